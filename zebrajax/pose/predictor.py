"""The public inference API.

    from zebrajax import predict                               # (this module, re-exported)
    predictor = predict.load("runs/ycbv/obj_000002")          # a training workdir (or checkpoint)
    poses = predictor.predict(image_rgb, K, boxes)             # boxes: (N, 4) x, y, w, h px
    router = predict.load("runs/ycbv")                        # a run folder: all its objects
    poses = router.predict(image_rgb, K, boxes, obj_ids=ids)  # each box by its object's head
    for p in poses:
        if p.ok:
            print(p.R, p.t, p.score, p.inliers)
        else:
            print("no pose:", p.reason)

Per box: crop (the padded box, the training crop method), the network (jitted, on a batch of
ROIs), then - also jitted - the code -> 3D lookup and the exact inverse pixel mapping on device,
and PnP by OpenCV through ``jax.pure_callback``.

The contract of :meth:`Predictor.predict`:

- an argument that concerns the whole call is checked before any work and a bad one is a
  ``ValueError`` that names it: the image (``(H, W, 3)`` or ``(H, W)`` / ``(H, W, 1)`` gray,
  uint8, or float in [0, 1]; 16-bit, integer, boolean, RGBA, channel-first and empty images
  are refused), ``K`` (3 x 3, finite, positive focal lengths, last row 0 0 1), ``boxes``
  (``(N, 4)`` numbers) and ``scores`` (``N`` finite numbers);
- a bad box (not finite, under 1 px wide or high, or not overlapping the image) gives that box
  ``ok=False`` with the reason; the other boxes are computed as if it were absent;
- a pose is ``ok`` only if PnP succeeded, it is finite, the object lies in front of the camera
  (t_z > 0) and its model origin projects near its box (within one box size); otherwise
  ``ok=False`` and the ``reason`` (an empty mask, too few points, PnP failure, ...).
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


def check_image(image) -> np.ndarray:
    """The image as (H, W, 3) uint8 RGB, or a ValueError that says what is wrong with it."""
    if image is None:
        raise ValueError("image is None; expected an (H, W, 3) uint8 RGB array")
    img = np.asarray(image)
    if img.dtype == object or not (np.issubdtype(img.dtype, np.number) or img.dtype == bool):
        raise ValueError(f"image must be a numeric array, got dtype {img.dtype}")
    if img.ndim == 3 and img.shape[0] in (1, 3, 4) and img.shape[2] > 4:
        raise ValueError(f"image has shape {img.shape}: channel-first; pass it as (H, W, C) "
                         "(image.transpose(1, 2, 0))")
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    if img.ndim == 3 and img.shape[2] == 4:
        raise ValueError("image has 4 channels (RGBA?); pass the RGB channels, image[..., :3]")
    if not (img.ndim == 2 or (img.ndim == 3 and img.shape[2] == 3)):
        raise ValueError(f"image must be (H, W, 3) RGB or (H, W) gray, got shape {img.shape}")
    if img.shape[0] < 1 or img.shape[1] < 1:
        raise ValueError(f"image is empty: shape {img.shape}")
    if img.dtype == bool:
        raise ValueError("image is boolean (a mask?); expected uint8 RGB")
    if np.issubdtype(img.dtype, np.floating):
        if not np.isfinite(img).all():
            raise ValueError("image has NaN or infinite values")
        lo, hi = float(img.min()), float(img.max())
        if lo < 0.0 or hi > 1.0:
            raise ValueError(f"a float image must lie in [0, 1], this one spans [{lo:g}, {hi:g}]"
                             " (for 0-255 values pass image.astype(np.uint8))")
        img = np.round(img * 255.0).astype(np.uint8)
    elif img.dtype != np.uint8:
        raise ValueError(f"image must be uint8 (or float in [0, 1]), got {img.dtype}"
                         + (": convert 16-bit images to 8 bits first" if img.dtype == np.uint16
                            else ""))
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    return img


def check_K(K) -> np.ndarray:
    try:
        K = np.asarray(K, np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"K must be a 3x3 array of numbers, got {K!r}") from None
    if K.shape != (3, 3):
        raise ValueError(f"K must be 3x3, got shape {K.shape}")
    if not np.isfinite(K).all():
        raise ValueError(f"K has NaN or infinite entries: {K.tolist()}")
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise ValueError(f"K's focal lengths must be positive, got fx={K[0, 0]}, fy={K[1, 1]}")
    if not np.allclose(K[2], [0.0, 0.0, 1.0]):
        raise ValueError(f"K's last row must be [0, 0, 1], got {K[2].tolist()}")
    return K


def check_boxes(boxes, scores) -> tuple[np.ndarray, np.ndarray | None]:
    try:
        arr = np.asarray(boxes, np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"boxes must be (N, 4) numbers [x, y, w, h], got {boxes!r}") from None
    if arr.size == 0:
        arr = arr.reshape(0, 4)
    if arr.ndim == 1 and arr.size == 4:
        arr = arr[None]
    if arr.ndim != 2 or arr.shape[1] != 4:
        raise ValueError(f"boxes must be (N, 4) [x, y, w, h], got shape {arr.shape}")
    if scores is None:
        return arr, None
    try:
        s = np.asarray(scores, np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise ValueError(f"scores must be {len(arr)} numbers, got {scores!r}") from None
    if s.shape != (len(arr),):
        raise ValueError(f"scores has {s.size} values for {len(arr)} boxes")
    if not np.isfinite(s).all():
        raise ValueError(f"scores must be finite, got {s.tolist()}")
    return arr, s


def box_problem(box: np.ndarray, width: int, height: int) -> str:
    """Why a box [x, y, w, h] cannot be used ("" when it can)."""
    x, y, w, h = box
    if not np.isfinite(box).all():
        return f"box {box.tolist()} is not finite"
    if w < 1 or h < 1:
        return f"box {box.tolist()} is under 1 px wide or high"
    if x >= width or y >= height or x + w <= 0 or y + h <= 0:
        return f"box {box.tolist()} does not overlap the {width}x{height} image"
    return ""


def pose_problem(R: np.ndarray, t: np.ndarray, K: np.ndarray, box: np.ndarray) -> str:
    """Why a solved pose is not a pose of the object in its box ("" when it is): its kind, then
    after a colon the numbers of this case."""
    if not (np.isfinite(R).all() and np.isfinite(t).all()):
        return "pose is not finite"
    if not t[2] > 0:
        return f"pose puts the object behind the camera: t_z = {t[2]:.1f} mm"
    u = K[0, 0] * t[0] / t[2] + K[0, 2]
    v = K[1, 1] * t[1] / t[2] + K[1, 2]
    x, y, w, h = box
    if not (x - w <= u <= x + 2 * w and y - h <= v <= y + 2 * h):
        return (f"pose centre away from its box: projects to ({u:.0f}, {v:.0f}), box "
                f"[{x:.0f}, {y:.0f}, {w:.0f}, {h:.0f}]")
    return ""


def _failed(reason: str, score: float = 0.0) -> "Pose":
    return Pose(R=np.eye(3), t=np.zeros(3), score=score, inliers=0, correspondences=0,
                ok=False, reason=reason)


def _bucket(n: int) -> int:
    """Pad ROI batches to powers of two so few shapes are compiled."""
    b = 1
    while b < n:
        b *= 2
    return b


@partial(jax.jit, static_argnames=("solver", "bits", "radix", "kept_digits"))
def _lookup_and_solve(mask, codes, crops, K, *, table, solver, bits, radix, kept_digits):
    """Lookup + PnP of a ROI batch (the first ``kept_digits`` digits of each code). One compiled
    program for every predictor of the same settings and table size: the table is an argument,
    not a constant (``--codes-from-labels`` makes a predictor per image)."""
    codes = codes[..., :kept_digits] if radix == 2 else codes[..., :kept_digits, :]

    def one(m, c, a):
        p3, p2, v = pnp.correspondences(m, c, a, table, bits, radix)
        R, t, n, reason = pnp.solve_pnp(p3, p2, v, K, solver, pnp.px_per_cell(a))
        return R, t, n, reason, jnp.sum(v)

    return jax.vmap(one)(mask, codes, crops)


class Predictor:
    """Network + surface encoding + settings of one object.

    Args:
      apply_fn: (images (B, S, S, 3) uint8 RGB, crops (B, 2, 3) affines full image -> output
        map) -> (mask logits (B, s, s), code logits); :func:`load` builds it from a checkpoint
        (the network ignores the affines).  ``--codes-from-labels`` evaluation and tests pass
        functions that crop ground-truth code maps with the affines instead.
      encoding: the object's :class:`zebrajax.surface.encoding.SurfaceEncoding`, or None for a
        network without one (e.g. converted without ``--codes``): :meth:`raw_outputs` works, while
        :meth:`predict` and :attr:`encoding` raise a ValueError saying what is missing.
      config: the training config (a ConfigDict or its saved dict), laid over
        :func:`zebrajax.config.base` (:func:`zebrajax.config.restore`; None: the defaults):
        the crops (``input_size``, ``crop_method``, ``padding``), ``net.radix``, ``input_bgr``
        and the default solver (``pnp``) come from it, as in training.
      obj_id: the object.  variables, net: the network's, when made by :func:`from_variables`
        (for :meth:`raw_outputs` on float crops).  head: the object's head in a multi-object
        network (None for a one-object network).
    """

    def __init__(self, apply_fn: Callable, encoding: encoding_lib.SurfaceEncoding | None,
                 config=None, *, obj_id: int = 0, variables=None, net=None,
                 head: int | None = None):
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
        self.head = head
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
        img = check_image(image)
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
            out = _apply_normalised(self.net, self.variables, jnp.asarray(rois, jnp.float32),
                                    _heads(self.head, len(rois)))
            return np.asarray(out["mask"]), np.asarray(out["codes"])
        mask, codes = self.apply_fn(jnp.asarray(rois), None)
        return np.asarray(mask), np.asarray(codes)

    def _postprocess(self, solver: pnp.SolverConfig, ignore_bits: int):
        """The jitted lookup + PnP of a ROI batch, keeping the first bits - ignore_bits bits."""
        key = (solver, ignore_bits)
        if key not in self._post:
            s = self.radix.bit_length() - 1
            bits = self.bits - ignore_bits
            table = jnp.asarray(self.encoding.table(bits))
            self._post[key] = partial(_lookup_and_solve, table=table, solver=solver, bits=bits,
                                      radix=self.radix, kept_digits=bits // s)
        return self._post[key]

    @property
    def objects(self) -> tuple[int, ...]:
        return (self.obj_id,)

    def select(self, obj_id: int) -> "Predictor":
        """This predictor, if it is ``obj_id``'s (as :meth:`ObjectRouter.select`)."""
        if int(obj_id) != self.obj_id:
            raise ValueError(f"this predictor poses obj {self.obj_id}, not obj {obj_id}")
        return self

    def predict(self, image: np.ndarray, K: np.ndarray, boxes, scores=None,
                solver: str | pnp.SolverConfig | None = None, ignore_bits: int = 0,
                timings: dict | None = None, *, obj_ids=None) -> list[Pose]:
        """Poses for the boxes of one image.

        Args:
          image: (H, W, 3) uint8 RGB, (H, W) gray, or float in [0, 1] (see the module doc for
            what is refused).  K: (3, 3) the image's intrinsics.
          boxes: (N, 4) [x, y, w, h] px (BOP convention).  scores: (N,) detection scores.
          solver: a :class:`zebrajax.pose.pnp.SolverConfig`; or None for the ``pnp`` section of the
            training config (the paper's RANSAC/EPnP, 2 px, where it has none); or a name of
            :data:`zebrajax.pose.pnp.SOLVERS`, with that section's threshold and refinement.
          ignore_bits: use only the first ``bits - ignore_bits`` bits (the paper's Fig. 4b).
          timings: if a dict, filled with the seconds of "crop_network_s" and
            "postprocess_pnp_s" and the raw "outputs" (mask logits, code logits, affines) of the
            boxes, as NumPy arrays.
          obj_ids: each box's object (as :meth:`ObjectRouter.predict`); here every one must be
            this predictor's object (None: all are).
        """
        image = check_image(image)
        K = check_K(K)
        all_boxes, all_scores = check_boxes(boxes, scores)
        if obj_ids is not None:
            wrong = sorted(set(check_obj_ids(obj_ids, len(all_boxes)).tolist()) - {self.obj_id})
            if wrong:
                raise ValueError(f"obj_ids {wrong} given to the predictor of obj {self.obj_id}; "
                                 "load the run folder for a predictor of several objects")
        if len(all_boxes) == 0:
            return []
        h_img, w_img = image.shape[:2]
        problems = [box_problem(b, w_img, h_img) for b in all_boxes]
        good = [i for i, p in enumerate(problems) if not p]
        boxes = all_boxes[good]
        scores = None if all_scores is None else all_scores[good]
        n = len(boxes)
        if n == 0:
            return [_failed(p, 0.0 if all_scores is None else float(all_scores[i]))
                    for i, p in enumerate(problems)]
        if not 0 <= ignore_bits < self.bits:
            raise ValueError(f"ignore_bits must be in [0, {self.bits}), got {ignore_bits}")
        if self.radix != 2 and ignore_bits % (self.radix.bit_length() - 1):
            raise ValueError(f"ignore_bits must drop whole radix-{self.radix} digits")
        cfg = (solver if isinstance(solver, pnp.SolverConfig)
               else pnp.from_config(self.config, solver))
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
        solved = []
        for i in range(n):
            ok = int(reason[i]) == 0
            nc = int(ncorr[i])
            score = float(scores[i]) if scores is not None else (float(inl[i]) / nc if nc else 0.0)
            Ri, ti = R[i].astype(np.float64), t[i].astype(np.float64)
            why = "" if ok else ("empty mask" if nc == 0 else pnp.FAIL_REASONS[int(reason[i])])
            if ok:
                why = pose_problem(Ri, ti, K, boxes[i])
            solved.append(Pose(R=Ri, t=ti, score=score, inliers=int(inl[i]), correspondences=nc,
                               ok=not why, reason=why))
        out, it = [], iter(solved)
        for i, p in enumerate(problems):
            out.append(_failed(p, 0.0 if all_scores is None else float(all_scores[i])) if p
                       else next(it))
        return out


