"""Evaluation: ``python -m zebrajax.evaluate CONFIG --workdir DIR``.

    python -m zebrajax.evaluate experiments/lmo.py --workdir runs/lmo \\
        --detections lmo-detections/maskrcnn_pbr_bop22_lmo-test_subset.json --solver ransac_epnp
    python -m zebrajax.evaluate experiments/lmo.py --workdir runs/check --codes-from-labels

For every object of the config: the test instances of ``test_split`` with visib_fract > 0.1, the
boxes of the detection file (BOP'22 list or the legacy "scene/im" dict; the highest-scoring ones
per image and object, as many as the object has instances there) or the ground-truth
``bbox_visib``, poses from :mod:`zebrajax.predict`, matched greedily to the ground truth.  A missed
or failed instance counts as an error of 10 m.

Writes to ``{workdir}/eval_{split}/``: ``results.json`` (``mean`` with ``add_s_recall`` as a
fraction, per object, the symmetric-object list used), ``results.csv``, the BOP results CSV
``zebrajax_{dataset}-{split}.csv`` (failed estimates left out, real per-image times), timing per
stage, per-bit error rates (where ground-truth code maps exist) and PNG pictures: pose overlays,
predicted bit planes beside the ground truth, the per-bit error histogram.

``--codes-from-labels`` replaces the network by the prerendered ground-truth code maps and
visible masks (rendered on demand): the check of data and geometry to run before training.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

from zebrajax import bop, metrics, pnp
from zebrajax import codes as codes_lib

METHOD = "zebrajax"


# --------------------------------------------------------------------------------------------
# Detections.
# --------------------------------------------------------------------------------------------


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


# --------------------------------------------------------------------------------------------
# Ground-truth code maps in place of the network.
# --------------------------------------------------------------------------------------------


def label_apply_fn(code_map: np.ndarray, bits: int):
    """An ``apply_fn`` for :class:`zebrajax.predict.Predictor` that crops a full-image code map
    (-1 = background) with the affines: +-10 logits for the mask and for every bit."""
    import jax.numpy as jnp

    from zebrajax import transforms

    def apply_fn(images, crops):
        s = images.shape[1] // 2
        masks, logits = [], []
        for A in np.asarray(crops):
            c = transforms.warp_labels(code_map, A, s, fill=-1)
            masks.append(np.where(c >= 0, 10.0, -10.0))
            b = codes_lib.codes_to_bits(np.maximum(c, 0).astype(np.uint32), bits).astype(np.float32)
            logits.append((2.0 * b - 1.0) * 10.0)
        return jnp.asarray(np.stack(masks), jnp.float32), jnp.asarray(np.stack(logits), jnp.float32)

    return apply_fn


# --------------------------------------------------------------------------------------------
# Pictures (OpenCV only).
# --------------------------------------------------------------------------------------------


def overlay(image, K, est, gt, pts) -> np.ndarray:
    """GT points in green, estimate in magenta."""
    out = image.copy()
    sub = pts[:: max(1, len(pts) // 3000)]
    for (R, t), col in ((gt, (0, 255, 0)), (est, (255, 0, 255))):
        if R is None:
            continue
        uv = np.round(metrics.project(K, metrics.transform_points(R, t, sub))).astype(int)
        ok = (uv[:, 0] >= 0) & (uv[:, 0] < out.shape[1]) & (uv[:, 1] >= 0) & (uv[:, 1] < out.shape[0])
        out[uv[ok, 1], uv[ok, 0]] = col
    return out


def bit_planes_picture(pred_codes: np.ndarray, gt_codes: np.ndarray, bits: int) -> np.ndarray:
    """Rows: predicted and ground-truth bit planes (MSB left), white = 1, grey = background."""
    rows = []
    for codes in (pred_codes, gt_codes):
        tiles = []
        for j in range(bits):
            plane = ((np.maximum(codes, 0) >> (bits - 1 - j)) & 1).astype(np.uint8) * 255
            plane = np.where(codes < 0, 60, plane).astype(np.uint8)
            tiles.append(np.pad(plane, 2, constant_values=0))
        rows.append(np.concatenate(tiles, axis=1))
    return np.concatenate(rows, axis=0)


def histogram_picture(rates: np.ndarray, title: str = "per-bit error rate") -> np.ndarray:
    """A bar chart (RGB uint8) of per-bit error rates, bit 1 (MSB) on the left."""
    import cv2

    n = len(rates)
    W, H, m = 40 * n + 80, 320, 40
    img = np.full((H, W, 3), 255, np.uint8)
    top = max(0.5, float(np.nanmax(rates)) if n else 0.5)
    for j, r in enumerate(rates):
        x0 = m + 40 * j + 6
        h = int((H - 2 * m) * (0 if not np.isfinite(r) else r) / top)
        cv2.rectangle(img, (x0, H - m - h), (x0 + 26, H - m), (60, 90, 200), -1)
        cv2.putText(img, str(j + 1), (x0 + 4, H - m + 16), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
    cv2.line(img, (m, H - m), (W - m // 2, H - m), (0, 0, 0), 1)
    cv2.putText(img, f"{title} (max {top:.2f})", (m, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1)
    return img


def _write_png(path: str, rgb: np.ndarray) -> None:
    import cv2

    os.makedirs(os.path.dirname(path), exist_ok=True)
    img = rgb[:, :, ::-1] if rgb.ndim == 3 else rgb
    cv2.imwrite(path, img)


# --------------------------------------------------------------------------------------------
# The evaluation of one object.
# --------------------------------------------------------------------------------------------


def evaluate_object(cfg, obj_id: int, out_dir: str, predictor=None, detections=None,
                    solver: str | pnp.SolverConfig | None = None, codes_from_labels: bool = False,
                    ignore_bits: int = 0, pictures: int = 4, progress: bool = True,
                    labels_dir: str | None = None, use_labels: bool = True,
                    max_images: int | None = None) -> dict:
    """Evaluate one object on ``cfg.test_split``; returns its result dict.

    ``solver``: a :class:`zebrajax.pnp.SolverConfig`, a solver name (with the rest of
    ``cfg.pnp``: threshold, units, iterations, refinement), or None for ``cfg.pnp`` as it is.
    ``use_labels=False`` skips the ground-truth code maps (no per-bit errors or bit pictures);
    ``max_images`` scores only the first images that show the object (validation in training).
    """
    from tqdm import tqdm

    from zebrajax import encoding as encoding_lib
    from zebrajax import meshes, predict, prepare, render

    root, split = cfg.dataset_root, cfg.test_split
    if not isinstance(solver, pnp.SolverConfig):
        solver = pnp.from_config(cfg, solver)
    info = bop.load_models_info(os.path.join(root, "models", "models_info.json"))
    if obj_id not in info:
        raise ValueError(f"{root}/models/models_info.json has no obj {obj_id}")
    diameter = info[obj_id].diameter
    ds = bop.DATASETS.get(cfg.dataset)
    symmetric = bool(ds and ds.is_symmetric(obj_id))
    syms = bop.symmetry_transforms(info[obj_id])
    pts = meshes.load_mesh(bop.model_path(os.path.join(root, "models"), obj_id)).vertices
    labels = labels_dir or prepare.labels_dir(cfg, split)
    have_labels = use_labels and os.path.isdir(labels)
    enc = predictor.encoding if predictor is not None else encoding_lib.load(
        os.path.join(prepare.codes_dir(cfg), f"obj_{obj_id:06d}.npz"))
    bits = enc.bits

    results, bop_rows, bit_err, bit_cnt = [], [], np.zeros(bits), 0
    t_stage = {"crop_network_s": 0.0, "postprocess_pnp_s": 0.0, "images": 0}
    pics = 0
    scene_ids = bop.list_scenes(root, split)
    todo = []
    for scene_id in scene_ids:
        sdir = bop.scene_dir(root, split, scene_id)
        gts = bop.load_scene_gt(os.path.join(sdir, "scene_gt.json"))
        infos = bop.load_scene_gt_info(os.path.join(sdir, "scene_gt_info.json"))
        cams = bop.load_scene_camera(os.path.join(sdir, "scene_camera.json"))
        for im_id in sorted(gts):
            inst = [(g_id, g, infos[im_id][g_id]) for g_id, g in enumerate(gts[im_id])
                    if g.obj_id == obj_id and infos[im_id][g_id].visib_fract > cfg.test_min_visib_fract]
            if inst:
                todo.append((scene_id, sdir, im_id, inst, cams[im_id]))
    if max_images is not None:
        todo = todo[:max_images]
    bar = tqdm(todo, desc=f"eval obj {obj_id}", unit="img", disable=not progress, file=sys.stderr)
    for scene_id, sdir, im_id, inst, cam in bar:
        image = bop.load_image(bop.image_path(sdir, im_id))
        if detections is not None:
            dets = sorted([d for d in detections.get((scene_id, im_id), []) if d[0] == obj_id],
                          key=lambda d: -d[2])[: len(inst)]
            boxes = [d[1] for d in dets]
            scores = [d[2] for d in dets]
        else:
            boxes = [i.bbox_visib for _, _, i in inst]
            scores = [1.0] * len(inst)
        gt_map = None
        if codes_from_labels or have_labels:
            gt_map = np.full(image.shape[:2], -1, np.int32)
            for g_id, _, _ in inst:
                c = render.read_code_map(os.path.join(labels, f"{scene_id:06d}",
                                                      f"{im_id:06d}_{g_id:06d}.png"))
                mv = bop.load_mask(bop.mask_path(sdir, im_id, g_id, True))
                gt_map = np.where(mv & (c >= 0), c, gt_map)
        pred = predictor
        if codes_from_labels:
            pred = predict.Predictor(label_apply_fn(gt_map, bits), enc, input_size=cfg.input_size,
                                     crop_method=cfg.crop_method, padding=cfg.padding,
                                     radix=2, obj_id=obj_id)
        t0 = time.perf_counter()
        timings: dict = {}
        poses = pred.predict(image, cam.K, boxes, scores, solver=solver, ignore_bits=ignore_bits,
                             timings=timings) if boxes else []
        t_img = time.perf_counter() - t0
        t_stage["crop_network_s"] += timings.get("crop_network_s", 0.0)
        t_stage["postprocess_pnp_s"] += timings.get("postprocess_pnp_s", 0.0)
        t_stage["images"] += 1
        # Per-bit errors inside the ground-truth visible mask.
        if gt_map is not None and boxes and not codes_from_labels and "outputs" in timings:
            from zebrajax import transforms

            m_log, c_log, crops = timings["outputs"]
            for k in range(len(boxes)):
                g = transforms.warp_labels(gt_map, crops[k], c_log.shape[1], fill=-1)
                sel = g >= 0
                if sel.any():
                    pb = codes_lib.codes_to_bits(codes_lib.logits_to_codes(c_log[k][sel], pred.radix), bits)
                    gb = codes_lib.codes_to_bits(g[sel].astype(np.uint32), bits)
                    bit_err += (pb != gb).sum(0)
                    bit_cnt += int(sel.sum())
                if pics < pictures:
                    pc = codes_lib.logits_to_codes(c_log[k], pred.radix).astype(np.int64)
                    pc = np.where(m_log[k] > 0, pc, -1)
                    _write_png(os.path.join(out_dir, "pictures", f"obj{obj_id:06d}_{scene_id}_{im_id}_bits.png"),
                               np.repeat(bit_planes_picture(pc, g, bits)[..., None], 3, 2))
        # Greedy matching: estimates by score, each to the unmatched GT of lowest error.
        errs = {g_id: [metrics.FAILED_ERROR_MM] * 3 for g_id, _, _ in inst}  # add_s, add, adi
        est_for = {}
        order = np.argsort([-p.score for p in poses]) if poses else []
        free = {g_id: g for g_id, g, _ in inst}
        for k in order:
            p = poses[k]
            if p.ok:
                bop_rows.append({"scene_id": scene_id, "im_id": im_id, "obj_id": obj_id,
                                 "score": p.score, "R": p.R, "t": p.t, "time": t_img})
            if not p.ok or not free:
                continue
            cand = {g_id: metrics.add_s(p.R, p.t, g.R, g.t, pts, symmetric) for g_id, g in free.items()}
            g_id = min(cand, key=cand.get)
            g = free.pop(g_id)
            errs[g_id] = [cand[g_id], metrics.add(p.R, p.t, g.R, g.t, pts),
                          metrics.adi(p.R, p.t, g.R, g.t, pts)]
            est_for[g_id] = p
            if pics < pictures:
                _write_png(os.path.join(out_dir, "pictures", f"obj{obj_id:06d}_{scene_id}_{im_id}_pose.png"),
                           overlay(image, cam.K, (p.R, p.t), (g.R, g.t), pts))
        pics += 1
        for g_id, g, i in inst:
            p = est_for.get(g_id)
            row = {"scene_id": scene_id, "im_id": im_id, "gt_id": g_id,
                   "visib_fract": i.visib_fract, "add_s": errs[g_id][0], "add": errs[g_id][1],
                   "adi": errs[g_id][2], "ok": p is not None}
            if p is not None:
                row["mssd"] = metrics.mssd(p.R, p.t, g.R, g.t, pts, syms)
                # BOP normalises MSPD to a 640 px wide image.
                row["mspd"] = metrics.mspd(p.R, p.t, g.R, g.t, cam.K, pts, syms) * 640.0 / image.shape[1]
                row["re_deg"] = metrics.re(p.R, g.R)
                row["te_mm"] = metrics.te(p.t, g.t)
            results.append(row)
    add_s = np.array([r["add_s"] for r in results])
    adi_e = np.array([r["adi"] for r in results])
    th = metrics.bop_thresholds()
    mssd = np.array([r.get("mssd", np.inf) for r in results])
    mspd = np.array([r.get("mspd", np.inf) for r in results])
    summary = {
        "obj_id": obj_id, "instances": len(results), "symmetric": symmetric,
        "add_s_recall": metrics.recall(add_s, diameter),
        "auc_add_s": metrics.vocap_auc(adi_e / 1000.0),
        "auc_add_s_or_add": metrics.vocap_auc(add_s / 1000.0),
        "ar_mssd": float(np.mean([np.mean(mssd < t * diameter) for t in th["mssd"]])) if len(results) else float("nan"),
        "ar_mspd": float(np.mean([np.mean(mspd < t) for t in th["mspd"]])) if len(results) else float("nan"),
        "failed": int(sum(not r["ok"] for r in results)),
        "diameter_mm": diameter,
        "per_bit_error": (bit_err / bit_cnt).tolist() if bit_cnt else None,
        "timing": {k: (v / max(t_stage["images"], 1) if k != "images" else v) for k, v in t_stage.items()},
    }
    return {"summary": summary, "instances": results, "bop_rows": bop_rows}


def run(cfg, workdir: str, detections_path: str | None = None, solver: str | None = None,
        codes_from_labels: bool = False, ignore_bits: int = 0, out_dir: str | None = None,
        progress: bool = True, labels: bool = True, checkpoint: str = "auto") -> dict:
    """Evaluate every object of ``cfg``; write and return the results.

    ``labels``: render the test split's ground-truth code maps (resumable) for the per-bit error
    rates and the bit-plane pictures; ``codes_from_labels`` needs them anyway.
    ``checkpoint``: "auto" (the best by validation where training kept one, else the last),
    "best" or "last" (zebrajax.predict.load's ``which``).
    """
    from zebrajax import predict, prepare, render_labels

    solver_cfg = pnp.from_config(cfg, solver)  # an unknown name is a ValueError there
    split = cfg.test_split
    out_dir = out_dir or os.path.join(workdir, f"eval_{split}" + ("_labels" if codes_from_labels else ""))
    os.makedirs(out_dir, exist_ok=True)
    dets = load_detections(detections_path) if detections_path else None
    labels_dir = None
    if codes_from_labels:  # ground-truth code maps (and masks where missing)
        from zebrajax import encode

        models = encode.find_models(os.path.join(cfg.dataset_root, "models"))
        encode.encode_folder({o: models[o] for o in cfg.objects}, prepare.codes_dir(cfg),
                             bits=cfg.net.bits, seed=cfg.seed, progress=progress)
        render_labels.run(cfg.dataset_root, split, prepare.codes_dir(cfg),
                          prepare.labels_dir(cfg, split), objects=set(cfg.objects), progress=progress)
    elif labels:
        # Ground truth in the trained models' own codes, kept with the results (the dataset may
        # hold other encodings, or be read-only apart from its masks).
        import shutil

        codes = os.path.join(out_dir, "codes")
        os.makedirs(codes, exist_ok=True)
        for obj_id in cfg.objects:
            src = os.path.join(workdir, f"obj_{obj_id:06d}", predict.ENCODING_FILE)
            if os.path.isfile(src):
                shutil.copyfile(src, os.path.join(codes, f"obj_{obj_id:06d}.npz"))
        labels_dir = os.path.join(out_dir, f"{split}_codes")
        render_labels.run(cfg.dataset_root, split, codes, labels_dir, objects=set(cfg.objects),
                          progress=progress)
    per_obj, rows = {}, []
    for obj_id in cfg.objects:
        pred = None if codes_from_labels else predict.load(
            os.path.join(workdir, f"obj_{obj_id:06d}"), which=checkpoint)
        r = evaluate_object(cfg, int(obj_id), out_dir, pred, dets, solver_cfg, codes_from_labels,
                            ignore_bits, progress=progress, labels_dir=labels_dir)
        if pred is not None:
            r["summary"]["checkpoint"] = {k: pred.checkpoint[k] for k in ("which", "step")}
        per_obj[str(obj_id)] = r["summary"]
        rows += r["bop_rows"]
        with open(os.path.join(out_dir, f"instances_obj{int(obj_id):06d}.json"), "w") as f:
            json.dump(r["instances"], f, indent=1)
    keys = ("add_s_recall", "auc_add_s", "auc_add_s_or_add", "ar_mssd", "ar_mspd")
    mean = {k: float(np.nanmean([v[k] for v in per_obj.values()])) for k in keys}
    mean["instances"] = int(sum(v["instances"] for v in per_obj.values()))
    ds = bop.DATASETS.get(cfg.dataset)
    result = {"dataset": cfg.dataset, "split": split, "solver": solver_cfg.name,
              "pnp": {"threshold": solver_cfg.threshold,
                      "threshold_units": solver_cfg.threshold_units,
                      "iterations": solver_cfg.iterations, "refine": solver_cfg.refine},
              "detections": detections_path or "ground-truth bbox_visib",
              "codes_from_labels": codes_from_labels, "ignore_bits": ignore_bits,
              "symmetric_obj_ids": list(ds.symmetric_obj_ids) if ds else [],
              "symmetric_list": "ZebraPose paper (zebrajax.bop.DATASETS[...].symmetric_obj_ids)",
              "mean": mean, "objects": per_obj}
    with open(os.path.join(out_dir, "results.json"), "w") as f:
        json.dump(result, f, indent=1)
    with open(os.path.join(out_dir, "results.csv"), "w") as f:
        f.write("obj_id,instances," + ",".join(keys) + ",failed\n")
        for o, v in per_obj.items():
            f.write(f"{o},{v['instances']}," + ",".join(f"{v[k]:.4f}" for k in keys) + f",{v['failed']}\n")
        f.write("mean," + str(mean["instances"]) + "," + ",".join(f"{mean[k]:.4f}" for k in keys) + ",\n")
    metrics.write_bop_csv(os.path.join(out_dir, f"{METHOD}_{cfg.dataset}-{split}.csv"), rows)
    rates = [v["per_bit_error"] for v in per_obj.values() if v["per_bit_error"]]
    if rates:
        _write_png(os.path.join(out_dir, "pictures", "per_bit_error.png"),
                   histogram_picture(np.mean(np.array(rates), 0)))
    return result


def format_table(result: dict) -> str:
    lines = ["| obj | instances | ADD(-S) recall | AUC ADD-S | AUC ADD(-S) | failed | checkpoint |",
             "|---|---|---|---|---|---|---|"]
    for o, v in result["objects"].items():
        ck = v.get("checkpoint")
        ck = f"{ck['which']} (step {ck['step']})" if ck else "-"
        lines.append(f"| {o} | {v['instances']} | {100 * v['add_s_recall']:.1f} | "
                     f"{100 * v['auc_add_s']:.1f} | {100 * v['auc_add_s_or_add']:.1f} | {v['failed']} "
                     f"| {ck} |")
    m = result["mean"]
    lines.append(f"| mean | {m['instances']} | {100 * m['add_s_recall']:.1f} | {100 * m['auc_add_s']:.1f} | "
                 f"{100 * m['auc_add_s_or_add']:.1f} | | |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    from zebrajax import config as config_lib

    p = argparse.ArgumentParser(prog="python -m zebrajax.evaluate", description=__doc__.split("\n\n")[0])
    p.add_argument("config")
    p.add_argument("overrides", nargs="*", help="key=value config overrides")
    p.add_argument("--workdir", required=True, help="the training workdir (holds obj_XXXXXX/)")
    p.add_argument("--detections", default=None, help="BOP'22 or legacy detection JSON")
    p.add_argument("--solver", default=None, choices=pnp.SOLVERS,
                   help="default: the config's pnp.solver (threshold etc.: pnp.* overrides)")
    p.add_argument("--codes-from-labels", action="store_true",
                   help="ground-truth code maps and visible masks instead of the network")
    p.add_argument("--ignore-bits", type=int, default=0)
    p.add_argument("--checkpoint", default="auto", choices=("auto", "best", "last"),
                   help="auto: the best by validation if training kept one, else the last")
    p.add_argument("--config-arg", default=None)
    p.add_argument("--out", default=None, help="output folder (default WORKDIR/eval_SPLIT)")
    p.add_argument("--no-labels", action="store_true",
                   help="do not render ground-truth code maps of the test split (no per-bit errors)")
    args = p.parse_intermixed_args(argv)
    try:
        cfg = config_lib.load(args.config, args.overrides, args.config_arg)
        result = run(cfg, args.workdir, args.detections, args.solver, args.codes_from_labels,
                     args.ignore_bits, args.out, labels=not args.no_labels,
                     checkpoint=args.checkpoint)
    except (KeyError, ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(format_table(result))
    print(f"mean ADD(-S) recall: {100 * result['mean']['add_s_recall']:.1f} % "
          f"({result['mean']['instances']} instances, {result['solver']})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
