"""Evaluate every object of a config and write the results (the job behind
``python -m zebrajax.evaluate``).

For every object of the config: the test instances of ``test_split`` with visib_fract >= 0.1, the
boxes of the detection file (BOP'22 list or the legacy "scene/im" dict; the highest-scoring ones
per image and object, as many as the object has instances there) or the ground-truth
``bbox_visib``, poses from :mod:`zebrajax.predict`, matched greedily to the ground truth.  A missed
or failed instance counts as an error of 10 m.

Writes to ``{workdir}/eval_{split}/`` (or ``out_dir``; a folder holding the evaluation of
another dataset folder, split or detection file is refused: :func:`claim_out_dir`):
``results.json`` (``mean`` with ``add_s_recall`` as a
fraction, per object, the symmetric-object list used), ``results.csv``, the BOP results CSV
``zebrajax_{dataset}-{split}.csv`` (failed estimates left out; one time per image, the sum over
its objects, as the BOP toolkit requires), timing per
stage, per-bit error rates and the mask IoU (predicted vs ground-truth visible mask in the ROIs;
where ground-truth code maps exist) and PNG pictures: pose overlays,
predicted bit planes beside the ground truth, the per-bit error histogram.

``--codes-from-labels`` replaces the network by the prerendered ground-truth code maps and
visible masks (rendered on demand): the check of data and geometry to run before training.

The dataset is only read: what evaluation derives from it (masks it lacks, ground-truth code
maps, the encodings of ``--codes-from-labels``) goes under the output folder.
"""

from __future__ import annotations

import os
import shutil
import sys

import numpy as np

from zebrajax import config, storage
from zebrajax.evaluation import pictures, scoring
from zebrajax.formats import detections, results
from zebrajax.evaluation import targets as targets_lib
from zebrajax.formats import bop
from zebrajax.model import checkpoint as ckpt_lib
from zebrajax.pose import pnp
from zebrajax.pose import predictor as predictor_lib
from zebrajax.rendering import labels as labels_lib
from zebrajax.surface import folder

METHOD = "zebrajax"