def check_obj_ids(obj_ids, n: int) -> np.ndarray:
    """``obj_ids`` as (n,) int64, or a ValueError naming what is wrong."""
    try:
        ids = np.asarray(obj_ids).reshape(-1)
    except (TypeError, ValueError):
        raise ValueError(f"obj_ids must be {n} integers, got {obj_ids!r}") from None
    if ids.shape != (n,):
        raise ValueError(f"obj_ids has {ids.size} values for {n} boxes")
    if ids.size and not (np.issubdtype(ids.dtype, np.integer)
                         or (np.issubdtype(ids.dtype, np.floating)
                             and np.all(ids == np.round(ids)))):
        raise ValueError(f"obj_ids must be integers, got {ids.tolist()}")
    return ids.astype(np.int64)


class ObjectRouter:
    """Predictors of several objects behind one :meth:`predict`, which sends each box to its
    object's network (a head of one multi-object network, or the object's own network).

    :func:`load` returns one for a run folder (``obj_XXXXXX/`` workdirs, ``all_objects/``, or
    both) or a multi-object workdir; :meth:`select` gives one object's :class:`Predictor`.
    """

    def __init__(self, predictors: dict):
        if not predictors:
            raise ValueError("ObjectRouter needs at least one object's predictor")
        self.predictors = {int(k): v for k, v in sorted(predictors.items())}

    @property
    def objects(self) -> tuple[int, ...]:
        return tuple(self.predictors)

    def select(self, obj_id: int) -> Predictor:
        """The :class:`Predictor` of ``obj_id``."""
        if int(obj_id) not in self.predictors:
            raise ValueError(f"no network for obj {obj_id}: this model poses objects "
                             f"{list(self.objects)}")
        return self.predictors[int(obj_id)]

    def predict(self, image: np.ndarray, K: np.ndarray, boxes, scores=None,
                solver: str | pnp.SolverConfig | None = None, ignore_bits: int = 0, *,
                obj_ids=None) -> list[Pose]:
        """Poses for the boxes of one image, box i posed by object ``obj_ids[i]``'s network;
        the arguments and the per-box contract are :meth:`Predictor.predict`'s.  ``obj_ids``
        may be left out when the router holds one object."""
        all_boxes, all_scores = check_boxes(boxes, scores)
        if obj_ids is None:
            if len(self.objects) != 1:
                raise ValueError("obj_ids is needed: this model poses objects "
                                 f"{list(self.objects)}")
            obj_ids = [self.objects[0]] * len(all_boxes)
        ids = check_obj_ids(obj_ids, len(all_boxes))
        unknown = sorted(set(ids.tolist()) - set(self.objects))
        if unknown:
            raise ValueError(f"obj_ids {unknown} have no network: this model poses objects "
                             f"{list(self.objects)}")
        image, K = check_image(image), check_K(K)
        out: list[Pose | None] = [None] * len(all_boxes)
        for o in sorted(set(ids.tolist())):
            rows = np.flatnonzero(ids == o)
            poses = self.predictors[o].predict(
                image, K, all_boxes[rows], None if all_scores is None else all_scores[rows],
                solver=solver, ignore_bits=ignore_bits)
            for r, p in zip(rows, poses):
                out[r] = p
        return out


