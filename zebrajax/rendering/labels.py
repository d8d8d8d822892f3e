"""Prerender the training labels of a BOP split (the job behind
``python -m zebrajax.render_labels``).

For every (image, GT instance) of the split whose object has a surface encoding:

- the object's code map, ``{out}/{scene_id:06d}/{im_id:06d}_{gt_id:06d}.png`` (BOP mask naming;
  format: :func:`zebrajax.formats.codemap.write_code_map`, background distinct from code 0),
  rendered alone (amodal) from the encoding's upsampled mesh with OpenCV pixel centres;
- ``mask/`` and ``mask_visib/`` of every instance of the image, where the dataset lacks them (the
  BOP toolkit's convention; occlusion by the other annotated objects): into the scene folder, or
  with ``masks_dir`` into ``{masks_dir}/{scene_id:06d}/mask(_visib)/`` (evaluation's choice: it
  leaves the dataset as it is; :func:`mask_path` finds either).

Defaults: encodings from ``{root}/zebrajax_codes`` (``python -m zebrajax.encode --models
{root}/models --out {root}/zebrajax_codes``), labels to ``{root}/{split}_codes``.  The run is
resumable (images whose files all exist are skipped; files are written atomically) and records the
encodings it used in ``{out}/encodings.json``; a later run with different encodings is an error.
"""

from __future__ import annotations

import dataclasses
import multiprocessing
import os
import sys

import numpy as np
from tqdm import tqdm

from zebrajax import storage
from zebrajax.formats import bop, codemap
from zebrajax.rendering.annotate import SceneAnnotator
from zebrajax.rendering.renderer import Renderer
from zebrajax.surface import encoding, meshes, symmetry
from zebrajax.surface.folder import file_sha256, output_path

_WORKER: dict = {}  # per worker process: renderers and loaded models (see _init_worker)


@dataclasses.dataclass(frozen=True)
class ImageTask:
    """One image to label (picklable, sent to a worker)."""

    scene_dir: str
    out_dir: str  # code maps of this scene
    im_id: int
    size: tuple[int, int]  # (width, height)
    K: tuple  # 9 floats
    instances: tuple  # (gt_id, obj_id, R 9 floats, t 3 floats)
    code_gt_ids: tuple  # gt ids that get a code map
    need_masks: bool
    # (gt_id, R 9 floats, t 3 floats): the poses code maps are rendered at where they differ
    # from the ground truth (symmetry-aware labels: the canonical pose)
    code_poses: tuple = ()
    mask_scene: str = ""  # where rendered masks go ("" = scene_dir)


def mask_path(scene_dir: str, im_id: int, gt_id: int, visib: bool,
              masks_dir: str | None = None) -> str:
    """The dataset's mask where it has one, else the one :func:`run` rendered under
    ``masks_dir`` (``{masks_dir}/{scene_id:06d}/...``)."""
    p = bop.mask_path(scene_dir, im_id, gt_id, visib)
    if masks_dir and not os.path.exists(p):
        scene = os.path.join(masks_dir, os.path.basename(os.path.normpath(scene_dir)))
        return bop.mask_path(scene, im_id, gt_id, visib)
    return p


def _code_path(task: ImageTask, gt_id: int) -> str:
    return os.path.join(task.out_dir, f"{task.im_id:06d}_{gt_id:06d}.png")


def _outputs(task: ImageTask) -> list[str]:
    paths = [_code_path(task, g) for g in task.code_gt_ids]
    if task.need_masks:
        for gt_id, *_ in task.instances:
            paths.append(bop.mask_path(task.mask_scene or task.scene_dir, task.im_id, gt_id, False))
            paths.append(bop.mask_path(task.mask_scene or task.scene_dir, task.im_id, gt_id, True))
    return paths


def _init_worker(models_dir: str, encodings: dict[int, str], backend: str | None) -> None:
    _WORKER.clear()
    _WORKER.update(models_dir=models_dir, encodings=encodings, backend=backend,
                   code_renderers={}, annotators={}, meshes={}, codes={})


def _code_renderer(size):
    r = _WORKER["code_renderers"].get(size)
    if r is None:
        r = Renderer(*size, backend=_WORKER["backend"], pixel_center="opencv")
        _WORKER["code_renderers"][size] = r
    return r


def _annotator(size):
    a = _WORKER["annotators"].get(size)
    if a is None:
        a = SceneAnnotator(*size, backend=_WORKER["backend"])
        _WORKER["annotators"][size] = a
    return a


def _mesh(obj_id: int):
    m = _WORKER["meshes"].get(obj_id)
    if m is None:
        m = meshes.load_mesh(bop.model_path(_WORKER["models_dir"], obj_id))
        _WORKER["meshes"][obj_id] = m
    return m


