"""Training throughput of the real train step (network + loss + Adam) on random batches.

    python benchmarks/bench_train.py                      # full-size (paper) model, B = 1, 4, 8
    python benchmarks/bench_train.py --config quickstart --batches 8,16,32
    python benchmarks/bench_train.py --steps 3
    python benchmarks/bench_train.py --config quickstart --batches 16 --set input_size=96
    python benchmarks/bench_train.py --config lmo_real --batches 16 --set objects_per_network=all

Prints a Markdown table: images/s for the jitted training step and for the forward pass (eval
mode), compile time, median step time after one warm-up step.  The device is whatever JAX uses.
A multi-object config (``objects_per_network=all``) gets batches whose rows cycle through its
objects, each routed to its head and histogram row.
"""

import argparse
import os
import pathlib
import platform
import statistics
import time
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from zebrajax import config
from zebrajax.model import losses
from zebrajax.model import network as model
from zebrajax.training import state as train_state
from zebrajax.training import step as step_lib

EXP = pathlib.Path(__file__).resolve().parents[1] / "experiments"


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--config", default="ycbv", help="experiment name in experiments/")
    p.add_argument("--batches", default="1,4,8")
    p.add_argument("--steps", type=int, default=3)
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="config overrides")
    args = p.parse_args()
    cfg = config.load(str(EXP / f"{args.config}.py"), overrides=args.set)
    tx = train_state.make_optimizer(cfg)
    net = model.make_net(cfg)
    loss_cfg = losses.LossConfig.from_config(cfg)
    state0 = jax.jit(partial(train_state.create, cfg, tx=tx))(jax.random.key(0))
    S, s = cfg.input_size, cfg.input_size // 2
    dev = jax.devices()[0]
    print(f"config {args.config}: input {S}, width {cfg.net.base_width}, blocks {tuple(cfg.net.blocks)},"
          f" {cfg.net.bits} bits, {net.config.heads or 1} head(s); device {dev.device_kind} ({dev.platform}); "
          f"{platform.machine()}, {os.cpu_count()} cores; jax {jax.__version__}")
    print("| batch | train img/s | train step s | forward img/s | compile train s |")
    print("|---|---|---|---|---|")
    for B in [int(b) for b in args.batches.split(",")]:
        rng = np.random.default_rng(0)
        batch = {
            "image": jnp.asarray(rng.integers(0, 255, (B, S, S, 3), np.uint8)),
            "mask": jnp.asarray(rng.random((B, s, s)) < 0.3, jnp.float32),
            "full_mask": jnp.asarray(rng.random((B, s, s)) < 0.4, jnp.float32),
            "codes": jnp.asarray(rng.integers(-1, 2**cfg.net.bits, (B, s, s)), jnp.int32),
            "obj_id": jnp.asarray([cfg.objects[i % len(cfg.objects)] for i in range(B)], jnp.int32),
        }
        objects = tuple(int(o) for o in cfg.objects) if net.config.heads else ()
        index = model.object_index(batch["obj_id"], objects) if objects else None
        step = jax.jit(partial(step_lib.train_step, net=net, loss_cfg=loss_cfg, tx=tx, bgr=False,
                               objects=objects))
        t0 = time.perf_counter()
        compiled = step.lower(state0, batch).compile()
        t_compile = time.perf_counter() - t0
        state = state0
        times = []
        for i in range(args.steps + 1):
            t0 = time.perf_counter()
            state, metrics, _ = compiled(state, batch)
            jax.block_until_ready(metrics["loss"])
            if i:
                times.append(time.perf_counter() - t0)
        t_step = statistics.median(times)
        fwd = jax.jit(lambda v, x: net.apply(v, x, obj_index=index))
        v = {"params": state.params, "batch_stats": state.batch_stats}
        x = model.normalize_images(batch["image"])
        jax.block_until_ready(fwd(v, x))
        t0 = time.perf_counter()
        for _ in range(args.steps):
            jax.block_until_ready(fwd(v, x))
        t_fwd = (time.perf_counter() - t0) / args.steps
        print(f"| {B} | {B / t_step:.2f} | {t_step:.3f} | {B / t_fwd:.2f} | {t_compile:.1f} |",
              flush=True)


if __name__ == "__main__":
    main()
