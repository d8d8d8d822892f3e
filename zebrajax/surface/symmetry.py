"""Symmetry-aware training labels (the official v2 labels, ``generate_training_labels_for_BOP_v2``).

A symmetric object's poses P and P∘S (S a symmetry) show the same image but would get different
code maps, so the network is asked for two answers to one input.  The official v2 generator
renders every label from the *canonical* pose instead: of all the poses equivalent under the
object's symmetries, the one whose rotation is closest to the identity (Frobenius norm):

- discrete symmetries (4x4 ``symmetries_discrete`` of ``models_info.json``): the best of the
  identity and each listed transform;
- a continuous symmetry (``symmetries_continuous``: axis, offset): the angle about the axis in
  closed form, θ* = atan2(tr(R [a]x), tr R − aᵀRa) (for the z axis the official
  atan2(R01 − R10, R00 + R11)); with an offset the translation follows;
- both: the continuous step after every discrete candidate, the best kept.

The official code handles only coordinate axes with a zero offset; this one any axis and offset.
More than one continuous symmetry (a sphere) has no unique canonical pose and is an error.
"""

from __future__ import annotations

import numpy as np


def _skew(a: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])


def axis_rotation(axis, angle: float) -> np.ndarray:
    """Rodrigues' rotation about ``axis`` (any length) by ``angle`` rad."""
    a = np.asarray(axis, np.float64)
    kx = _skew(a / np.linalg.norm(a))
    return np.eye(3) + np.sin(angle) * kx + (1 - np.cos(angle)) * kx @ kx


def best_angle(R: np.ndarray, axis) -> float:
    """The θ minimising ‖R · Rot(axis, θ) − I‖_F (maximising its trace), in closed form."""
    a = np.asarray(axis, np.float64)
    a = a / np.linalg.norm(a)
    return float(np.arctan2(np.trace(R @ _skew(a)), np.trace(R) - a @ R @ a))


def canonical_pose(R: np.ndarray, t: np.ndarray, info) -> tuple[np.ndarray, np.ndarray]:
    """The pose equivalent to (R, t) under ``info``'s symmetries (a
    :class:`zebrajax.formats.bop.ModelInfo`) whose rotation is closest to the identity;
    (R, t) itself for an object without symmetries."""
    R = np.asarray(R, np.float64).reshape(3, 3)
    t = np.asarray(t, np.float64).reshape(3)
    cont = list(info.symmetries_continuous)
    if len(cont) > 1:
        raise ValueError(f"obj {info.obj_id}: {len(cont)} continuous symmetries have no unique "
                         "canonical pose (symmetry-aware labels support at most one)")
    if not cont and not info.symmetries_discrete:
        return R, t
    candidates = [(np.eye(3), np.zeros(3))] + [
        (np.asarray(m, np.float64)[:3, :3], np.asarray(m, np.float64)[:3, 3])
        for m in info.symmetries_discrete]
    best, best_err = (R, t), np.inf
    for R_s, t_s in candidates:
        R1, t1 = R @ R_s, R @ t_s + t  # model x -> R (R_s x + t_s) + t
        if cont:
            axis = np.asarray(cont[0]["axis"], np.float64)
            offset = np.asarray(cont[0]["offset"], np.float64).reshape(3)
            rot = axis_rotation(axis, best_angle(R1, axis))
            # x -> rot (x - offset) + offset, then the pose
            R1, t1 = R1 @ rot, R1 @ (offset - rot @ offset) + t1
        err = float(np.linalg.norm(R1 - np.eye(3)))
        if err < best_err - 1e-12:
            best, best_err = (R1, t1), err
    return best
