"""2D-3D correspondences from network outputs (on device) and PnP through OpenCV (host callback).

``correspondences`` runs under jit: threshold the mask (sigma > 0.5) and the bits (sigma > 0.5,
or argmax per digit for radix > 2), read each pixel's code, look its 3D point up in the
encoding's prefix table, and map the output pixel back to the full image through the crop
actually applied: the training label of output cell (u, v) is the code of the full-image pixel
nearest to ``A^-1 (u, v)`` (``zebrajax.data.crops.warp_labels``, nearest sampling), so the 2D
point of the cell is that pixel's centre, ``round(A^-1 (u, v))`` (OpenCV pixel centres; the
official code's ``int(u w / 128 + x1)`` is the same idea with truncation).  Using the continuous
``A^-1 (u, v)`` instead adds a structured +-0.5 px quantisation error: with the exact code map in
place of the network it gave up to 0.13 deg rotation error, against 0.01-0.02 deg with the pixel
centres.

``solve_pnp`` is a ``jax.pure_callback`` around OpenCV with fixed output shapes, an ``ok`` flag
and no exception ever raised inside jit.  Solvers (each followed by a refinement on the
inliers; two runs give the same poses):

- ``ransac_epnp``: ``cv2.solvePnPRansac`` with EPnP hypotheses, 2 px, 150 iterations, the final
  EPnP on the inliers (the official code's RANSAC/PnP; with ``refine="none"`` exactly that);
- ``magsac``: OpenCV USAC with MAGSAC++ scoring and sigma-consensus local optimisation;
- ``gc_ransac``: OpenCV USAC with graph-cut local optimisation over a spatial neighbourhood
  graph: a stand-in for Progressive-X (the paper's best solver, GC-RANSAC based, which has no
  pip package); its poses are not Progressive-X's.

Refinement (``SolverConfig.refine``, opt-in; the official path has none): ``"lm"``,
Levenberg-Marquardt on the image-space reprojection error, or ``"sqpnp"``, OpenCV's SQPnP, the
global minimum of the object-space (line-of-sight) error.  A wrong low-order bit moves a pixel's
3D point to a nearby group: noise on the 3D points, not on the pixels.  The image-space fit then
regresses the pixels on noisy points and attenuates the fitted scale f / z by
var(X) / (var(X) + sigma^2) (errors in the variables), so the object is placed too far; the
object-space error has no such bias (the expected noise term does not depend on the pose).  On
the quick start's network the LM poses lie a median 14 mm too far (object at 360 mm), the SQPnP
ones 2 mm (benchmarks/RESULTS.md).

Thresholds (``SolverConfig.threshold_units``): in full-image pixels (the paper's 2 px, for
128 x 128 outputs of LM-O-sized boxes, about 1-2 image px per output cell), or in output cells,
scaled per ROI by the crop, for configs whose cells cover several image pixels.
"""

from __future__ import annotations

import dataclasses

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from zebrajax import config
from zebrajax.surface import codes as codes_lib

SOLVERS = ("ransac_epnp", "magsac", "gc_ransac")
THRESHOLD_UNITS = ("image", "output")
REFINERS = ("lm", "sqpnp", "none")


