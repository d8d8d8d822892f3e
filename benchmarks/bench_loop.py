"""What the training loop adds to the bare train step (loader hand-off, logging, syncs, checkpoints).

    python benchmarks/bench_loop.py                       # the quick start, 300 steps
    python benchmarks/bench_loop.py --steps 500 --set net.conv_gradients=xla

Runs, in one process on the quick start's data (synthesized into runs/quickstart_data_v5 on
first use, as the quick start does): (1) the real loop, ``zebrajax.training.loop.train_object``,
in a fresh workdir for ``--steps`` steps with the config's logging and checkpointing, timed by
its own log rows from the end of its first logging interval (compilation excluded) to its end;
(2) the bare jitted step over batches taken beforehand from the same loader into memory, for as
many steps.  Prints steps/s of both and the loop's overhead.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import shutil
import tempfile
import time
from functools import partial

import jax
import numpy as np

from zebrajax import config
from zebrajax.data import pipeline, prepare
from zebrajax.model import network
from zebrajax.model.losses import LossConfig
from zebrajax.training import loop
from zebrajax.training import state as state_lib
from zebrajax.training.step import train_step

EXP = pathlib.Path(__file__).resolve().parents[1] / "experiments"


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE")
    args = p.parse_args()
    cfg = config.load(str(EXP / "quickstart.py"), overrides=args.set)
    prepare.prepare(cfg, progress=True)
    obj = int(cfg.objects[0])
    n = args.steps
    # (1) the loop
    work = tempfile.mkdtemp(prefix="bench_loop_")
    c = config.load(str(EXP / "quickstart.py"), overrides=args.set + [f"num_steps={n}", "val_every=0"])
    t0 = time.perf_counter()
    loop.train_object(c, os.path.join(work, f"obj_{obj:06d}"), obj, progress=False)
    t_loop_total = time.perf_counter() - t0
    with open(os.path.join(work, f"obj_{obj:06d}", "metrics.jsonl")) as f:
        rows = [r for r in map(json.loads, f) if "steps_per_s" in r]
    first = rows[0]["step"]
    loop_time = sum((b["step"] - a["step"]) / b["steps_per_s"] for a, b in zip(rows, rows[1:]))
    loop_rate = (rows[-1]["step"] - first) / loop_time
    shutil.rmtree(work)
    # (2) the bare step on batches in memory
    it = pipeline.make_train_iterator(loop.build_data(cfg, (obj,)), num_workers=cfg.num_workers)
    batches = [next(it) for _ in range(n - first)]
    tx = state_lib.make_optimizer(cfg)
    state = jax.jit(partial(state_lib.create, cfg, tx=tx))(jax.random.key(0))
    step = jax.jit(partial(train_step, net=network.make_net(cfg), loss_cfg=LossConfig.from_config(cfg),
                           tx=tx, bgr=cfg.input_bgr), donate_argnums=(0,))
    state, m, _ = step(state, jax.tree.map(np.asarray, batches[0]))
    jax.block_until_ready(m)
    t0 = time.perf_counter()
    for b in batches:
        state, m, _ = step(state, b)
    jax.block_until_ready(m)
    bare_rate = len(batches) / (time.perf_counter() - t0)
    print(f"quick start ({' '.join(args.set) or 'as configured'}), batch {config.batch_size(cfg)}, "
          f"{platform.machine()} {os.cpu_count()} cores, jax {jax.__version__}; the loop: "
          f"{n} steps in {t_loop_total:.1f} s incl. compile, timed over steps {first}-{n}")
    print("| what | steps/s |")
    print("|---|---|")
    print(f"| bare jitted step, batches in memory | {bare_rate:.2f} |")
    print(f"| training loop (loader, logging every {cfg.log_every}, checkpoint every "
          f"{cfg.checkpoint_every}) | {loop_rate:.2f} |")
    print(f"| loop overhead | {100 * (bare_rate / loop_rate - 1):+.1f} % |")


if __name__ == "__main__":
    main()
