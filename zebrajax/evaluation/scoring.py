"""The evaluation of one object on a BOP split: instances, boxes, poses, matching, scores.

For every image of ``cfg.test_split`` showing the object with visib_fract >=
``cfg.test_min_visib_fract``: the boxes (the highest-scoring detections of the object, as many
as it has instances there, or the ground-truth ``bbox_visib``), poses from a
:class:`zebrajax.pose.predictor.Predictor`, matched greedily to the ground truth.  A missed or
failed instance counts as an error of 10 m (``metrics.FAILED_ERROR_MM``).
"""

from __future__ import annotations

import dataclasses
import os
import sys
import time

import numpy as np
from tqdm import tqdm

from zebrajax.data import crops, prepare
from zebrajax.evaluation import label_net, matching, metrics, pictures
from zebrajax.evaluation import targets as targets_lib
from zebrajax.formats import bop, codemap
from zebrajax.pose import pnp
from zebrajax.pose.predictor import Predictor
from zebrajax.rendering import labels as labels_lib
from zebrajax.surface import codes as codes_lib
from zebrajax.surface import encoding as encoding_lib
from zebrajax.surface import meshes


@dataclasses.dataclass(frozen=True)
class ObjectFacts:
    """What scoring needs to know of an object: its diameter, symmetry and model points."""

    obj_id: int
    diameter: float  # mm, of models_eval/models_info.json where it exists (the toolkit's)
    symmetric: bool  # ADD-S instead of ADD (cfg.add_s_objects: the paper's list or models_info)
    syms: list  # symmetry transforms {"R", "t"} for MSSD / MSPD, of the same models_info
    points: np.ndarray  # (N, 3) model vertices, mm (ADD(-S), as the ZebraPose paper)
    eval_points: np.ndarray  # (M, 3) of models_eval/ where it exists (MSSD, MSPD: the toolkit's)
    eval_models: str = "models_eval"  # where diameter, syms and eval_points came from


@dataclasses.dataclass
class ImageWork:
    """One test image showing the object: its instances (gt_id, GTInstance, GTInfo)."""

    scene_id: int
    scene_dir: str
    im_id: int
    instances: list
    camera: bop.Camera


def object_facts(cfg, obj_id: int) -> ObjectFacts:
    """The object's scoring facts.  MSSD / MSPD use ``models_eval/`` (its vertices, diameter and
    symmetries), as the BOP toolkit does; where that folder lacks the object they fall back to
    ``models/``, and ``eval_models`` says so (``report.run`` warns)."""
    root = cfg.dataset_root
    info_path = os.path.join(root, "models", "models_info.json")
    info = bop.load_models_info(info_path)
    if obj_id not in info:
        raise ValueError(f"{info_path} has no obj {obj_id}")
    pts = meshes.load_mesh(bop.model_path(os.path.join(root, "models"), obj_id)).vertices
    eval_dir = os.path.join(root, "models_eval")
    eval_path = bop.model_path(eval_dir, obj_id)
    eval_info_path = os.path.join(eval_dir, "models_info.json")
    if os.path.isfile(eval_path) and os.path.isfile(eval_info_path):
        eval_info = bop.load_models_info(eval_info_path)
        if obj_id not in eval_info:
            raise ValueError(f"{eval_info_path} has no obj {obj_id} (but {eval_path} exists)")
        ev, eval_pts, source = (eval_info[obj_id], meshes.load_mesh(eval_path).vertices,
                                "models_eval")
    else:
        ev, eval_pts, source = info[obj_id], pts, "models"
    if cfg.get("add_s_objects", "paper") == "models_info":
        symmetric = ev.is_symmetric
    else:
        ds = bop.DATASETS.get(cfg.dataset)
        symmetric = bool(ds and ds.is_symmetric(obj_id))
    return ObjectFacts(obj_id, ev.diameter, symmetric, bop.symmetry_transforms(ev), pts, eval_pts,
                       source)


