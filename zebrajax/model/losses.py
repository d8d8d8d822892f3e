"""The ZebraPose losses, pure and jit-friendly, with the EMA bit-error histogram as explicit state.

Symbols (the official loss code's): z_0 the mask logit, z_j the code logits, g_j the target bits
(or digits), m the target mask (visible by default), M = 1[sigmoid(z_0) > 0.5] the hard predicted
mask (no gradient).

- mask loss: L_mask = mean_{b,x,y} |sigmoid(z_0) - m|  (L1 on the sigmoid);
- batch bit-error rate: h_j = sum |round(sigmoid(z_j)) - g_j| M / (sum M + 1) over the batch;
- histogram: H <- h at step 0, H <- lam h + (1 - lam) H afterwards (lam = 0.05), updated before
  the weights, so the current batch counts; H is carried in the train state and checkpointed;
- weights: w_j = exp(s min(H_j, c - H_j)), no gradient (official s = 3, c = 0.51; the paper's
  s = 0.5, c = 0.5 selectable; ``hist_weighting=False`` gives w = 1, plain BCE);
- code loss: l_j = mean_{b,x,y} BCEWithLogits(M z_j, g_j) (pixels outside M get logit 0: a
  constant log 2 with no gradient that stays in the denominator, as the official code);
  ``masked_mean=True`` divides by sum M instead; L_hier = sum_j w_j l_j / sum_j w_j;
- radix r > 2: cross-entropy per digit over r logits, masked the same way, w = 1 (the histogram
  is still tracked, as the per-digit error rate, for logging);
- total: L = alpha L_hier + L_mask, alpha = 3.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from zebrajax import config
from zebrajax.surface import codes as codes_lib


@dataclasses.dataclass(frozen=True)
class LossConfig:
    """The ``loss`` section of the config, whole, with the code's ``bits`` and ``radix``:
    ``LossConfig(bits=cfg.net.bits, radix=cfg.net.radix, **cfg.loss)`` (the defaults, the
    official ones, live in ``zebrajax.config.base()``)."""

    bits: int
    radix: int
    hist_weighting: bool
    ema: float  # lambda of the histogram EMA
    sharpness: float  # s: official 3 (paper 0.5)
    center: float  # c: official 0.51 (paper 0.5)
    code_weight: float  # alpha
    masked_mean: bool  # False: official mean over all pixels
    mask_target: str  # "visible" (official default) or "full"

    @classmethod
    def from_config(cls, cfg) -> "LossConfig":
        return cls(bits=int(cfg.net.bits), radix=int(cfg.net.radix), **cfg.loss)

    @classmethod
    def from_defaults(cls, **changes) -> "LossConfig":
        """``config.base()``'s loss (and code length) with ``changes``."""
        return cls(**{**cls.from_config(config.base()).__dict__, **changes})

    def __post_init__(self):
        codes_lib.num_digits(self.bits, self.radix)
        if self.radix != 2 and self.hist_weighting:
            raise ValueError("histogram weighting exists only for binary codes (radix 2); set "
                             "hist_weighting=False for radix > 2, as the paper's radix ablation")
        if self.mask_target not in ("visible", "full"):
            raise ValueError(f"mask_target must be 'visible' or 'full', got {self.mask_target!r}")

    @property
    def num_digits(self) -> int:
        return codes_lib.num_digits(self.bits, self.radix)


def init_hist(cfg: LossConfig) -> jax.Array:
    """(n_digits,) float32 zeros: the histogram before the first step."""
    return jnp.zeros((cfg.num_digits,), jnp.float32)


def digit_targets(code_map: jax.Array, cfg: LossConfig) -> jax.Array:
    """(B, H, W) int codes (-1 = background) -> (B, H, W, n_digits) int32 digits, MSB first.

    Background pixels get digit 0 everywhere, as id 0 in the official labels.
    """
    c = jnp.where(code_map >= 0, code_map, 0).astype(jnp.uint32)
    return codes_lib.codes_to_digits(c, cfg.bits, cfg.radix).astype(jnp.int32)


