"""Synthetic BOP training data from CAD models (the job behind ``python -m zebrajax.synthesize``).

Writes a complete BOP dataset root: ``OUT/models/`` (a copy of the meshes + models_info.json),
``OUT/camera.json`` and ``OUT/{split}/{scene_id:06d}/`` with ``rgb/`` (jpg or png),
``depth/`` (16-bit png, ``depth_scale`` 0.1 mm), ``mask/``, ``mask_visib/``, ``scene_gt.json``,
``scene_camera.json`` and ``scene_gt_info.json`` (computed as the BOP toolkit does, see
:class:`zebrajax.rendering.annotate.SceneAnnotator`).  It is ready for
``zebrajax.render_labels`` and training.

Each image shows several objects of the folder, close together so that they occlude each other,
posed as ``views`` says (:mod:`zebrajax.rendering.scenes`: uniform rotations, upright objects
seen from above, or table-top scenes with a textured table, distractors and occluders), under
random lights, in the meshes' vertex colours or textures (a flat grey-ish colour, reported,
when a model has neither), over a random background (procedural textures; half of them
replaced by crops of ``--backgrounds DIR`` images, or of scikit-image's sample photos with
``--backgrounds skimage``), with mild photometric noise or, with ``camera_effects``, a
camera's white balance, exposure, blur, noise and JPEG (:mod:`zebrajax.rendering.photo`).
Models in metres, or unlike their ``models_info.json`` diameter, are errors.  Image ``i`` depends
only on (seed, i), so a run is deterministic and resumable: images already in a scene's
``scene_gt.json`` are kept, the JSON files are rewritten atomically every ``--flush`` images.
Objects with few visible pixels stay, marked by their ``visib_fract``.
"""

from __future__ import annotations

import dataclasses
import json
import multiprocessing
import os
import sys

import cv2
import numpy as np
import trimesh
from tqdm import tqdm

from zebrajax import config, storage
from zebrajax.formats import bop, codemap
from zebrajax.rendering import photo, scenes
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
    views: str  # "sphere": uniform rotations; "upper": from above; "table": table-top scenes
    distance: tuple  # table: camera to the point looked at, (min, max) mm
    elevation: tuple  # table: camera elevation over the table, (min, max) deg
    table_radius: float  # table: objects stand within this radius (mm) of that point
    tilt: float  # table: objects lean by up to this many degrees
    distractors: int  # table: up to this many random primitives around the objects
    occluders: int  # table: up to this many primitives between the camera and an object
    random_materials: bool  # per-image metallic / roughness of every surface
    camera_effects: bool  # white balance, exposure, blur, sensor noise, JPEG (else mild noise)
    camera_exposure: bool  # table: fill light, auto exposure and white balance on the lights
    rgb_format: str  # "jpg" or "png"
    jpg_quality: int
    images_per_scene: int

    def __post_init__(self):
        object.__setattr__(self, "K", tuple(float(k) for k in self.K))
        if self.K and len(self.K) != 9:
            raise ValueError(f"synthetic.K must be 9 numbers (or empty), got {self.K}")
        if self.views not in VIEWS:
            raise ValueError(f"synthetic.views must be one of {VIEWS}, got {self.views!r}")
        for name in ("distance", "elevation"):
            v = tuple(float(x) for x in getattr(self, name))
            object.__setattr__(self, name, v)
            if len(v) != 2 or not v[0] <= v[1]:
                raise ValueError(f"synthetic.{name} must be (min, max) with min <= max, got {v}")
        if self.distance[0] <= 0:
            raise ValueError(f"synthetic.distance must be positive (mm), got {self.distance}")
        if not (-10.0 <= self.elevation[0] and self.elevation[1] <= 90.0):
            raise ValueError(f"synthetic.elevation must lie in [-10, 90] deg, got {self.elevation}")
        if self.distractors < 0 or self.occluders < 0:
            raise ValueError(f"synthetic.distractors ({self.distractors}) and occluders "
                             f"({self.occluders}) must be >= 0")
        if self.camera_exposure and self.views != "table":
            raise ValueError("synthetic.camera_exposure exposes for the table's lights: it needs "
                             f"views='table', got views={self.views!r}")
        if (self.distractors or self.occluders) and self.views != "table":
            raise ValueError("synthetic.distractors and occluders stand on the table: they need "
                             f"views='table', got views={self.views!r}")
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
                "background_dir": self.backgrounds, "views": self.views,
                # vertex and light colours decoded from sRGB before linear shading (issue 44):
                # a split rendered before that shows paler objects and does not resume
                "colour": COLOUR_PIPELINE, **self._new_fields()}

    def _new_fields(self) -> dict:
        """The fields added with table-top scenes, recorded only where they are used, so that
        splits written before them still resume."""
        out = {}
        if self.views == "table":
            out.update(distance=list(self.distance), elevation=list(self.elevation),
                       table_radius=self.table_radius, tilt=self.tilt,
                       distractors=self.distractors, occluders=self.occluders)
        if self.random_materials:
            out["random_materials"] = True
        if self.camera_effects:
            out["camera_effects"] = True
        if self.camera_exposure:
            out["camera_exposure"] = True
        return out


