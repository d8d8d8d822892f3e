"""Synthetic BOP training data from CAD models (the job behind ``python -m zebrajax.synthesize``).

Writes a complete BOP dataset root: ``OUT/models/`` (a copy of the meshes + models_info.json),
``OUT/camera.json`` and ``OUT/{split}/{scene_id:06d}/`` with ``rgb/`` (jpg or png),
``depth/`` (16-bit png, ``depth_scale`` 0.1 mm), ``mask/``, ``mask_visib/``, ``scene_gt.json``,
``scene_camera.json`` and ``scene_gt_info.json`` (computed as the BOP toolkit does, see
:class:`zebrajax.rendering.annotate.SceneAnnotator`).  It is ready for ``zebrajax.render_labels`` and training.

Each image shows several objects of the folder, close together so that they occlude each other,
with uniformly random rotations (the whole view sphere) at distances where their image size is
realistic, random lights (intensity, colour, direction), the meshes' vertex colours or textures
(a random grey-ish tint when a model has neither), a random background (procedural textures;
half of them replaced by crops of ``--backgrounds DIR`` images, or of scikit-image's sample
photos with ``--backgrounds skimage``) and photometric
noise.  Image ``i`` depends only on (seed, i), so a run is deterministic and resumable: images
already in a scene's ``scene_gt.json`` are kept, the JSON files are rewritten atomically every
``--flush`` images.  Objects with few visible pixels stay, marked by their ``visib_fract``.
"""

from __future__ import annotations

import dataclasses
import json
import multiprocessing
import os
import shutil
import sys

import cv2
import numpy as np
import trimesh
from tqdm import tqdm

from zebrajax import config
from zebrajax.formats import bop, codemap
from zebrajax.rendering.annotate import SceneAnnotator
from zebrajax.rendering.renderer import Renderer, pose_matrix
from zebrajax.surface import demo as demo_lib
from zebrajax.surface import meshes

DEPTH_SCALE = 0.1  # mm per depth-PNG unit, as YCB-V and T-LESS
_WORKER: dict = {}  # per worker process: renderers, models, background images


LMO_FOCAL = (572.4114, 573.57043)  # LM-O's fx, fy at 640 x 480 (the default camera, scaled)


@dataclasses.dataclass(frozen=True)
class SynthConfig:
    """The ``synthetic`` section of the config, whole (``SynthConfig(**cfg.synthetic)``; the
    defaults live in ``zebrajax.config.base()``): what to synthesize, and how scenes are drawn
    (lengths in mm, sizes in px)."""

    models: str  # BOP models folder ("" with demo=True: the built-in demo objects)
    demo: bool
    images: int  # training images (split train_splits[0]; 0 = none)
    test_images: int  # held-out images (split test_split)
    val_images: int  # validation images (split val_split)
    width: int
    height: int
    K: tuple  # 9 floats, or () for LM-O's focal lengths scaled to the width, centred
    min_objects: int
    max_objects: int
    min_size: float  # object diameter in the image / min(width, height)
    max_size: float
    spread: float  # std of object centres around the scene centre / image size
    workers: int  # rendering processes (the images do not depend on it)
    backgrounds: str  # "" procedural; a folder of images; "skimage": its sample photos
    views: str  # "sphere": uniform rotations; "upper": from above (elevation 15-85 deg)
    rgb_format: str  # "jpg" or "png"
    jpg_quality: int
    images_per_scene: int

    def __post_init__(self):
        object.__setattr__(self, "K", tuple(float(k) for k in self.K))
        if self.K and len(self.K) != 9:
            raise ValueError(f"synthetic.K must be 9 numbers (or empty), got {self.K}")
        if self.views not in VIEWS:
            raise ValueError(f"synthetic.views must be one of {VIEWS}, got {self.views!r}")
        if self.rgb_format not in ("jpg", "png"):
            raise ValueError(f"synthetic.rgb_format must be jpg or png, got {self.rgb_format!r}")
        if not 1 <= self.min_objects <= self.max_objects:
            raise ValueError(f"synthetic.min_objects {self.min_objects} and max_objects "
                             f"{self.max_objects} must satisfy 1 <= min <= max")
        if not 0 < self.min_size <= self.max_size:
            raise ValueError(f"synthetic.min_size {self.min_size} and max_size {self.max_size} "
                             "must satisfy 0 < min <= max")

    @classmethod
    def from_config(cls, cfg) -> "SynthConfig":
        return cls(**cfg.synthetic)

    @classmethod
    def from_defaults(cls, **changes) -> "SynthConfig":
        """``config.base()``'s ``synthetic`` section with ``changes``."""
        return cls(**{**config.base().synthetic, **changes})

    def intrinsics(self) -> np.ndarray:
        """(3, 3) the camera: ``K``, or LM-O's focal lengths scaled to the width, centred."""
        if self.K:
            return np.asarray(self.K, np.float64).reshape(3, 3)
        fx, fy = (f * self.width / 640 for f in LMO_FOCAL)
        return np.array([[fx, 0.0, self.width / 2], [0.0, fy, self.height / 2], [0, 0, 1.0]])

    def scene_record(self) -> dict:
        """The fields that decide the pixels (recorded in ``synthesis.json``; a resumed split
        must match them)."""
        return {"width": self.width, "height": self.height,
                "K": self.intrinsics().reshape(-1).tolist(), "min_objects": self.min_objects,
                "max_objects": self.max_objects, "min_size": self.min_size,
                "max_size": self.max_size, "spread": self.spread, "rgb_format": self.rgb_format,
                "jpg_quality": self.jpg_quality, "images_per_scene": self.images_per_scene,
                "background_dir": self.backgrounds, "views": self.views}