def test_images(cfg, obj_id: int, max_images: int | None = None,
                targets: targets_lib.Targets = targets_lib.ALL) -> list[ImageWork]:
    """The images of ``cfg.test_split`` with scored instances of the object (``targets``;
    default: those above the visibility threshold), in scene and image order (the first
    ``max_images`` of them)."""
    root, split = cfg.dataset_root, cfg.test_split
    todo = []
    for scene_id in bop.list_scenes(root, split):
        sdir = bop.scene_dir(root, split, scene_id)
        gts = bop.load_scene_gt(os.path.join(sdir, "scene_gt.json"))
        infos = bop.load_scene_gt_info(os.path.join(sdir, "scene_gt_info.json"))
        cams = bop.load_scene_camera(os.path.join(sdir, "scene_camera.json"))
        for im_id in sorted(gts):
            inst = targets.select(scene_id, im_id, obj_id, [
                (g_id, g, infos[im_id][g_id]) for g_id, g in enumerate(gts[im_id])
                if g.obj_id == obj_id], cfg.test_min_visib_fract)
            if inst:
                todo.append(ImageWork(scene_id, sdir, im_id, inst, cams[im_id]))
    return todo[:max_images] if max_images is not None else todo


def boxes_for(work: ImageWork, obj_id: int, detections) -> tuple[list, list]:
    """(boxes, scores): the best detections of the object in the image (at most one per
    instance), or the ground-truth visible boxes with score 1 without detections."""
    if detections is None:
        return [i.bbox_visib for _, _, i in work.instances], [1.0] * len(work.instances)
    dets = sorted([d for d in detections.get((work.scene_id, work.im_id), []) if d[0] == obj_id],
                  key=lambda d: -d[2])[: len(work.instances)]
    return [d[1] for d in dets], [d[2] for d in dets]


def gt_code_map(work: ImageWork, labels_dir: str, shape,
                masks_dir: str | None = None) -> np.ndarray:
    """The image's ground-truth code map of the object's instances inside their visible masks
    (-1 elsewhere); masks the dataset lacks are read from ``masks_dir``."""
    gt_map = np.full(shape, -1, np.int32)
    for g_id, _, _ in work.instances:
        c = codemap.read_code_map(os.path.join(labels_dir, f"{work.scene_id:06d}",
                                               f"{work.im_id:06d}_{g_id:06d}.png"))
        mv = bop.load_mask(labels_lib.mask_path(work.scene_dir, work.im_id, g_id, True, masks_dir))
        gt_map = np.where(mv & (c >= 0), c, gt_map)
    return gt_map


@dataclasses.dataclass
class RoiErrors:
    """One ROI's network outputs against the ground truth, in its output map: the cropped
    ground-truth codes (-1 outside the visible mask), the predicted codes (-1 outside the
    predicted mask), wrong-bit counts over the ground-truth visible pixels, and the masks'
    intersection and union."""

    gt: np.ndarray
    pred: np.ndarray
    wrong_bits: np.ndarray  # (bits,)
    pixels: int  # ground-truth visible pixels
    mask_inter: int
    mask_union: int


def roi_errors(outputs, gt_map: np.ndarray, bits: int, radix: int):
    """:class:`RoiErrors` per ROI of ``outputs`` (mask logits, code logits, affines)."""
    m_log, c_log, affines = outputs
    for k in range(len(affines)):
        g = crops.warp_labels(gt_map, affines[k], c_log.shape[1], fill=-1)
        sel = g >= 0
        wrong = np.zeros(bits)
        if sel.any():
            pb = codes_lib.codes_to_bits(codes_lib.logits_to_codes(c_log[k][sel], radix), bits)
            gb = codes_lib.codes_to_bits(g[sel].astype(np.uint32), bits)
            wrong = (pb != gb).sum(0)
        pm = m_log[k] > 0
        pc = codes_lib.logits_to_codes(c_log[k], radix).astype(np.int64)
        yield RoiErrors(g, np.where(pm, pc, -1), wrong, int(sel.sum()),
                        int((pm & sel).sum()), int((pm | sel).sum()))


def by_score(poses) -> list:
    """The poses, highest score first (the order of matching and of the BOP rows)."""
    return [poses[k] for k in np.argsort([-p.score for p in poses])] if poses else []


