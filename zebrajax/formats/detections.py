"""Detection files: the BOP'22 list (``scene_id``, ``image_id``, ``category_id``, ``bbox``,
``score``) and the legacy dict keyed ``"scene/im"`` (``obj_id``, ``bbox_est``, ``score``).

A bad entry (a missing field, a box that is not four finite numbers with positive width and
height, a score that is not finite) is skipped with a warning that names the file, the entry
and the reason, and is counted (:func:`load_detections_checked`); a file that is not a
detection file at all is an error.
"""

from __future__ import annotations

import sys

import numpy as np

from zebrajax.formats import bop


def _entry(obj_id, bbox, score) -> tuple[int, np.ndarray, float]:
    box = np.asarray(bbox, np.float64).reshape(-1)
    if box.shape != (4,):
        raise ValueError(f"bbox must be 4 numbers [x, y, w, h], got {bbox!r}")
    if not np.isfinite(box).all():
        raise ValueError(f"bbox is not finite: {box.tolist()}")
    if not (box[2] > 0 and box[3] > 0):
        raise ValueError(f"bbox has a non-positive width or height: {box.tolist()}")
    s = float(score)
    if not np.isfinite(s):
        raise ValueError(f"score is not finite: {score!r}")
    return int(obj_id), box, s


def load_detections_checked(path: str, warn: bool = True):
    """(detections, skipped): detections as :func:`load_detections`, skipped a list of
    {"entry", "reason"} for the entries left out (each also printed as a warning)."""
    raw = bop.load_json(path)
    out: dict = {}
    skipped = []

    def skip(where, e):
        skipped.append({"entry": where, "reason": str(e)})
        if warn:
            print(f"warning: {path}: detection {where} skipped: {e}", file=sys.stderr)

    if isinstance(raw, list):
        for i, d in enumerate(raw):
            try:
                key = (int(d["scene_id"]), int(d["image_id"]))
                e = _entry(d["category_id"], d["bbox"], d["score"])
                out.setdefault(key, []).append(e)
            except (KeyError, TypeError, ValueError) as e:
                skip(i, e if not isinstance(e, KeyError) else f"missing field {e}")
    elif isinstance(raw, dict):
        for k, dets in raw.items():
            try:
                scene, im = (int(x) for x in k.split("/"))
            except ValueError:
                skip(repr(k), "the key is not 'scene/im'")
                continue
            if not isinstance(dets, list):
                skip(repr(k), f"expected a list of detections, got {type(dets).__name__}")
                continue
            for j, d in enumerate(dets):
                try:
                    e = _entry(d["obj_id"], d["bbox_est"], d["score"])
                    out.setdefault((scene, im), []).append(e)
                except (KeyError, TypeError, ValueError) as e:
                    skip(f"{k!r}[{j}]", e if not isinstance(e, KeyError) else f"missing field {e}")
    else:
        raise ValueError(f"{path}: expected a JSON list (BOP'22) or dict (legacy) of detections")
    return out, skipped


def load_detections(path: str) -> dict[tuple[int, int], list[tuple[int, np.ndarray, float]]]:
    """(scene_id, im_id) -> [(obj_id, bbox [x, y, w, h] float, score)], from a BOP'22 list
    (``image_id``, ``category_id``) or a legacy dict keyed ``"scene/im"`` (``bbox_est``); bad
    entries are skipped with a warning."""
    return load_detections_checked(path)[0]
