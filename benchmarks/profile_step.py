"""Where a CPU train step's time goes: the jitted step split into its parts, each jitted alone.

    python benchmarks/profile_step.py                         # paper size (experiments/ycbv.py), batch 4
    python benchmarks/profile_step.py --config quickstart --batch 16 --reps 5
    python benchmarks/profile_step.py --set net.conv_impl=xla

Parts, each its own jitted function on the same random batch and state, run interleaved
(every part once per rep), medians:

- ``step``: the whole ``zebrajax.training.step.train_step`` (network, loss, Adam, finite check);
- ``net fwd+bwd (BN train)``: the network's forward and backward with a plain sum of its outputs
  as the loss, BatchNorm in training mode (batch statistics, running-average update);
- ``net fwd+bwd (BN eval)``: the same with BatchNorm reading its running statistics, so the
  difference is what batch statistics cost;
- ``net fwd (BN train)``: the forward alone;
- ``loss fwd+bwd``: ``zebrapose_loss`` and its gradient with respect to the network outputs
  (histogram update included);
- ``Adam update``: ``tx.update`` and the parameter update on a gradient of the parameters' shapes;
- ``finite check``: the all-finite reduction over the gradients that the step returns.

``rest of the step`` = step - net fwd+bwd (BN train) - loss - Adam - finite check: what fusion
across the parts saves (negative) or costs.  Also prints XLA's cost analysis of the step (flops,
bytes accessed) and the parameter count.  For the convolutions alone see
``benchmarks/bench_vs_torch.py --layers``.
"""

from __future__ import annotations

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


def _batch(cfg, B: int) -> dict:
    rng = np.random.default_rng(0)
    S, s = cfg.input_size, cfg.input_size // 2
    return {"image": jnp.asarray(rng.integers(0, 255, (B, S, S, 3), np.uint8)),
            "mask": jnp.asarray(rng.random((B, s, s)) < 0.3, jnp.float32),
            "full_mask": jnp.asarray(rng.random((B, s, s)) < 0.4, jnp.float32),
            "codes": jnp.asarray(rng.integers(-1, 2**cfg.net.bits, (B, s, s)), jnp.int32),
            "obj_id": jnp.full((B,), int(cfg.objects[0]), jnp.int32)}


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--config", default="ycbv", help="experiment name in experiments/")
    p.add_argument("--batch", type=int, default=4)
    p.add_argument("--reps", type=int, default=3)
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE")
    args = p.parse_args()
    cfg = config.load(str(EXP / f"{args.config}.py"), overrides=[*args.set, "objects_per_network=one"])
    cfg.backbone_weights = ""  # timing only: no weight files
    tx = train_state.make_optimizer(cfg)
    net = model.make_net(cfg)
    loss_cfg = losses.LossConfig.from_config(cfg)
    state = jax.jit(partial(train_state.create, cfg, tx=tx))(jax.random.key(0))
    batch = _batch(cfg, args.batch)
    x = model.normalize_images(batch["image"])
    rng = jax.random.key(1)

    def net_loss(params, bn_train: bool):
        v = {"params": params, "batch_stats": state.batch_stats}
        if bn_train:
            out, upd = net.apply(v, x, train=True, mutable=["batch_stats"], rngs={"dropout": rng})
        else:
            out, upd = net.apply(v, x, train=False, rngs={"dropout": rng}), {}
        return sum(jnp.sum(o.astype(jnp.float32)) for o in jax.tree.leaves(out)), upd

    outs = jax.jit(lambda p: net.apply({"params": p, "batch_stats": state.batch_stats}, x,
                                       train=True, mutable=["batch_stats"],
                                       rngs={"dropout": rng})[0])(state.params)
    grads = jax.tree.map(jnp.ones_like, state.params)

    def loss_grad(o):
        return jax.value_and_grad(lambda o: losses.zebrapose_loss(
            o, batch, state.hist, state.step, loss_cfg)[0])(o)

    def adam(g, opt_state, params):
        upd, opt_state = tx.update(g, opt_state, params)
        return jax.tree.map(lambda a, b: a + b, params, upd), opt_state

    def finite(g):
        return jnp.all(jnp.stack([jnp.all(jnp.isfinite(v)) for v in jax.tree.leaves(g)]))

    step = jax.jit(partial(step_lib.train_step, net=net, loss_cfg=loss_cfg, tx=tx, bgr=False))
    parts = {
        "step": (step, (state, batch)),
        "net fwd+bwd (BN train)": (jax.jit(jax.value_and_grad(partial(net_loss, bn_train=True),
                                                              has_aux=True)), (state.params,)),
        "net fwd+bwd (BN eval)": (jax.jit(jax.value_and_grad(partial(net_loss, bn_train=False),
                                                             has_aux=True)), (state.params,)),
        "net fwd (BN train)": (jax.jit(partial(net_loss, bn_train=True)), (state.params,)),
        "loss fwd+bwd": (jax.jit(loss_grad), (outs,)),
        "Adam update": (jax.jit(adam), (grads, state.opt_state, state.params)),
        "finite check": (jax.jit(finite), (grads,)),
    }
    compiled, t_compile = {}, {}
    for name, (fn, a) in parts.items():
        t0 = time.perf_counter()
        compiled[name] = fn.lower(*a).compile()
        jax.block_until_ready(compiled[name](*a))  # warm-up
        t_compile[name] = time.perf_counter() - t0
    times = {name: [] for name in parts}
    for _ in range(args.reps):
        for name, (_, a) in parts.items():
            t0 = time.perf_counter()
            jax.block_until_ready(compiled[name](*a))
            times[name].append(time.perf_counter() - t0)
    med = {n: statistics.median(t) for n, t in times.items()}
    cost = compiled["step"].cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    n_params = sum(int(np.prod(v.shape)) for v in jax.tree.leaves(state.params))
    dev = jax.devices()[0]
    print(f"config {args.config} ({' '.join(args.set) or 'as is'}): input {cfg.input_size}, "
          f"encoder {cfg.net.encoder}, {cfg.net.bits} bits, conv_impl {cfg.net.conv_impl}, batch "
          f"{args.batch}, {n_params / 1e6:.1f} M params; {dev.platform}, {platform.machine()}, "
          f"{os.cpu_count()} cores, jax {jax.__version__}; medians of {args.reps} interleaved "
          f"reps.  XLA cost analysis of the step: {cost.get('flops', float('nan')) / 1e9:.1f} "
          f"GFLOP, {cost.get('bytes accessed', float('nan')) / 2**30:.2f} GiB accessed.")
    print()
    print("| part | s | share of the step | compile + first run, s |")
    print("|---|---|---|---|")
    total = med["step"]
    for name in parts:
        print(f"| {name} | {med[name]:.3f} | {100 * med[name] / total:.0f} % "
              f"| {t_compile[name]:.1f} |")
    rest = total - med["net fwd+bwd (BN train)"] - med["loss fwd+bwd"] - med["Adam update"] \
        - med["finite check"]
    bn = med["net fwd+bwd (BN train)"] - med["net fwd+bwd (BN eval)"]
    print(f"| rest of the step (fusion across parts) | {rest:.3f} | {100 * rest / total:.0f} % | |")
    print(f"| BatchNorm batch statistics (train - eval) | {bn:.3f} | {100 * bn / total:.0f} % | |")


if __name__ == "__main__":
    main()
