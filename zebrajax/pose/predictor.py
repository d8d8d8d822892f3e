"""The public inference API.

    from zebrajax import predict                               # (this module, re-exported)
    predictor = predict.load("runs/ycbv/obj_000002")          # a training workdir (or checkpoint)
    poses = predictor.predict(image_rgb, K, boxes)             # boxes: (N, 4) x, y, w, h px
    for p in poses:
        if p.ok:
            print(p.R, p.t, p.score, p.inliers)
        else:
            print("no pose:", p.reason)

Per box: crop (the padded box, the training crop method), the network (jitted, on a batch of
ROIs), then - also jitted - the code -> 3D lookup and the exact inverse pixel mapping on device,
and PnP by OpenCV through ``jax.pure_callback``.  Nothing raises for an empty mask or too few
points: that pose has ``ok=False`` and a ``reason``.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from functools import partial
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from zebrajax import config as config_lib
from zebrajax.data import crops as crops_lib
from zebrajax.model import checkpoint, network
from zebrajax.model.checkpoint import ENCODING_FILE
from zebrajax.pose import pnp
from zebrajax.surface import encoding as encoding_lib


@dataclasses.dataclass(frozen=True)
class Pose:
    """One estimate: R (3, 3) and t (3,) mm, model -> camera."""

    R: np.ndarray
    t: np.ndarray
    score: float  # the detection score when given, else the inlier fraction
    inliers: int
    correspondences: int
    ok: bool
    reason: str = ""


def _bucket(n: int) -> int:
    """Pad ROI batches to powers of two so few shapes are compiled."""
    b = 1
    while b < n:
        b *= 2
    return b


class Predictor:
    """Network + surface encoding + settings of one object.

    Args:
      apply_fn: (images (B, S, S, 3) uint8 RGB, crops (B, 2, 3) affines full image -> output
        map) -> (mask logits (B, s, s), code logits); :func:`load` builds it from a checkpoint
        (the network ignores the affines).  ``--codes-from-labels`` evaluation and tests pass
        functions that crop ground-truth code maps with the affines instead.
      encoding: the object's :class:`zebrajax.surface.encoding.SurfaceEncoding`, or None for a network
        without one (e.g. converted without ``--codes``): :meth:`raw_outputs` works, while
        :meth:`predict` and :attr:`encoding` raise a ValueError saying what is missing.
      config: the training config (a ConfigDict or its saved dict), laid over
        :func:`zebrajax.config.base` (:func:`zebrajax.config.restore`; None: the defaults):
        the crops (``input_size``, ``crop_method``, ``padding``), ``net.radix``, ``input_bgr``
        and the default solver (``pnp``) come from it, as in training.
      obj_id: the object.  variables, net: the network's, when made by :func:`from_variables`
        (for :meth:`raw_outputs` on float crops).
    """

    def __init__(self, apply_fn: Callable, encoding: encoding_lib.SurfaceEncoding | None,
                 config=None, *, obj_id: int = 0, variables=None, net=None):
        cfg = config_lib.restore(config or {})
        self.apply_fn = apply_fn
        self._encoding = encoding
        self.input_size = int(cfg.input_size)
        self.crop_method = cfg.crop_method
        self.padding = float(cfg.padding)
        self.radix = int(cfg.net.radix)
        self.input_bgr = bool(cfg.input_bgr)
        self.obj_id = int(obj_id)
        self.config = json.loads(cfg.to_json())
        self.variables = variables
        self.net = net
        self.checkpoint = {}  # {"which", "step", "workdir"} when made by load()
        self._post = {}

    @property
    def encoding(self) -> encoding_lib.SurfaceEncoding:
        if self._encoding is None:
            raise ValueError(
                f"this model has no surface encoding ({ENCODING_FILE} in its workdir), so it "
                "gives raw_outputs() but no poses; for a converted model rerun python -m "
                "zebrajax.convert with --codes FILE, or copy the object's encoding .npz there")
        return self._encoding

    @property
    def bits(self) -> int:
        return self.encoding.bits

    def crops(self, image: np.ndarray, boxes) -> tuple[np.ndarray, np.ndarray]:
        """ROIs (N, S, S, 3) uint8 and their affines (N, 2, 3) full image -> output map."""
        img = np.asarray(image)
        if img.ndim == 2:
            img = np.repeat(img[:, :, None], 3, axis=2)
        h, w = img.shape[:2]
        rois, affines = [], []
        for b in np.asarray(boxes, np.float64).reshape(-1, 4):
            box = crops_lib.pad_box(b, self.padding)
            a_in, a_out = crops_lib.crop_affines(box, self.input_size, self.crop_method, (w, h))
            rois.append(crops_lib.warp_image(img, a_in, self.input_size))
            affines.append(a_out)
        return np.stack(rois), np.stack(affines).astype(np.float32)

    def raw_outputs(self, rois) -> tuple[np.ndarray, np.ndarray]:
        """Mask and code logits of a batch of ROIs.

        For a network loaded from a checkpoint, ``rois`` are (B, S, S, 3) uint8 RGB crops, or
        float32 crops already normalised the way the network expects (for comparing outputs
        with another implementation).
        """
        rois = np.asarray(rois)
        if rois.dtype != np.uint8 and self.net is not None:
            out = _apply_normalised(self.net, self.variables, jnp.asarray(rois, jnp.float32))
            return np.asarray(out["mask"]), np.asarray(out["codes"])
        mask, codes = self.apply_fn(jnp.asarray(rois), None)
        return np.asarray(mask), np.asarray(codes)

    def _postprocess(self, solver: pnp.SolverConfig, ignore_bits: int):
        """The jitted lookup + PnP of a ROI batch, keeping the first bits - ignore_bits bits."""
        key = (solver, ignore_bits)
        if key not in self._post:
            s = self.radix.bit_length() - 1
            kept_digits = (self.bits - ignore_bits) // s
            table = jnp.asarray(self.encoding.table(self.bits - ignore_bits))
            bits, radix = self.bits - ignore_bits, self.radix

            def post(mask, codes, crops, K):
                codes = codes[..., :kept_digits] if radix == 2 else codes[..., :kept_digits, :]

                def one(m, c, a):
                    p3, p2, v = pnp.correspondences(m, c, a, table, bits, radix)
                    R, t, n, reason = pnp.solve_pnp(p3, p2, v, K, solver, pnp.px_per_cell(a))
                    return R, t, n, reason, jnp.sum(v)

                return jax.vmap(one)(mask, codes, crops)

            self._post[key] = jax.jit(post)
        return self._post[key]

    def predict(self, image: np.ndarray, K: np.ndarray, boxes, scores=None,
                solver: str | pnp.SolverConfig | None = None, ignore_bits: int = 0,
                timings: dict | None = None) -> list[Pose]:
        """Poses for the boxes of one image.

        Args:
          image: (H, W, 3) uint8 RGB (or (H, W) gray).  K: (3, 3) the image's intrinsics.
          boxes: (N, 4) [x, y, w, h] px (BOP convention).  scores: (N,) detection scores.
          solver: a :class:`zebrajax.pose.pnp.SolverConfig`; or None for the ``pnp`` section of the
            training config (the paper's RANSAC/EPnP, 2 px, where it has none); or a name of
            :data:`zebrajax.pose.pnp.SOLVERS`, with that section's threshold and refinement.
          ignore_bits: use only the first ``bits - ignore_bits`` bits (the paper's Fig. 4b).
          timings: if a dict, filled with the seconds of "crop_network_s" and
            "postprocess_pnp_s" and the raw "outputs" (mask logits, code logits, affines) of the
            boxes, as NumPy arrays.
        """
        boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
        n = len(boxes)
        if n == 0:
            return []
        if not 0 <= ignore_bits < self.bits:
            raise ValueError(f"ignore_bits must be in [0, {self.bits}), got {ignore_bits}")
        if self.radix != 2 and ignore_bits % (self.radix.bit_length() - 1):
            raise ValueError(f"ignore_bits must drop whole radix-{self.radix} digits")
        cfg = solver if isinstance(solver, pnp.SolverConfig) else pnp.from_config(self.config, solver)
        t0 = time.perf_counter()
        rois, affines = self.crops(image, boxes)
        nb = _bucket(n)
        pad = nb - n
        if pad:
            rois = np.concatenate([rois, np.zeros((pad,) + rois.shape[1:], rois.dtype)])
            affines = np.concatenate([affines, np.repeat(affines[:1], pad, 0)])
        mask, codes = self.apply_fn(jnp.asarray(rois), affines)
        mask, codes = jax.block_until_ready((mask, codes))
        t1 = time.perf_counter()
        R, t, inl, reason, ncorr = self._postprocess(cfg, ignore_bits)(
            mask, codes, jnp.asarray(affines), jnp.asarray(K, jnp.float32))
        R, t, inl, reason, ncorr = (np.asarray(x) for x in (R, t, inl, reason, ncorr))
        if timings is not None:
            timings["crop_network_s"] = t1 - t0
            timings["postprocess_pnp_s"] = time.perf_counter() - t1
            timings["outputs"] = (np.asarray(mask)[:n], np.asarray(codes)[:n], affines[:n])
        out = []
        for i in range(n):
            ok = int(reason[i]) == 0
            nc = int(ncorr[i])
            if scores is not None:
                score = float(np.asarray(scores).reshape(-1)[i])
            else:
                score = float(inl[i]) / nc if nc else 0.0
            out.append(Pose(R=R[i].astype(np.float64), t=t[i].astype(np.float64), score=score,
                            inliers=int(inl[i]), correspondences=nc, ok=ok,
                            reason="" if ok else ("empty mask" if nc == 0 else
                                                  pnp.FAIL_REASONS[int(reason[i])])))
        return out


@partial(jax.jit, static_argnames=("net", "bgr"))
def _forward(variables, images, *, net, bgr: bool):
    """Mask and code logits of uint8 crops (variables are an argument, so predictors of the same
    network - e.g. one per validation during training - share one compiled function)."""
    out = net.apply(variables, network.normalize_images(images, bgr), train=False)
    return out["mask"], out["codes"]


@partial(jax.jit, static_argnums=(0,))
def _apply_normalised(net, variables, x):
    return net.apply(variables, x, train=False)


def load(workdir_or_checkpoint: str, step: int | None = None, which: str = "last") -> Predictor:
    """A :class:`Predictor` from a training workdir, a ``checkpoints/`` or ``best/`` folder or one
    checkpoint step folder (its step is used).

    ``which``: "last" (the newest checkpoint, or ``step``), "best" (the best one by validation
    ADD(-S), kept in ``best/`` when training validated) or "auto" (best if there is one, else
    last).  A path inside ``best/`` means "best".
    """
    if which not in ("last", "best", "auto"):
        raise ValueError(f"which must be 'last', 'best' or 'auto', got {which!r}")
    path = os.path.abspath(os.fspath(workdir_or_checkpoint))
    workdir = checkpoint.resolve_workdir(path)
    if os.path.relpath(path, workdir).split(os.sep)[0] == checkpoint.BEST:
        which = "best"
    if step is None and os.path.basename(path).isdigit():
        step = int(os.path.basename(path))
    if which == "auto":
        which = "best" if checkpoint.read_config(workdir, checkpoint.BEST) is not None else "last"
    subdir = checkpoint.BEST if which == "best" else checkpoint.CHECKPOINTS
    cfg_json = checkpoint.read_config(workdir, subdir)
    if cfg_json is None:
        raise FileNotFoundError(f"{workdir}/{subdir} holds no finished checkpoint")
    cfg = config_lib.restore(cfg_json)
    template = network.abstract_variables(network.make_net(cfg), cfg.input_size)
    mngr = checkpoint.manager(workdir, subdir=subdir)
    try:
        step, variables = checkpoint.restore_variables(mngr, template, step)
    finally:
        mngr.close()
    enc_path = os.path.join(workdir, ENCODING_FILE)
    enc = None  # without one (a converted model without --codes), only raw_outputs() works
    if os.path.isfile(enc_path):
        enc = encoding_lib.load(enc_path)
        if enc.bits != cfg.net.bits:
            raise ValueError(f"{enc_path} has {enc.bits} bits, the network {cfg.net.bits}")
    obj = os.path.basename(workdir)
    obj_id = int(obj.split("_")[-1]) if obj.startswith("obj_") else int(cfg.objects[0])
    pred = from_variables(cfg, variables, enc, obj_id)
    pred.checkpoint = {"which": which, "step": int(step), "workdir": workdir}
    return pred


def from_variables(cfg, variables, enc: encoding_lib.SurfaceEncoding, obj_id: int) -> Predictor:
    """A :class:`Predictor` for network ``variables`` ({"params", "batch_stats"}) of the network
    that ``cfg`` describes (a ConfigDict or its saved dict, laid over the defaults by
    :func:`zebrajax.config.restore`), with the object's encoding ``enc``."""
    cfg = config_lib.restore(cfg)
    net = network.make_net(cfg)
    bgr = bool(cfg.input_bgr)

    def apply_fn(images, crops):
        del crops  # the network sees the crops only
        return _forward(variables, images, net=net, bgr=bgr)

    return Predictor(apply_fn, enc, cfg, obj_id=obj_id, variables=variables, net=net)
