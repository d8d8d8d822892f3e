"""One shared network against one network per object, on the same CPU budget (issue 22).

    python benchmarks/shared_vs_per_object.py experiments/lmo_real.py --runs runs/share \\
        --models ../shared/data/lmo-6D_Pose-yufu-wang/lmo/models \\
        --real ../shared/data/lmo-6D_Pose-yufu-wang/lmo \\
        --detections ../shared/data/lmo-detections/maskrcnn_pbr_bop22_lmo-test_subset.json \\
        --steps-per-object 400 [--set synthetic.images=1200 ...]

Trains the config twice on the same synthesized data (made once, by the first arm):

- ``per_object``: the paper's layout, ``objects_per_network=one``, ``--steps-per-object`` steps
  for each of the K objects;
- ``shared``: ``objects_per_network=all``, one network for all K objects, K x that many steps.

Both take the same number of batches of the same size through the same encoder-decoder (the
per-object heads cost one 1x1 conv either way), so the same CPU time; the wall time of each arm
is printed to show it.  Then each arm is scored with ``benchmarks/sim2real_gap.py``'s three test
sets (the held-out synthetic scenes, the real images with ground-truth boxes and with
detections) and one table per arm is printed, plus the means side by side.  The real images are
a test set: read the table, do not tune on it.  Resumable: a finished arm or evaluation is kept.
"""

import argparse
import json
import os
import shutil
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SETS = (("synthetic held-out, GT boxes", "eval_synth"), ("real, GT boxes", "eval_real_gt"),
        ("real, detections", "eval_real_det"))


def _copy_real(src: str, dst: str) -> str:
    """A writable copy of the real dataset (evaluation writes mask_visib/ into it)."""
    if not os.path.isdir(dst):
        shutil.copytree(src, dst + ".tmp")
        os.replace(dst + ".tmp", dst)
    return dst


def _train(args, arm: str, overrides: list[str]) -> float:
    """Train one arm (skipped when finished); returns the seconds it took now."""
    t0 = time.perf_counter()
    cmd = [sys.executable, "-m", "zebrajax.train", args.config, "--workdir",
           os.path.join(args.runs, arm)] + overrides
    print("+", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True, cwd=ROOT)
    return time.perf_counter() - t0


def _evaluate(args, arm: str, overrides: list[str], real: str) -> None:
    cmd = [sys.executable, os.path.join(ROOT, "benchmarks", "sim2real_gap.py"), args.config,
           "--workdir", os.path.join(args.runs, arm), "--real", real, "--detections",
           args.detections] + [f"--set={o}" for o in overrides]
    print("+", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True, cwd=ROOT)


def _mean_bits(res: dict) -> tuple[float, float]:
    """Mean over objects of the per-bit error of bits 1-3 and of all bits."""
    rows = [v["per_bit_error"] for v in res["objects"].values() if v.get("per_bit_error")]
    if not rows:
        return float("nan"), float("nan")
    return (sum(sum(r[:3]) / 3 for r in rows) / len(rows),
            sum(sum(r) / len(r) for r in rows) / len(rows))


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("config")
    p.add_argument("--runs", required=True, help="folder for the two arms")
    p.add_argument("--models", required=True, help="the objects' BOP models folder")
    p.add_argument("--real", required=True, help="the real BOP dataset (test split)")
    p.add_argument("--detections", required=True)
    p.add_argument("--steps-per-object", type=int, required=True)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="config overrides for both arms")
    args = p.parse_args()
    os.makedirs(args.runs, exist_ok=True)
    real = _copy_real(args.real, os.path.join(args.runs, "real"))
    sys.path.insert(0, ROOT)
    from zebrajax import config

    common = [f"synthetic.models={os.path.abspath(args.models)}",
              f"dataset_root={os.path.abspath(os.path.join(args.runs, 'data'))}"] + args.set
    k = len(config.load(args.config, common).objects)
    arms = {"per_object": common + ["objects_per_network=one",
                                    f"num_steps={args.steps_per_object}"],
            "shared": common + ["objects_per_network=all",
                                f"num_steps={k * args.steps_per_object}"]}
    times_path = os.path.join(args.runs, "train_seconds.json")
    times = json.load(open(times_path)) if os.path.isfile(times_path) else {}
    for arm, ov in arms.items():
        if arm not in times:
            times[arm] = _train(args, arm, ov)
            with open(times_path, "w") as f:
                json.dump(times, f)
        _evaluate(args, arm, ov, real)
    print(f"\nbudget: {k} objects, {args.steps_per_object} steps each or {k * args.steps_per_object}"
          f" shared; train command wall time (first arm includes the synthesis and labels): "
          + ", ".join(f"{a} {t / 60:.1f} min" for a, t in times.items()))
    print_table(args.runs, arms)
    return 0


def print_table(runs: str, arms) -> None:
    """One row per (arm, test set) of the arms' ``RUNS/ARM/eval_*/results.json`` means."""
    print("\n| arm | test set | instances | ADD(-S) % | AUC ADD-S | AUC ADD(-S) | AR_MSSD | AR_MSPD "
          "| mask IoU | bit err 1-3 | bit err all |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for arm in arms:
        for name, sub in SETS:
            with open(os.path.join(runs, arm, sub, "results.json")) as f:
                res = json.load(f)
            m = res["mean"]
            b3, ball = _mean_bits(res)
            iou = f"{m['mask_iou']:.2f}" if m.get("mask_iou") is not None else "-"
            print(f"| {arm} | {name} | {m['instances']} | {100 * m['add_s_recall']:.1f} | "
                  f"{100 * m['auc_add_s']:.1f} | {100 * m['auc_add_s_or_add']:.1f} | "
                  f"{m['ar_mssd']:.3f} | {m['ar_mspd']:.3f} | {iou} | {b3:.2f} | {ball:.2f} |")


if __name__ == "__main__":
    sys.exit(main())