def run(cfg, workdir: str, detections_path: str | None = None, solver: str | None = None,
        codes_from_labels: bool = False, ignore_bits: int = 0, out_dir: str | None = None,
        progress: bool = True, labels: bool = True, checkpoint: str | int = "auto",
        targets: str = "auto") -> dict:
    """Evaluate every object of ``cfg``; write and return the results.

    ``labels``: render the test split's ground-truth code maps (resumable) for the per-bit error
    rates and the bit-plane pictures; ``codes_from_labels`` needs them anyway.
    ``checkpoint``: "auto" (the best by validation where training kept one, else the last),
    "best" or "last" (:func:`zebrajax.pose.predictor.load`'s ``which``), or a step number: that
    checkpoint of training (an error naming the steps kept where it is not one of them).
    ``targets``: which instances are scored (:mod:`zebrajax.evaluation.targets`).
    """
    solver_cfg = pnp.from_config(cfg, solver)  # an unknown name is a ValueError there
    split = cfg.test_split
    out_dir = out_dir or os.path.join(
        workdir, f"eval_{split}" + ("_labels" if codes_from_labels else ""))
    os.makedirs(out_dir, exist_ok=True)
    claim_out_dir(out_dir, cfg.dataset_root, split, detections_path)
    dets, skipped = (detections.load_detections_checked(detections_path) if detections_path
                     else (None, []))
    chosen = targets_lib.load(targets, cfg.dataset_root, split)
    # Derived labels (masks the dataset lacks, ground-truth code maps) go under out_dir: the
    # dataset is read, never written.
    masks_dir = os.path.join(out_dir, f"{split}_masks")
    labels_dir = os.path.join(out_dir, f"{split}_codes" + (
        "_sym" if cfg.symmetry_aware_labels else ""))
    if codes_from_labels:  # ground-truth code maps, encoded as training would encode them
        models = folder.find_models(os.path.join(cfg.dataset_root, "models"))
        codes = os.path.join(out_dir, "codes")
        folder.encode_folder({o: models[o] for o in cfg.objects}, codes,
                             bits=cfg.net.bits, seed=config.data_seed(cfg), progress=progress)
        labels_lib.run(cfg.dataset_root, split, codes, labels_dir,
                       objects=set(cfg.objects), progress=progress,
                       symmetry_aware=cfg.symmetry_aware_labels, masks_dir=masks_dir)
    elif labels:
        # Ground truth in the trained models' own codes, kept with the results (the dataset may
        # hold other encodings).
        codes = os.path.join(out_dir, "codes")
        os.makedirs(codes, exist_ok=True)
        for obj_id in cfg.objects:
            try:
                src = ckpt_lib.object_encoding_path(workdir, obj_id)
            except FileNotFoundError:
                continue  # named by the predictor's load below
            if os.path.isfile(src):
                shutil.copyfile(src, os.path.join(codes, f"obj_{obj_id:06d}.npz"))
        labels_lib.run(cfg.dataset_root, split, codes, labels_dir, objects=set(cfg.objects),
                       progress=progress, symmetry_aware=cfg.symmetry_aware_labels,
                       masks_dir=masks_dir)
    else:
        labels_dir = None
    per_obj, rows, image_times, items = {}, [], [], []
    nets = {}  # network workdir -> its loaded predictor (a multi-object network restored once)
    for obj_id in cfg.objects:
        pred = None
        if not codes_from_labels:
            wd = ckpt_lib.object_network(workdir, int(obj_id))
            if wd not in nets:
                nets[wd] = (predictor_lib.load(wd, step=checkpoint) if isinstance(checkpoint, int)
                            else predictor_lib.load(wd, which=checkpoint))
            pred = nets[wd].select(int(obj_id))
        r = scoring.evaluate_object(cfg, int(obj_id), out_dir, pred, dets, solver_cfg,
                                    codes_from_labels,
                            ignore_bits, progress=progress, labels_dir=labels_dir,
                            targets=chosen, masks_dir=masks_dir,
                            codes_dir=codes if codes_from_labels else None)
        if pred is not None:
            r["summary"]["checkpoint"] = {k: pred.checkpoint[k] for k in ("which", "step")}
        per_obj[str(obj_id)] = r["summary"]
        rows += r["bop_rows"]
        image_times += r["image_times"]
        items += r["items"]
        storage.write_json(os.path.join(out_dir, f"instances_obj{int(obj_id):06d}.json"),
                           r["instances"])
    keys = ("add_s_recall", "auc_add_s", "auc_add_s_or_add", "ar_mssd", "ar_mspd")
    mean = {k: float(np.nanmean([v[k] for v in per_obj.values()])) for k in keys}
    mean["instances"] = int(sum(v["instances"] for v in per_obj.values()))
    # The BOP toolkit's scores: recall pooled over all targets (mean over objects above).
    mean["bop19"] = bop19_pooled(items, chosen, cfg.objects)
    fallback = [o for o, v in per_obj.items() if v["eval_models"] != "models_eval"]
    if fallback:
        print(f"warning: {cfg.dataset_root}/models_eval/ lacks objects {', '.join(fallback)}: "
              "their MSSD / MSPD use models/ (vertices, diameter, symmetries), not the BOP "
              "toolkit's models_eval/; AR may differ from the toolkit's", file=sys.stderr)
    pooled: dict = {}  # recall by visibility over every instance of every object
    for v in per_obj.values():
        for k, (rec, n) in v["recall_by_visib"].items():
            hits, count = pooled.get(k, (0.0, 0))
            pooled[k] = (hits + rec * n, count + n)
    mean["recall_by_visib"] = {k: [h / n, n] for k, (h, n) in sorted(pooled.items())}
    ious = [v["mask_iou"] for v in per_obj.values() if v["mask_iou"] is not None]
    mean["mask_iou"] = float(np.mean(ious)) if ious else None
    add_s_objects = cfg.get("add_s_objects", "paper")
    add_s_label = ("models_info (every object with symmetries in models_eval/models_info.json)"
                   if add_s_objects == "models_info" else
                   "ZebraPose paper (zebrajax.formats.bop.DATASETS[...].symmetric_obj_ids)")
    if cfg.symmetry_aware_labels and add_s_objects == "paper":
        # what symmetry-aware labels canonicalise: symmetries in models/models_info.json
        info = bop.load_models_info(os.path.join(cfg.dataset_root, "models", "models_info.json"))
        canon = [o for o in per_obj if int(o) in info and info[int(o)].is_symmetric
                 and not per_obj[o]["symmetric"]]
        if canon:
            print(f"warning: objects {', '.join(canon)} were trained on canonical poses "
                  "(symmetry_aware_labels) but ADD(-S) scores them with plain ADD (the paper's "
                  "list); add_s_objects=models_info scores them with ADD-S", file=sys.stderr)
    result = {"dataset": cfg.dataset, "split": split, "solver": solver_cfg.solver,
              "pnp": {"threshold": solver_cfg.threshold,
                      "threshold_units": solver_cfg.threshold_units,
                      "iterations": solver_cfg.iterations, "refine": solver_cfg.refine},
              "detections": detections_path or "ground-truth bbox_visib",
              "detections_skipped": len(skipped), "detections_skipped_first": skipped[:20],
              "codes_from_labels": codes_from_labels, "ignore_bits": ignore_bits,
              "targets": chosen.name,
              # the objects ADD(-S) scored with ADD-S (cfg.add_s_objects)
              "symmetric_obj_ids": sorted(int(o) for o, v in per_obj.items() if v["symmetric"]),
              "symmetric_list": add_s_label,
              "mean": mean, "objects": per_obj}
    lines = ["obj_id,instances," + ",".join(keys) + ",failed\n"]
    for o, v in per_obj.items():
        lines.append(f"{o},{v['instances']}," + ",".join(f"{v[k]:.4f}" for k in keys)
                     + f",{v['failed']}\n")
    lines.append("mean_over_objects," + str(mean["instances"]) + ","
                 + ",".join(f"{mean[k]:.4f}" for k in keys) + ",\n")
    b19 = mean["bop19"]
    lines.append(f"pooled_{b19['pooling']},{b19['targets']},,,,{b19['ar_mssd']:.4f},"
                 f"{b19['ar_mspd']:.4f},\n")
    storage.write_text(os.path.join(out_dir, "results.csv"), "".join(lines))
    results.write_bop_csv(os.path.join(out_dir, f"{METHOD}_{cfg.dataset}-{split}.csv"),
                          scoring.per_image_times(rows, image_times))
    rates = [v["per_bit_error"] for v in per_obj.values() if v["per_bit_error"]]
    if rates:
        pictures.write_png(os.path.join(out_dir, "pictures", "per_bit_error.png"),
                           pictures.histogram_picture(np.mean(np.array(rates), 0)))
    # results.json last: a resumed curve or sweep takes an evaluation with it as done
    storage.write_json(os.path.join(out_dir, "results.json"), result)
    return result