VIEWS = ("sphere", "upper", "table")
COLOUR_PIPELINE = "srgb-decoded"  # synthesis.json's "colour": how colours reach the shader


def _init_worker(models_dir: str, obj_ids: list[int], cfg: SynthConfig,
                 backend: str | None) -> None:
    _WORKER.clear()
    rgb = Renderer(cfg.width, cfg.height, backend=backend, pixel_center="opencv")
    # Masks in the RGB's own pixel convention, so rgb, depth, masks and code maps align exactly.
    ann = SceneAnnotator(cfg.width, cfg.height, backend=backend, pixel_center="opencv")
    shapes = {}
    for obj_id in obj_ids:
        path = bop.model_path(models_dir, obj_id)
        m = meshes.load_mesh(path)
        ann.add(obj_id, m.vertices, m.faces)
        tex = _textured(path)
        colors = m.vertex_colors
        if tex is None and colors is None:
            colors = np.tile(untextured_colour(obj_id), (m.num_vertices, 1))
        rgb.add_color_model(obj_id, m.vertices, m.faces, colors, texture_mesh=tex)
        shapes[obj_id] = scenes.Shape.of(m.vertices)
    _WORKER.update(rgb=rgb, ann=ann, cfg=cfg, shapes=shapes,
                   natural=photo.natural_images(cfg.backgrounds))


def untextured_colour(obj_id: int) -> np.ndarray:
    """(3,) uint8: the flat grey-ish colour a model without vertex colours or texture gets."""
    return np.random.default_rng(obj_id).uniform(90, 200, 3).astype(np.uint8)


def check_models(models_dir: str, obj_ids: list[int], diameters: dict | None = None) -> list[str]:
    """Each model read once: a ValueError for one in metres or unlike its ``diameters`` entry
    (:func:`zebrajax.surface.meshes.check_size`); returns one message per model that has
    neither vertex colours nor a texture (it is rendered in :func:`untextured_colour`, which no
    camera will see: train on such a model only if the real object is uniformly coloured too)."""
    out = []
    for obj_id in obj_ids:
        path = bop.model_path(models_dir, obj_id)
        mesh = meshes.load_mesh(path)
        meshes.check_size(mesh, None if diameters is None else diameters[obj_id])
        if mesh.vertex_colors is None and _textured(path) is None:
            rgb = untextured_colour(obj_id).tolist()
            out.append(f"{path}: no vertex colours or texture; rendered in the flat colour "
                       f"RGB {rgb} instead")
    return out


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
    if cfg.views == "table":
        content = scenes.sample_table_scene(rng, obj_ids, _WORKER["shapes"], cfg,
                                            _WORKER["natural"])
    else:
        insts = scenes.sample_scene(rng, obj_ids, diameters, cfg)
        lights, ambient = scenes.sample_lights(rng)
        materials = ({o: (rng.uniform(0, 0.2), rng.uniform(0.35, 1.0)) for o, _, _ in insts}
                     if cfg.random_materials else None)
        content = scenes.Scene(insts, (), tuple(lights), ambient, materials)
    insts = content.instances
    keys = [o for o, _, _ in insts]
    poses = [pose_matrix(R, t) for _, R, t in insts]
    color, depth = _WORKER["rgb"].render_rgb(keys, poses, K, content.lights, content.ambient,
                                             content.props, content.materials)
    bg = photo.random_background(rng, cfg.height, cfg.width, _WORKER["natural"])
    img = np.where((depth > 0)[..., None], color, bg)
    img = (photo.camera_effects(rng, img) if cfg.camera_effects
           else photo.photometric_noise(rng, img))
    anns = _WORKER["ann"].annotate(keys, [R for _, R, _ in insts], [t for _, _, t in insts], K,
                                   scene_depth=depth if content.props else None)

    ext = ".jpg" if cfg.rgb_format == "jpg" else ".png"
    params = [cv2.IMWRITE_JPEG_QUALITY, cfg.jpg_quality] if ext == ".jpg" else []
    storage.write_image(os.path.join(scene, "rgb", f"{im_id:06d}{ext}"), img[:, :, ::-1], params)
    d16 = np.clip(np.round(depth / DEPTH_SCALE), 0, 65535).astype(np.uint16)
    storage.write_image(os.path.join(scene, "depth", f"{im_id:06d}.png"), d16)
    for gt_id, a in enumerate(anns):
        codemap.write_mask(bop.mask_path(scene, im_id, gt_id, False), a["mask"])
        codemap.write_mask(bop.mask_path(scene, im_id, gt_id, True), a["mask_visib"])
    gt = [{"cam_R_m2c": R.reshape(-1).tolist(), "cam_t_m2c": t.tolist(), "obj_id": o}
          for o, R, t in insts]
    cam = {"cam_K": K.reshape(-1).tolist(), "depth_scale": DEPTH_SCALE}
    return index, im_id, gt, cam, [a["gt_info"] for a in anns]