def image_object(work: ImageWork, ordered, facts: ObjectFacts,
                 image_width: int) -> matching.ImageObject:
    """The errors of every successful estimate in ``ordered`` to every scored instance of the
    image, normalised as the toolkit's thresholds are (MSSD / diameter, MSPD x 640 / image width,
    ADD(-S) / diameter), for :mod:`zebrajax.evaluation.matching`."""
    ok = [p for p in ordered if p.ok]
    K, ev, d = work.camera.K, facts.eval_points, facts.diameter
    errors = []
    for p in ok:
        e = {"mssd": {}, "mspd": {}, "add_s": {}}
        for g_id, g, _ in work.instances:
            e["mssd"][g_id] = metrics.mssd(p.R, p.t, g.R, g.t, ev, facts.syms) / d
            e["mspd"][g_id] = (metrics.mspd(p.R, p.t, g.R, g.t, K, ev, facts.syms)
                               * 640.0 / image_width)
            e["add_s"][g_id] = metrics.add_s(p.R, p.t, g.R, g.t, facts.points, facts.symmetric) / d
        errors.append(e)
    return matching.ImageObject(work.scene_id, work.im_id, facts.obj_id,
                                tuple(g_id for g_id, _, _ in work.instances),
                                tuple(float(p.score) for p in ok), tuple(errors))


def match(item: matching.ImageObject) -> dict:
    """{gt_id: estimate index in ``item``}: each estimate, by score, to the unmatched instance of
    lowest ADD(-S), whatever its error: the pairing of the per-instance rows (their errors, AUC,
    recall by visibility).  Recalls and AR match anew per threshold (:mod:`matching`)."""
    return matching.greedy_match(item.scores, [e["add_s"] for e in item.errors], np.inf,
                                 item.gt_ids)


def instance_row(work: ImageWork, g_id: int, g, info, pose, errors, facts: ObjectFacts) -> dict:
    """The errors of one ground-truth instance, given its matched pose and that estimate's
    :func:`image_object` errors, or None for both (a failed one counts 10 m)."""
    row = {"scene_id": work.scene_id, "im_id": work.im_id, "gt_id": g_id,
           "visib_fract": info.visib_fract, "ok": pose is not None}
    if pose is None:
        row.update(add_s=metrics.FAILED_ERROR_MM, add=metrics.FAILED_ERROR_MM,
                   adi=metrics.FAILED_ERROR_MM)
        return row
    pts, d = facts.points, facts.diameter
    row.update(add_s=errors["add_s"][g_id] * d, add=metrics.add(pose.R, pose.t, g.R, g.t, pts),
               adi=metrics.adi(pose.R, pose.t, g.R, g.t, pts))
    # MSSD and MSPD on the models_eval points, as the BOP toolkit; MSPD normalised to 640 px.
    row["mssd"] = errors["mssd"][g_id] * d
    row["mspd"] = errors["mspd"][g_id]
    row["re_deg"] = metrics.re(pose.R, g.R)
    row["te_mm"] = metrics.te(pose.t, g.t)
    return row


def summarize(results: list[dict], items: list, facts: ObjectFacts, bit_err, bit_cnt: int,
              t_stage: dict, mask_iu=(0, 0)) -> dict:
    """The object's scores: recalls and AR by the toolkit's per-threshold matching over its
    :class:`matching.ImageObject` ``items``; AUC and recall by visibility over its instance
    rows."""
    add_s = np.array([r["add_s"] for r in results])
    adi_e = np.array([r["adi"] for r in results])
    th = metrics.bop_thresholds()
    n = len(results)
    nan = float("nan")
    return {
        "obj_id": facts.obj_id, "instances": n, "symmetric": facts.symmetric,
        "add_s_recall": matching.recall(items, "add_s", 0.1, n) if n else nan,
        "auc_add_s": metrics.vocap_auc(adi_e / 1000.0),
        "auc_add_s_or_add": metrics.vocap_auc(add_s / 1000.0),
        "ar_mssd": matching.average_recall(items, "mssd", th["mssd"], n) if n else nan,
        "ar_mspd": matching.average_recall(items, "mspd", th["mspd"], n) if n else nan,
        "failed": int(sum(not r["ok"] for r in results)),
        "diameter_mm": facts.diameter,
        "eval_models": facts.eval_models,
        "recall_by_visib": recall_by_visib(results, facts.diameter),
        "per_bit_error": (bit_err / bit_cnt).tolist() if bit_cnt else None,
        # predicted vs ground-truth visible mask in the ROIs, pooled over them
        "mask_iou": mask_iu[0] / mask_iu[1] if mask_iu[1] else None,
        "timing": {k: (v / max(t_stage["images"], 1) if k != "images" else v)
                   for k, v in t_stage.items()},
    }


