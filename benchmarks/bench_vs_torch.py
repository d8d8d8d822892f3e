"""zebrajax (XLA:CPU, plain convs and ``zebrajax.model.cpu_conv``) vs the PyTorch twin, same CPU.

    python benchmarks/bench_vs_torch.py                                # both sizes, train + fwd
    python benchmarks/bench_vs_torch.py --sizes quickstart --steps 10
    python benchmarks/bench_vs_torch.py --sizes paper --steps 2
    python benchmarks/bench_vs_torch.py --layers --sizes quickstart    # per conv shape
    python benchmarks/bench_vs_torch.py --layers --sizes paper --reps 2

Sizes: ``quickstart`` = experiments/quickstart.py (64 px, width 16, blocks 1-1-1-1, decoder 32,
8 bits) at its batch 16; ``paper`` = experiments/ycbv.py (256 px, width 64, blocks 3-4-6-3,
16 bits) at batch 4 (``--batch-quickstart`` / ``--batch-paper`` change them); ``lite0`` =
experiments/lmo_real.py (the CPU CAD-only recipe) with its encoder, EfficientNet-Lite0, at
its batch (``--batch-lite0``; PyTorch twin ``tests/torch_twin.py: LiteZebraNet``).  ``--set
key=value`` overrides config fields of every size (e.g. ``input_size=128``).

``--layers`` also times the depthwise convolutions of the EfficientNet encoders: XLA's grouped
convolution, zebrajax's tap sum (``efficientnet.DepthwiseConv(impl="cpu")``, what
``conv_impl = "cpu"`` uses) and PyTorch's (``groups = C``).

Whole-network mode: the jitted zebrajax train step (``zebrajax.training.step.train_step``: network,
loss, Adam) with XLA's convolutions and with ``cpu_conv`` swapped in, the PyTorch twin
(``tests/torch_twin.py``; decoder narrowed to ``net.decoder_width``) trained with Adam on L1(sigmoid(mask))
+ 3 x BCE-with-logits(codes masked by the predicted mask) (the zebrajax loss without the
histogram weights; close enough for timing), and the forward passes (eval mode).  The three
variants run interleaved (A, B, C, A, B, C, ...) in one process; medians; ratios.

``--layers``: for every distinct convolution of the network (input shape, kernel, stride,
dilation, Cin, Cout), the median time of the forward, the input gradient and the kernel gradient
in XLA (autodiff of ``lax.conv_general_dilated`` / ``lax.conv_transpose``), in ``cpu_conv`` and
in PyTorch (``aten.convolution_backward`` with one output each); interleaved, medians.

The two zebrajax variants are the config's ``net.conv_impl = "xla"`` (XLA's own convolutions)
and ``"cpu"`` (:mod:`zebrajax.model.cpu_conv`; what ``"auto"``, the default, picks on a CPU).
PyTorch runs with ``torch.set_num_threads(--torch-threads)`` (default 2).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import statistics
import subprocess
import sys
import time
from functools import partial

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], np.float32)  # == zebrajax.model.network's
IMAGENET_STD = np.array([0.229, 0.224, 0.225], np.float32)


# --------------------------------------------------------------------------------------------
# The PyTorch side runs in a child process that never imports JAX.  Measured: once XLA has
# compiled the network in a process, PyTorch's 2-thread (OpenMP) operations in that process
# become 10-50x slower (a 0.2 ms conv takes ~30 ms; 1 thread is unaffected), which would make
# an in-process comparison meaningless.  The child runs one operation per request, so the
# two sides still alternate (A, B, A, B, ...); it reports its own time.  The child runs with
# OMP_WAIT_POLICY=PASSIVE (--omp-wait-policy): on this shared 2-core VM, with another job using
# the cores, libgomp's default spin-waiting made a quick-start PyTorch step vary between 0.07 s
# and 4 s; PASSIVE gave a steady 0.16 s (1 thread: 0.11 s).
# --------------------------------------------------------------------------------------------


def random_batch_np(input_size, bits, B, seed=0):
    S, s = input_size, input_size // 2
    rng = np.random.default_rng(seed)
    return {
        "image": rng.integers(0, 255, (B, S, S, 3), np.uint8),
        "mask": (rng.random((B, s, s)) < 0.3).astype(np.float32),
        "full_mask": (rng.random((B, s, s)) < 0.4).astype(np.float32),
        "codes": rng.integers(-1, 2**bits, (B, s, s)).astype(np.int32),
    }


def torch_worker():
    import torch

    spec = json.loads(sys.argv[sys.argv.index("--torch-worker") + 1])
    torch.set_num_threads(int(spec["threads"]))
    sys.path.insert(0, str(ROOT / "tests"))
    ops = {}
    out = sys.stdout
    for line in sys.stdin:
        req = json.loads(line)
        if req["cmd"] == "net":
            ops.update(_torch_net_ops(req))
            reply = {"threads": torch.get_num_threads(), "version": torch.__version__}
        elif req["cmd"] == "layer":
            ops.update(_torch_layer_ops(req))
            reply = {}
        elif req["cmd"] == "clear":
            ops.clear()
            reply = {}
        else:
            fn = ops[req["cmd"]]
            t0 = time.perf_counter()
            fn()
            reply = {"s": time.perf_counter() - t0}
        out.write(json.dumps(reply) + "\n")
        out.flush()


def _torch_net_ops(req):
    import torch
    import torch.nn.functional as F
    import torch_twin

    w, bits, blocks, dw = req["width"], req["bits"], tuple(req["blocks"]), req["decoder_width"]
    if req.get("encoder", "resnet34") == "efficientnet_lite0":
        net = torch_twin.LiteZebraNet(bits, w, dw, req.get("tail", "new"),
                                      req.get("tail_stages", 4))
    else:
        net = torch_twin.BinaryCodeNet(bits, w, blocks)
    if req.get("encoder", "resnet34") == "resnet34" and dw != 4 * w:  # narrower decoder
        a = net.net.aspp
        a.upsample_1 = torch_twin._upsample(4 * w, dw)
        a.upsample_2 = torch_twin._upsample(dw + w, dw)
        a.conv_1x1_4 = torch.nn.Conv2d(dw + w, 1 + bits, 1)
    fmt = torch.channels_last if req["channels_last"] else torch.contiguous_format
    net = net.to(memory_format=fmt)
    opt = torch.optim.Adam(net.parameters(), lr=2e-4)
    b = random_batch_np(req["input_size"], bits, req["batch"])
    mean = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
    x = ((torch.from_numpy(b["image"]).permute(0, 3, 1, 2).float() / 255.0 - mean) / std
         ).contiguous(memory_format=fmt)
    m = torch.from_numpy(b["mask"])
    codes = torch.from_numpy(b["codes"]).clamp(min=0)
    shifts = torch.arange(bits - 1, -1, -1)
    g = ((codes[..., None] >> shifts) & 1).float().permute(0, 3, 1, 2)  # (B, bits, s, s), MSB 1st

    def step():
        net.train()
        opt.zero_grad(set_to_none=True)
        mask, zc = net(x)
        prob = torch.sigmoid(mask[:, 0])
        pred = (prob > 0.5).float().detach()
        code_loss = F.binary_cross_entropy_with_logits(zc * pred[:, None], g)
        loss = 3.0 * code_loss + torch.mean(torch.abs(prob - m))
        loss.backward()
        opt.step()

    def fwd():
        net.eval()
        with torch.no_grad():
            net(x)

    return {"step": step, "fwd": fwd}


def _torch_layer_ops(req):
    import torch
    import torch.nn.functional as F

    kind, stride, dil, pad = req["kind"], req["stride"], req["dil"], req["pad"]
    rng = np.random.default_rng(0)
    x = torch.from_numpy(rng.standard_normal(req["x_nchw"], np.float32))
    g = torch.from_numpy(rng.standard_normal(req["y_nchw"], np.float32))
    w = torch.from_numpy(rng.standard_normal(req["w_torch"], np.float32))
    kk = req["w_torch"][2]
    groups = req["w_torch"][0] if kind == "dw" else 1
    if kind == "dw" or (kind == "conv" and any(lo != hi for lo, hi in pad)):
        # explicit (maybe asymmetric: TF "SAME") pads, then the convolution, as the twin does
        pads = [req["pad"][1][0], req["pad"][1][1], req["pad"][0][0], req["pad"][0][1]]
        x = F.pad(x, pads)
        padding, out_pad, transposed = [0, 0], [0, 0], False
        fwd = lambda: F.conv2d(x, w, None, stride, 0, dil, groups)  # noqa: E731
    elif kind == "conv":
        assert all(lo == hi for lo, hi in pad), pad
        padding, out_pad, transposed = [lo for lo, _ in pad], [0, 0], False
        fwd = lambda: F.conv2d(x, w, None, stride, padding, dil)  # noqa: E731
    else:  # flax HW(features)(in) + transpose_kernel == ConvTranspose2d weight (in, out, kh, kw)
        padding = [kk - 1 - lo for lo, _ in pad]
        out_pad = [hi - lo for lo, hi in pad]
        transposed = True
        fwd = lambda: F.conv_transpose2d(x, w, None, stride, padding, out_pad, 1, dil)  # noqa
    with torch.no_grad():
        assert tuple(fwd().shape) == tuple(g.shape), (fwd().shape, g.shape)

    def grad(mask):
        return lambda: torch.ops.aten.convolution_backward(
            g, x, w, None, list(stride), padding, list(dil), transposed, out_pad, groups, mask)

    def no_grad(f):
        def run():
            with torch.no_grad():
                f()
        return run

    return {"fwd": no_grad(fwd), "dx": no_grad(grad([True, False, False])),
            "dw": no_grad(grad([False, True, False]))}


class TorchWorker:
    """The child process; ``run(op)`` -> seconds."""

    def __init__(self, threads, omp_wait_policy="PASSIVE"):
        env = dict(os.environ)
        if omp_wait_policy:
            env["OMP_WAIT_POLICY"] = omp_wait_policy
        self.proc = subprocess.Popen(
            [sys.executable, __file__, "--torch-worker", json.dumps({"threads": threads})],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, bufsize=1, env=env)

    def call(self, **req):
        self.proc.stdin.write(json.dumps(req) + "\n")
        self.proc.stdin.flush()
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError("the PyTorch worker died")
        return json.loads(line)

    def runner(self, op):
        return lambda: self.call(cmd=op)["s"]

    def close(self):
        self.proc.stdin.close()
        self.proc.wait()


def torch_available() -> bool:
    try:
        import importlib.util

        return importlib.util.find_spec("torch") is not None
    except Exception:  # pragma: no cover
        return False


if __name__ == "__main__" and "--torch-worker" in sys.argv:
    torch_worker()
    sys.exit(0)

import flax.linen as nn  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
from jax import lax  # noqa: E402

sys.path.insert(0, str(ROOT))

from zebrajax import config  # noqa: E402
from zebrajax.model import cpu_conv, efficientnet, network  # noqa: E402
from zebrajax.model.losses import LossConfig  # noqa: E402
from zebrajax.training import state as train_state  # noqa: E402
from zebrajax.training.step import train_step  # noqa: E402

SIZES = {"quickstart": "quickstart", "paper": "ycbv", "lite0": "lmo_real"}
SIZE_OVERRIDES = {"lite0": ["net.encoder=efficientnet_lite0"]}
EXTRA_OVERRIDES: list[str] = []  # --set
NHWC = ("NHWC", "HWIO", "NHWC")


def median(xs):
    return statistics.median(xs) if xs else float("nan")


def interleave(fns: dict, reps: int, warmup: int = 1) -> dict:
    """{name: median seconds} of fns (each returns when done), run A, B, C, A, B, C, ..."""
    for f in fns.values():
        for _ in range(warmup):
            f()
    times = {k: [] for k in fns}
    for _ in range(reps):
        for k, f in fns.items():
            t0 = time.perf_counter()
            own = f()
            t = time.perf_counter() - t0
            times[k].append(own if isinstance(own, float) else t)
    return {k: median(v) for k, v in times.items()}


def load_cfg(size: str, impl: str = "auto"):
    return config.load(str(ROOT / "experiments" / f"{SIZES[size]}.py"),
                       SIZE_OVERRIDES.get(size, []) + EXTRA_OVERRIDES + [f"net.conv_impl={impl}"])


# --------------------------------------------------------------------------------------------
# Whole network.
# --------------------------------------------------------------------------------------------


def random_batch(cfg, B, seed=0):
    return random_batch_np(cfg.input_size, int(cfg.net.bits), B, seed)


def jax_runners(cfg, batch_np, impl):
    """The train step and forward with ``net.conv_impl = impl`` ("xla" or "cpu"; "cpu-nosplit":
    cpu_conv without its batch chunks for large tensors, ``SPLIT_BYTES = 0``, as before them)."""
    nosplit = impl == "cpu-nosplit"
    impl = "cpu" if nosplit else impl
    cfg = config.restore({**cfg.to_dict(), "net": {**cfg.net, "conv_impl": impl}})
    tx = train_state.make_optimizer(cfg)
    net = network.make_net(cfg)
    loss_cfg = LossConfig.from_config(cfg)
    state = jax.jit(partial(train_state.create, cfg, tx=tx))(jax.random.key(0))
    batch = {k: jnp.asarray(v) for k, v in batch_np.items()}
    step = jax.jit(partial(train_step, net=net, loss_cfg=loss_cfg, tx=tx, bgr=False))
    fwd = jax.jit(lambda v, x: net.apply(v, x, train=False))
    x = network.normalize_images(batch["image"])
    t0 = time.perf_counter()
    split = cpu_conv.SPLIT_BYTES
    cpu_conv.SPLIT_BYTES = 0 if nosplit else split  # read while tracing
    try:
        step_c = step.lower(state, batch).compile()
        fwd_c = fwd.lower({"params": state.params, "batch_stats": state.batch_stats}, x).compile()
    finally:
        cpu_conv.SPLIT_BYTES = split
    t_compile = time.perf_counter() - t0
    box = {"state": state}

    def run_step():
        box["state"], metrics, _ = step_c(box["state"], batch)
        jax.block_until_ready(metrics["loss"])

    v = {"params": state.params, "batch_stats": state.batch_stats}

    def run_fwd():
        jax.block_until_ready(fwd_c(v, x))

    return run_step, run_fwd, t_compile


def torch_runners(worker, cfg, B, channels_last=False):
    info = worker.call(cmd="net", width=int(cfg.net.base_width), bits=int(cfg.net.bits),
                       blocks=[int(b) for b in cfg.net.blocks],
                       decoder_width=int(cfg.net.decoder_width) or 4 * int(cfg.net.base_width),
                       input_size=int(cfg.input_size), batch=B, channels_last=channels_last,
                       encoder=cfg.net.encoder, tail=cfg.net.tail,
                       tail_stages=int(cfg.net.tail_stages))
    return worker.runner("step"), worker.runner("fwd"), info


def fmt(v, d=2):
    return "-" if v is None or v != v else f"{v:.{d}f}"


def bench_network(size, B, steps, worker, channels_last, impls=("xla", "cpu")):
    do_torch = worker is not None
    cfg = load_cfg(size)
    batch = random_batch(cfg, B)
    print(f"\n### {size}: {cfg.net.encoder} (tail {cfg.net.tail}, {cfg.net.tail_stages} "
          f"stages), input {cfg.input_size}, "
          f"width {cfg.net.base_width}, blocks "
          f"{tuple(cfg.net.blocks)}, decoder {cfg.net.decoder_width or 4 * cfg.net.base_width}, "
          f"{cfg.net.bits} bits, batch {B}, {steps} timed steps (median, interleaved)\n", flush=True)
    steps_fns, fwd_fns, compile_s = {}, {}, {}
    for impl in impls:
        s, f, c = jax_runners(cfg, batch, impl)
        steps_fns[f"jax_{impl}"], fwd_fns[f"jax_{impl}"], compile_s[impl] = s, f, c
    if do_torch:
        s, f, info = torch_runners(worker, cfg, B, channels_last)
        steps_fns["torch"], fwd_fns["torch"] = s, f
    t_step = interleave(steps_fns, steps)
    t_fwd = interleave(fwd_fns, max(steps, 3))
    ips = {k: B / v for k, v in t_step.items()}
    fps = {k: B / v for k, v in t_fwd.items()}
    print("| variant | train img/s | train step s | forward img/s | compile s |")
    print("|---|---|---|---|---|")
    names = {"jax_xla": "zebrajax, XLA convs", "jax_cpu": "zebrajax, cpu_conv",
             "jax_cpu-nosplit": "zebrajax, cpu_conv without batch chunks",
             "torch": f"PyTorch twin ({info['threads']} threads"
                      f"{', channels_last' if channels_last else ''})" if do_torch else ""}
    for k in steps_fns:
        c = compile_s.get(k[4:]) if k.startswith("jax") else None
        print(f"| {names[k]} | {fmt(ips[k])} | {fmt(t_step[k], 3)} | {fmt(fps[k])} | "
              f"{fmt(c, 1)} |")
    print()
    for label, rate, bold in (("train", ips, "**"), ("forward", fps, "")):
        parts = []
        if "jax_xla" in rate and "jax_cpu" in rate:
            parts.append(f"cpu_conv / XLA = {bold}{rate['jax_cpu'] / rate['jax_xla']:.2f}x{bold}")
        if "jax_cpu-nosplit" in rate and "jax_cpu" in rate:
            parts.append(f"cpu_conv / without batch chunks = "
                         f"{rate['jax_cpu'] / rate['jax_cpu-nosplit']:.2f}x")
        if do_torch:
            for k in rate:
                if k.startswith("jax"):
                    parts.append(f"{names[k]} / PyTorch = "
                                 f"{bold if k == 'jax_cpu' else ''}{rate[k] / rate['torch']:.2f}x"
                                 f"{bold if k == 'jax_cpu' else ''}")
        print(f"- {label}: " + "; ".join(parts))
    sys.stdout.flush()


# --------------------------------------------------------------------------------------------
# Per-layer mode.
# --------------------------------------------------------------------------------------------


def conv_shapes(cfg):
    """[(kind, (H, W, Cin), Cout, k, stride, dilation, padding, count)] of the network."""
    net = network.make_net(cfg)
    S = cfg.input_size
    seen = {}

    def icpt(next_fun, args, kwargs, context):
        m = context.module
        if context.method_name == "__call__" and isinstance(m, efficientnet.DepthwiseConv):
            x = args[0]
            k = (m.kernel, m.kernel)
            pad = tuple(tuple(int(a) for a in p) for p in m.padding)
            key = ("dw", tuple(x.shape[1:]), int(m.features), k, (m.stride,) * 2,
                   (m.dilation,) * 2, pad)
            seen[key] = seen.get(key, 0) + 1
        elif context.method_name == "__call__" and isinstance(m, (nn.Conv, nn.ConvTranspose)):
            x = args[0]
            k = tuple(m.kernel_size)
            nd = len(k)
            strides = cpu_conv._pairs(m.strides, nd)
            dil = cpu_conv._pairs(m.kernel_dilation, nd)
            pad = nn.linear.canonicalize_padding(m.padding, nd)
            if isinstance(pad, str):
                ke = [d * (kk - 1) + 1 for d, kk in zip(dil, k)]
                pad = lax.padtype_to_pads(x.shape[1:3], ke, strides, pad)
            pad = tuple(tuple(int(a) for a in p) for p in pad)
            kind = "convT" if isinstance(m, nn.ConvTranspose) else "conv"
            key = (kind, tuple(x.shape[1:]), int(m.features), k, strides, dil, pad)
            seen[key] = seen.get(key, 0) + 1
        return next_fun(*args, **kwargs)

    with nn.intercept_methods(icpt):
        jax.eval_shape(lambda: net.init(jax.random.key(0), jnp.zeros((1, S, S, 3)), train=False))
    return [k + (n,) for k, n in seen.items()]


def _dw_fn(stride, dil, pad, impl):
    """The depthwise convolution as zebrajax computes it (kernel (k, k, 1, C))."""
    def f(x, k):
        mod = efficientnet.DepthwiseConv(x.shape[-1], k.shape[0], stride[0], dil[0], pad,
                                         impl=impl)
        return mod.apply({"params": {"kernel": k}}, x)
    return f


def _jax_layer_fns(kind, x, k, stride, dil, pad, g, impl):
    if kind == "dw":
        f = _dw_fn(stride, dil, pad, impl)
    elif kind == "conv":
        conv = lax.conv_general_dilated if impl == "xla" else cpu_conv.conv_general_dilated
        f = lambda x, k: conv(x, k, stride, pad, rhs_dilation=dil,  # noqa: E731
                              dimension_numbers=NHWC)
    else:
        convt = lax.conv_transpose if impl == "xla" else cpu_conv.conv_transpose
        f = lambda x, k: convt(x, k, stride, pad, rhs_dilation=dil,  # noqa: E731
                               transpose_kernel=True)
    fwd = jax.jit(f)
    dx = jax.jit(lambda x, k, g: jax.vjp(f, x, k)[1](g)[0])
    dk = jax.jit(lambda x, k, g: jax.vjp(f, x, k)[1](g)[1])
    return {"fwd": lambda: jax.block_until_ready(fwd(x, k)),
            "dx": lambda: jax.block_until_ready(dx(x, k, g)),
            "dw": lambda: jax.block_until_ready(dk(x, k, g))}


def bench_layers(size, B, reps, worker, torch_threads, impls=("xla", "cpu")):
    do_torch = worker is not None
    cfg = load_cfg(size)
    shapes = conv_shapes(cfg)
    print(f"\n### {size} convolutions, batch {B}: median ms over {reps} interleaved reps "
          f"(XLA = autodiff of lax; cpu = zebrajax.cpu_conv; torch = aten, "
          f"{torch_threads if do_torch else 0} threads, own process)\n")
    cols = ["fwd", "dx", "dw"]
    shown = tuple(impls) + (("torch",) if do_torch else ())
    head = "| layer (n) | GFLOP fwd | " + " | ".join(
        f"{c} {'XLA' if i == 'xla' else i}" for c in cols for i in shown) + " | " + " | ".join(
        f"share of {'XLA' if i == 'xla' else i} total" for i in impls) + " |"
    print(head)
    print("|" + "---|" * (head.count("|") - 1))
    rng = np.random.default_rng(0)
    tot = {impl: {c: 0.0 for c in cols} for impl in ("xla", "cpu", "torch")}
    rows = []
    for kind, (H, W, cin), cout, k, stride, dil, pad, n in shapes:
        x = rng.standard_normal((B, H, W, cin), np.float32)
        if kind == "dw":
            kshape = k + (1, cout)
        elif kind == "conv":
            kshape = k + (cin, cout)
        else:
            kshape = k + (cout, cin)
        kern = (rng.standard_normal(kshape) / np.sqrt(np.prod(kshape[:3]))).astype(np.float32)
        y = jax.eval_shape(
            _dw_fn(stride, dil, pad, "xla") if kind == "dw"
            else (lambda x, k: lax.conv_general_dilated(x, k, stride, pad, rhs_dilation=dil,
                                                        dimension_numbers=NHWC))
            if kind == "conv"
            else (lambda x, k: lax.conv_transpose(x, k, stride, pad, rhs_dilation=dil,
                                                  transpose_kernel=True)),
            jnp.asarray(x), jnp.asarray(kern))
        g = rng.standard_normal(y.shape, np.float32)
        fns = {}
        for impl in impls:
            for c, f in _jax_layer_fns(kind, jnp.asarray(x), jnp.asarray(kern), stride, dil, pad,
                                       jnp.asarray(g), impl).items():
                fns[(impl, c)] = f
        if do_torch:
            worker.call(cmd="clear")
            worker.call(cmd="layer", kind=kind, stride=list(stride), dil=list(dil),
                        pad=[list(q) for q in pad], x_nchw=[B, cin, H, W],
                        y_nchw=[y.shape[0], y.shape[3], y.shape[1], y.shape[2]],
                        w_torch=[kshape[3], kshape[2], kshape[0], kshape[1]])
            for c in ("fwd", "dx", "dw"):
                fns[("torch", c)] = worker.runner(c)
        t = interleave(fns, reps)
        if kind == "dw":
            macs = np.prod(y.shape) * np.prod(kshape[:2])
        elif kind == "conv":
            macs = np.prod(y.shape) * np.prod(kshape[:2]) * cin
        else:
            macs = np.prod(x.shape) * np.prod(kshape[:2]) * cout
        gflop = 2 * macs / 1e9
        for (impl, c), v in t.items():
            tot[impl][c] += n * v
        name = (f"{kind} {H}x{W}x{cin}->{cout} k{k[0]} s{stride[0]} d{dil[0]}")
        rows.append((name, n, gflop, t))
    total = {i: sum(tot[i].values()) for i in impls}
    for name, n, gflop, t in rows:
        cells = []
        for c in cols:
            for impl in shown:
                cells.append(fmt(1e3 * t.get((impl, c), float("nan")), 1))
        shares = [f"{100 * n * sum(t[(i, c)] for c in cols) / total[i]:.1f} %" for i in impls]
        print(f"| {name} ({n}) | {gflop:.3f} | " + " | ".join(cells) + " | "
              + " | ".join(shares) + " |")
    print()
    print("Sum over the network's convolutions (each shape x its count), ms:\n")
    print("| impl | fwd | dx | dw | total |")
    print("|---|---|---|---|---|")
    for impl in shown:
        d = tot[impl]
        print(f"| {impl} | {1e3 * d['fwd']:.1f} | {1e3 * d['dx']:.1f} | {1e3 * d['dw']:.1f} | "
              f"{1e3 * sum(d.values()):.1f} |")
    if "xla" in total and "cpu" in total:
        print(f"\nconv fwd+bwd: cpu / XLA time = {total['cpu'] / total['xla']:.2f}")
    sys.stdout.flush()


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sizes", default="quickstart,paper")
    p.add_argument("--steps", type=int, default=0,
                   help="timed train steps per variant (default 10 quickstart, 2 paper)")
    p.add_argument("--layers", action="store_true", help="per-convolution breakdown instead")
    p.add_argument("--reps", type=int, default=0,
                   help="--layers repetitions (default 5 quickstart, 2 paper)")
    p.add_argument("--batch-quickstart", type=int, default=16)
    p.add_argument("--batch-paper", type=int, default=4)
    p.add_argument("--batch-lite0", type=int, default=16)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="config override for every size (repeatable)")
    p.add_argument("--impls", default="xla,cpu",
                   help="the JAX implementations timed: xla, cpu, cpu-nosplit (network mode), "
                        "comma-separated; without xla the paper size skips XLA's 67 s step")
    p.add_argument("--torch-threads", type=int, default=2)
    p.add_argument("--channels-last", action="store_true", help="PyTorch in channels_last")
    p.add_argument("--no-torch", action="store_true")
    p.add_argument("--omp-wait-policy", default="PASSIVE",
                   help="OMP_WAIT_POLICY of the PyTorch process ('' = libgomp's default)")
    args = p.parse_args()
    EXTRA_OVERRIDES.extend(args.set)
    worker = None
    if args.no_torch:
        print("--no-torch: skipping the PyTorch columns")
    elif not torch_available():
        print("PyTorch is not importable: skipping the PyTorch columns")
    else:
        worker = TorchWorker(args.torch_threads, args.omp_wait_policy)
    dev = jax.devices()[0]
    print(f"jax {jax.__version__} on {dev.platform} ({platform.machine()}, {os.cpu_count()} "
          f"cores); XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}; PyTorch in a child process, "
          f"{args.torch_threads} threads, OMP_WAIT_POLICY={args.omp_wait_policy!r}; load "
          f"average {os.getloadavg()[0]:.1f}")
    for size in args.sizes.split(","):
        B = {"quickstart": args.batch_quickstart, "lite0": args.batch_lite0}.get(
            size, args.batch_paper)
        if args.layers:
            reps = args.reps or (2 if size == "paper" else 5)
            bench_layers(size, B, reps, worker, args.torch_threads,
                         tuple(args.impls.split(",")))
        else:
            steps = args.steps or (2 if size == "paper" else 10)
            bench_network(size, B, steps, worker, args.channels_last,
                          tuple(args.impls.split(",")))
    if worker is not None:
        worker.close()


if __name__ == "__main__":
    main()