VIEWS = ("sphere", "upper")


# --------------------------------------------------------------------------------------------
# Backgrounds and noise.
# --------------------------------------------------------------------------------------------


def _value_noise(rng, h, w, octaves=4) -> np.ndarray:
    out = np.zeros((h, w, 3), np.float32)
    amp, total = 1.0, 0.0
    for o in range(octaves):
        cells = 2 ** (o + 2)
        grid = rng.random((cells, cells, 3)).astype(np.float32)
        out += amp * cv2.resize(grid, (w, h), interpolation=cv2.INTER_CUBIC)
        total += amp
        amp *= 0.5
    return np.clip(out / total, 0, 1)


def procedural_background(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """(H, W, 3) uint8: one of gradient, value noise, clutter of shapes, stripes/checker."""
    kind = rng.integers(4)
    base = rng.random(3)
    if kind == 0:  # linear gradient between two colours
        a, b = rng.random(3), rng.random(3)
        ang = rng.uniform(0, 2 * np.pi)
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        s = (np.cos(ang) * xx / w + np.sin(ang) * yy / h)
        s = (s - s.min()) / max(np.ptp(s), 1e-6)
        img = a[None, None] * (1 - s[..., None]) + b[None, None] * s[..., None]
    elif kind == 1:  # coloured value noise
        img = 0.5 * base[None, None] + 0.5 * _value_noise(rng, h, w)
    elif kind == 2:  # clutter of random rectangles and circles
        img = np.tile(base[None, None], (h, w, 1)).astype(np.float32)
        for _ in range(int(rng.integers(15, 60))):
            col = tuple(float(c) for c in rng.random(3))
            x, y = int(rng.integers(0, w)), int(rng.integers(0, h))
            r = int(rng.integers(5, max(6, min(h, w) // 4)))
            if rng.random() < 0.5:
                cv2.circle(img, (x, y), r, col, -1)
            else:
                cv2.rectangle(img, (x - r, y - r // 2), (x + r, y + r // 2), col, -1)
    else:  # stripes or a checkerboard
        yy, xx = np.mgrid[0:h, 0:w]
        period = int(rng.integers(8, 80))
        if rng.random() < 0.5:
            pattern = ((xx // period + yy // period) % 2).astype(np.float32)
        else:
            pattern = ((xx * np.cos(rng.uniform(0, np.pi)) + yy * np.sin(rng.uniform(0, np.pi)))
                       // period % 2).astype(np.float32)
        a, b = rng.random(3), rng.random(3)
        img = a[None, None] * (1 - pattern[..., None]) + b[None, None] * pattern[..., None]
    return (np.clip(img, 0, 1) * 255).astype(np.uint8)


SKIMAGE_BACKGROUNDS = "skimage"  # background_dir value: scikit-image's sample photos


def _natural_images(background_dir: str) -> list[np.ndarray]:
    """Natural background images: none for "" (procedural backgrounds only), scikit-image's
    sample photos for ``"skimage"`` (an error where it is not installed), else every image of
    the folder ``background_dir``.  Never a silent choice: the same config gives the same data
    on every machine."""
    if not background_dir:
        return []
    out = []
    if background_dir == SKIMAGE_BACKGROUNDS:
        try:
            from skimage import data as skdata
        except ImportError:
            raise ImportError("backgrounds 'skimage' needs scikit-image (pip install "
                              "scikit-image), or give a folder of images") from None
        for name in ("astronaut", "coffee", "chelsea", "rocket", "immunohistochemistry",
                     "hubble_deep_field"):
            img = np.asarray(getattr(skdata, name)())
            out.append(img[:, :, :3].astype(np.uint8))
        return out
    if not os.path.isdir(background_dir):
        raise FileNotFoundError(f"--backgrounds folder not found: {background_dir}")
    for name in sorted(os.listdir(background_dir)):
        if name.lower().endswith((".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")):
            img = cv2.imread(os.path.join(background_dir, name), cv2.IMREAD_COLOR)
            if img is not None:
                out.append(img[:, :, ::-1].copy())
    if not out:
        raise ValueError(f"--backgrounds folder has no readable images: {background_dir}")
    return out


def random_background(rng, h, w, natural: list[np.ndarray]) -> np.ndarray:
    """A procedural background, or (half the time when available) a random crop of a natural one."""
    if natural and rng.random() < 0.5:
        img = natural[int(rng.integers(len(natural)))]
        ih, iw = img.shape[:2]
        scale = max(h / ih, w / iw) * rng.uniform(1.0, 2.0)
        img = cv2.resize(img, (int(np.ceil(iw * scale)), int(np.ceil(ih * scale))))
        y0 = int(rng.integers(0, img.shape[0] - h + 1))
        x0 = int(rng.integers(0, img.shape[1] - w + 1))
        out = img[y0:y0 + h, x0:x0 + w]
        if rng.random() < 0.5:
            out = out[:, ::-1]
        return np.ascontiguousarray(out)
    return procedural_background(rng, h, w)


def photometric_noise(rng, img: np.ndarray) -> np.ndarray:
    """Brightness/contrast jitter, optional slight blur, Gaussian sensor noise."""
    x = img.astype(np.float32)
    x = (x - 128.0) * rng.uniform(0.8, 1.2) + 128.0 + rng.uniform(-20, 20)
    if rng.random() < 0.3:
        x = cv2.GaussianBlur(x, (0, 0), rng.uniform(0.3, 1.0))
    x += rng.normal(0.0, rng.uniform(0.0, 6.0), x.shape)
    return np.clip(x, 0, 255).astype(np.uint8)


# --------------------------------------------------------------------------------------------
# Scenes.
# --------------------------------------------------------------------------------------------


def _random_rotation(rng) -> np.ndarray:
    """Uniform on SO(3) (Shoemake's quaternion method)."""
    u1, u2, u3 = rng.random(3)
    q = np.array([np.sqrt(1 - u1) * np.sin(2 * np.pi * u2), np.sqrt(1 - u1) * np.cos(2 * np.pi * u2),
                  np.sqrt(u1) * np.sin(2 * np.pi * u3), np.sqrt(u1) * np.cos(2 * np.pi * u3)])
    x, y, z, w = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _upper_view_rotation(rng) -> np.ndarray:
    """Model -> camera rotation seen from the upper hemisphere of the model (z up): elevation
    U[15, 85] deg, azimuth U[0, 360), roll U[-15, 15] deg about the optical axis."""
    el = np.radians(rng.uniform(15, 85))
    az = rng.uniform(0, 2 * np.pi)
    roll = np.radians(rng.uniform(-15, 15))
    d = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])  # to the camera
    z = -d  # the optical axis, in model coordinates
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)  # image "down" is model -z (roughly)
    R = np.stack([x, y, z])  # rows: camera axes in model coordinates
    c, s = np.cos(roll), np.sin(roll)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]) @ R


def sample_scene(rng, obj_ids: list[int], diameters: dict[int, float], cfg: SynthConfig):
    """Objects and poses of one image: list of (obj_id, R (3, 3), t (3,) mm)."""
    K = cfg.intrinsics()
    n = int(rng.integers(cfg.min_objects, cfg.max_objects + 1))
    replace = n > len(obj_ids)
    chosen = rng.choice(obj_ids, size=n, replace=replace)
    f = 0.5 * (K[0, 0] + K[1, 1])
    side = min(cfg.width, cfg.height)
    cu = cfg.width * rng.uniform(0.35, 0.65)
    cv = cfg.height * rng.uniform(0.35, 0.65)
    out = []
    for obj_id in chosen:
        size = rng.uniform(cfg.min_size, cfg.max_size) * side  # px
        z = f * diameters[int(obj_id)] / size
        u = cu + rng.normal(0, cfg.spread) * cfg.width
        v = cv + rng.normal(0, cfg.spread) * cfg.height
        x = (u - K[0, 2]) * z / K[0, 0]
        y = (v - K[1, 2]) * z / K[1, 1]
        R = _upper_view_rotation(rng) if cfg.views == "upper" else _random_rotation(rng)
        out.append((int(obj_id), R, np.array([x, y, z])))
    return out


def sample_lights(rng):
    lights = []
    for _ in range(int(rng.integers(1, 4))):
        d = rng.normal(size=3)
        d[2] = abs(d[2]) + 0.3  # travelling into the scene, away from the camera
        tint = 1.0 - 0.35 * rng.random(3)
        kind = "directional" if rng.random() < 0.6 else "point"
        intensity = rng.uniform(1.5, 5.0) if kind == "directional" else rng.uniform(2e6, 8e6)
        lights.append((kind, tint, intensity, d))
    ambient = tuple(rng.uniform(0.1, 0.5) * (1.0 - 0.2 * rng.random(3)))
    return lights, ambient


def _init_worker(models_dir: str, obj_ids: list[int], cfg: SynthConfig, backend: str | None) -> None:
    _WORKER.clear()
    rgb = Renderer(cfg.width, cfg.height, backend=backend, pixel_center="opencv")
    # Masks in the RGB's own pixel convention, so rgb, depth, masks and code maps align exactly.
    ann = SceneAnnotator(cfg.width, cfg.height, backend=backend, pixel_center="opencv")
    for obj_id in obj_ids:
        path = bop.model_path(models_dir, obj_id)
        m = meshes.load_mesh(path)
        ann.add(obj_id, m.vertices, m.faces)
        tex = _textured(path)
        colors = m.vertex_colors
        if tex is None and colors is None:
            shade = np.random.default_rng(obj_id).uniform(90, 200, 3).astype(np.uint8)
            colors = np.tile(shade, (m.num_vertices, 1))
        rgb.add_color_model(obj_id, m.vertices, m.faces, colors, texture_mesh=tex)
    _WORKER.update(rgb=rgb, ann=ann, cfg=cfg, natural=_natural_images(cfg.backgrounds))


def _textured(path: str):
    """The trimesh of a model whose texture image is available, else None."""
    try:
        tm = trimesh.load(path, force="mesh", process=False)
    except Exception:
        return None
    vis = getattr(tm, "visual", None)
    if getattr(vis, "kind", None) == "texture" and getattr(vis.material, "image", None) is not None:
        return tm
    return None


def synthesize_image(args) -> tuple[int, int, list, dict, list]:
    """Render, annotate and write image ``index`` (a pure function of seed and index)."""
    index, seed, scene, im_id, obj_ids, diameters = args
    cfg: SynthConfig = _WORKER["cfg"]
    rng = np.random.default_rng([seed, index])
    K = cfg.intrinsics()
    insts = sample_scene(rng, obj_ids, diameters, cfg)
    lights, ambient = sample_lights(rng)
    keys = [o for o, _, _ in insts]
    poses = [pose_matrix(R, t) for _, R, t in insts]
    color, depth = _WORKER["rgb"].render_rgb(keys, poses, K, lights, ambient)
    bg = random_background(rng, cfg.height, cfg.width, _WORKER["natural"])
    img = np.where((depth > 0)[..., None], color, bg)
    img = photometric_noise(rng, img)
    anns = _WORKER["ann"].annotate(keys, [R for _, R, _ in insts], [t for _, _, t in insts], K)

    ext = ".jpg" if cfg.rgb_format == "jpg" else ".png"
    params = [cv2.IMWRITE_JPEG_QUALITY, cfg.jpg_quality] if ext == ".jpg" else []
    _imwrite(os.path.join(scene, "rgb", f"{im_id:06d}{ext}"), img[:, :, ::-1], params)
    d16 = np.clip(np.round(depth / DEPTH_SCALE), 0, 65535).astype(np.uint16)
    _imwrite(os.path.join(scene, "depth", f"{im_id:06d}.png"), d16)
    for gt_id, a in enumerate(anns):
        codemap.write_mask(bop.mask_path(scene, im_id, gt_id, False), a["mask"])
        codemap.write_mask(bop.mask_path(scene, im_id, gt_id, True), a["mask_visib"])
    gt = [{"cam_R_m2c": R.reshape(-1).tolist(), "cam_t_m2c": t.tolist(), "obj_id": o}
          for o, R, t in insts]
    cam = {"cam_K": K.reshape(-1).tolist(), "depth_scale": DEPTH_SCALE}
    return index, im_id, gt, cam, [a["gt_info"] for a in anns]


def _imwrite(path: str, img: np.ndarray, params=()) -> None:
    os.makedirs(os.path.dirname(path), exist_ok=True)
    root, ext = os.path.splitext(path)
    tmp = f"{root}.tmp{ext}"
    if not cv2.imwrite(tmp, img, list(params)):
        raise OSError(f"cannot write {tmp}")
    os.replace(tmp, path)


def _write_json(path: str, obj) -> None:
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=1)
    os.replace(tmp, path)


def _copy_models(models_dir: str, out_models: str, obj_ids: list[int]) -> None:
    os.makedirs(out_models, exist_ok=True)
    for obj_id in obj_ids:
        src = bop.model_path(models_dir, obj_id)
        dst = bop.model_path(out_models, obj_id)
        if os.path.abspath(src) != os.path.abspath(dst):
            shutil.copyfile(src, dst)
    info = bop.load_json(os.path.join(models_dir, "models_info.json"))
    _write_json(os.path.join(out_models, "models_info.json"),
                {str(k): info[str(k)] for k in obj_ids})


def synthesize(cfg: SynthConfig, out: str, images: int, split: str = "train_pbr",
               seed: int = 0, objects=None, backend: str | None = None, flush: int = 25,
               progress: bool = True) -> dict:
    """Write ``images`` synthetic images of ``cfg``'s objects (``cfg.models``, or the demo
    objects with ``cfg.demo``) as the BOP split ``split`` under ``out``, with ``cfg.workers``
    processes; returns counts.  Image i is a pure function of (seed, i)."""
    models_dir, workers = cfg.models, cfg.workers
    if cfg.demo:
        models_dir = os.path.join(out, "models")
        demo_lib.write_models(models_dir)
    if not models_dir or not os.path.isdir(models_dir):
        raise FileNotFoundError(f"models folder not found: {models_dir}")
    info = bop.load_models_info(os.path.join(models_dir, "models_info.json"))
    obj_ids = sorted(objects) if objects else sorted(info)
    for o in obj_ids:
        if o not in info:
            raise ValueError(f"{os.path.join(models_dir, 'models_info.json')}: no entry for obj {o}")
        if not os.path.isfile(bop.model_path(models_dir, o)):
            raise FileNotFoundError(f"expected model not found: {bop.model_path(models_dir, o)}")
    _copy_models(models_dir, os.path.join(out, "models"), obj_ids)
    K = cfg.intrinsics()
    _write_json(os.path.join(out, "camera.json"), {
        "cx": K[0, 2], "cy": K[1, 2], "fx": K[0, 0], "fy": K[1, 1], "width": cfg.width,
        "height": cfg.height, "depth_scale": DEPTH_SCALE})
    diameters = {o: info[o].diameter for o in obj_ids}
    record = {"seed": seed, "images": images, "objects": obj_ids, "config": cfg.scene_record(),
              "natural_backgrounds": len(_natural_images(cfg.backgrounds)),
              "pixel_center": "opencv"}
    os.makedirs(os.path.join(out, split), exist_ok=True)
    rec_path = os.path.join(out, split, "synthesis.json")
    if os.path.isfile(rec_path):  # resuming: the images written so far must come from these settings
        old = bop.load_json(rec_path)
        same = {k: old.get(k) for k in ("seed", "objects", "config", "natural_backgrounds")}
        new = json.loads(json.dumps({k: record[k] for k in same}))
        if same != new:
            raise ValueError(f"{rec_path}: this split was synthesized with other settings "
                             f"({old.get('config')}, seed {old.get('seed')}); delete "
                             f"{os.path.join(out, split)} or write to another --out")
    _write_json(rec_path, record)

    # Existing scenes: keep what is written (resume).
    scenes: dict[int, dict[str, dict]] = {}
    tasks = []
    for index in range(images):
        scene_id, im_id = divmod(index, cfg.images_per_scene)
        if scene_id not in scenes:
            sdir = bop.scene_dir(out, split, scene_id)
            files = {}
            for name in ("scene_gt", "scene_camera", "scene_gt_info"):
                p = os.path.join(sdir, f"{name}.json")
                files[name] = bop.load_json(p) if os.path.isfile(p) else {}
            scenes[scene_id] = files
        if str(im_id) not in scenes[scene_id]["scene_gt_info"]:
            tasks.append((index, seed, bop.scene_dir(out, split, scene_id), im_id, obj_ids, diameters))
    stats = {"images": images, "skipped": images - len(tasks)}

    def flush_all():
        for scene_id, files in scenes.items():
            sdir = bop.scene_dir(out, split, scene_id)
            os.makedirs(sdir, exist_ok=True)
            for name in ("scene_gt", "scene_camera", "scene_gt_info"):  # gt_info last: resume key
                ordered = dict(sorted(files[name].items(), key=lambda kv: int(kv[0])))
                _write_json(os.path.join(sdir, f"{name}.json"), ordered)

    init = (models_dir, obj_ids, cfg, backend)
    bar = tqdm(total=len(tasks), desc=f"synthesize {split}", unit="img", disable=not progress,
               file=sys.stderr)
    done = 0

    def collect(result):
        nonlocal done
        index, im_id, gt, cam, gt_info = result
        files = scenes[index // cfg.images_per_scene]
        files["scene_gt"][str(im_id)] = gt
        files["scene_camera"][str(im_id)] = cam
        files["scene_gt_info"][str(im_id)] = gt_info
        done += 1
        bar.update()
        if done % flush == 0:
            flush_all()

    try:
        if workers <= 1:
            _init_worker(*init)
            for t in tasks:
                collect(synthesize_image(t))
        else:
            ctx = multiprocessing.get_context("spawn")
            with ctx.Pool(workers, initializer=_init_worker, initargs=init) as pool:
                for result in pool.imap_unordered(synthesize_image, tasks, chunksize=2):
                    collect(result)
    finally:
        flush_all()  # also on Ctrl-C or an error: what was rendered is kept
        bar.close()
    return stats