def bop19_ar(items: list, n_targets: int | None = None) -> dict:
    """AR_MSSD and AR_MSPD as the BOP toolkit's ``eval_bop19_pose`` computes them: per threshold,
    the toolkit's greedy matching and the recall pooled over every target (not a mean of
    per-object recalls), then the mean over the thresholds.  ``items``: the
    :class:`matching.ImageObject` of every evaluated object; ``n_targets``: the denominator (the
    targets file's count; default: the instances in ``items``)."""
    th = metrics.bop_thresholds()
    n = sum(len(it.gt_ids) for it in items) if n_targets is None else int(n_targets)
    if not n:
        return {"ar_mssd": float("nan"), "ar_mspd": float("nan"), "targets": 0}
    return {"ar_mssd": matching.average_recall(items, "mssd", th["mssd"], n),
            "ar_mspd": matching.average_recall(items, "mspd", th["mspd"], n), "targets": n}


VISIB_BINS = (0.0, 0.3, 0.5, 0.7, 0.9, 1.01)  # visib_fract bin edges (the last holds 1.0)


def recall_by_visib(results: list[dict], diameter: float) -> dict:
    """{"lo-hi": [recall, instances]} of ADD(-S) < 0.1 d per visib_fract bin (empty bins
    left out)."""
    out = {}
    for lo, hi in zip(VISIB_BINS[:-1], VISIB_BINS[1:]):
        sel = [r["add_s"] for r in results if lo <= r["visib_fract"] < hi]
        if sel:
            out[f"{lo:.1f}-{min(hi, 1.0):.1f}"] = [
                float(np.mean(np.asarray(sel) < 0.1 * diameter)), len(sel)]
    return out


