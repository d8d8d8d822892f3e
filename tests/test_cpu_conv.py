"""zebrajax.cpu_conv computes what lax.conv_general_dilated / lax.conv_transpose and their
autodiff compute, on every convolution of the quick-start and paper networks.

Shapes are read from the Flax networks themselves (``nn.intercept_methods`` on every
``nn.Conv`` / ``nn.ConvTranspose`` call).  The quick-start network's shapes run as they are
(batch 2, real channels and maps: its ASPP rates 12 and 18 exceed the 8x8 map); the paper
network's run at batch 2 with 1/8 of the channels and maps of at most 32x32 (its 32x32 ASPP map
and dilations are kept).  Every case: forward, input gradient and kernel gradient for a random
cotangent, with the "auto" implementation choice and with the matrix-product / col2im backward
forced, in float32 (max error <= 1e-5 x max |reference|), and for the quick-start shapes in
float64 as well (<= 1e-12: the same sums, only the order of the float additions differs).
"""

from __future__ import annotations

import functools

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax

from zebrajax import config
from zebrajax.model import cpu_conv
from zebrajax.model import network as model

NHWC = ("NHWC", "HWIO", "NHWC")
EXPERIMENTS = {"quickstart": "experiments/quickstart.py", "paper": "experiments/ycbv.py"}


def _network_convs(size: str):
    """{(kind, (H, W, Cin), Cout, k, strides, dilation, padding)} of the network."""
    import pathlib

    root = pathlib.Path(__file__).resolve().parents[1]
    cfg = config.load(str(root / EXPERIMENTS[size]))
    net = model.make_net(cfg)
    S = cfg.input_size
    seen = set()

    def icpt(next_fun, args, kwargs, context):
        m = context.module
        if context.method_name == "__call__" and isinstance(m, (nn.Conv, nn.ConvTranspose)):
            x = args[0]
            k = tuple(m.kernel_size)
            strides = cpu_conv._pairs(m.strides)
            dil = cpu_conv._pairs(m.kernel_dilation)
            pad = nn.linear.canonicalize_padding(m.padding, 2)
            if isinstance(pad, str):
                ke = [d * (kk - 1) + 1 for d, kk in zip(dil, k)]
                pad = lax.padtype_to_pads(x.shape[1:3], ke, strides, pad)
            pad = tuple(tuple(int(a) for a in p) for p in pad)
            kind = "convT" if isinstance(m, nn.ConvTranspose) else "conv"
            seen.add((kind, tuple(x.shape[1:]), int(m.features), k, strides, dil, pad))
        return next_fun(*args, **kwargs)

    with nn.intercept_methods(icpt):
        jax.eval_shape(lambda: net.init(jax.random.key(0), jnp.zeros((1, S, S, 3)), train=False))
    return sorted(seen)