@dataclasses.dataclass(frozen=True)
class SolverConfig:
    """The ``pnp`` section of the config, whole (``SolverConfig(**cfg.pnp)``, or
    :func:`from_config`); the defaults live in ``zebrajax.config.base()``."""

    solver: str  # one of SOLVERS
    threshold: float  # reprojection inlier threshold, in ``threshold_units``
    # "image": full-image pixels (the paper's 2 px).  "output": output-map cells, converted per
    # ROI to image pixels by the crop's scale, so the threshold follows the correspondences'
    # noise, which grows with the ROI's size in the image (one cell = crop size / output size).
    threshold_units: str
    iterations: int  # RANSAC iterations (USAC: maximum)
    confidence: float
    min_points: int  # fewer correspondences -> ok = False
    # An extra fit on the inliers: "none" (the official path: solvePnPRansac's EPnP on the
    # inliers and nothing else), "lm" (Levenberg-Marquardt on the image-space reprojection
    # error) or "sqpnp" (the global minimum of the object-space error, cv2 SQPnP: unbiased in
    # depth when the noise is in the 3D points, see the module doc).
    refine: str
    # The USAC solvers' (magsac, gc_ransac) random generator state.  OpenCV's classic RANSAC
    # (ransac_epnp) samples with its own fixed generator whatever the seed (cv2.setRNGSeed
    # does not reach it): deterministic, but the seed does not change its poses.
    seed: int

    def __post_init__(self):
        if self.solver not in SOLVERS:
            raise ValueError(f"unknown PnP solver {self.solver!r}; choose one of {SOLVERS}")
        if self.threshold_units not in THRESHOLD_UNITS:
            raise ValueError(f"unknown threshold_units {self.threshold_units!r}; choose one of "
                             f"{THRESHOLD_UNITS}")
        if not self.threshold > 0:
            raise ValueError(f"PnP threshold must be > 0, got {self.threshold}")
        if self.refine not in REFINERS:
            raise ValueError(f"unknown refine {self.refine!r}; choose one of {REFINERS}")

    @classmethod
    def from_defaults(cls, **changes) -> "SolverConfig":
        """``config.base()``'s solver (the paper's RANSAC/EPnP, 2 px) with ``changes``."""
        return cls(**{**config.base().pnp, **changes})


def from_config(cfg, solver: str | None = None) -> SolverConfig:
    """The solver of a config's ``pnp`` section (a ConfigDict or its saved dict); ``solver``
    replaces its solver name.  Saved configs get the section through
    :func:`zebrajax.config.restore` (the defaults for checkpoints written before it existed)."""
    section = dict(cfg["pnp"])
    if solver:
        section["solver"] = solver
    return SolverConfig(**section)


FAIL_REASONS = ("", "too few correspondences", "solver found no pose", "solver error",
                "non-finite pose")


def solve_host(pts3d: np.ndarray, pts2d: np.ndarray, K: np.ndarray, cfg: SolverConfig,
               px_per_cell: float = 1.0):
    """PnP on the host.  Never raises.

    Args:
      pts3d: (N, 3) model points, mm.  pts2d: (N, 2) image points, px (OpenCV centres).  K: (3, 3).
      px_per_cell: image pixels per output-map cell of this ROI (used where
        ``cfg.threshold_units == "output"``).
    Returns:
      (R (3, 3) float64, t (3,) float64 mm, inliers int, reason code int: 0 = ok, else an index
      into FAIL_REASONS).
    """
    R_fail, t_fail = np.eye(3), np.zeros(3)
    pts3d = np.ascontiguousarray(pts3d, np.float64).reshape(-1, 3)
    pts2d = np.ascontiguousarray(pts2d, np.float64).reshape(-1, 2)
    K = np.asarray(K, np.float64).reshape(3, 3)
    threshold = cfg.threshold * (float(px_per_cell) if cfg.threshold_units == "output" else 1.0)
    if len(pts3d) < max(cfg.min_points, 4):
        return R_fail, t_fail, 0, 1
    try:
        if cfg.solver == "ransac_epnp":
            ok, rvec, tvec, inliers = cv2.solvePnPRansac(
                pts3d, pts2d, K, None, reprojectionError=threshold,
                iterationsCount=cfg.iterations, confidence=cfg.confidence, flags=cv2.SOLVEPNP_EPNP)
        else:
            p = cv2.UsacParams()
            p.threshold = threshold
            p.maxIterations = cfg.iterations
            p.confidence = cfg.confidence
            p.randomGeneratorState = cfg.seed
            p.sampler = cv2.SAMPLING_UNIFORM
            if cfg.solver == "magsac":
                p.score = cv2.SCORE_METHOD_MAGSAC
                p.loMethod = cv2.LOCAL_OPTIM_SIGMA
            else:
                p.score = cv2.SCORE_METHOD_MSAC
                p.loMethod = cv2.LOCAL_OPTIM_GC
                p.neighborsSearch = cv2.NEIGH_GRID
            ok, _, rvec, tvec, inliers = cv2.solvePnPRansac(pts3d, pts2d, K, None, params=p)
    except cv2.error:
        return R_fail, t_fail, 0, 3
    if not ok or inliers is None or len(inliers) < 4:
        return R_fail, t_fail, 0 if inliers is None else len(inliers), 2
    inl = np.asarray(inliers).reshape(-1)
    if cfg.refine != "none" and len(inl) >= 6:
        try:
            if cfg.refine == "lm":
                rvec, tvec = cv2.solvePnPRefineLM(pts3d[inl], pts2d[inl], K, None, rvec, tvec)
            else:
                ok2, r2, t2 = cv2.solvePnP(pts3d[inl], pts2d[inl], K, None,
                                           flags=cv2.SOLVEPNP_SQPNP)
                if ok2:
                    rvec, tvec = r2, t2
        except cv2.error:
            pass  # keep the RANSAC pose
    R, _ = cv2.Rodrigues(rvec)
    t = np.asarray(tvec, np.float64).reshape(3)
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
        return R_fail, t_fail, len(inl), 4
    return R, t, len(inl), 0


