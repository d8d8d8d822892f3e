"""How the synthesizer's renders differ from photos, object by object, without training anything.

    python benchmarks/appearance_gap.py --real ../shared/data/lmo-real-val50/lmo \\
        [--objects 1,5,6,8] [--min-visib 0.9] [--draws 2] [--as-before] \\
        [--out runs/appearance_gap] [--picture docs/images/appearance_gap.png]

For every ground-truth instance of a BOP folder (``--split``, default ``test``) whose
``visib_fract`` (``scene_gt_info.json``) is at least ``--min-visib``, all the image's annotated
objects are rendered at their ground-truth poses with the synthesizer's own parts: the lights of
a table-top scene (:func:`zebrajax.rendering.scenes.sample_table_lights`, the table's "up" taken
as the mean of the objects' model +z axes, the point looked at as their mean position), random
materials as in table-top scenes, the renders laid over the photo and then the synthesizer's
camera effects (:func:`zebrajax.rendering.photo.camera_effects`).  Inside the instance's
visible mask (rendered, eroded by 2 px so that no pixel of the boundary counts), the photo and
the render are compared:

- HSV saturation and value (OpenCV, 0-255);
- contrast: the standard deviation of the grey levels;
- gradient energy: the mean Sobel magnitude of the grey image (a 3x3 kernel, /8);
- fine detail: the standard deviation of grey minus its Gaussian blur (sigma 1.5): texture and
  sensor noise together;
- highlights: the share of pixels with value >= 250 (clipped speculars); shadows: value < 25;
- colour-histogram distance: the Bhattacharyya distance between the object's pooled 8x8x8 RGB
  histograms, render against photo, beside the distance between two halves of the photos (the
  instances of even and odd image ids): the floor that the photos' own variation sets.

``--draws`` renders each image that many times with independent lights, materials and camera
effects.  ``--as-before`` renders as the synthesizer did before issue 44 (the models' sRGB
vertex colours and the lights' colour temperatures handed to the shader as if linear): it
re-encodes the vertex colours with the shader's gamma so that the renderer's decoding gives
back the old values, and uses :func:`zebrajax.rendering.photo.kelvin_rgb` for the lights.
Prints a markdown table (photo / render per cell), writes ``OUT/appearance_gap.json`` and, with
``--picture``, photo crops beside render crops.  Needs no training and no network.  The real
images are only looked at: nothing here is trained on.
"""

from __future__ import annotations

import argparse
import os
import sys

import cv2
import numpy as np
from tqdm import tqdm

from zebrajax import storage
from zebrajax.formats import bop
from zebrajax.rendering import annotate, photo, scenes
from zebrajax.rendering.renderer import DISPLAY_GAMMA, Renderer, pose_matrix
from zebrajax.surface import meshes

STATS = ("saturation", "value", "contrast", "gradient", "detail", "highlights", "shadows")
ERODE_PX = 2
HIST_BINS = 8


def pixel_stats(img_rgb: np.ndarray, mask: np.ndarray) -> dict:
    """The per-instance statistics above of ``img_rgb`` (H, W, 3) uint8 inside ``mask``."""
    hsv = cv2.cvtColor(img_rgb, cv2.COLOR_RGB2HSV)
    grey = cv2.cvtColor(img_rgb, cv2.COLOR_RGB2GRAY).astype(np.float32)
    gx = cv2.Sobel(grey, cv2.CV_32F, 1, 0, ksize=3) / 8.0
    gy = cv2.Sobel(grey, cv2.CV_32F, 0, 1, ksize=3) / 8.0
    high = grey - cv2.GaussianBlur(grey, (0, 0), 1.5)
    v = hsv[..., 2][mask].astype(np.float32)
    return {"saturation": float(hsv[..., 1][mask].mean()), "value": float(v.mean()),
            "contrast": float(grey[mask].std()),
            "gradient": float(np.hypot(gx, gy)[mask].mean()),
            "detail": float(high[mask].std()),
            "highlights": float((v >= 250).mean()), "shadows": float((v < 25).mean())}


def rgb_histogram(pixels: np.ndarray) -> np.ndarray:
    """(N, 3) uint8 -> a normalised (8, 8, 8) float32 histogram."""
    idx = (pixels.astype(np.int64) * HIST_BINS) // 256
    flat = (idx[:, 0] * HIST_BINS + idx[:, 1]) * HIST_BINS + idx[:, 2]
    h = np.bincount(flat, minlength=HIST_BINS ** 3).astype(np.float32)
    return h / max(float(h.sum()), 1.0)


def bhattacharyya(h1: np.ndarray, h2: np.ndarray) -> float:
    """Bhattacharyya distance of two normalised histograms: sqrt(1 - sum sqrt(h1 h2)), 0 for
    equal ones, 1 for disjoint ones (OpenCV's HISTCMP_BHATTACHARYYA)."""
    bc = float(np.sum(np.sqrt(h1.astype(np.float64) * h2.astype(np.float64))))
    return float(np.sqrt(max(0.0, 1.0 - bc)))


