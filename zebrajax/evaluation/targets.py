"""Which test instances are scored (``evaluate --targets``).

- ``all``: every instance with visib_fract >= ``test_min_visib_fract`` (0.1), as the BOP
  toolkit's ``visib_gt_min``;
- ``bop19``: the BOP'19 targets, ``{dataset_root}/test_targets_bop19.json`` (entries
  ``{"scene_id", "im_id", "obj_id", "inst_count"}``): in each listed image, the object's
  ``inst_count`` most visible instances (LM-O: 1,445 targets in 200 images);
- ``auto`` (the default): ``bop19`` where that file exists and the split is ``test``, else ``all``;
- a file: a BOP targets JSON as above; a keyframe list (PoseCNN's ``keyframe.txt``, lines
  ``0048/000001``, i.e. scene/image); or a detection file (BOP'22 list or legacy ``"scene/im"``
  dict), whose images are the keyframes (the paper's YCB-V numbers): in those images every
  instance above the visibility threshold.
"""

from __future__ import annotations

import dataclasses
import json
import os

BOP19_FILE = "test_targets_bop19.json"


@dataclasses.dataclass(frozen=True)
class Targets:
    name: str  # "all", "bop19" or the file's path
    counts: dict | None = None  # {(scene_id, im_id, obj_id): inst_count}
    images: frozenset | None = None  # {(scene_id, im_id)}

    def select(self, scene_id: int, im_id: int, obj_id: int, instances: list,
               min_visib: float) -> list:
        """The scored ones of an image's (gt_id, GTInstance, GTInfo) ``instances`` of ``obj_id``."""
        if self.counts is not None:
            n = self.counts.get((scene_id, im_id, obj_id), 0)
            return sorted(instances, key=lambda x: -x[2].visib_fract)[:n] if n else []
        if self.images is not None and (scene_id, im_id) not in self.images:
            return []
        return [x for x in instances if x[2].visib_fract >= min_visib]  # the toolkit's rule


ALL = Targets("all")


def load(spec: str, dataset_root: str, split: str) -> Targets:
    """The :class:`Targets` of ``spec`` ("auto", "all", "bop19" or a file)."""
    bop19 = os.path.join(dataset_root, BOP19_FILE)
    if spec == "auto":
        spec = "bop19" if split == "test" and os.path.isfile(bop19) else "all"
    if spec == "all":
        return ALL
    if spec == "bop19":
        if not os.path.isfile(bop19):
            raise FileNotFoundError(f"--targets bop19: {bop19} not found (use --targets all, or "
                                    "give the targets file's path)")
        return Targets("bop19", counts=_read_target_counts(bop19))
    if not os.path.isfile(spec):
        raise FileNotFoundError(f"--targets file not found: {spec}")
    if spec.endswith(".txt"):
        return Targets(spec, images=_read_keyframes(spec))
    try:
        with open(spec) as f:
            data = json.load(f)
    except json.JSONDecodeError as e:
        raise ValueError(f"{spec}: not valid JSON ({e})") from None
    if isinstance(data, list) and data and isinstance(data[0], dict) and "inst_count" in data[0]:
        return Targets(spec, counts=_read_target_counts(spec, data))
    if isinstance(data, list) and all(isinstance(d, dict) and "scene_id" in d and "image_id" in d
                                      for d in data):
        return Targets(spec, images=frozenset((int(d["scene_id"]), int(d["image_id"]))
                                              for d in data))
    if isinstance(data, dict):
        try:
            return Targets(spec, images=frozenset(tuple(int(x) for x in k.split("/"))
                                                  for k in data))
        except ValueError:
            pass
    raise ValueError(f"{spec}: neither a BOP targets file, a BOP'22 detection list nor a "
                     "legacy 'scene/im' detection dict")


def _read_target_counts(path: str, data=None) -> dict:
    if data is None:
        with open(path) as f:
            data = json.load(f)
    out = {}
    for k, d in enumerate(data):
        try:
            key = (int(d["scene_id"]), int(d["im_id"]), int(d["obj_id"]))
            out[key] = out.get(key, 0) + int(d["inst_count"])
        except (KeyError, TypeError, ValueError):
            raise ValueError(f"{path}: entry {k} is not a BOP target "
                             f"(scene_id, im_id, obj_id, inst_count): {d!r}") from None
    return out


def _read_keyframes(path: str) -> frozenset:
    out = set()
    with open(path) as f:
        for n, line in enumerate(f, 1):
            line = line.strip()
            if not line:
                continue
            try:
                scene, im = line.split("/")
                out.add((int(scene), int(im)))
            except ValueError:
                raise ValueError(f"{path}, line {n}: expected scene/image like 0048/000001, "
                                 f"got {line!r}") from None
    return frozenset(out)