def solve_pnp(pts3d, pts2d, valid, K, cfg: SolverConfig, px_per_cell=1.0):
    """jit/vmap-compatible PnP: a ``jax.pure_callback`` with fixed output shapes.

    Args:
      pts3d: (N, 3) float32, pts2d: (N, 2) float32, valid: (N,) bool (padding rows False), K (3, 3).
      px_per_cell: () image pixels per output cell (:func:`px_per_cell`), for
        ``threshold_units="output"``.
    Returns:
      R (3, 3) float32, t (3,) float32 mm, inliers () int32, reason () int32 (0 = ok).
    """

    def callback(p3, p2, v, k, ppc):
        v = np.asarray(v, bool)
        R, t, n, reason = solve_host(np.asarray(p3)[v], np.asarray(p2)[v], np.asarray(k), cfg,
                                     float(ppc))
        return (R.astype(np.float32), t.astype(np.float32), np.int32(n), np.int32(reason))

    shapes = (jax.ShapeDtypeStruct((3, 3), jnp.float32), jax.ShapeDtypeStruct((3,), jnp.float32),
              jax.ShapeDtypeStruct((), jnp.int32), jax.ShapeDtypeStruct((), jnp.int32))
    return jax.pure_callback(callback, shapes, pts3d, pts2d, valid, K,
                             jnp.asarray(px_per_cell, jnp.float32), vmap_method="sequential")


def px_per_cell(crop):
    """Image pixels per output-map cell of a crop affine (2, 3) full image -> output map.

    The geometric mean of the two axes' scales (they differ for a non-square resize crop).
    """
    a = crop[..., :2, :2]
    return 1.0 / jnp.sqrt(jnp.abs(a[..., 0, 0] * a[..., 1, 1] - a[..., 0, 1] * a[..., 1, 0]))


def correspondences(mask_logits, code_logits, crop, table, bits: int, radix: int):
    """Dense 2D-3D pairs of one ROI (fixed shapes, for jit).

    Args:
      mask_logits: (s, s).  code_logits: (s, s, n) or (s, s, n, r).
      crop: (2, 3) affine full image -> output map (pixel centres).
      table: (2**bits, 3) the prefix table of the code length decoded (to use fewer bits, pass
        only the logits of the first digits and the matching shorter table).
    Returns:
      pts3d (s*s, 3), pts2d (s*s, 2) full-image px, valid (s*s,) bool (= predicted mask).
    """
    s_h, s_w = mask_logits.shape
    ids = codes_lib.logits_to_codes(code_logits, radix).reshape(-1).astype(jnp.int32)
    pts3d = jnp.asarray(table)[ids]
    v, u = jnp.meshgrid(jnp.arange(s_h, dtype=jnp.float32), jnp.arange(s_w, dtype=jnp.float32),
                        indexing="ij")
    A = jnp.concatenate([crop.astype(jnp.float32), jnp.array([[0.0, 0.0, 1.0]])], axis=0)
    Ainv = jnp.linalg.inv(A)
    uv1 = jnp.stack([u.reshape(-1), v.reshape(-1), jnp.ones(s_h * s_w)], axis=1)
    pts2d = jnp.floor((uv1 @ Ainv.T)[:, :2] + 0.5)  # the source pixel of the label
    valid = (mask_logits > 0).reshape(-1)
    return pts3d.astype(jnp.float32), pts2d, valid