def _reduced(case):
    """A paper-network case at 1/8 of the channels and maps of at most 32 (same geometry)."""
    kind, (H, W, cin), cout, k, strides, dil, pad = case
    cin = cin if cin <= 3 else cin // 8
    cout = max(cout // 8, 2)
    if H > 32:
        pad = tuple(pad)  # stride-2 / dilation-1 layers: 16 keeps every tap pattern
        H = W = 16
    return kind, (H, W, cin), cout, k, strides, dil, pad


QUICK = _network_convs("quickstart")
PAPER = [_reduced(c) for c in _network_convs("paper")]
CASES = ([pytest.param(c, id="quick-" + "-".join(map(str, c[:2] + c[2:6]))) for c in QUICK]
         + [pytest.param(c, id="paper-" + "-".join(map(str, c[:2] + c[2:6]))) for c in PAPER])


def test_the_cases_cover_the_interesting_shapes():
    flat = QUICK + PAPER
    assert any(c[3] == (7, 7) and c[4] == (2, 2) for c in flat)  # the stem
    assert any(c[3] == (1, 1) and c[4] == (2, 2) for c in flat)  # strided 1x1 projection
    assert any(c[3] == (3, 3) and c[4] == (2, 2) and c[0] == "conv" for c in flat)
    assert {d[0] for c in flat for d in [c[5]]} >= {1, 2, 4, 6, 12, 18}
    assert any(c[0] == "convT" for c in flat)
    # ASPP rates beyond the quick-start network's 8x8 map: taps in the padding only.
    assert any(c[5][0] > c[1][0] for c in QUICK)


@functools.lru_cache(maxsize=None)
def _compiled(case, dtype):
    kind, _, _, _, strides, dil, pad = case
    if kind == "conv":
        def plain(x, k):
            return lax.conv_general_dilated(x, k, strides, pad, rhs_dilation=dil,
                                            dimension_numbers=NHWC)

        def custom(x, k, **impl):
            return cpu_conv.conv_general_dilated(x, k, strides, pad, rhs_dilation=dil,
                                                 dimension_numbers=NHWC, **impl)
    else:
        def plain(x, k):
            return lax.conv_transpose(x, k, strides, pad, rhs_dilation=dil, transpose_kernel=True)

        def custom(x, k, **impl):
            return cpu_conv.conv_transpose(x, k, strides, pad, rhs_dilation=dil,
                                           transpose_kernel=True, **impl)

    def both(x, k, g):
        out = []
        # "auto" picks XLA's kernel gradient for most of these small cases; the forced variant
        # runs the matrix-product kernel gradient and col2im input gradient on every shape.
        forced = functools.partial(custom, kernel_grad="taps", input_grad="col2im")
        for f in (plain, custom, forced):
            y, vjp = jax.vjp(f, x, k)
            out.append((y,) + tuple(vjp(g)))
        return out

    return plain, jax.jit(both)


def _check(case, dtype, tol, rng):
    kind, (H, W, cin), cout, k, strides, dil, pad = case
    kshape = k + ((cin, cout) if kind == "conv" else (cout, cin))
    x = jnp.asarray(rng.standard_normal((2, H, W, cin)), dtype)
    kern = jnp.asarray(rng.standard_normal(kshape) / np.sqrt(np.prod(kshape[:3])), dtype)
    plain, both = _compiled(case, dtype)
    y_shape = jax.eval_shape(plain, x, kern).shape
    g = jnp.asarray(rng.standard_normal(y_shape), dtype)
    ref, *gots = both(x, kern, g)
    for impl, got in zip(("auto", "taps/col2im"), gots):
        for name, a, b in zip(("forward", "input grad", "kernel grad"), ref, got):
            assert a.shape == b.shape and a.dtype == b.dtype, (name, a.shape, b.shape)
            a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
            scale = max(np.max(np.abs(a)), 1e-30)
            err = np.max(np.abs(a - b)) / scale
            assert err <= tol, (f"{impl} {name}: max error {err:.2e} of max |ref| "
                                f"({np.dtype(dtype).name})")


@pytest.mark.parametrize("case", CASES)
def test_matches_lax_autodiff(case):
    rng = np.random.default_rng(0)
    _check(case, jnp.float32, 1e-5, rng)
    if case in QUICK:  # float64 too (same sums to 1e-12); the paper cases share the code paths
        with jax.enable_x64(True):
            _check(case, jnp.float64, 1e-12, rng)


@pytest.mark.parametrize("kernel_grad,input_grad", [("taps", "col2im"), ("xla", "xla")])
def test_forced_implementations_match(kernel_grad, input_grad):
    """Every backward implementation (not just the ones "auto" picks) is exact."""
    rng = np.random.default_rng(1)
    conv = functools.partial(cpu_conv.conv_general_dilated, kernel_grad=kernel_grad,
                             input_grad=input_grad)
    for xs, ks, s, p, d in [((2, 9, 9, 5), (3, 3, 5, 7), (2, 2), ((1, 1), (1, 1)), (1, 1)),
                            ((2, 8, 8, 5), (3, 3, 5, 7), (1, 1), ((6, 6), (6, 6)), (6, 6)),
                            ((2, 11, 11, 3), (7, 7, 3, 4), (2, 2), ((3, 3), (3, 3)), (1, 1)),
                            ((2, 8, 8, 5), (3, 3, 5, 4), (1, 1), ((2, 2), (2, 2)), (2, 2))]:
        with jax.enable_x64(True):
            x = jnp.asarray(rng.standard_normal(xs))
            k = jnp.asarray(rng.standard_normal(ks))
            f0 = lambda x, k: lax.conv_general_dilated(  # noqa: E731
                x, k, s, p, rhs_dilation=d, dimension_numbers=NHWC)
            f1 = lambda x, k: conv(x, k, s, p, rhs_dilation=d, dimension_numbers=NHWC)  # noqa
            g = jnp.asarray(rng.standard_normal(jax.eval_shape(f0, x, k).shape))
            both = jax.jit(lambda x, k, g: [(y,) + vjp(g) for y, vjp in (jax.vjp(f, x, k)
                                                                      for f in (f0, f1))])
            r0, r1 = both(x, k, g)
            for a, b in zip(r0, r1):
                np.testing.assert_allclose(b, a, rtol=0, atol=1e-12 * float(jnp.max(abs(a))))


def test_unsupported_layouts_fall_back_to_lax():
    x = jnp.ones((2, 3, 8, 8))
    k = jnp.ones((4, 3, 3, 3))
    dn = ("NCHW", "OIHW", "NCHW")
    a = lax.conv_general_dilated(x, k, (1, 1), "SAME", dimension_numbers=dn)
    b = cpu_conv.conv_general_dilated(x, k, (1, 1), "SAME", dimension_numbers=dn)
    np.testing.assert_array_equal(a, b)
    xg = jnp.ones((2, 8, 8, 4))
    kg = jnp.ones((3, 3, 2, 4))
    a = lax.conv_general_dilated(xg, kg, (1, 1), "SAME", dimension_numbers=NHWC,
                                 feature_group_count=2)
    b = cpu_conv.conv_general_dilated(xg, kg, (1, 1), "SAME", dimension_numbers=NHWC,
                                      feature_group_count=2)
    np.testing.assert_array_equal(a, b)


@pytest.mark.slow
def test_flax_modules_have_the_same_parameters_and_outputs():
    x = jax.random.normal(jax.random.key(0), (2, 8, 8, 6))
    for plain, custom in [
        (nn.Conv(5, (3, 3), (2, 2), padding=[(1, 1), (1, 1)]),
         cpu_conv.Conv(5, (3, 3), (2, 2), padding=[(1, 1), (1, 1)])),
        (nn.ConvTranspose(4, (3, 3), strides=(2, 2), padding=((1, 2), (1, 2)),
                          transpose_kernel=True, use_bias=False),
         cpu_conv.ConvTranspose(4, (3, 3), strides=(2, 2), padding=((1, 2), (1, 2)),
                                transpose_kernel=True, use_bias=False)),
        (nn.ConvTranspose(4, (3, 3), strides=(2, 2), padding="SAME"),
         cpu_conv.ConvTranspose(4, (3, 3), strides=(2, 2), padding="SAME")),
    ]:
        v = jax.jit(plain.init)(jax.random.key(1), x)
        assert jax.tree.map(jnp.shape, v) == jax.tree.map(
            jnp.shape, jax.eval_shape(custom.init, jax.random.key(1), x))
        np.testing.assert_allclose(jax.jit(custom.apply)(v, x), jax.jit(plain.apply)(v, x),
                                   rtol=1e-5, atol=1e-5)


def _net(cfg, impl, dtype=jnp.float32):
    return model.ZebraPoseNet(model.NetConfig(**{**cfg.net, "conv_impl": impl}), dtype=dtype)


@pytest.mark.slow
def test_whole_quickstart_network_gradients_match():
    """The quick-start network (train mode) with net.conv_impl "cpu" against "xla": the same
    initial parameters, loss and parameter gradients, computed in float64 so that only the
    order of additions differs (~20 s: two compiles)."""
    import pathlib

    root = pathlib.Path(__file__).resolve().parents[1]
    cfg = config.load(str(root / EXPERIMENTS["quickstart"]))
    with jax.enable_x64(True):
        x = jax.random.normal(jax.random.key(0), (2, cfg.input_size, cfg.input_size, 3),
                              jnp.float64)
        results = []
        for impl in ("xla", "cpu"):
            net = _net(cfg, impl, jnp.float64)
            variables = net.init(jax.random.key(1), x, train=False)
            params = jax.tree.map(lambda p: p.astype(jnp.float64), variables["params"])

            def loss(params):
                out, _ = net.apply({"params": params, "batch_stats": variables["batch_stats"]},
                                   x, train=True, mutable=["batch_stats"])
                return jnp.sum(jnp.sin(out["mask"])) + jnp.sum(jnp.cos(out["codes"]))

            results.append((variables, jax.jit(jax.value_and_grad(loss))(params)))
        (v_ref, ref), (v_got, got) = results
    for a, b in zip(jax.tree.leaves(v_ref), jax.tree.leaves(v_got)):  # the same initialisation
        np.testing.assert_array_equal(a, b)
    np.testing.assert_allclose(got[0], ref[0], rtol=1e-10)
    # Biases right before a BatchNorm have a zero gradient up to rounding noise: measured
    # against the largest gradient of the network there.
    top = max(float(np.max(np.abs(np.asarray(a)))) for a in jax.tree.leaves(ref[1]))
    for (path, a), b in zip(jax.tree_util.tree_leaves_with_path(ref[1]), jax.tree.leaves(got[1])):
        a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)  # (outside x64: NumPy)
        scale = max(float(np.max(np.abs(a))), 1e-3 * top)
        err = float(np.max(np.abs(a - b))) / scale
        assert err <= 1e-9, f"{jax.tree_util.keystr(path)}: {err:.2e}"


