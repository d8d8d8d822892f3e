"""Where the synthetic-to-real gap is: one trained workdir scored on the held-out synthetic scenes
and on real images (ground-truth boxes and real detections), side by side.

    python benchmarks/sim2real_gap.py experiments/lmo_real.py --workdir runs/lmo_real \\
        --real BOP/lmo --detections maskrcnn_pbr_bop22_lmo-test.json [--config-arg ARG]

Runs ``zebrajax.evaluate`` three times (skipped where ``results.json`` already exists) into
``WORKDIR/eval_synth``, ``WORKDIR/eval_real_gt`` and ``WORKDIR/eval_real_det`` and prints, per
object: instances, mask IoU in the ROIs (predicted vs ground-truth visible mask), the mean
per-bit error rate of bits 1-3 and of all bits, and the ADD(-S) recall, for each test set.
The real images are a test set here: read the table, do not tune on it.
"""

import argparse
import json
import os
import sys

import numpy as np

from zebrajax import config
from zebrajax.evaluation import report


def _run(cfg_path, arg, workdir, out, overrides, detections):
    path = os.path.join(out, "results.json")
    if not os.path.isfile(path):
        cfg = config.load(cfg_path, overrides, arg)
        report.run(cfg, workdir, detections, out_dir=out)
    with open(path) as f:
        return json.load(f)


def _cell(v):
    bits = v.get("per_bit_error") or []
    coarse = f"{np.mean(bits[:3]):.2f}" if bits else "-"
    every = f"{np.mean(bits):.2f}" if bits else "-"
    iou = f"{v['mask_iou']:.2f}" if v.get("mask_iou") is not None else "-"
    return f"{v['instances']} | {iou} | {coarse} | {every} | {100 * v['add_s_recall']:.1f}"


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("config")
    p.add_argument("--workdir", required=True)
    p.add_argument("--real", required=True, help="the real BOP dataset folder (test split)")
    p.add_argument("--detections", required=True)
    p.add_argument("--config-arg", default=None)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="config overrides (those the workdir was trained with)")
    args = p.parse_args()
    sets = [("synthetic, GT boxes", "eval_synth", args.set, None),
            ("real, GT boxes", "eval_real_gt", args.set + [f"dataset_root={args.real}"], None),
            ("real, detections", "eval_real_det", args.set + [f"dataset_root={args.real}"],
             args.detections)]
    results = [(name, _run(args.config, args.config_arg, args.workdir,
                           os.path.join(args.workdir, sub), ov, det))
               for name, sub, ov, det in sets]
    head = " | ".join(f"{n}: inst / mask IoU / bit err 1-3 / all / ADD(-S) %" for n, _ in results)
    print(f"| obj | {head} |")
    print("|---|" + "---|" * (5 * len(results)))
    for obj in results[0][1]["objects"]:
        cells = " | ".join(_cell(r["objects"].get(obj, {"instances": 0, "add_s_recall": 0.0}))
                           for _, r in results)
        print(f"| {obj} | {cells} |")
    means = " | ".join(f"{r['mean']['instances']} | "
                       f"{r['mean']['mask_iou']:.2f} | | | {100 * r['mean']['add_s_recall']:.1f}"
                       if r["mean"].get("mask_iou") is not None else "| | | |"
                       for _, r in results)
    print(f"| mean | {means} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
