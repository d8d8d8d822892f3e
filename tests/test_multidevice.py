"""Data parallelism: 4 fake CPU devices give the losses of one device (run in a subprocess,
because XLA_FLAGS must be set before jax is imported)."""

import json
import os
import pathlib
import subprocess
import sys

import numpy as np
import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]

SCRIPT = r"""
import json, os
from functools import partial
import jax, jax.numpy as jnp, numpy as np
from zebrajax import config
from zebrajax.model import losses
from zebrajax.model import network as model
from zebrajax.training import sharding
from zebrajax.training import state as train_state
from zebrajax.training import step as step_lib
assert len(jax.devices()) == 4, jax.devices()
MULTI = os.environ["ZEBRAJAX_TEST_MULTI"] == "1"  # a 3-object network, mixed batches
cfg = config.load("experiments/quickstart.py", ["input_size=32", "net.base_width=8", "net.bits=4",
                                                "split_batch=8"]
                  + (["objects=1,2,3", "objects_per_network=all"] if MULTI else []))
objects = (1, 2, 3) if MULTI else ()
tx = train_state.make_optimizer(cfg)
net = model.make_net(cfg)
loss_cfg = losses.LossConfig.from_config(cfg)
rng = np.random.default_rng(0)
batches = [{"image": rng.integers(0, 255, (8, 32, 32, 3), np.uint8),
            "mask": (rng.random((8, 16, 16)) < 0.4).astype(np.float32),
            "full_mask": (rng.random((8, 16, 16)) < 0.5).astype(np.float32),
            "codes": rng.integers(-1, 16, (8, 16, 16)).astype(np.int32),
            "obj_id": rng.integers(1, 4, (8,)).astype(np.int32)} for _ in range(3)]
out = {}
for n in (1, 4):
    mesh = sharding.make_mesh(jax.devices()[:n])
    repl = sharding.replicated(mesh)
    state = jax.jit(partial(train_state.create, cfg, tx=tx), out_shardings=repl)(jax.random.key(0))
    step = jax.jit(partial(step_lib.train_step, net=net, loss_cfg=loss_cfg, tx=tx, bgr=False,
                           objects=objects),
                   out_shardings=(repl, repl, repl))
    losses, hists = [], []
    for b in batches:
        gb = sharding.to_global(b, mesh)
        assert len(gb["image"].sharding.device_set) == n
        state, m, finite = step(state, gb)
        losses.append(float(m["loss"]))
        hists.append(np.asarray(m["hist"]).tolist())
    leaves = jax.tree.leaves(state.params)
    out[n] = {"loss": losses, "hist": hists,
              "param_sum": float(sum(jnp.sum(jnp.abs(p)) for p in leaves)),
              "bn_mean": float(jnp.sum(jax.tree.leaves(state.batch_stats)[0]))}
print("RESULT" + json.dumps(out))
"""


@pytest.mark.slow
@pytest.mark.parametrize("multi", [False, True])
def test_four_devices_equal_one(multi):
    """One network of one object, and one of three objects (per-object heads and histogram
    rows, batches mixing them)."""
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4",
               JAX_PLATFORMS="cpu", ZEBRAJAX_TEST_MULTI="1" if multi else "0")
    proc = subprocess.run([sys.executable, "-c", SCRIPT], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    line = [l for l in proc.stdout.splitlines() if l.startswith("RESULT")][0]
    res = json.loads(line[len("RESULT"):])
    one, four = res["1"], res["4"]
    # Steps 1-2 agree to float32 reduction order.  Later steps drift slightly: Adam divides by
    # sqrt(v), amplifying rounding differences of near-zero gradients (seen: 1e-4 at step 3).
    np.testing.assert_allclose(four["loss"][:2], one["loss"][:2], rtol=1e-5)
    np.testing.assert_allclose(four["loss"], one["loss"], rtol=1e-3)
    np.testing.assert_allclose(four["hist"][:2], one["hist"][:2], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(four["param_sum"], one["param_sum"], rtol=1e-4)
    np.testing.assert_allclose(four["bn_mean"], one["bn_mean"], rtol=1e-3, atol=1e-5)
    assert one["loss"][0] != one["loss"][2]  # it trained
    if multi:
        assert np.asarray(one["hist"]).shape == (3, 3, 4)  # (steps, objects, bits)


SHARD_SCRIPT = r"""
import jax, numpy as np
from zebrajax.training import sharding
assert len(jax.devices()) == 4, jax.devices()
mesh = sharding.make_mesh()
batch = {"image": np.arange(8 * 2 * 3, dtype=np.float32).reshape(8, 2, 3),
         "obj_id": np.arange(8, dtype=np.int32)}
g = sharding.to_global(batch, mesh)
for k, v in batch.items():
    shards = sorted(g[k].addressable_shards, key=lambda s: s.index[0].start)
    assert len(shards) == 4 and len({s.device for s in shards}) == 4
    for i, s in enumerate(shards):  # device i holds rows 2i, 2i+1 of the global batch
        np.testing.assert_array_equal(np.asarray(s.data), v[2 * i:2 * i + 2])
    np.testing.assert_array_equal(np.asarray(g[k]), v)
assert sharding.process_slice(8) == slice(0, 8)
try:
    sharding.check_batch_size(6, mesh)
except ValueError as e:
    print("REFUSED", e)
sharding.check_batch_size(8, mesh)
print("OK")
"""


def test_four_devices_split_a_batch_by_rows():
    """The batch is split along its first axis, device i holding rows 2i and 2i+1 of 8, and a
    batch that does not divide by the devices is refused by name (no training: seconds)."""
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4",
               JAX_PLATFORMS="cpu")
    proc = subprocess.run([sys.executable, "-c", SHARD_SCRIPT], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "REFUSED batch size 6 is not divisible by the 4 devices" in proc.stdout
    assert proc.stdout.strip().endswith("OK")