def hist_weights(hist: jax.Array, cfg: LossConfig) -> jax.Array:
    """w_j = exp(s min(H_j, c - H_j)), or ones without histogram weighting."""
    if not cfg.hist_weighting:
        return jnp.ones_like(hist)
    return jnp.exp(cfg.sharpness * jnp.minimum(hist, cfg.center - hist))


def _bce_with_logits(z, g):
    return jnp.maximum(z, 0.0) - z * g + jnp.log1p(jnp.exp(-jnp.abs(z)))


def zebrapose_loss(outputs: dict, batch: dict, hist: jax.Array, step: jax.Array, cfg: LossConfig):
    """The training loss.

    Args:
      outputs: {"mask": (B, H, W) logits, "codes": (B, H, W, n) logits (radix 2) or
        (B, H, W, n, r)}.
      batch: {"mask": (B, H, W) visible mask 0/1, "full_mask": (B, H, W) (only for
        mask_target="full"), "codes": (B, H, W) int codes, -1 = background}.
      hist: (n,) the carried histogram; step: () int, the step of this batch (0 = first).
    Returns:
      (loss, aux) with aux = {"hist": (n,) the updated histogram, "metrics": dict of scalars and
      (n,) vectors: mask_loss, code_loss, bit_error (this batch's h), hist, weights}.
    """
    z0 = outputs["mask"].astype(jnp.float32)
    zc = outputs["codes"].astype(jnp.float32)
    target_mask = batch["full_mask"] if cfg.mask_target == "full" else batch["mask"]
    m = target_mask.astype(jnp.float32)
    prob = jax.nn.sigmoid(z0)
    mask_loss = jnp.mean(jnp.abs(prob - m))
    pred = jax.lax.stop_gradient((prob > 0.5).astype(jnp.float32))  # (B, H, W)
    denom_all = pred.size
    g = digit_targets(batch["codes"], cfg)  # (B, H, W, n)
    if cfg.radix == 2:
        zc_sg = jax.lax.stop_gradient(zc)
        bit_pred = (jax.nn.sigmoid(zc_sg) > 0.5).astype(jnp.float32)
        err = jnp.abs(bit_pred - g) * pred[..., None]
        z_masked = zc * pred[..., None]
        per_px = _bce_with_logits(z_masked, g.astype(jnp.float32))  # (B, H, W, n)
    else:
        zc_sg = jax.lax.stop_gradient(zc)
        err = (jnp.argmax(zc_sg, axis=-1) != g).astype(jnp.float32) * pred[..., None]
        z_masked = zc * pred[..., None, None]
        logp = jax.nn.log_softmax(z_masked, axis=-1)
        per_px = -jnp.take_along_axis(logp, g[..., None], axis=-1)[..., 0]  # (B, H, W, n)
    sum_pred = jnp.sum(pred)
    bit_error = jax.lax.stop_gradient(jnp.sum(err, axis=(0, 1, 2)) / (sum_pred + 1.0))
    new_hist = jnp.where(step == 0, bit_error, cfg.ema * bit_error + (1.0 - cfg.ema) * hist)
    w = jax.lax.stop_gradient(hist_weights(new_hist, cfg))
    if cfg.masked_mean:
        per_digit = jnp.sum(per_px * pred[..., None], axis=(0, 1, 2)) / jnp.maximum(sum_pred, 1.0)
    else:
        per_digit = jnp.sum(per_px, axis=(0, 1, 2)) / denom_all
    code_loss = jnp.sum(w * per_digit) / jnp.sum(w)
    loss = cfg.code_weight * code_loss + mask_loss
    metrics = {"loss": loss, "mask_loss": mask_loss, "code_loss": code_loss,
               "bit_error": bit_error, "hist": new_hist, "weights": w,
               "pred_mask_fraction": sum_pred / denom_all}
    return loss, {"hist": new_hist, "metrics": metrics}