def render_image(task: ImageTask) -> int:
    """Render the missing label files of one image; returns the number of files written."""
    K = np.asarray(task.K, np.float64).reshape(3, 3)
    written = 0
    by_gt = {gt_id: (obj_id, np.asarray(R).reshape(3, 3), np.asarray(t)) for gt_id, obj_id, R, t in
             task.instances}
    if task.code_gt_ids:
        r = _code_renderer(task.size)
        code_pose = {g: (np.asarray(R).reshape(3, 3), np.asarray(t)) for g, R, t in task.code_poses}
        for gt_id in task.code_gt_ids:
            path = _code_path(task, gt_id)
            if os.path.exists(path):
                continue
            obj_id, R, t = by_gt[gt_id]
            R, t = code_pose.get(gt_id, (R, t))
            if not r.has(obj_id):
                enc = encoding.load(_WORKER["encodings"][obj_id])
                r.add_code_model(obj_id, enc.vertices, enc.faces, enc.face_codes)
            codes, _ = r.render_codes(obj_id, R, t, K)
            codemap.write_code_map(path, codes)
            written += 1
    if task.need_masks:
        gt_ids = sorted(by_gt)
        where = task.mask_scene or task.scene_dir
        paths = [(bop.mask_path(where, task.im_id, g, False),
                  bop.mask_path(where, task.im_id, g, True)) for g in gt_ids]
        if not all(os.path.exists(p) for pair in paths for p in pair):
            a = _annotator(task.size)
            for g in gt_ids:
                if not a.has(by_gt[g][0]):
                    m = _mesh(by_gt[g][0])
                    a.add(by_gt[g][0], m.vertices, m.faces)
            res = a.annotate([by_gt[g][0] for g in gt_ids], [by_gt[g][1] for g in gt_ids],
                             [by_gt[g][2] for g in gt_ids], K)
            for (pm, pv), ann in zip(paths, res):
                codemap.write_mask(pm, ann["mask"])
                codemap.write_mask(pv, ann["mask_visib"])
                written += 2
    return written


def _scene_image_size(scene: str, fallback: tuple[int, int] | None) -> tuple[int, int]:
    for modality in ("rgb", "gray"):
        folder = os.path.join(scene, modality)
        if os.path.isdir(folder):
            names = sorted(os.listdir(folder))
            if names:
                img = bop.load_image(os.path.join(folder, names[0]))  # names a bad file
                return img.shape[1], img.shape[0]
    if fallback is None:
        raise FileNotFoundError(f"{scene}: no rgb/ or gray/ images and no camera.json to size "
                                "the labels")
    return fallback


def plan(dataset_root: str, split: str, codes_dir: str, out_dir: str, objects=None,
         scenes=None, symmetry_aware: bool = False,
         masks_dir: str | None = None) -> tuple[list[ImageTask], dict[int, str]]:
    """All image tasks of a split (finished ones included) and the encodings they use.
    ``symmetry_aware``: code maps of symmetric objects from their canonical poses
    (:mod:`zebrajax.surface.symmetry`); ``masks_dir``: where masks the dataset lacks go."""
    models_dir = os.path.join(dataset_root, "models")
    if not os.path.isdir(models_dir):
        raise FileNotFoundError(f"expected BOP models folder not found: {models_dir}")
    infos = {}
    if symmetry_aware:
        infos = bop.load_models_info(os.path.join(models_dir, "models_info.json"))
    fallback = None
    cam_path = os.path.join(dataset_root, "camera.json")
    if os.path.isfile(cam_path):
        cam = bop.load_camera(cam_path)
        fallback = (cam["width"], cam["height"])
    scene_ids = bop.list_scenes(dataset_root, split)
    if scenes:
        scene_ids = [s for s in scene_ids if s in set(scenes)]
    encodings: dict[int, str] = {}
    tasks: list[ImageTask] = []
    for scene_id in scene_ids:
        scene = bop.scene_dir(dataset_root, split, scene_id)
        gts = bop.load_scene_gt(os.path.join(scene, "scene_gt.json"))
        cams = bop.load_scene_camera(os.path.join(scene, "scene_camera.json"))
        size = _scene_image_size(scene, fallback)
        for im_id in sorted(gts):
            if im_id not in cams:
                raise ValueError(f"{os.path.join(scene, 'scene_camera.json')}: no camera for "
                                 f"image {im_id}")
            insts = gts[im_id]
            code_ids, code_poses = [], []
            for gt_id, g in enumerate(insts):
                if objects is not None and g.obj_id not in objects:
                    continue
                if g.obj_id not in encodings:
                    path = output_path(codes_dir, g.obj_id)
                    if not os.path.isfile(path):
                        raise FileNotFoundError(
                            f"no surface encoding for obj {g.obj_id}: expected {path}; run "
                            f"python -m zebrajax.encode --models {models_dir} --out {codes_dir}")
                    encodings[g.obj_id] = path
                code_ids.append(gt_id)
                info = infos.get(g.obj_id)
                if info is not None and info.is_symmetric:
                    R, t = symmetry.canonical_pose(g.R, g.t, info)
                    code_poses.append((gt_id, tuple(R.reshape(-1).tolist()), tuple(t.tolist())))
            need_masks = not all(
                os.path.exists(bop.mask_path(scene, im_id, gt_id, v))
                for gt_id in range(len(insts)) for v in (False, True))
            mask_scene = (os.path.join(masks_dir, f"{scene_id:06d}") if need_masks and masks_dir
                          else "")
            if need_masks:
                for g in insts:
                    p = bop.model_path(models_dir, g.obj_id)
                    if not os.path.isfile(p):
                        raise FileNotFoundError(
                            f"image {im_id} of {scene} needs masks, but the model of obj "
                            f"{g.obj_id} is missing: {p}")
            tasks.append(ImageTask(
                scene, os.path.join(out_dir, f"{scene_id:06d}"), im_id, size,
                tuple(cams[im_id].K.reshape(-1).tolist()),
                tuple((gt_id, g.obj_id, tuple(g.R.reshape(-1).tolist()), tuple(g.t.tolist()))
                      for gt_id, g in enumerate(insts)),
                tuple(code_ids), need_masks, tuple(code_poses), mask_scene))
    return tasks, encodings


