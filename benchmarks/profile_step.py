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

``--trace N``: N more steps under ``jax.profiler``; XLA:CPU records one event per executed
HLO instruction (its "thunk": a convolution, a matrix product, a fusion), and each is classed by
the compiled step's HLO text: convolutions, matrix products (cpu_conv's per-tap products and its
1x1 convolutions), reductions (BatchNorm statistics and their gradients, the loss), data
movement (copies, transposes, pads, slices, concatenations) and elementwise fusions, and by where
in the program it comes from (a BatchNorm module: ``bn*``, ``*_bn``; the rest of the
network; the loss and the optimizer; read from the instructions' ``op_name`` metadata, a
fusion counted as BatchNorm where any of its parts is).  Prints seconds per step for each
class and the 15 costliest instructions.
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import os
import pathlib
import platform
import re
import statistics
import tempfile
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


_INSTR = re.compile(r"^\s*(?:ROOT )?%(\S+) = (\S+?(?:\{[^}]*\})?) ([\w-]+)\((.*)$")
_BN = re.compile(r"^(bn\w*|\w*_bn|BatchNorm\w*)$")  # the networks' BatchNorm module names
_MOVE = {"copy", "transpose", "pad", "slice", "concatenate", "dynamic-slice",
         "dynamic-update-slice", "reverse", "bitcast", "broadcast", "reshape", "parameter",
         "constant", "tuple", "get-tuple-element", "iota"}


def hlo_instructions(text: str) -> dict:
    """{instruction name: (class, where, shape)} of a compiled module's HLO text."""
    comps, cur, instrs = {}, None, {}
    for line in text.splitlines():
        m = re.match(r"^(?:ENTRY )?%(\S+) .*\{$", line)
        if m and not line.startswith(" "):
            cur = comps.setdefault(m.group(1), [])
            continue
        m = _INSTR.match(line)
        if m and cur is not None:
            name, shape, op, rest = m.groups()
            calls = re.findall(r"calls=%([\w.-]+)", rest)
            names = re.findall(r'op_name="([^"]*)"', rest)
            cur.append((op, calls, names))
            instrs[name] = (op, calls, names, shape)

    def ops_of(comp, seen=()):
        out, names = set(), []
        for op, calls, nm in comps.get(comp, []):
            out.add(op)
            names += nm
            for c in calls:
                if c not in seen:
                    o, n = ops_of(c, seen + (c,))
                    out |= o
                    names += n
        return out, names

    table = {}
    for name, (op, calls, names, shape) in instrs.items():
        ops, inner = {op}, list(names)
        for c in calls:
            o, n = ops_of(c)
            ops |= o
            inner += n
        if "convolution" in ops:
            cls = "convolution"
        elif "dot" in ops:
            cls = "matrix product"
        elif "reduce" in ops or "reduce-window" in ops:
            cls = "reduction"
        elif ops - {"fusion"} <= _MOVE:
            cls = "data movement"
        else:
            cls = "elementwise"
        segments = {seg for n in inner for seg in n.split("/")}
        if any(_BN.search(seg) for seg in segments):
            where = "BatchNorm"
        elif any("ZebraPoseNet" in n for n in inner):
            where = "network (not BatchNorm)"
        elif inner:
            where = "loss, optimizer, step"
        else:
            where = "(no metadata)"
        table[name] = (cls, where, shape)
    return table


def trace_step(compiled, args, n: int) -> tuple[dict, float]:
    """{instruction name: total seconds per step} of ``n`` runs under the profiler, and the
    wall time per step."""
    with tempfile.TemporaryDirectory() as d:
        jax.profiler.start_trace(d)
        t0 = time.perf_counter()
        for _ in range(n):
            jax.block_until_ready(compiled(*args))
        wall = (time.perf_counter() - t0) / n
        jax.profiler.stop_trace()
        (path,) = glob.glob(os.path.join(d, "**", "*.trace.json.gz"), recursive=True)
        with gzip.open(path) as f:
            events = json.load(f)["traceEvents"]
    per = collections.Counter()
    for e in events:
        if e.get("ph") == "X":
            per[e["name"]] += e.get("dur", 0.0) * 1e-6 / n
    return per, wall


def print_trace(compiled, args, n: int) -> None:
    table = hlo_instructions(compiled.as_text())
    per, wall = trace_step(compiled, args, n)
    rows = [(name, t) + table[name] for name, t in per.items() if name in table]
    total = sum(r[1] for r in rows)
    print(f"\n### The step's executed HLO instructions ({n} traced steps, {wall:.2f} s per step "
          f"wall; instruction time summed {total:.2f} s: instructions may overlap on the "
          "cores)\n")
    by = collections.defaultdict(float)
    for _, t, cls, where, _ in rows:
        by[(cls, where)] += t
    print("| class | where | s per step | share of instruction time |")
    print("|---|---|---|---|")
    for (cls, where), t in sorted(by.items(), key=lambda kv: -kv[1]):
        print(f"| {cls} | {where} | {t:.3f} | {100 * t / total:.1f} % |")
    print("\n| instruction | class | where | shape | s per step |")
    print("|---|---|---|---|---|")
    for name, t, cls, where, shape in sorted(rows, key=lambda r: -r[1])[:15]:
        print(f"| {name} | {cls} | {where} | {shape.split('{')[0]} | {t:.3f} |")


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--config", default="ycbv", help="experiment name in experiments/")
    p.add_argument("--batch", type=int, default=4)
    p.add_argument("--reps", type=int, default=3)
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE")
    p.add_argument("--trace", type=int, default=0, metavar="N",
                   help="also trace N steps and class the time of every HLO instruction")
    p.add_argument("--only-trace", action="store_true", help="skip the parts' timing")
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
    if args.only_trace:
        parts = {"step": parts["step"]}
    compiled, t_compile = {}, {}
    for name, (fn, a) in parts.items():
        t0 = time.perf_counter()
        compiled[name] = fn.lower(*a).compile()
        jax.block_until_ready(compiled[name](*a))  # warm-up
        t_compile[name] = time.perf_counter() - t0
    reps = 0 if args.only_trace else args.reps  # --only-trace: the trace times the step
    times = {name: [] for name in parts}
    for _ in range(reps):
        for name, (_, a) in parts.items():
            t0 = time.perf_counter()
            jax.block_until_ready(compiled[name](*a))
            times[name].append(time.perf_counter() - t0)
    cost = compiled["step"].cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    n_params = sum(int(np.prod(v.shape)) for v in jax.tree.leaves(state.params))
    dev = jax.devices()[0]
    print(f"config {args.config} ({' '.join(args.set) or 'as is'}): input {cfg.input_size}, "
          f"encoder {cfg.net.encoder}, {cfg.net.bits} bits, conv_impl {cfg.net.conv_impl}, batch "
          f"{args.batch}, {n_params / 1e6:.1f} M params; {dev.platform}, {platform.machine()}, "
          f"{os.cpu_count()} cores, jax {jax.__version__}; "
          f"{f'medians of {reps} interleaved reps' if reps else 'parts not timed (--only-trace)'}"
          f".  XLA cost analysis of the step: {cost.get('flops', float('nan')) / 1e9:.1f} "
          f"GFLOP, {cost.get('bytes accessed', float('nan')) / 2**30:.2f} GiB accessed.")
    if args.trace:
        print_trace(compiled["step"], parts["step"][1], args.trace)
    if args.only_trace:
        return
    med = {n: statistics.median(t) for n, t in times.items()}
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
