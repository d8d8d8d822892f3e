"""Pose the detections of a folder of photos and write what a user looks at (the job behind
``python -m zebrajax.predict RUN --images ... --detections ... --out OUT``).

Inputs, all checked before any image is posed:

- images: files or folders (searched recursively for .png/.jpg/.jpeg/.tif/.tiff).  An image's
  (scene_id, im_id) come from its BOP path ``.../SSSSSS/rgb/IIIIII.png`` (or ``gray/``), else from
  a file name of digits (scene 0), so that the CSV matches the dataset and the detections;
- cameras: ``--K fx,fy,cx,cy`` (one camera), ``--camera FILE`` (a BOP ``camera.json``: one
  camera; or a ``scene_camera.json``: K per image id), or nothing for BOP-layout images, whose
  scene's own ``scene_camera.json`` is read;
- detections: a BOP'22 list or a legacy ``"scene/im"`` dict (:mod:`zebrajax.formats.detections`).

Every detection of an object the run holds (score >= ``min_score``) is posed; detections of other
objects are skipped with one warning naming them.  Writes ``OUT/poses.csv`` (BOP19: failed
estimates left out, one time per image), ``OUT/poses.json`` (every detection, with its reason
where it failed) and ``OUT/overlays/<image>.png``: the photo with each estimate's projected model
contour and axes, its box and object id, and failed boxes in red with their reason.
"""

from __future__ import annotations

import os
import re
import sys
import time

import cv2
import numpy as np
from tqdm import tqdm

from zebrajax import storage
from zebrajax.formats import bop
from zebrajax.formats import results as results_csv
from zebrajax.formats import detections as detections_lib

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".tif", ".tiff")


def find_images(paths) -> list[str]:
    """The image files of ``paths`` (files, or folders searched recursively), sorted."""
    out = []
    for p in paths:
        if os.path.isdir(p):
            for root, _, names in os.walk(p):
                out += [os.path.join(root, n) for n in names
                        if n.lower().endswith(IMAGE_EXTENSIONS)]
        elif os.path.isfile(p):
            out.append(p)
        else:
            raise FileNotFoundError(f"--images: no such file or folder: {p}")
    if not out:
        raise FileNotFoundError(f"--images: no image ({', '.join(IMAGE_EXTENSIONS)}) in "
                                f"{', '.join(map(str, paths))}")
    return sorted(dict.fromkeys(os.path.abspath(p) for p in out))


def image_ids(path: str) -> tuple[int, int]:
    """(scene_id, im_id) of an image: its BOP path ``SSSSSS/{rgb,gray}/IIIIII.ext``, else a file
    name of digits (scene 0)."""
    stem = os.path.splitext(os.path.basename(path))[0]
    parent = os.path.basename(os.path.dirname(path))
    scene = os.path.basename(os.path.dirname(os.path.dirname(path)))
    if stem.isdigit() and parent in ("rgb", "gray") and re.fullmatch(r"\d{6}", scene):
        return int(scene), int(stem)
    if stem.isdigit():
        return 0, int(stem)
    raise ValueError(f"{path}: cannot tell its image id: name it by its id (e.g. 000042.png) or "
                     "keep the BOP layout SSSSSS/rgb/IIIIII.png, as the detections name images")


def parse_K(text: str) -> np.ndarray:
    """``"fx,fy,cx,cy"`` -> (3, 3) K."""
    try:
        fx, fy, cx, cy = (float(x) for x in text.split(","))
    except ValueError:
        raise ValueError(f"--K: expected fx,fy,cx,cy (4 numbers), got {text!r}") from None
    if not all(np.isfinite([fx, fy, cx, cy])) or fx <= 0 or fy <= 0:
        raise ValueError(f"--K: fx and fy must be positive and all four finite, got {text!r}")
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def cameras_for(images: list[str], ids: list[tuple[int, int]], camera: str | None,
                K: str | None) -> list[np.ndarray]:
    """Each image's K (3, 3), or a ValueError naming the first image without one."""
    if K and camera:
        raise ValueError("give --K or --camera, not both")
    if K:
        return [parse_K(K)] * len(images)
    if camera:
        raw = bop.load_json(camera)
        if isinstance(raw, dict) and "fx" in raw:  # a dataset camera.json: one camera
            return [bop.load_camera(camera)["K"]] * len(images)
        per_image = bop.load_scene_camera(camera)
        scenes = sorted({s for s, _ in ids})
        if len(scenes) > 1:
            raise ValueError(f"--camera {camera} is one scene's scene_camera.json but the images "
                             f"come from scenes {scenes}: leave --camera out to read each BOP "
                             "scene's own scene_camera.json")
        out = []
        for path, (_, im) in zip(images, ids):
            if im not in per_image:
                raise ValueError(f"{camera} has no camera for image {im} ({path})")
            out.append(per_image[im].K)
        return out
    out, cache = [], {}
    for path, (_, im) in zip(images, ids):
        scene_dir = os.path.dirname(os.path.dirname(path))
        f = os.path.join(scene_dir, "scene_camera.json")
        if not os.path.isfile(f):
            raise ValueError(f"{path}: no camera: give --K fx,fy,cx,cy or --camera FILE "
                             f"(camera.json or scene_camera.json); {f} does not exist")
        if f not in cache:
            cache[f] = bop.load_scene_camera(f)
        if im not in cache[f]:
            raise ValueError(f"{f} has no camera for image {im} ({path})")
        out.append(cache[f][im].K)
    return out