def table_frame(instances) -> tuple[np.ndarray, np.ndarray]:
    """(R_cw, centre) of the table the instances stand on: world z = the mean model +z axis in
    camera coordinates, the centre their mean position (mm)."""
    up = np.mean([np.asarray(g.R)[:, 2] for g in instances], 0)
    up /= max(np.linalg.norm(up), 1e-9)
    a = np.array([1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(a, up)
    x /= np.linalg.norm(x)
    y = np.cross(up, x)
    return np.stack([x, y, up], 1), np.mean([np.asarray(g.t) for g in instances], 0)


def _before_colours(vc: np.ndarray) -> np.ndarray:
    """Vertex colours that the renderer decodes (``** 2.2``) to the old undecoded values."""
    return np.round(255.0 * (vc.astype(np.float64) / 255.0) ** (1.0 / DISPLAY_GAMMA)).astype(
        np.uint8)


def render_like_synthesis(rng, r: Renderer, photo_rgb, gts, K, as_before: bool,
                          camera: bool):
    """The image's objects rendered at their ground-truth poses with table-top lights, random
    materials and camera effects, laid over the photo.  Returns (rgb uint8, per-instance
    visible masks)."""
    R_cw, centre = table_frame(gts)
    colour = photo.kelvin_rgb if as_before else photo.kelvin_linear
    lights, ambient = scenes.sample_table_lights(rng, R_cw, centre, colour, camera=camera)
    materials = {g.obj_id: (rng.uniform(0, 0.2), rng.uniform(0.35, 1.0)) for g in gts}
    keys = [g.obj_id for g in gts]
    poses = [pose_matrix(g.R, g.t) for g in gts]
    color, depth = r.render_rgb(keys, poses, K, lights, ambient, materials=materials)
    img = np.where((depth > 0)[..., None], color, photo_rgb)
    img = photo.camera_effects(rng, img)
    depths = [r.render_depth(g.obj_id, g.R, g.t, K) for g in gts]
    return img, annotate.visible_masks(depths)


def _crop(img, mask, size=96):
    ys, xs = np.nonzero(mask)
    cy, cx = (ys.min() + ys.max()) / 2, (xs.min() + xs.max()) / 2
    half = 0.6 * max(ys.max() - ys.min(), xs.max() - xs.min()) + 2
    M = np.array([[size / (2 * half), 0, size / 2 - cx * size / (2 * half)],
                  [0, size / (2 * half), size / 2 - cy * size / (2 * half)]])
    return cv2.warpAffine(img, M, (size, size), flags=cv2.INTER_AREA)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--real", required=True, help="a BOP dataset folder with ground truth")
    p.add_argument("--split", default="test")
    p.add_argument("--models", default="", help="models folder (default: REAL/models)")
    p.add_argument("--objects", default="", help="comma-separated obj ids (default: all)")
    p.add_argument("--min-visib", type=float, default=0.9)
    p.add_argument("--draws", type=int, default=2, help="renders per image")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--as-before", action="store_true",
                   help="render as before issue 44 (colours not decoded from sRGB)")
    p.add_argument("--camera-exposure", action="store_true",
                   help="synthetic.camera_exposure: fill light, auto exposure and white balance")
    p.add_argument("--out", default="runs/appearance_gap")
    p.add_argument("--picture", default="", help="write photo | render crops (PNG) here")
    args = p.parse_args(argv)

    models = args.models or os.path.join(args.real, "models")
    info = bop.load_models_info(os.path.join(models, "models_info.json"))
    wanted = {int(o) for o in args.objects.split(",") if o} or set(info)
    sample_scene = None
    frames = []  # (scene dir, im_id, gts, gt_infos, K)
    for scene_id in bop.list_scenes(args.real, args.split):
        sdir = bop.scene_dir(args.real, args.split, scene_id)
        gt = bop.load_scene_gt(os.path.join(sdir, "scene_gt.json"))
        gt_info = bop.load_scene_gt_info(os.path.join(sdir, "scene_gt_info.json"))
        cams = bop.load_scene_camera(os.path.join(sdir, "scene_camera.json"))
        for im_id in sorted(gt):
            frames.append((sdir, im_id, gt[im_id], gt_info[im_id], cams[im_id].K))
        sample_scene = sdir
    if sample_scene is None:
        raise FileNotFoundError(f"{os.path.join(args.real, args.split)}: no scenes")
    h, w = bop.load_image(bop.image_path(frames[0][0], frames[0][1])).shape[:2]
    r = Renderer(w, h, pixel_center="bop")
    present = sorted({g.obj_id for f in frames for g in f[2]})
    for obj_id in present:
        if obj_id not in info:
            raise ValueError(f"{models}/models_info.json: no entry for obj {obj_id}, which "
                             f"{args.real} annotates")
        m = meshes.load_mesh(bop.model_path(models, obj_id))
        if m.vertex_colors is None:
            raise ValueError(f"{bop.model_path(models, obj_id)}: no vertex colours (textured "
                             "models are not compared by this benchmark)")
        vc = _before_colours(m.vertex_colors) if args.as_before else m.vertex_colors
        r.add_color_model(obj_id, m.vertices, m.faces, vc)

    kernel = np.ones((2 * ERODE_PX + 1, 2 * ERODE_PX + 1), np.uint8)
    per_obj: dict[int, dict] = {}
    crops: dict[int, list] = {}
    for sdir, im_id, gts, infos, K in tqdm(frames, desc="appearance gap", unit="img",
                                           file=sys.stderr):
        real = bop.load_image(bop.image_path(sdir, im_id))
        for draw in range(args.draws):
            rng = np.random.default_rng([args.seed, int(os.path.basename(sdir)), im_id, draw])
            rendered, masks = render_like_synthesis(rng, r, real, gts, K, args.as_before,
                                                    args.camera_exposure)
            for g, gi, mask in zip(gts, infos, masks):
                if g.obj_id not in wanted or gi.visib_fract < args.min_visib:
                    continue
                m = cv2.erode(mask.astype(np.uint8), kernel) > 0
                if m.sum() < 100:
                    continue
                d = per_obj.setdefault(g.obj_id, {"real": [], "render": [], "real_px": [[], []],
                                                  "render_px": []})
                if draw == 0:
                    d["real"].append(pixel_stats(real, m))
                    d["real_px"][im_id % 2].append(real[m])
                d["render"].append(pixel_stats(rendered, m))
                d["render_px"].append(rendered[m])
                if draw == 0 and len(crops.setdefault(g.obj_id, [])) < 4:
                    crops[g.obj_id].append((_crop(real, mask), _crop(rendered, mask)))

    result = {"real": args.real, "split": args.split, "min_visib": args.min_visib,
              "draws": args.draws, "seed": args.seed, "as_before": args.as_before,
              "camera_exposure": args.camera_exposure,
              "objects": {}}
    for obj_id in sorted(per_obj):
        d = per_obj[obj_id]
        real_all = np.concatenate(d["real_px"][0] + d["real_px"][1])
        row = {"instances": len(d["real"])}
        for k in STATS:
            row[k] = [float(np.mean([s[k] for s in d["real"]])),
                      float(np.mean([s[k] for s in d["render"]]))]
        row["hist_distance"] = bhattacharyya(rgb_histogram(real_all),
                                             rgb_histogram(np.concatenate(d["render_px"])))
        halves = d["real_px"]
        row["hist_floor"] = (bhattacharyya(rgb_histogram(np.concatenate(halves[0])),
                                           rgb_histogram(np.concatenate(halves[1])))
                             if halves[0] and halves[1] else None)
        result["objects"][str(obj_id)] = row
    os.makedirs(args.out, exist_ok=True)
    name = "before" if args.as_before else "camera" if args.camera_exposure else "colour"
    path = os.path.join(args.out, f"appearance_gap_{name}.json")
    storage.write_json(path, result)

    print(f"photo / render ({name}), inside the "
          f"visible masks of instances >= {args.min_visib:.0%} visible, {args.draws} renders "
          "each")
    print("| obj | n | saturation | value | contrast | gradient | fine detail | highlights % "
          "| shadows % | hist dist (photo floor) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for obj_id, row in result["objects"].items():
        cells = [f"{row[k][0]:.0f} / {row[k][1]:.0f}" for k in STATS[:3]]
        cells += [f"{row[k][0]:.1f} / {row[k][1]:.1f}" for k in STATS[3:5]]
        cells += [f"{100 * row[k][0]:.1f} / {100 * row[k][1]:.1f}" for k in STATS[5:]]
        floor = "-" if row["hist_floor"] is None else f"{row['hist_floor']:.2f}"
        print(f"| {obj_id} | {row['instances']} | " + " | ".join(cells)
              + f" | {row['hist_distance']:.2f} ({floor}) |")
    print(f"wrote {path}")
    if args.picture and crops:
        rows = []
        for obj_id in sorted(crops):
            pairs = [np.concatenate([a, b], 1) for a, b in crops[obj_id]]
            while len(pairs) < 4:
                pairs.append(np.zeros_like(pairs[0]))
            row = np.concatenate([np.pad(x, ((2, 2), (4, 4), (0, 0)), constant_values=255)
                                  for x in pairs], 1)
            cv2.putText(row, str(obj_id), (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255),
                        1, cv2.LINE_AA)
            rows.append(row)
        storage.write_image(args.picture, np.concatenate(rows, 0)[:, :, ::-1])
        print(f"wrote {args.picture} (each pair: photo | render)")


if __name__ == "__main__":
    main()