def _heads(head: int | None, n: int):
    return None if head is None else jnp.full((n,), head, jnp.int32)


@partial(jax.jit, static_argnames=("net", "bgr"))
def _forward(variables, images, index, *, net, bgr: bool):
    """Mask and code logits of uint8 crops (variables are an argument, so predictors of the same
    network - e.g. one per validation during training - share one compiled function).
    ``index``: (B,) head indices for a multi-object network, else None."""
    out = net.apply(variables, network.normalize_images(images, bgr), train=False,
                    obj_index=index)
    return out["mask"], out["codes"]


@partial(jax.jit, static_argnums=(0,))
def _apply_normalised(net, variables, x, index):
    return net.apply(variables, x, train=False, obj_index=index)


def load(workdir_or_checkpoint: str, step: int | None = None, which: str = "last",
         obj_id: int | None = None) -> "Predictor | ObjectRouter":
    """A predictor from a training run.

    ``workdir_or_checkpoint``: a run folder (holding ``obj_XXXXXX/`` or ``all_objects/``), one
    network's workdir, its ``checkpoints/`` or ``best/`` folder, or one checkpoint step folder
    (its step is used).  Returns a :class:`Predictor` for one object (a one-object workdir, or
    ``obj_id`` given), else an :class:`ObjectRouter` over the objects (a run folder or a
    multi-object workdir), whose ``predict`` routes each box by its obj id.  One-object and
    multi-object networks load the same way.

    ``which``: "last" (the newest checkpoint, or ``step``: then ``checkpoint["which"]`` is
    "step"), "best" (the best one by validation ADD(-S), kept in ``best/`` when training
    validated) or "auto" (best if there is one, else last).  A path inside ``best/`` means
    "best".
    """
    if which not in ("last", "best", "auto"):
        raise ValueError(f"which must be 'last', 'best' or 'auto', got {which!r}")
    path = os.path.abspath(os.fspath(workdir_or_checkpoint))
    if checkpoint.is_run_dir(path):
        if obj_id is not None:
            return load(checkpoint.object_network(path, obj_id), step, which, obj_id)
        nets = checkpoint.run_networks(path)
        loaded = {wd: load(wd, step, which) for wd in dict.fromkeys(nets.values())}
        return ObjectRouter({o: loaded[wd].select(o) for o, wd in nets.items()})
    workdir = checkpoint.resolve_workdir(path)
    if os.path.relpath(path, workdir).split(os.sep)[0] == checkpoint.BEST:
        which = "best"
    if step is None and os.path.basename(path).isdigit():
        step = int(os.path.basename(path))
    asked_step = step is not None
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
    # A step asked for (a learning curve's point) is not "the last" one: say which it is.
    info = {"which": "step" if asked_step and which == "last" else which, "step": int(step),
            "workdir": workdir}
    if network.num_heads(cfg):
        objects = [int(o) for o in cfg.objects]
        if obj_id is not None and int(obj_id) not in objects:
            raise ValueError(f"{workdir}: this network poses objects {objects}, not obj {obj_id}")
        preds = {}
        for o in objects if obj_id is None else [int(obj_id)]:
            preds[o] = from_variables(cfg, variables, _read_encoding(
                checkpoint.encoding_path(workdir, o), cfg), o)
            preds[o].checkpoint = dict(info)
        return preds[int(obj_id)] if obj_id is not None else ObjectRouter(preds)
    enc = _read_encoding(checkpoint.encoding_path(workdir), cfg)
    obj = os.path.basename(workdir)
    own = int(obj.split("_")[-1]) if obj.startswith("obj_") else int(cfg.objects[0])
    if obj_id is not None and int(obj_id) != own:
        raise ValueError(f"{workdir} is the network of obj {own}, not obj {obj_id}")
    pred = from_variables(cfg, variables, enc, own)
    pred.checkpoint = info
    return pred


