"""Detection files: the BOP'22 list (``scene_id``, ``image_id``, ``category_id``, ``bbox``,
``score``) and the legacy dict keyed ``"scene/im"`` (``obj_id``, ``bbox_est``, ``score``)."""

from __future__ import annotations

import numpy as np

from zebrajax.formats import bop


def load_detections(path: str) -> dict[tuple[int, int], list[tuple[int, np.ndarray, float]]]:
    """(scene_id, im_id) -> [(obj_id, bbox [x, y, w, h] float, score)], from a BOP'22 list
    (``image_id``, ``category_id``) or a legacy dict keyed ``"scene/im"`` (``bbox_est``)."""
    raw = bop.load_json(path)
    out: dict = {}
    if isinstance(raw, list):
        for i, d in enumerate(raw):
            try:
                key = (int(d["scene_id"]), int(d["image_id"]))
                out.setdefault(key, []).append(
                    (int(d["category_id"]), np.asarray(d["bbox"], np.float64), float(d["score"])))
            except (KeyError, TypeError, ValueError) as e:
                raise ValueError(f"{path}: detection {i} is not a BOP'22 entry ({e})") from e
    elif isinstance(raw, dict):
        for k, dets in raw.items():
            try:
                scene, im = (int(x) for x in k.split("/"))
                for d in dets:
                    out.setdefault((scene, im), []).append(
                        (int(d["obj_id"]), np.asarray(d["bbox_est"], np.float64), float(d["score"])))
            except (KeyError, TypeError, ValueError) as e:
                raise ValueError(f"{path}: entry {k!r} is not a legacy detection ({e})") from e
    else:
        raise ValueError(f"{path}: expected a JSON list (BOP'22) or dict (legacy) of detections")
    return out