def read_image(path: str) -> np.ndarray:
    img = cv2.imread(path, cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"{path}: not a readable image")
    return img[:, :, ::-1].copy()


def plan(images: list[str], detections_path: str, objects, min_score: float = 0.0):
    """Match detections to images before any work: (ids, per-image [(obj, box, score)], notes).

    A detection file that names none of the images is an error (the wrong file, or images
    named by other ids); detections of objects the run does not hold are left out (in notes)."""
    ids = [image_ids(p) for p in images]
    for p in images:  # the file's signature only: a truncated image is named when it is read
        if not cv2.haveImageReader(p):
            raise ValueError(f"{p}: not an image OpenCV can read")
    seen: dict = {}
    for p, key in zip(images, ids):
        if key in seen:
            raise ValueError(f"{p} and {seen[key]} have the same (scene, image) ids {key}")
        seen[key] = p
    dets, skipped = detections_lib.load_detections_checked(detections_path)
    matched = [k for k in dets if k in seen]
    if dets and not matched:
        some = ", ".join(f"{s}/{i}" for s, i in sorted(dets)[:3])
        mine = ", ".join(f"{s}/{i}" for s, i in ids[:3])
        raise ValueError(f"{detections_path} names none of the {len(images)} images (it names "
                         f"scene/image {some}, ...; the images are {mine}, ...)")
    held = {int(o) for o in objects}
    per_image, other, low = [], {}, 0
    for key in ids:
        keep = []
        for obj, box, score in dets.get(key, []):
            if obj not in held:
                other[obj] = other.get(obj, 0) + 1
            elif score < min_score:
                low += 1
            else:
                keep.append((obj, box, score))
        per_image.append(keep)
    notes = {"skipped_entries": len(skipped), "other_objects": dict(sorted(other.items())),
             "below_min_score": low,
             "other_images": sum(len(v) for k, v in dets.items() if k not in seen)}
    return ids, per_image, notes


def _project(K: np.ndarray, p: np.ndarray) -> np.ndarray:
    """(N, 3) camera points -> (N, 2) pixels."""
    uv = p @ np.asarray(K, np.float64).T
    return uv[:, :2] / uv[:, 2:3]


def _contour_mask(enc, R, t, K, shape) -> np.ndarray:
    """The posed model's silhouette (its projected faces filled)."""
    h, w = shape
    p = enc.vertices.astype(np.float64) @ R.T + t
    mask = np.zeros((h, w), np.uint8)
    front = p[:, 2] > 1e-3
    if not front.any():
        return mask
    uv = _project(K, p)
    faces = enc.faces[front[enc.faces].all(1)]
    tri = np.round(uv[faces] * 4).astype(np.int32)  # 2 bits of sub-pixel precision
    ok = (np.abs(tri) < 2**28).all((1, 2))
    cv2.fillPoly(mask, list(tri[ok]), 1, lineType=cv2.LINE_8, shift=2)
    return mask


COLORS = [(255, 64, 255), (0, 220, 255), (255, 200, 0), (120, 255, 80), (255, 120, 60),
          (160, 120, 255), (255, 255, 255), (0, 160, 255)]


