"""The ZebraPose losses, pure and jit-friendly, with the EMA bit-error histogram as explicit state.

Symbols (the official loss code's): z_0 the mask logit, z_j the code logits, g_j the target bits
(or digits), m the target mask (visible by default), M = 1[sigmoid(z_0) > 0.5] the hard predicted
mask (no gradient).

- mask loss: L_mask = mean_{b,x,y} |sigmoid(z_0) - m|  (L1 on the sigmoid, the official
  ``mask_loss="l1"``), or mean_{b,x,y} BCEWithLogits(z_0, m) (``mask_loss="bce"``).  The L1
  gradient, dL/dz_0 = sign(sigmoid(z_0) - m) sigmoid'(z_0), weights every pixel alike and
  vanishes once a logit saturates, so when background pixels (most of a crop) win early, an
  empty predicted mask is a fixed point: the collapse the training loop's restart guard
  catches.  The BCE gradient, sigmoid(z_0) - m, stays near -1 on a missed object pixel however
  negative its logit;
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

A multi-object network carries one histogram row per object, (K, n): each object's h, EMA,
weights and L_hier are computed over its own samples, and the code term is their mean weighted
by the objects' sample counts in the batch (:func:`zebrapose_loss`).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from zebrajax import config
from zebrajax.surface import codes as codes_lib


MASK_LOSSES = ("l1", "bce")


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
    mask_loss: str = "l1"  # "l1" (official: L1 on the sigmoid) or "bce"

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
        if self.mask_loss not in MASK_LOSSES:
            raise ValueError(f"loss.mask_loss must be one of {MASK_LOSSES}, got {self.mask_loss!r}")

    @property
    def num_digits(self) -> int:
        return codes_lib.num_digits(self.bits, self.radix)


def init_hist(cfg: LossConfig, num_objects: int = 0) -> jax.Array:
    """The histogram before the first step: (n_digits,) zeros for a one-object network, or
    (num_objects, n_digits) NaN for a multi-object one (NaN: the object was not seen yet; its
    first batch sets its row, as step 0 does for one object)."""
    if num_objects:
        return jnp.full((int(num_objects), cfg.num_digits), jnp.nan, jnp.float32)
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


def zebrapose_loss(outputs: dict, batch: dict, hist: jax.Array, step: jax.Array, cfg: LossConfig,
                   obj_index: jax.Array | None = None):
    """The training loss.

    Args:
      outputs: {"mask": (B, H, W) logits, "codes": (B, H, W, n) logits (radix 2) or
        (B, H, W, n, r)}.
      batch: {"mask": (B, H, W) visible mask 0/1, "full_mask": (B, H, W) (only for
        mask_target="full"), "codes": (B, H, W) int codes, -1 = background}.
      hist: (n,) the carried histogram of a one-object network, or (K, n) one per object of a
        multi-object network (NaN rows: not seen yet).  step: () int, the step of this batch
        (0 = first; used for the one-object histogram).
      obj_index: (B,) int in [0, K), each sample's object (needed with a (K, n) ``hist``).
    Returns:
      (loss, aux) with aux = {"hist": the updated histogram, "metrics": dict of scalars and
      (n,) - or (K, n) - vectors: mask_loss, code_loss, bit_error (this batch's h; NaN for an
      object absent from the batch), hist, weights, pred_mask_fraction (pooled over the batch)
      and, multi-object only, object_mask_fraction (K,): each object's (NaN where absent)}.

    Multi-object: each object k has its own h_k (over its samples' pixels), its own EMA row
    (updated only when it is in the batch), weights and hierarchical term L_k (per-digit means
    over its samples' pixels); L_hier = sum_k (B_k / B) L_k with B_k its samples in the batch.
    With one object this is exactly the one-object loss.  The mask loss is over all pixels.
    """
    if hist.ndim == 1:  # one object: row 0 of a 1-object histogram; "not seen" = step 0
        first = jnp.where(step == 0, jnp.nan, hist)[None]
        loss, aux = _per_object_loss(outputs, batch, first,
                                     jnp.zeros(outputs["mask"].shape[:1], jnp.int32), cfg)
        aux["hist"] = aux["hist"][0]
        for k in ("bit_error", "hist", "weights"):
            aux["metrics"][k] = aux["metrics"][k][0]
        del aux["metrics"]["object_mask_fraction"]  # = pred_mask_fraction
        return loss, aux
    if obj_index is None:
        raise ValueError(f"a per-object histogram {hist.shape} needs obj_index (each sample's "
                         "object)")
    return _per_object_loss(outputs, batch, hist, obj_index, cfg)


def _per_object_loss(outputs, batch, hist, obj_index, cfg: LossConfig):
    z0 = outputs["mask"].astype(jnp.float32)
    zc = outputs["codes"].astype(jnp.float32)
    target_mask = batch["full_mask"] if cfg.mask_target == "full" else batch["mask"]
    m = target_mask.astype(jnp.float32)
    prob = jax.nn.sigmoid(z0)
    if cfg.mask_loss == "bce":
        mask_loss = jnp.mean(_bce_with_logits(z0, m))
    else:
        mask_loss = jnp.mean(jnp.abs(prob - m))
    pred = jax.lax.stop_gradient((prob > 0.5).astype(jnp.float32))  # (B, H, W)
    B, H, W = pred.shape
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
    # Per-sample sums, then per object through the (B, K) one-hot membership.
    onehot = jax.nn.one_hot(obj_index, hist.shape[0], dtype=jnp.float32)  # (B, K)
    count = jnp.sum(onehot, axis=0)  # (K,) samples of each object
    present = count > 0
    pred_k = onehot.T @ jnp.sum(pred, axis=(1, 2))  # (K,)
    err_k = onehot.T @ jnp.sum(err, axis=(1, 2))  # (K, n)
    bit_error = jax.lax.stop_gradient(err_k / (pred_k + 1.0)[:, None])
    ema = cfg.ema * bit_error + (1.0 - cfg.ema) * hist
    new_hist = jnp.where(present[:, None], jnp.where(jnp.isnan(hist), bit_error, ema), hist)
    w = jax.lax.stop_gradient(jnp.where(present[:, None], hist_weights(new_hist, cfg), 1.0))
    if cfg.masked_mean:
        sums = onehot.T @ jnp.sum(per_px * pred[..., None], axis=(1, 2))
        per_digit = sums / jnp.maximum(pred_k, 1.0)[:, None]
    else:
        per_digit = (onehot.T @ jnp.sum(per_px, axis=(1, 2))) / (
            jnp.maximum(count, 1.0) * (H * W))[:, None]
    code_k = jnp.sum(w * per_digit, axis=1) / jnp.sum(w, axis=1)  # (K,)
    code_loss = jnp.sum(count * code_k) / B
    loss = cfg.code_weight * code_loss + mask_loss
    nan = jnp.float32(jnp.nan)
    metrics = {"loss": loss, "mask_loss": mask_loss, "code_loss": code_loss,
               "bit_error": jnp.where(present[:, None], bit_error, nan), "hist": new_hist,
               "weights": jnp.where(present[:, None], w, nan),
               "pred_mask_fraction": jnp.sum(pred) / pred.size,
               # each object's own predicted-mask fraction (NaN: not in the batch), so that
               # one object's empty mask is seen beside the others' (the collapse guard)
               "object_mask_fraction": jnp.where(present, pred_k / (jnp.maximum(count, 1.0)
                                                                    * (H * W)), nan)}
    return loss, {"hist": new_hist, "metrics": metrics}