def _read_encoding(path: str, cfg) -> encoding_lib.SurfaceEncoding | None:
    """The encoding at ``path``, or None without one (a converted model without --codes, for
    which only raw_outputs() works)."""
    if not os.path.isfile(path):
        return None
    enc = encoding_lib.load(path)
    if enc.bits != cfg.net.bits:
        raise ValueError(f"{path} has {enc.bits} bits, the network {cfg.net.bits}")
    return enc


def from_variables(cfg, variables, enc: encoding_lib.SurfaceEncoding, obj_id: int) -> Predictor:
    """A :class:`Predictor` for network ``variables`` ({"params", "batch_stats"}) of the network
    that ``cfg`` describes (a ConfigDict or its saved dict, laid over the defaults by
    :func:`zebrajax.config.restore`), with the object's encoding ``enc``; for a multi-object
    network, the head of ``obj_id`` (its position in ``cfg.objects``)."""
    cfg = config_lib.restore(cfg)
    net = network.make_net(cfg)
    bgr = bool(cfg.input_bgr)
    head = None
    if net.config.heads:
        objects = [int(o) for o in cfg.objects]
        if int(obj_id) not in objects:
            raise ValueError(f"obj {obj_id} has no head in this network (objects {objects})")
        head = objects.index(int(obj_id))

    def apply_fn(images, crops):
        del crops  # the network sees the crops only
        return _forward(variables, images, _heads(head, images.shape[0]), net=net, bgr=bgr)

    return Predictor(apply_fn, enc, cfg, obj_id=obj_id, variables=variables, net=net, head=head)