@pytest.mark.parametrize("size,extra", [
    ("quickstart", ["optim.schedule=constant"]),  # (its cosine warm-up starts at lr 0)
    # the paper network's layers and widths at a 64 px input and batch 1 (one CPU step)
    ("paper", ["input_size=64", "split_batch=1,0", "backbone_weights="]),
])
@pytest.mark.slow
def test_one_training_step_equals_xla(size, extra):
    """One real training step (network, loss with its histogram, Adam) with net.conv_impl="cpu"
    gives the loss and updated parameters of net.conv_impl="xla" (float32, 1e-5 relative)."""
    import pathlib
    from functools import partial

    from zebrajax.model.losses import LossConfig
    from zebrajax.training import state as state_lib
    from zebrajax.training.step import train_step

    root = pathlib.Path(__file__).resolve().parents[1]
    outs = []
    for impl in ("xla", "cpu"):
        cfg = config.load(str(root / EXPERIMENTS[size]), extra + [f"net.conv_impl={impl}"])
        B, S, s = config.batch_size(cfg), cfg.input_size, cfg.input_size // 2
        rng = np.random.default_rng(0)
        batch = {"image": rng.integers(0, 255, (B, S, S, 3), np.uint8),
                 "mask": (rng.random((B, s, s)) < 0.4).astype(np.float32),
                 "full_mask": (rng.random((B, s, s)) < 0.5).astype(np.float32),
                 "codes": rng.integers(-1, 2**cfg.net.bits, (B, s, s)).astype(np.int32)}
        tx = state_lib.make_optimizer(cfg)
        state = jax.jit(partial(state_lib.create, cfg, tx=tx))(jax.random.key(0))
        step = jax.jit(partial(train_step, net=model.make_net(cfg),
                               loss_cfg=LossConfig.from_config(cfg), tx=tx, bgr=False))
        new, metrics, finite = step(state, batch)
        outs.append((state, new, metrics))
    (s0, a, ma), (s1, b, mb) = outs
    for x, y in zip(jax.tree.leaves(s0.params), jax.tree.leaves(s1.params)):
        np.testing.assert_array_equal(x, y)  # the same initialisation
    np.testing.assert_allclose(mb["loss"], ma["loss"], rtol=1e-5)
    np.testing.assert_allclose(mb["hist"], ma["hist"], rtol=1e-5, atol=1e-7)
    # Adam's first moment after one step is (1 - b1) g: the step's gradients, compared leaf by
    # leaf against the leaf's largest value.  The ASPP conv biases sit right before a
    # BatchNorm: their true gradient is 0 and both computed ones are float32 rounding, so they
    # are only checked to be that.
    ga = jax.tree_util.tree_leaves_with_path(a.opt_state[0].mu)
    gb = jax.tree.leaves(b.opt_state[0].mu)
    top = max(float(np.abs(np.asarray(g)).max()) for _, g in ga)
    assert top > 0
    for (path, x), y in zip(ga, gb):
        x, y = np.asarray(x), np.asarray(y)
        name = jax.tree_util.keystr(path)
        if "aspp" in name and "'conv_" in name and name.endswith("['bias']"):
            assert max(np.abs(x).max(), np.abs(y).max()) <= 1e-3 * top, name
            continue
        assert float(np.abs(x - y).max()) <= 1e-5 * float(np.abs(x).max()), name


