"""Pose errors and scores, with the BOP toolkit's argument order (``pose_error.py``).

Lengths in mm; ``t`` may be (3,) or (3, 1).  ``syms`` is a list of {"R": (3, 3), "t": (3, 1)}
(:func:`zebrajax.formats.bop.symmetry_transforms`).  Definitions as in the BOP toolkit:
ADD/ADI (Hinterstoisser 2012), MSSD/MSPD (BOP 2019, max over symmetries), VOC-style AUC.
"""

from __future__ import annotations

import math

import numpy as np

FAILED_ERROR_MM = 10_000.0  # what a failed estimate counts as (the official test loop)


def _t(t) -> np.ndarray:
    return np.asarray(t, np.float64).reshape(3)


def transform_points(R, t, pts) -> np.ndarray:
    """(N, 3) model points -> camera frame: R x + t."""
    return np.asarray(pts, np.float64) @ np.asarray(R, np.float64).T + _t(t)


def add(R_est, t_est, R_gt, t_gt, pts) -> float:
    """ADD: mean distance between the model points in the two poses (mm)."""
    e = transform_points(R_est, t_est, pts)
    g = transform_points(R_gt, t_gt, pts)
    return float(np.linalg.norm(e - g, axis=1).mean())


def adi(R_est, t_est, R_gt, t_gt, pts) -> float:
    """ADI / ADD-S: for every GT-posed point, the distance to the nearest estimated-posed point,
    averaged (mm)."""
    from scipy.spatial import cKDTree

    e = transform_points(R_est, t_est, pts)
    g = transform_points(R_gt, t_gt, pts)
    d, _ = cKDTree(e).query(g, k=1)
    return float(d.mean())


def re(R_est, R_gt) -> float:
    """Rotation error in degrees (the toolkit uses the inverse, not the transpose)."""
    rot = np.asarray(R_est) @ np.linalg.inv(np.asarray(R_gt))
    c = np.clip((np.trace(rot) - 1.0) / 2.0, -1.0, 1.0)
    return float(math.degrees(math.acos(c)))


def te(t_est, t_gt) -> float:
    """Translation error (mm)."""
    return float(np.linalg.norm(_t(t_gt) - _t(t_est)))


def mssd(R_est, t_est, R_gt, t_gt, pts, syms) -> float:
    """Maximum symmetry-aware surface distance (mm): min over symmetries of the max distance."""
    e = transform_points(R_est, t_est, pts)
    best = np.inf
    for s in syms:
        R = np.asarray(R_gt) @ np.asarray(s["R"])
        t = np.asarray(R_gt) @ np.asarray(s["t"]).reshape(3) + _t(t_gt)
        best = min(best, float(np.linalg.norm(e - transform_points(R, t, pts), axis=1).max()))
    return best


def project(K, pts_cam) -> np.ndarray:
    p = pts_cam @ np.asarray(K, np.float64).T
    return p[:, :2] / p[:, 2:3]


def mspd(R_est, t_est, R_gt, t_gt, K, pts, syms) -> float:
    """Maximum symmetry-aware projection distance (px)."""
    e = project(K, transform_points(R_est, t_est, pts))
    best = np.inf
    for s in syms:
        R = np.asarray(R_gt) @ np.asarray(s["R"])
        t = np.asarray(R_gt) @ np.asarray(s["t"]).reshape(3) + _t(t_gt)
        g = project(K, transform_points(R, t, pts))
        best = min(best, float(np.linalg.norm(e - g, axis=1).max()))
    return best


def add_s(R_est, t_est, R_gt, t_gt, pts, symmetric: bool) -> float:
    """ADD(-S): ADI for symmetric objects, ADD otherwise."""
    return (adi if symmetric else add)(R_est, t_est, R_gt, t_gt, pts)


def recall(errors_mm, diameter: float, fraction: float = 0.1) -> float:
    """Fraction of errors strictly below ``fraction`` x diameter (NaN counts as a failure)."""
    e = np.asarray(errors_mm, np.float64)
    if e.size == 0:
        return float("nan")
    return float(np.mean(np.nan_to_num(e, nan=np.inf) < fraction * diameter))


def vocap_auc(errors_m, max_m: float = 0.1) -> float:
    """The YCB-Video all-points AUC of errors (in metres) up to ``max_m`` (VOCap), in [0, 1].

    Errors > max_m count as failures (exactly max_m is kept); n includes them.  Returns 0 when no
    error is <= max_m (the original returns NaN there).
    """
    d = np.asarray(errors_m, np.float64).reshape(-1)
    n = d.size
    if n == 0:
        return float("nan")
    d = np.where(np.isnan(d) | (d > max_m), np.inf, d)
    d = np.sort(d)
    acc = np.arange(1, n + 1) / n
    keep = np.isfinite(d)
    d, acc = d[keep], acc[keep]
    if d.size == 0:
        return 0.0
    mrec = np.concatenate([[0.0], d, [max_m]])
    mpre = np.concatenate([[0.0], acc, [acc[-1]]])
    mpre = np.maximum.accumulate(mpre)
    i = np.flatnonzero(mrec[1:] != mrec[:-1]) + 1
    return float(np.sum((mrec[i] - mrec[i - 1]) * mpre[i]) / max_m)


def bop_thresholds():
    """The BOP19 grids, generated as the toolkit does (inexact floats included)."""
    return {"mssd": np.arange(0.05, 0.51, 0.05), "mspd": np.arange(5, 51, 5),
            "vsd_tau": np.arange(0.05, 0.51, 0.05), "vsd_theta": np.arange(0.05, 0.51, 0.05)}
