"""A training run's learning curve: every kept checkpoint scored on the held-out synthetic scenes
and on real images with detections, one row per step, and a plot.

    python benchmarks/learning_curve.py experiments/lmo_real_one.py --workdir runs/lmo_real_one \\
        --real ../shared/data/lmo-6D_Pose-yufu-wang/lmo \\
        --detections ../shared/data/lmo-detections/maskrcnn_pbr_bop22_lmo-test_subset.json \\
        [--steps 1000,2000,4000] [--set KEY=VALUE ...] [--plot docs/images/curve.png]

Each point is ``zebrajax.evaluate --checkpoint STEP`` into ``WORKDIR/curve/STEP_{synth,real}``
(skipped where its ``results.json`` exists, so an interrupted curve resumes).  Per object and
test set: ADD(-S) recall, AR_MSSD and AR_MSPD over that object's own targets (not the pooled
BOP19 figure, which counts the other objects' targets as misses), the mask IoU in the ROIs and the
mean per-bit error (bits 1-3 and all).  Writes ``WORKDIR/curve/curve.json`` and prints a markdown
table.  The real images are a test set here: read the curve, do not tune on it.
"""

from __future__ import annotations

import argparse
import os

import numpy as np

from zebrajax import config, storage
from zebrajax.evaluation import report
from zebrajax.model import checkpoint as ckpt_lib


def _steps(workdir: str, obj_id: int) -> list[int]:
    wd = ckpt_lib.object_network(workdir, obj_id)
    folder = os.path.join(wd, ckpt_lib.CHECKPOINTS)
    if not os.path.isdir(folder):
        raise FileNotFoundError(f"{folder}: no checkpoints")
    return sorted(int(s) for s in os.listdir(folder) if s.isdigit())


def _point(cfg_path, arg, workdir, out, overrides, detections, step):
    """One evaluation: its results.json where a finished run left one, else (absent, or
    unreadable after a kill: a warning names it) evaluated anew."""
    done = storage.read_json_result(os.path.join(out, "results.json"))
    if done is not None:
        return done
    storage.sweep_temporaries(out)  # what a killed evaluation left half-written
    cfg = config.load(cfg_path, overrides, arg)
    return report.run(cfg, workdir, detections, out_dir=out, checkpoint=step, progress=False)


def _row(v: dict) -> dict:
    bits = v.get("per_bit_error") or []
    return {"instances": v["instances"], "add_s": v["add_s_recall"], "ar_mssd": v["ar_mssd"],
            "ar_mspd": v["ar_mspd"], "mask_iou": v.get("mask_iou"),
            "bit_err_1_3": float(np.mean(bits[:3])) if bits else None,
            "bit_err_all": float(np.mean(bits)) if bits else None,
            "per_bit_error": bits, "recall_by_visib": v.get("recall_by_visib")}


def _fmt(x, pct=False):
    if x is None:
        return "-"
    return f"{100 * x:.1f}" if pct else f"{x:.3f}"


def plot(curve: dict, path: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    for obj, rows in curve["objects"].items():
        steps = [r["step"] for r in rows]
        for name, style in (("synth", "-o"), ("real", "--s")):
            axes[0].plot(steps, [100 * r[name]["add_s"] for r in rows], style,
                         label=f"obj {obj}, {name}")
            axes[1].plot(steps, [r[name]["ar_mspd"] for r in rows], style, label=f"{name}")
            axes[2].plot(steps, [r[name]["bit_err_all"] or np.nan for r in rows], style,
                         label=f"{name}")
    for ax, title in zip(axes, ("ADD(-S) recall %", "AR_MSPD", "mean per-bit error")):
        ax.set_xlabel("training step")
        ax.set_title(title)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(curve.get("title", ""), fontsize=10)
    fig.tight_layout()
    storage.write_figure(path, fig, dpi=110)


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("config")
    p.add_argument("--workdir", required=True)
    p.add_argument("--real", required=True, help="the real BOP dataset folder (test split)")
    p.add_argument("--detections", required=True)
    p.add_argument("--steps", default="", help="comma-separated steps (default: every kept one)")
    p.add_argument("--config-arg", default=None)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="config overrides (those the workdir was trained with)")
    p.add_argument("--plot", default="", help="write the curve's plot (PNG) here")
    p.add_argument("--title", default="")
    args = p.parse_args()
    cfg = config.load(args.config, args.set, args.config_arg)
    out = os.path.join(args.workdir, "curve")
    curve = {"config": args.config, "workdir": args.workdir, "real": args.real,
             "detections": args.detections, "title": args.title, "objects": {}}
    for obj in cfg.objects:
        steps = ([int(s) for s in args.steps.split(",")] if args.steps
                 else _steps(args.workdir, int(obj)))
        rows = []
        for step in steps:
            synth = _point(args.config, args.config_arg, args.workdir,
                           os.path.join(out, f"{step}_synth"), args.set, None, step)
            real = _point(args.config, args.config_arg, args.workdir,
                          os.path.join(out, f"{step}_real"),
                          args.set + [f"dataset_root={args.real}"], args.detections, step)
            rows.append({"step": step, "synth": _row(synth["objects"][str(obj)]),
                         "real": _row(real["objects"][str(obj)])})
            print(f"obj {obj} step {step}: synthetic ADD(-S) "
                  f"{_fmt(rows[-1]['synth']['add_s'], True)} %, real "
                  f"{_fmt(rows[-1]['real']['add_s'], True)} %", flush=True)
        curve["objects"][str(obj)] = rows
    storage.write_json(os.path.join(out, "curve.json"), curve)
    print("| obj | step | set | instances | ADD(-S) % | AR_MSSD | AR_MSPD | mask IoU "
          "| bit err 1-3 | bit err all |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for obj, rows in curve["objects"].items():
        for r in rows:
            for name in ("synth", "real"):
                v = r[name]
                print(f"| {obj} | {r['step']} | {name} | {v['instances']} | "
                      f"{_fmt(v['add_s'], True)} | {_fmt(v['ar_mssd'])} | {_fmt(v['ar_mspd'])} | "
                      f"{_fmt(v['mask_iou'])} | {_fmt(v['bit_err_1_3'])} | "
                      f"{_fmt(v['bit_err_all'])} |")
    if args.plot:
        plot(curve, args.plot)
        print(f"wrote {args.plot}")


if __name__ == "__main__":
    main()