def evaluate_object(cfg, obj_id: int, out_dir: str, predictor=None, detections=None,
                    solver: str | pnp.SolverConfig | None = None, codes_from_labels: bool = False,
                    ignore_bits: int = 0, pictures_max: int = 4, progress: bool = True,
                    labels_dir: str | None = None, use_labels: bool = True,
                    max_images: int | None = None,
                    targets: targets_lib.Targets = targets_lib.ALL,
                    masks_dir: str | None = None, codes_dir: str | None = None) -> dict:
    """Evaluate one object on ``cfg.test_split``; returns {"summary", "instances", "bop_rows"}.

    ``solver``: a :class:`zebrajax.pose.pnp.SolverConfig`, a solver name (with the rest of
    ``cfg.pnp``), or None for ``cfg.pnp`` as it is.  ``use_labels=False`` skips the ground-truth
    code maps (no per-bit errors or bit pictures); ``max_images`` scores only the first images
    that show the object (validation in training); ``pictures_max`` pictures are written to
    ``{out_dir}/pictures``; ``masks_dir``: where masks the dataset lacks were rendered;
    ``codes_dir``: the encodings of ``codes_from_labels`` (default: the config's).
    """
    if not isinstance(solver, pnp.SolverConfig):
        solver = pnp.from_config(cfg, solver)
    facts = object_facts(cfg, obj_id)
    labels = labels_dir or prepare.labels_dir(cfg, cfg.test_split)
    have_labels = use_labels and os.path.isdir(labels)
    enc = predictor.encoding if predictor is not None else encoding_lib.load(
        os.path.join(codes_dir or prepare.codes_dir(cfg), f"obj_{obj_id:06d}.npz"))
    bits = enc.bits
    results, items, bop_rows, bit_err, bit_cnt = [], [], [], np.zeros(bits), 0
    image_times = []  # (scene_id, im_id, s): this object's share of each image's time
    mask_iu = np.zeros(2, np.int64)  # intersection, union
    t_stage = {"crop_network_s": 0.0, "postprocess_pnp_s": 0.0, "images": 0}
    pics = 0
    todo = test_images(cfg, obj_id, max_images, targets)
    if codes_from_labels:  # the stand-in network gives binary logits, whatever net.radix is
        label_cfg = cfg.to_dict()
        label_cfg["net"]["radix"] = 2
    for work in tqdm(todo, desc=f"eval obj {obj_id}", unit="img", disable=not progress,
                     file=sys.stderr):
        image = bop.load_image(bop.image_path(work.scene_dir, work.im_id))
        boxes, scores = boxes_for(work, obj_id, detections)
        gt_map = gt_code_map(work, labels, image.shape[:2], masks_dir) if (
            codes_from_labels or have_labels) else None
        pred = predictor
        if codes_from_labels:
            pred = Predictor(label_net.label_apply_fn(gt_map, bits), enc, label_cfg, obj_id=obj_id)
        t0 = time.perf_counter()
        timings: dict = {}
        poses = pred.predict(image, work.camera.K, boxes, scores, solver=solver,
                             ignore_bits=ignore_bits, timings=timings) if boxes else []
        t_img = time.perf_counter() - t0
        image_times.append((work.scene_id, work.im_id, t_img))
        for k in ("crop_network_s", "postprocess_pnp_s"):
            t_stage[k] += timings.get(k, 0.0)
        t_stage["images"] += 1
        stem = os.path.join(out_dir, "pictures", f"obj{obj_id:06d}_{work.scene_id}_{work.im_id}")
        if gt_map is not None and boxes and not codes_from_labels and "outputs" in timings:
            for e in roi_errors(timings["outputs"], gt_map, bits, pred.radix):
                bit_err += e.wrong_bits
                bit_cnt += e.pixels
                mask_iu += (e.mask_inter, e.mask_union)
                if pics < pictures_max:
                    pictures.write_png(stem + "_bits.png", np.repeat(
                        pictures.bit_planes_picture(e.pred, e.gt, bits)[..., None], 3, 2))
        ordered = by_score(poses)
        for p in ordered:
            if p.ok:
                bop_rows.append({"scene_id": work.scene_id, "im_id": work.im_id, "obj_id": obj_id,
                                 "score": p.score, "R": p.R, "t": p.t, "time": t_img})
        item = image_object(work, ordered, facts, image.shape[1])
        items.append(item)
        ok = [p for p in ordered if p.ok]
        matched = match(item)
        if pics < pictures_max:
            gts = {g_id: g for g_id, g, _ in work.instances}
            for g_id, k in matched.items():
                g, p = gts[g_id], ok[k]
                pictures.write_png(stem + "_pose.png", pictures.overlay(
                    image, work.camera.K, (p.R, p.t), (g.R, g.t), facts.points))
        pics += 1
        for g_id, g, i in work.instances:
            k = matched.get(g_id)
            results.append(instance_row(work, g_id, g, i, None if k is None else ok[k],
                                        None if k is None else item.errors[k], facts))
    summary = summarize(results, items, facts, bit_err, bit_cnt, t_stage,
                        tuple(int(v) for v in mask_iu))
    return {"summary": summary, "instances": results, "items": items, "bop_rows": bop_rows,
            "image_times": image_times}


def per_image_times(bop_rows: list[dict], image_times) -> list[dict]:
    """The BOP rows with one ``time`` per image, as the BOP toolkit requires: the image's wall
    time over all its objects (the sum of every object's ``(scene_id, im_id, s)`` entry)."""
    total: dict = {}
    for scene_id, im_id, t in image_times:
        total[(scene_id, im_id)] = total.get((scene_id, im_id), 0.0) + t
    return [{**r, "time": total[(r["scene_id"], r["im_id"])]} for r in bop_rows]
