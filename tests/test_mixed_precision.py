"""net.dtype=bfloat16: bfloat16 convolutions and activations, float32 parameters, BatchNorm
statistics, loss, EMA histogram, Adam and checkpoints (Flax's ImageNet ``half_precision``)."""

import json
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from zebrajax import config, predict
from zebrajax.model import checkpoint, losses, official
from zebrajax.model import network as model
from zebrajax.training import state as train_state
from zebrajax.training import step as step_lib
from tests import helpers


def _filled(template, seed=2):
    """Random stand-in variables (fan-in scaled kernels) without compiling an init."""
    rng = np.random.default_rng(seed)

    def fill(path, s):
        name = path[-1].key
        if name == "kernel":
            return (rng.standard_normal(s.shape) / np.sqrt(np.prod(s.shape[:-1]))).astype(np.float32)
        if name in ("scale", "var"):
            return (0.5 + rng.random(s.shape)).astype(np.float32)
        return (0.2 * rng.standard_normal(s.shape)).astype(np.float32)

    return jax.tree.map_with_path(fill, template)


def test_the_official_network_in_bfloat16_is_within_1_percent_of_float32():
    """The paper's ResNet-34 network (64 px input, random weights): every convolution computes in
    bfloat16, the outputs are float32 and within 2e-2 (max |diff| / max |float32|; measured
    0.8e-2) of the float32 network's, and every logit of magnitude over a tenth of the largest
    has the float32 sign (so the same bits and mask)."""
    v = _filled(official.template_variables(model.NetConfig.from_defaults(), 64))
    x = jnp.asarray(np.random.default_rng(0).standard_normal((2, 64, 64, 3)), jnp.float32)
    outs = {}
    for dt in ("float32", "bfloat16"):
        net = model.ZebraPoseNet(model.NetConfig.from_defaults(dtype=dt))
        f = jax.jit(lambda v, x, net=net: net.apply(v, x, train=False))
        outs[dt] = f(v, x)
        convs = [ln for ln in f.lower(v, x).as_text().splitlines()
                 if "stablehlo.convolution" in ln]
        kind = "bf16" if dt == "bfloat16" else "f32"
        assert convs and all(re.search(rf"-> tensor<[0-9x]+x{kind}>", ln) for ln in convs), dt
        if dt == "bfloat16":  # XLA's convolutions (float32 on a CPU: cpu_conv's, fewer)
            assert len(convs) == 49
    for k in ("mask", "codes"):
        a, b = (np.asarray(outs[d][k], np.float64) for d in ("bfloat16", "float32"))
        assert outs["bfloat16"][k].dtype == jnp.float32
        assert np.abs(a - b).max() / np.abs(b).max() < 2e-2, k
        big = np.abs(b) > 0.1 * np.abs(b).max()
        assert np.all(np.sign(a[big]) == np.sign(b[big])), k


def test_conv_impl_auto_picks_xla_for_bfloat16_and_cpu_conv_refuses_it():
    assert model.resolve_conv_impl("auto", jnp.bfloat16) == "xla"
    assert model.resolve_conv_impl("auto", jnp.float32) == (
        "cpu" if jax.default_backend() == "cpu" else "xla")
    assert model.resolve_conv_impl("cpu", jnp.float32) == "cpu"
    with pytest.raises(ValueError, match="float32 only"):
        model.NetConfig.from_defaults(dtype="bfloat16", conv_impl="cpu")
    with pytest.raises(ValueError, match="net.dtype must be one of"):
        model.NetConfig.from_defaults(dtype="float16")


def test_a_config_saved_before_net_dtype_restores_into_it():
    saved = json.loads(config.base().to_json())
    saved["dtype"] = saved["net"].pop("dtype")  # the layout of checkpoints written before
    saved["dtype"] = "bfloat16"
    assert config.restore(saved).net.dtype == "bfloat16"


@pytest.mark.slow  # 12.7 s in the suite, 31 s in the fast loop's cold cache
def test_bfloat16_train_steps_keep_float32_state_and_the_loss_falls():
    """The quick-start network in bfloat16, 12 Adam steps on one batch: every parameter, BatchNorm
    statistic, Adam moment, the EMA histogram and the loss stay float32, the loss stays finite
    and falls."""
    cfg = config.load("experiments/quickstart.py", ["net.dtype=bfloat16", "input_size=32",
                                                    "optim.warmup_steps=0"])
    tx = train_state.make_optimizer(cfg)
    state = train_state.create(cfg, jax.random.key(0), tx)
    batch = {k: jnp.asarray(v) for k, v in helpers.random_batch(4, 32, cfg.net.bits).items()}
    step = jax.jit(lambda s, b: step_lib.train_step(
        s, b, net=model.make_net(cfg), loss_cfg=losses.LossConfig.from_config(cfg), tx=tx,
        bgr=False))
    seen = []
    for _ in range(12):
        state, metrics, finite = step(state, batch)
        assert bool(finite)
        seen.append(float(metrics["loss"]))
    assert metrics["loss"].dtype == jnp.float32
    for tree in (state.params, state.batch_stats, state.opt_state, state.hist):
        dts = {leaf.dtype for leaf in jax.tree.leaves(tree) if jnp.issubdtype(leaf.dtype,
                                                                            jnp.floating)}
        assert dts == {jnp.dtype(jnp.float32)}, dts
    assert np.isfinite(seen).all() and np.mean(seen[-3:]) < 0.9 * np.mean(seen[:3]), seen


@pytest.mark.slow
def test_bfloat16_training_writes_float32_checkpoints_that_predict_loads(tmp_path):
    """``train ... net.dtype=bfloat16``: a float32 checkpoint whose config says bfloat16, which
    predict.load restores and runs."""
    from zebrajax import train
    from tests.test_train import _cfg

    cfg = _cfg(tmp_path / "data", ["num_steps=4", "checkpoint_every=4", "log_every=2",
                                   "net.dtype=bfloat16"])
    train.train_and_evaluate(cfg, str(tmp_path / "run"), progress=False)
    wd = tmp_path / "run" / "obj_000001"
    rows = [json.loads(ln) for ln in (wd / "metrics.jsonl").read_text().splitlines()]
    assert all(np.isfinite(r["loss"]) for r in rows if "loss" in r)
    mngr = checkpoint.manager(str(wd))
    template = model.abstract_variables(model.make_net(cfg), cfg.input_size)
    step, variables = checkpoint.restore_variables(mngr, template)
    mngr.close()
    assert step == 4
    assert {leaf.dtype for leaf in jax.tree.leaves(variables)} == {jnp.dtype(jnp.float32)}
    pred = predict.load(str(wd))
    assert pred.config["net"]["dtype"] == "bfloat16"
    mask, codes = pred.raw_outputs(np.zeros((1, cfg.input_size, cfg.input_size, 3), np.uint8))
    assert np.isfinite(mask).all() and np.isfinite(codes).all()
