"""backbone: torchvision ResNet-34 ImageNet weights -> the stem, layer1 and layer2
(config ``backbone_weights``), as the official code initialises them."""

import os
import re
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from zebrajax import config
from zebrajax.model import backbone
from zebrajax.model import network as model
from zebrajax.training import state as train_state

TORCH_REASON = "PyTorch is not installed (pip install 'zebrajax[torch]'); skipping"
SIZE = 32  # input size: the backbone tests need full widths, not a large input


def resnet34_state_dict(seed: int = 0) -> dict[str, np.ndarray]:
    """Random tensors under the torchvision ``resnet34().state_dict()`` names and shapes used
    here (plus some of layer3/layer4/fc, which must be ignored)."""
    rng = np.random.default_rng(seed)
    sd = {}

    def conv(name, cout, cin, k):
        w = rng.standard_normal((cout, cin, k, k)) / np.sqrt(cin * k * k)
        sd[name] = w.astype(np.float32)

    def bn(name, c):
        sd[f"{name}.weight"] = (0.5 + rng.random(c)).astype(np.float32)
        sd[f"{name}.bias"] = (0.1 * rng.standard_normal(c)).astype(np.float32)
        sd[f"{name}.running_mean"] = (0.1 * rng.standard_normal(c)).astype(np.float32)
        sd[f"{name}.running_var"] = (0.5 + rng.random(c)).astype(np.float32)
        sd[f"{name}.num_batches_tracked"] = np.array(100, np.int64)

    conv("conv1.weight", 64, 3, 7)
    bn("bn1", 64)
    for stage, (n, cin, cout) in {"layer1": (3, 64, 64), "layer2": (4, 64, 128)}.items():
        for i in range(n):
            p = f"{stage}.{i}"
            conv(f"{p}.conv1.weight", cout, cin if i == 0 else cout, 3)
            bn(f"{p}.bn1", cout)
            conv(f"{p}.conv2.weight", cout, cout, 3)
            bn(f"{p}.bn2", cout)
            if i == 0 and cin != cout:
                conv(f"{p}.downsample.0.weight", cout, cin, 1)
                bn(f"{p}.downsample.1", cout)
    conv("layer3.0.conv1.weight", 256, 128, 3)
    conv("layer4.0.conv1.weight", 512, 256, 3)
    sd["fc.weight"] = np.zeros((1000, 512), np.float32)
    sd["fc.bias"] = np.zeros(1000, np.float32)
    return sd


def make_cfg(weights: str = "", **net):
    cfg = config.base()
    cfg.input_size = SIZE
    cfg.net.blocks = (3, 4, 1, 1)  # torchvision's layer1/layer2; small new stages
    cfg.backbone_weights = weights
    for k, v in net.items():
        cfg.net[k] = v
    return cfg


def _create(cfg):
    tx = train_state.make_optimizer(cfg)
    # Under jit, as zebrajax.train creates the state: the file is read while tracing.
    return jax.jit(partial(train_state.create, cfg, tx=tx))(jax.random.key(0))


@pytest.fixture(scope="module")
def npz_weights(tmp_path_factory):
    path = tmp_path_factory.mktemp("tv") / "resnet34.npz"
    sd = resnet34_state_dict()
    np.savez(path, **sd)
    return str(path), sd


def _template(net_cfg=model.NetConfig.from_defaults(blocks=(3, 4, 1, 1)), seed=0):
    """Random NumPy variables of the network (no init to compile)."""
    rng = np.random.default_rng(seed)
    shapes = jax.eval_shape(lambda r: model.init_variables(model.ZebraPoseNet(net_cfg), r, SIZE),
                            jax.random.key(0))
    return jax.tree.map(lambda s: rng.standard_normal(s.shape).astype(s.dtype), shapes)


def test_stem_layer1_layer2_are_replaced_and_nothing_else(npz_weights):
    path, sd = npz_weights
    before = _template()
    after = backbone.load_backbone(before, path, model.NetConfig.from_defaults(blocks=(3, 4, 1, 1)))
    n_replaced = 0
    for (p, a), (_, b) in zip(jax.tree.leaves_with_path(after), jax.tree.leaves_with_path(before)):
        if p[1].key.startswith(("stem_", "layer1_", "layer2_")):
            n_replaced += a.size
            assert not np.array_equal(a, b), p
        else:
            assert a is b, p  # untouched
    want = sum(v.size for name, v in sd.items()
               if name.startswith(("conv1.", "bn1.", "layer1.", "layer2."))
               and not name.endswith("num_batches_tracked"))
    assert n_replaced == want