def _copy_models(models_dir: str, out_models: str, obj_ids: list[int]) -> None:
    os.makedirs(out_models, exist_ok=True)
    for obj_id in obj_ids:
        src = bop.model_path(models_dir, obj_id)
        dst = bop.model_path(out_models, obj_id)
        if os.path.abspath(src) != os.path.abspath(dst):
            with open(src, "rb") as f:
                storage.write_bytes(dst, f.read())  # whole or not at all
    info = bop.load_json(os.path.join(models_dir, "models_info.json"))
    storage.write_json(os.path.join(out_models, "models_info.json"),
                {str(k): info[str(k)] for k in obj_ids})


def synthesize(cfg: SynthConfig, out: str, images: int, split: str = "train_pbr",
               seed: int = 0, objects=None, backend: str | None = None, flush: int = 25,
               progress: bool = True) -> dict:
    """Write ``images`` synthetic images of ``cfg``'s objects (``cfg.models``, or the demo
    objects with ``cfg.demo``) as the BOP split ``split`` under ``out``, with ``cfg.workers``
    processes; returns counts.  Image i is a pure function of (seed, i).  Holds the lock of
    ``out`` (one writer per dataset folder) while it writes."""
    with storage.folder_lock(out, f"synthesize {split}"):
        return _synthesize(cfg, out, images, split, seed, objects, backend, flush, progress)


def _synthesize(cfg, out, images, split, seed, objects, backend, flush, progress) -> dict:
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
            raise ValueError(f"{os.path.join(models_dir, 'models_info.json')}: "
                             f"no entry for obj {o}")
        if not os.path.isfile(bop.model_path(models_dir, o)):
            raise FileNotFoundError(f"expected model not found: {bop.model_path(models_dir, o)}")
    # a model in metres, or not the one models_info.json describes, is an error
    messages = check_models(models_dir, obj_ids, {o: info[o].diameter for o in obj_ids})
    if progress:
        for message in messages:
            print(f"synthesize: {message}", file=sys.stderr)
    _copy_models(models_dir, os.path.join(out, "models"), obj_ids)
    K = cfg.intrinsics()
    storage.write_json(os.path.join(out, "camera.json"), {
        "cx": K[0, 2], "cy": K[1, 2], "fx": K[0, 0], "fy": K[1, 1], "width": cfg.width,
        "height": cfg.height, "depth_scale": DEPTH_SCALE})
    diameters = {o: info[o].diameter for o in obj_ids}
    record = {"seed": seed, "images": images, "objects": obj_ids, "config": cfg.scene_record(),
              "natural_backgrounds": photo.natural_count(cfg.backgrounds),
              "pixel_center": "opencv"}
    os.makedirs(os.path.join(out, split), exist_ok=True)
    rec_path = os.path.join(out, split, "synthesis.json")
    # resuming: the images written so far must come from these settings
    if os.path.isfile(rec_path):
        old = bop.load_json(rec_path)
        same = {k: old.get(k) for k in ("seed", "objects", "config", "natural_backgrounds")}
        new = json.loads(json.dumps({k: record[k] for k in same}))
        if same != new:
            raise ValueError(f"{rec_path}: this split was synthesized with other settings "
                             f"({old.get('config')}, seed {old.get('seed')}); delete "
                             f"{os.path.join(out, split)} or write to another --out")
    storage.write_json(rec_path, record)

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
            tasks.append((index, seed, bop.scene_dir(out, split, scene_id), im_id, obj_ids,
                          diameters))
    stats = {"images": images, "skipped": images - len(tasks)}
    if not tasks:  # a finished split: no renderer to start, no records to rewrite
        return stats

    def flush_all():
        for scene_id, files in scenes.items():
            sdir = bop.scene_dir(out, split, scene_id)
            os.makedirs(sdir, exist_ok=True)
            for name in ("scene_gt", "scene_camera", "scene_gt_info"):  # gt_info last: resume key
                ordered = dict(sorted(files[name].items(), key=lambda kv: int(kv[0])))
                storage.write_json(os.path.join(sdir, f"{name}.json"), ordered)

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