SOURCE = "source.json"


def claim_out_dir(out_dir: str, dataset_root: str, split: str,
                  detections_path: str | None) -> None:
    """Record in ``out_dir/source.json`` what is evaluated there (the dataset folder, split and
    detection file), and refuse a folder that holds the evaluation of something else: its
    results would be overwritten and its ground-truth labels (keyed by scene and image ids)
    taken for this dataset's.  Another checkpoint of the same evaluation may rewrite it."""
    source = {"dataset_root": os.path.abspath(dataset_root), "split": split,
              "detections": os.path.abspath(detections_path) if detections_path else None}
    path = os.path.join(out_dir, SOURCE)
    if os.path.isfile(path):
        old = bop.load_json(path)
        if old != source:
            def say(s):
                return (f"{s.get('dataset_root')} split {s.get('split')}, detections "
                        f"{s.get('detections') or 'none (ground-truth boxes)'}")
            raise FileExistsError(
                f"{out_dir} holds the evaluation of {say(old)}; this one is of {say(source)}. "
                f"Give it its own folder (--out DIR), or delete {out_dir}")
        return
    storage.write_json(path, source, indent=2)


def bop19_pooled(items: list, chosen: targets_lib.Targets, objects) -> dict:
    """AR_MSSD / AR_MSPD pooled over targets, and which pooling it is: ``pooling`` "bop19" (a
    BOP targets file: the denominator is every target it lists, as the toolkit counts them,
    objects this config does not evaluate included) or "instances" (``--targets all`` or a
    keyframe list: the scored instances; not the toolkit's denominator)."""
    if chosen.counts is None:
        out = scoring.bop19_ar(items)
        return {**out, "pooling": "instances", "targets_file": None, "targets_not_evaluated": 0,
                "label": f"pooled over the {out['targets']} scored instances (targets "
                         f"{chosen.name}: not a BOP targets file, so not the toolkit's count)"}
    n = sum(chosen.counts.values())
    others = sum(c for (_, _, o), c in chosen.counts.items() if o not in set(map(int, objects)))
    out = scoring.bop19_ar(items, n)
    name = targets_lib.BOP19_FILE if chosen.name == "bop19" else chosen.name
    label = f"as the BOP toolkit pools them over the {n} targets of {name}"
    if others:
        label += f" ({others} of them of objects not evaluated here, counted as misses)"
    return {**out, "pooling": "bop19", "targets_file": chosen.name,
            "targets_not_evaluated": others, "label": label}


def format_table(result: dict) -> str:
    lines = ["| obj | instances | ADD(-S) recall | AUC ADD-S | AUC ADD(-S) | failed | checkpoint |",
             "|---|---|---|---|---|---|---|"]
    for o, v in result["objects"].items():
        ck = v.get("checkpoint")
        if not ck:
            ck = "-"
        elif ck["which"] == "step":  # a step asked for: not "last"
            ck = f"step {ck['step']}"
        else:
            ck = f"{ck['which']} (step {ck['step']})"
        lines.append(f"| {o} | {v['instances']} | {100 * v['add_s_recall']:.1f} | "
                     f"{100 * v['auc_add_s']:.1f} | {100 * v['auc_add_s_or_add']:.1f} | "
                     f"{v['failed']} "
                     f"| {ck} |")
    m = result["mean"]
    lines.append(f"| mean | {m['instances']} | {100 * m['add_s_recall']:.1f} | "
                 f"{100 * m['auc_add_s']:.1f} | "
                 f"{100 * m['auc_add_s_or_add']:.1f} | | |")
    return "\n".join(lines)
