"""Does the predicted mask collapse to empty?  The mask losses side by side (issue 23).

    python benchmarks/mask_collapse.py experiments/lmo_real.py --runs runs/collapse \\
        --obj 8 --steps 400 --seeds 0 1 --losses l1 bce [--set dataset_root=... ...]

Trains one object's network (``objects_per_network=one``) for ``--steps`` steps per
(mask loss, seed) arm with the restart guard off (``collapse_window=0``), logging every 10 steps,
with the training seed varied on fixed data (``data_seed=0``),
and prints the fraction of pixels the network predicts as object (``pred_mask_fraction``: the
hard mask M that gates the code loss) at a few steps, the first step at which it is 0 and the
last logged mask and code losses.  An arm collapsed when the fraction stays 0: the code loss has
no pixel left to learn from.  Resumable: a finished arm is read back, not retrained.
"""

import argparse
import json
import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SHOW = (10, 50, 100, 200, 400, 1000)


def _rows(workdir: str, obj: int) -> list[dict]:
    path = os.path.join(workdir, f"obj_{obj:06d}", "metrics.jsonl")
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("config")
    p.add_argument("--runs", required=True)
    p.add_argument("--obj", type=int, required=True)
    p.add_argument("--steps", type=int, default=400)
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    p.add_argument("--losses", nargs="+", default=["l1", "bce"])
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = p.parse_args()
    results = []
    for loss in args.losses:
        for seed in args.seeds:
            workdir = os.path.join(args.runs, f"{loss}_seed{seed}")
            done = os.path.join(workdir, "done.json")
            if not os.path.isfile(done):
                cmd = [sys.executable, "-m", "zebrajax.train", args.config, "--workdir", workdir,
                       f"objects={args.obj}", "objects_per_network=one", f"num_steps={args.steps}",
                       "log_every=10", f"checkpoint_every={args.steps}", "collapse_window=0",
                       "val_every=0", f"seed={seed}", "data_seed=0", f"loss.mask_loss={loss}"] + args.set
                print("+", " ".join(cmd), flush=True)
                subprocess.run(cmd, check=True, cwd=ROOT)
                with open(done, "w") as f:
                    json.dump({"cmd": cmd}, f)
            results.append((loss, seed, _rows(workdir, args.obj)))
    show = [s for s in SHOW if s <= args.steps]
    print(f"\nobject {args.obj}, {args.steps} steps, guard off; predicted-mask fraction at step:")
    print("| mask loss | seed | " + " | ".join(str(s) for s in show)
          + " | first step at 0 | steps at 0 | last mask loss | last code loss |")
    print("|---|---|" + "---|" * (len(show) + 4))
    for loss, seed, rows in results:
        frac = {r["step"]: r["pred_mask_fraction"] for r in rows}
        zero = [r["step"] for r in rows if r["pred_mask_fraction"] == 0.0]
        cells = " | ".join(f"{frac[s]:.3f}" if s in frac else "-" for s in show)
        print(f"| {loss} | {seed} | {cells} | {zero[0] if zero else '-'} | "
              f"{len(zero)}/{len(rows)} | {rows[-1]['mask_loss']:.3f} | {rows[-1]['code_loss']:.3f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