@pytest.mark.slow
@pytest.mark.parametrize("per_network", ["one", "all"])
def test_train_state_create_loads_the_file(npz_weights, per_network):
    """Through the config, under jit as zebrajax.train creates the state; a multi-object
    network (three heads) starts from the ImageNet encoder the same way."""
    path, sd = npz_weights
    cfg = make_cfg(path)
    if per_network == "all":
        cfg.objects, cfg.objects_per_network = (1, 5, 6), "all"
    state = _create(cfg)
    if per_network == "all":
        assert state.params["object_heads"]["kernel"].shape[0] == 3 and state.hist.shape[0] == 3
    p, s = state.params, state.batch_stats
    k = lambda name: np.transpose(sd[name], (2, 3, 1, 0))  # noqa: E731  (O,I,kh,kw)->(kh,kw,I,O)
    np.testing.assert_array_equal(p["stem_conv"]["kernel"], k("conv1.weight"))
    np.testing.assert_array_equal(p["stem_bn"]["scale"], sd["bn1.weight"])
    np.testing.assert_array_equal(s["stem_bn"]["mean"], sd["bn1.running_mean"])
    np.testing.assert_array_equal(p["layer1_2"]["conv2"]["kernel"], k("layer1.2.conv2.weight"))
    np.testing.assert_array_equal(s["layer1_2"]["bn2"]["var"], sd["layer1.2.bn2.running_var"])
    np.testing.assert_array_equal(p["layer2_0"]["downsample_conv"]["kernel"],
                                  k("layer2.0.downsample.0.weight"))
    np.testing.assert_array_equal(s["layer2_0"]["downsample_bn"]["mean"],
                                  sd["layer2.0.downsample.1.running_mean"])
    np.testing.assert_array_equal(p["layer2_3"]["bn1"]["bias"], sd["layer2.3.bn1.bias"])
    # Adam's moments start at zero for the loaded weights too.
    assert all(float(jnp.abs(x).max()) == 0 for x in jax.tree.leaves(state.opt_state[0].mu))


def test_restoring_needs_no_weight_file(tmp_path):
    cfg = make_cfg(str(tmp_path / "gone.pth"))
    abstract = train_state.abstract(cfg, train_state.make_optimizer(cfg))
    assert abstract.params["stem_conv"]["kernel"].shape == (7, 7, 3, 64)
    with pytest.raises(FileNotFoundError, match="gone.pth"):
        _create(cfg)


def test_errors(tmp_path, npz_weights):
    path, sd = npz_weights
    with pytest.raises(ValueError, match="net.base_width = 64"):
        backbone.load_backbone({}, path, model.NetConfig.from_defaults(base_width=16))
    with pytest.raises(ValueError, match=r"start with \(3, 4\)"):
        backbone.load_backbone({}, path, model.NetConfig.from_defaults(blocks=(2, 4, 1, 1)))
    variables = jax.eval_shape(lambda r: model.init_variables(
        model.ZebraPoseNet(model.NetConfig.from_defaults(blocks=(3, 4, 1, 1))), r, SIZE), jax.random.key(0))
    broken = {k: v for k, v in sd.items() if k != "layer2.3.conv2.weight"}
    broken["layer1.0.bn1.running_var"] = np.ones(32, np.float32)
    with pytest.raises(ValueError) as e:
        backbone.backbone_arrays(broken, variables, "my_resnet.pth")
    msg = str(e.value)
    assert "my_resnet.pth" in msg and "missing layer2.3.conv2.weight" in msg
    assert "layer1.0.bn1.running_var has shape (32,)" in msg
    bad = tmp_path / "weights.h5"
    bad.write_bytes(b"")
    with pytest.raises(ValueError, match="weights.h5: unknown weight-file type"):
        backbone.read_state_dict(bad)