def _check_manifest(out_dir: str, encodings: dict[int, str], symmetry_aware: bool = False,
                    write: bool = True) -> bool:
    """Record the encodings used (``write``); refuse to mix labels of different encodings, or
    symmetry-aware labels with plain ones.  Returns whether the record lacks any of them."""
    path = os.path.join(out_dir, "encodings.json")
    current = {}
    for obj_id, p in sorted(encodings.items()):
        with np.load(p, allow_pickle=False) as z:
            current[str(obj_id)] = {"file": os.path.abspath(p), "sha256": file_sha256(p),
                                    "bits": int(z["bits"]), "seed": int(z["seed"])}
        if symmetry_aware:
            current[str(obj_id)]["symmetry_aware"] = True
    previous = {}
    if os.path.isfile(path):
        previous = bop.load_json(path)
        for k, v in current.items():
            if k in previous and previous[k]["sha256"] != v["sha256"]:
                raise ValueError(
                    f"{path}: labels of obj {k} were rendered from another encoding "
                    f"({previous[k]['file']}); delete {out_dir} or use another --out")
            if k in previous and previous[k].get("symmetry_aware", False) != symmetry_aware:
                raise ValueError(
                    f"{path}: labels of obj {k} were rendered with symmetry_aware="
                    f"{not symmetry_aware}; delete {out_dir} or use another --out")
    merged = {**previous, **current}
    if write and merged != previous:
        os.makedirs(out_dir, exist_ok=True)
        storage.write_json(path, merged, indent=2)
    return merged != previous


def _missing(tasks: list[ImageTask]) -> list[ImageTask]:
    return [t for t in tasks if not all(os.path.exists(p) for p in _outputs(t))]


def run(dataset_root: str, split: str, codes_dir: str | None = None, out_dir: str | None = None,
        objects=None, scenes=None, workers: int = 1, backend: str | None = None,
        progress: bool = True, symmetry_aware: bool = False, masks_dir: str | None = None) -> dict:
    """Render every missing label of a split; returns counts.  ``symmetry_aware``: see
    :func:`plan` (the labels go to their own folder: the default ``out_dir`` gets ``_sym``);
    ``masks_dir``: masks the dataset lacks go there instead of into its scene folders."""
    codes_dir = codes_dir or os.path.join(dataset_root, "zebrajax_codes")
    out_dir = out_dir or os.path.join(dataset_root,
                                      f"{split}_codes" + ("_sym" if symmetry_aware else ""))
    tasks, encodings = plan(dataset_root, split, codes_dir, out_dir, objects, scenes,
                            symmetry_aware, masks_dir)
    # What is missing, checked before the lock: a split with nothing to write takes no lock, so
    # evaluations of one finished split never collide.
    if not _missing(tasks) and not _check_manifest(out_dir, encodings, symmetry_aware,
                                                   write=False):
        return {"images": len(tasks), "skipped": len(tasks), "files": 0}
    with storage.folder_lock(out_dir, f"render_labels {split}"):  # one writer per folder
        return _render(tasks, encodings, out_dir, dataset_root, split, workers, backend,
                       progress, symmetry_aware)


def _render(tasks, encodings, out_dir, dataset_root, split, workers, backend, progress,
            symmetry_aware) -> dict:
    _check_manifest(out_dir, encodings, symmetry_aware)
    todo = _missing(tasks)  # again under the lock: another writer may have done some
    stats = {"images": len(tasks), "skipped": len(tasks) - len(todo), "files": 0}
    init = (os.path.join(dataset_root, "models"), encodings, backend)
    bar = tqdm(total=len(todo), desc=f"labels {split}", unit="img", disable=not progress,
               file=sys.stderr, smoothing=0.1)
    if workers <= 1:
        _init_worker(*init)
        for t in todo:
            stats["files"] += render_image(t)
            bar.update()
    else:
        # spawn: every worker gets a fresh process with its own OpenGL context.
        ctx = multiprocessing.get_context("spawn")
        with ctx.Pool(workers, initializer=_init_worker, initargs=init) as pool:
            for n in pool.imap_unordered(render_image, todo, chunksize=4):
                stats["files"] += n
                bar.update()
    bar.close()
    return stats