@pytest.mark.slow
def test_batch_chunks_of_large_tensors(monkeypatch):
    """SPLIT_BYTES: a convolution whose tensors exceed it runs on batch chunks; forward, input
    and kernel gradients equal lax's autodiff (float64, 1e-12), for a stride-1, a strided and a
    transposed convolution; the chunking rule itself by hand."""
    monkeypatch.setattr(cpu_conv, "SPLIT_BYTES", 3 * 8 * 8 * 5 * 8)  # 3 samples of 8x8x5 f64
    assert cpu_conv._batch_chunks(7, 8 * 8 * 5 * 8) == [(0, 3), (3, 6), (6, 7)]
    assert cpu_conv._batch_chunks(3, 8 * 8 * 5 * 8) == [(0, 3)]
    assert cpu_conv._batch_chunks(2, 10**9) == [(0, 1), (1, 2)]
    rng = np.random.default_rng(4)
    with jax.enable_x64(True):
        x = jnp.asarray(rng.standard_normal((7, 8, 8, 5)))
        for k_shape, s, p, transpose in [((3, 3, 5, 6), (1, 1), ((1, 1), (1, 1)), False),
                                         ((3, 3, 5, 6), (2, 2), ((1, 1), (1, 1)), False),
                                         ((3, 3, 4, 5), (2, 2), ((1, 2), (1, 2)), True)]:
            k = jnp.asarray(rng.standard_normal(k_shape))
            if transpose:
                f0 = lambda x, k: lax.conv_transpose(x, k, s, p, transpose_kernel=True)  # noqa
                f1 = lambda x, k: cpu_conv.conv_transpose(  # noqa: E731
                    x, k, s, p, transpose_kernel=True)
            else:
                f0 = lambda x, k: lax.conv_general_dilated(  # noqa: E731
                    x, k, s, p, dimension_numbers=NHWC)
                f1 = lambda x, k: cpu_conv.conv_general_dilated(  # noqa: E731
                    x, k, s, p, dimension_numbers=NHWC)
            g = jnp.asarray(rng.standard_normal(jax.eval_shape(f0, x, k).shape))
            r0, r1 = [(y,) + vjp(g) for y, vjp in (jax.vjp(f, x, k) for f in (f0, f1))]
            for a, b in zip(r0, r1):
                np.testing.assert_allclose(b, a, rtol=0, atol=1e-12 * float(jnp.max(abs(a))))