@pytest.mark.slow
def test_features_match_pytorch(tmp_path):
    """A torchvision-layout ResNet-34 saved with torch.save: our stem, layer1 and layer2 outputs
    equal its conv1-bn1-relu, layer1 and layer2 outputs (max relative error < 1e-4)."""
    torch = pytest.importorskip("torch", reason=TORCH_REASON)
    from tests import torch_twin

    tv = torch_twin.randomize(torch_twin.TorchvisionResNet34(), seed=1)
    path = tmp_path / "resnet34-random.pth"
    torch.save(tv.state_dict(), path)
    net_cfg = model.NetConfig.from_defaults(blocks=(3, 4, 1, 1))
    variables = backbone.load_backbone(_template(net_cfg), path, net_cfg)
    x = np.random.default_rng(0).standard_normal((2, 3, SIZE, SIZE)).astype(np.float32)
    with torch.no_grad():
        want = [t.numpy().transpose(0, 2, 3, 1) for t in tv.features(torch.from_numpy(x))]
    _, inter = model.ZebraPoseNet(net_cfg).apply(
        variables, jnp.asarray(x.transpose(0, 2, 3, 1)), train=False,
        capture_intermediates=True, mutable=["intermediates"])
    inter = inter["intermediates"]
    got = [np.maximum(inter["stem_bn"]["__call__"][0], 0),  # x_128 = relu(bn(conv(x)))
           inter["layer1_2"]["__call__"][0], inter["layer2_3"]["__call__"][0]]
    for name, g, w in zip(("stem", "layer1", "layer2"), got, want):
        assert g.shape == w.shape
        err = float(np.abs(g - w).max() / np.abs(w).max())
        print(f"{name}: relative error (max|a-b|/max|b|) {err:.2e}")
        assert err < 1e-4, (name, err)
    assert os.path.getsize(path) > 80e6  # the whole ResNet-34 was saved; only part is used


@pytest.mark.slow
@pytest.mark.parametrize("scale", [0.0, 0.1, 1.0])
def test_backbone_learning_rate_scale(scale):
    """optim.backbone_lr_scale: Adam's first update is -lr g / (|g| + eps) = -lr sign(g) (closed
    form), so the loaded layers (stem, layer1, layer2) move by scale x lr and the rest by lr; 0
    leaves them exactly where they are."""
    cfg = make_cfg("some/resnet34.npz")  # only the label of the loaded layers matters here
    cfg.optim.learning_rate, cfg.optim.backbone_lr_scale, cfg.optim.eps = 1e-3, scale, 1e-12
    params = _template()["params"]
    grads = jax.tree.map(lambda p: np.random.default_rng(p.size).standard_normal(p.shape)
                         .astype(np.float32) + 0.1, params)
    tx = train_state.make_optimizer(cfg)
    updates, _ = tx.update(grads, tx.init(params), params)
    seen = set()
    for (path, u), g in zip(jax.tree.leaves_with_path(updates), jax.tree.leaves(grads)):
        top = path[0].key
        loaded = top.startswith(("stem_", "layer1_", "layer2_"))
        seen.add(loaded)
        want = -(scale if loaded else 1.0) * 1e-3 * np.sign(g)
        np.testing.assert_allclose(np.asarray(u), want, rtol=1e-4, atol=1e-12, err_msg=top)
    assert seen == {True, False}


def test_backbone_groups_of_efficientnet():
    """Lite0's ImageNet layers are features_*; the tail stages join them only with
    net.tail="imagenet"; the decoder and head never."""
    for tail, tail_loaded in (("new", False), ("imagenet", True)):
        cfg = make_cfg("w.npz", encoder="efficientnet_lite0", tail=tail)
        params = jax.eval_shape(lambda r: model.init_variables(model.make_net(cfg), r, SIZE),
                                jax.random.key(0))["params"]
        groups = train_state.param_groups(cfg, params)
        tops = {k: jax.tree.leaves(v)[0] for k, v in groups.items()}
        assert any(k.startswith("features_") for k in tops)
        for k, g in tops.items():
            stage = re.fullmatch(r"final_\d+_\d+", k) is not None  # final_{stage}_{block}
            loaded = k.startswith("features_") or (stage and tail_loaded)
            assert g == ("backbone" if loaded else "rest"), (tail, k)
        assert {"backbone", "rest"} == set(tops.values())
        assert any(re.fullmatch(r"final_\d+_\d+", k) for k in tops)  # the tail stages exist
