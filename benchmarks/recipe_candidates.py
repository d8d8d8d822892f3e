"""Candidate recipes on the same synthesized data, one table of what each choice is worth (issue 23).

    python benchmarks/recipe_candidates.py experiments/lmo_real.py --runs runs/share \\
        --models ../shared/data/lmo-6D_Pose-yufu-wang/lmo/models \\
        --real ../shared/data/lmo-6D_Pose-yufu-wang/lmo \\
        --detections ../shared/data/lmo-detections/maskrcnn_pbr_bop22_lmo-test_subset.json \\
        --arm "bce loss.mask_loss=bce num_steps=2000" \\
        --arm "lite0 net.encoder=efficientnet_lite0 backbone_weights=package num_steps=1000" \\
        [--set synthetic.images=1200 ...]

Each ``--arm "NAME KEY=VALUE ..."`` trains the config with the common ``--set`` overrides and its
own (into ``RUNS/NAME``; the data in ``RUNS/data`` is synthesized once, by whichever arm runs
first), then is scored by ``benchmarks/sim2real_gap.py`` on the held-out synthetic scenes and on
the real images with ground-truth boxes and with detections.  Prints the training wall time and
seconds per step of each arm and one row per (arm, test set).  The real images are the small
validation set of ``../shared`` (10 images): say which choices were made on them.  Resumable: a
finished arm or evaluation is kept (``RUNS/train_seconds.json``, ``RUNS/NAME/eval_*``).
"""

import argparse
import json
import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "benchmarks"))

import shared_vs_per_object as svp  # noqa: E402  (the benchmarks folder's own helpers)


def _steps(workdir: str) -> int:
    """The last logged step of the workdir's network."""
    names = [d for d in sorted(os.listdir(workdir)) if d.startswith(("obj_", "all_objects"))]
    last = 0
    for d in names:
        path = os.path.join(workdir, d, "metrics.jsonl")
        if os.path.isfile(path):
            with open(path) as f:
                rows = [json.loads(line) for line in f if line.strip()]
            last += rows[-1]["step"] if rows else 0
    return last


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("config")
    p.add_argument("--runs", required=True)
    p.add_argument("--models", required=True)
    p.add_argument("--real", required=True)
    p.add_argument("--detections", required=True)
    p.add_argument("--arm", action="append", required=True, metavar='"NAME KEY=VALUE ..."')
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = p.parse_args()
    os.makedirs(args.runs, exist_ok=True)
    real = svp._copy_real(args.real, os.path.join(args.runs, "real"))
    common = [f"synthetic.models={os.path.abspath(args.models)}",
              f"dataset_root={os.path.abspath(os.path.join(args.runs, 'data'))}"] + args.set
    arms = {}
    for spec in args.arm:
        name, *ov = spec.split()
        if name in arms or "=" in name:
            raise SystemExit(f"--arm {spec!r}: the first word must be a new arm name")
        arms[name] = common + ov
    times_path = os.path.join(args.runs, "train_seconds.json")
    times = json.load(open(times_path)) if os.path.isfile(times_path) else {}
    for arm, ov in arms.items():
        if arm not in times:
            times[arm] = svp._train(args, arm, ov)
            with open(times_path, "w") as f:
                json.dump(times, f, indent=1)
        svp._evaluate(args, arm, ov, real)
    print("\n| arm | overrides | train min | s / step |")
    print("|---|---|---|---|")
    for arm, ov in arms.items():
        steps = _steps(os.path.join(args.runs, arm))
        print(f"| {arm} | {' '.join(ov[len(common):])} | {times[arm] / 60:.1f} | "
              f"{times[arm] / max(steps, 1):.2f} |")
    svp.print_table(args.runs, arms)
    return 0


if __name__ == "__main__":
    sys.exit(main())