def draw(image: np.ndarray, K: np.ndarray, results: list[dict], encodings: dict) -> np.ndarray:
    """The photo with each estimate's model contour and axes, box and obj id; failed boxes red
    with their reason."""
    out = np.ascontiguousarray(image.copy())
    h, w = out.shape[:2]
    font = cv2.FONT_HERSHEY_SIMPLEX
    for r in results:
        x, y, bw, bh = (int(round(v)) for v in r["bbox"])
        if not r["ok"]:
            cv2.rectangle(out, (x, y), (x + bw, y + bh), (255, 40, 40), 1)
            why = r["reason"].split(":")[0]  # the kind; the numbers are in poses.json
            cv2.putText(out, f"obj {r['obj_id']}: {why}"[:60], (x, max(12, y - 4)), font,
                        0.4, (255, 40, 40), 1, cv2.LINE_AA)
            continue
        col = COLORS[r["obj_id"] % len(COLORS)]
        R, t = np.asarray(r["R"]), np.asarray(r["t"])
        enc = encodings[r["obj_id"]]
        mask = _contour_mask(enc, R, t, K, (h, w))
        contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(out, contours, -1, col, 2, cv2.LINE_AA)
        size = 0.5 * float(np.max(np.ptp(enc.vertices, axis=0)))
        axes = np.array([[0, 0, 0], [size, 0, 0], [0, size, 0], [0, 0, size]], np.float64)
        pc = axes @ R.T + t
        if (pc[:, 2] > 1e-3).all():
            uv = np.round(_project(K, pc)).astype(int)
            for k, c in ((1, (255, 0, 0)), (2, (0, 255, 0)), (3, (0, 0, 255))):
                cv2.line(out, tuple(uv[0]), tuple(uv[k]), c, 2, cv2.LINE_AA)
        cv2.rectangle(out, (x, y), (x + bw, y + bh), col, 1)
        cv2.putText(out, f"obj {r['obj_id']} {r['score']:.2f}", (x, max(12, y - 4)), font, 0.45,
                    col, 1, cv2.LINE_AA)
    return out


def run(router, images: list[str], Ks: list[np.ndarray], ids, per_image, out_dir: str,
        solver=None, overlays: bool = True, progress: bool = True) -> dict:
    """Pose every planned detection; write poses.csv, poses.json and the overlays."""
    os.makedirs(out_dir, exist_ok=True)
    encodings = {o: router.select(o).encoding for o in router.objects}
    rows, everything, reasons = [], [], {}
    names = _overlay_names(images)
    bar = tqdm(list(zip(images, Ks, ids, per_image)), desc="predict", unit="img",
               disable=not progress, file=sys.stderr, dynamic_ncols=True)
    for path, K, (scene, im), dets in bar:
        image = read_image(path)
        t0 = time.perf_counter()
        poses = []
        if dets:
            boxes = np.array([b for _, b, _ in dets], np.float64)
            poses = router.predict(image, K, boxes, np.array([s for _, _, s in dets]),
                                   solver=solver, obj_ids=[o for o, _, _ in dets])
        seconds = time.perf_counter() - t0
        results = []
        for (obj, box, score), p in zip(dets, poses):
            r = {"image": path, "scene_id": scene, "im_id": im, "obj_id": int(obj),
                 "bbox": [float(v) for v in box], "score": float(score), "ok": bool(p.ok),
                 "reason": p.reason, "inliers": p.inliers, "correspondences": p.correspondences,
                 "R": np.asarray(p.R).tolist(), "t": np.asarray(p.t).tolist()}
            results.append(r)
            if p.ok:
                rows.append({"scene_id": scene, "im_id": im, "obj_id": obj, "score": score,
                             "R": p.R, "t": p.t, "time": seconds})
            else:
                kind = p.reason.split(":")[0]  # the numbers stay in poses.json and the overlay
                reasons[kind] = reasons.get(kind, 0) + 1
        everything += results
        if overlays:
            pic = draw(image, K, results, encodings)
            f = os.path.join(out_dir, "overlays", names[path])
            storage.write_image(f, np.ascontiguousarray(pic[:, :, ::-1]))
    bar.close()
    results_csv.write_bop_csv(os.path.join(out_dir, "poses.csv"), rows)
    storage.write_json(os.path.join(out_dir, "poses.json"), everything)
    return {"images": len(images), "detections": len(everything), "posed": len(rows),
            "failed": dict(sorted(reasons.items(), key=lambda kv: -kv[1]))}


def _overlay_names(images: list[str]) -> dict:
    """One overlay file name per image: the image's name (as .png), with its scene folder where
    two images share a name."""
    stems = [os.path.splitext(os.path.basename(p))[0] for p in images]
    out = {}
    for p, s in zip(images, stems):
        if stems.count(s) > 1:
            scene, im = image_ids(p)
            s = f"{scene:06d}_{s}"
        out[p] = f"{s}.png"
    return out
