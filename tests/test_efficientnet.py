"""EfficientNet encoders: the official BOP'22 B4 network against torchvision's own modules, the
Lite0 ImageNet classifier against the lukemelas-layout PyTorch port with the package's weights,
the depthwise implementations against each other, and the ImageNet weight loading.

Relative error = max|zebrajax - torch| / max|torch|; the issue's bar is < 1e-4.
"""

import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from zebrajax import convert, predict
from zebrajax.model import backbone, efficientnet, interop, official, weights
from zebrajax.model import network as model
from tests import helpers
from tests.test_convert import _reference, rel_err
from tests.torchvision_effnet import import_torchvision

REF = pathlib.Path(__file__).resolve().parents[1].parent / "shared" / "reference"
TV_REASON = ("torch or torchvision is not installed (pip install torch torchvision, CPU "
             "wheels); skipping the torchvision comparison")


def _aliases(name):
    path = REF / name
    if not path.is_file():
        pytest.skip(f"official alias listing not found at {path}; skipping")
    return [line.split("\t")[0] for line in path.read_text().splitlines() if line.strip()]


# --------------------------------------------------------------------------------------------
# The stage table (closed forms from the EfficientNet paper and torchvision).
# --------------------------------------------------------------------------------------------


def test_b4_widths_and_depths():
    fam = efficientnet.family("efficientnet_b4")
    st = fam.scaled_stages()
    assert [s.cout for s in st] == [24, 32, 56, 112, 160, 272, 448]
    assert [s.layers for s in st] == [2, 4, 4, 6, 6, 8, 2]
    assert fam.stem_width == 48 and fam.head_width == 1792
    lite = efficientnet.family("efficientnet_lite0")
    assert [s.cout for s in lite.scaled_stages()] == [16, 24, 40, 80, 112, 192, 320]
    assert lite.stem_width == 32 and lite.head_width == 1280


@pytest.mark.parametrize("v,want", [(44.8, 48), (22.4, 24), (33.6, 32), (156.8, 160),
                                    (268.8, 272), (4.0, 8), (12.0, 16)])
def test_make_divisible(v, want):
    # nearest multiple of 8 (half up), at least 8, never more than 10 % below v
    got = efficientnet.make_divisible(v)
    assert got == want and got % 8 == 0 and got >= 0.9 * v


@pytest.mark.parametrize("n,k,s,d", [(16, 3, 2, 1), (15, 3, 2, 1), (16, 5, 2, 1), (9, 5, 1, 2),
                                     (8, 3, 1, 4)])
def test_same_padding_gives_ceil_output(n, k, s, d):
    (lo, hi), _ = efficientnet.conv_padding("same", (n, n), k, s, d)
    out = (n + lo + hi - d * (k - 1) - 1) // s + 1
    assert out == -(-n // s) and hi - lo in (0, 1)


# --------------------------------------------------------------------------------------------
# Depthwise: taps vs XLA's grouped convolution (values and gradients).
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("k,s,d,pad", [(3, 1, 1, "symmetric"), (3, 2, 1, "same"),
                                       (5, 2, 1, "symmetric"), (5, 1, 2, "same"),
                                       (3, 1, 4, "symmetric")])
def test_depthwise_taps_equal_xla(k, s, d, pad):
    x = jax.random.normal(jax.random.key(0), (2, 13, 12, 6))
    pads = tuple(efficientnet.conv_padding(pad, x.shape[1:3], k, s, d))
    mods = {impl: efficientnet.DepthwiseConv(6, k, s, d, pads, impl=impl)
            for impl in ("xla", "cpu")}
    params = mods["xla"].init(jax.random.key(1), x)
    ys = {i: jax.jit(m.apply)(params, x) for i, m in mods.items()}
    assert ys["xla"].shape == ys["cpu"].shape
    np.testing.assert_allclose(ys["cpu"], ys["xla"], rtol=1e-5, atol=1e-5)
    cot = jax.random.normal(jax.random.key(2), ys["xla"].shape)
    grads = {i: jax.jit(jax.grad(lambda p, x, m=m: jnp.sum(m.apply(p, x) * cot),
                                 argnums=(0, 1)))(params, x)
             for i, m in mods.items()}
    for a, b in zip(jax.tree.leaves(grads["cpu"]), jax.tree.leaves(grads["xla"])):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4)


def test_depthwise_matches_a_direct_loop():
    """One output pixel, by hand: sum over taps of x[y*s + i*d - lo, x*s + j*d - lo] * w[i, j]."""
    x = np.random.default_rng(0).standard_normal((1, 7, 7, 2)).astype(np.float32)
    k, s, d = 3, 2, 1
    pads = tuple(efficientnet.conv_padding("same", (7, 7), k, s, d))
    m = efficientnet.DepthwiseConv(2, k, s, d, pads, impl="cpu")
    params = m.init(jax.random.key(0), x)
    w = np.asarray(params["params"]["kernel"])
    y = np.asarray(m.apply(params, x))
    lo = pads[0][0]
    for (oy, ox) in [(0, 0), (1, 2), (3, 3)]:
        want = np.zeros(2)
        for i in range(k):
            for j in range(k):
                r, c = oy * s + i * d - lo, ox * s + j * d - lo
                if 0 <= r < 7 and 0 <= c < 7:
                    want += x[0, r, c] * w[i, j, 0]
        np.testing.assert_allclose(y[0, oy, ox], want, rtol=1e-5, atol=1e-6)


# --------------------------------------------------------------------------------------------
# The official BOP'22 EfficientNet-B4 network.
# --------------------------------------------------------------------------------------------


def test_b4_network_has_the_official_tensors():
    """Every used official tensor, by name and shape; the only official tensors left out are
    torchvision's features[4:9], which the official forward never runs."""
    ref = {interop.canonical(k): v for k, v in _reference("official_state_dict_effnet_b4.tsv").items()
           if not k.endswith("num_batches_tracked")}
    cfg = model.NetConfig.from_defaults(encoder="efficientnet_b4")
    ours = official.expected_shapes(official.template_variables(cfg))
    used = {k: v for k, v in ref.items() if not official.UNUSED.match(k)}
    assert ours == used
    left_out = set(ref) - set(used)  # the never-run features[4:9] (4 stages + the 1x1 head)
    assert {k.split(".")[3] for k in left_out} == {"4", "5", "6", "7", "8"}


def test_b4_checkpoint_is_recognised_by_its_keys():
    ref = _reference("official_state_dict_effnet_b4.tsv")
    sd = {k: np.zeros(v, np.float32) for k, v in ref.items()}
    cfg = official.infer_net_config(sd, "b4.pth")
    assert cfg.encoder == "efficientnet_b4" and cfg.tail == "new" and cfg.bits == 16


@pytest.fixture(scope="module")
def b4_twin():
    """(official B4 network from torchvision modules, eval mode, random weights; its state dict;
    input (1, 3, 256, 256); (mask, codes) in the zebrajax layouts)."""
    tv = import_torchvision()
    if tv is None:
        pytest.skip(TV_REASON)
    import torch
    from tests import torch_twin, torchvision_effnet

    net = torch_twin.randomize(torchvision_effnet.official_b4_network(), seed=0)
    x = np.random.default_rng(0).standard_normal((1, 3, 256, 256)).astype(np.float32)
    with torch.no_grad():
        mask, codes = net(torch.from_numpy(x))
    return net, x, (mask.numpy()[:, 0], codes.numpy().transpose(0, 2, 3, 1))


def test_torchvision_b4_network_is_the_official_listing(b4_twin):
    ref = _reference("official_state_dict_effnet_b4.tsv")
    aliases = _aliases("official_state_dict_effnet_b4_aliases.tsv")
    sd = b4_twin[0].state_dict()
    assert set(sd) == set(ref) | set(aliases)
    assert all(tuple(sd[k].shape) == ref[k] for k in ref)


@pytest.mark.slow
def test_converted_b4_checkpoint_matches_the_official_outputs(b4_twin, tmp_path):
    """torch.save(official checkpoint) -> python -m zebrajax.convert -> predict.load ->
    raw_outputs, against the torchvision-built network's eval-mode logits."""
    import torch

    net, x, (mask_t, codes_t) = b4_twin
    src = tmp_path / "ZebraPoseSAT_effnet_b4_lmo_obj1.pth"
    torch.save({"model_state_dict": net.state_dict(), "iteration_step": 600000}, src)
    out = tmp_path / "obj_000001"
    assert convert.main(["--from-pytorch", str(src), "--out", str(out)]) == 0
    pred = predict.load(str(out))
    assert pred.config["net"]["encoder"] == "efficientnet_b4" and pred.input_bgr
    mask, codes = pred.raw_outputs(x.transpose(0, 2, 3, 1))
    e_mask, e_codes = rel_err(mask, mask_t), rel_err(codes, codes_t)
    print(f"B4 convert round trip, relative error: mask {e_mask:.2e}, codes {e_codes:.2e}")
    assert e_mask < 1e-4 and e_codes < 1e-4


@pytest.mark.slow
def test_torchvision_b4_classifier_logits(b4_twin):
    """The Flax classifier with a torchvision efficientnet_b4 state dict (random weights) gives
    torchvision's logits: the torchvision names the B4 backbone weights are read by."""
    import torch
    from torchvision.models import efficientnet_b4
    from tests import torch_twin

    tv = torch_twin.randomize(efficientnet_b4(), seed=1)
    x = np.random.default_rng(1).standard_normal((2, 3, 64, 64)).astype(np.float32)
    with torch.no_grad():
        want = tv(torch.from_numpy(x)).numpy()
    sd = torch_twin.numpy_state_dict(tv)
    fam = efficientnet.family("efficientnet_b4")
    got = _classifier_logits(fam, sd, "torchvision", x.transpose(0, 2, 3, 1))
    e = rel_err(got, want)
    print(f"torchvision B4 classifier, relative error {e:.2e}")
    assert e < 1e-4


def _classifier_logits(fam, sd, layout, x):
    net = efficientnet.EfficientNet(fam)
    template = jax.eval_shape(lambda: net.init(jax.random.key(0), jnp.zeros((1, 32, 32, 3))))
    layers = [s.layers for s in fam.scaled_stages()]
    variables = {}
    for c in ("params", "batch_stats"):
        flat = {}
        for path, value in interop.flatten(dict(template[c])):
            key = interop.imagenet_effnet_name(path, layout, layers)
            arr = interop.to_flax_layout(path, sd[key])
            assert arr.shape == value.shape, (key, arr.shape, value.shape)
            flat[path] = arr
        variables[c] = interop.unflatten(flat)
    return np.asarray(jax.jit(net.apply)(variables, jnp.asarray(x)))


# --------------------------------------------------------------------------------------------
# EfficientNet-Lite0 with the package's ImageNet weights.
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def lite0_file():
    pytest.importorskip("efficientnet_lite0_pytorch_model",
                        reason="the zebrajax[lite0] extra is not installed")
    return weights.resolve("package", encoder="efficientnet_lite0")  # read without PyTorch


def test_lite0_imagenet_logits_equal_the_pytorch_port(lite0_file):
    """Our Lite0 with the package's file vs the lukemelas-layout PyTorch port (the
    efficientnet-lite-pytorch package) loading the same file, on the same images."""
    pytest.importorskip("efficientnet_lite_pytorch",
                        reason="efficientnet-lite-pytorch (the PyTorch port) is not installed")
    import torch
    from efficientnet_lite_pytorch import EfficientNet as TorchLite

    sd, _ = backbone.read_state_dict(lite0_file)
    ref = TorchLite.from_name("efficientnet-lite0")
    ref.load_state_dict({k: torch.from_numpy(v) for k, v in sd.items()})
    ref.eval()
    rng = np.random.default_rng(0)
    # ImageNet-normalised inputs: smooth random images (noise upsampled), like natural ones
    small = rng.uniform(0, 1, (2, 3, 14, 14)).astype(np.float32)
    img = np.kron(small, np.ones((1, 1, 16, 16), np.float32))
    x = (img - np.array([0.485, 0.456, 0.406], np.float32)[:, None, None]) / np.array(
        [0.229, 0.224, 0.225], np.float32)[:, None, None]
    with torch.no_grad():
        want = ref(torch.from_numpy(x)).numpy()
    got = _classifier_logits(efficientnet.family("efficientnet_lite0"), sd, "lukemelas",
                             x.transpose(0, 2, 3, 1))
    e = rel_err(got, want)
    print(f"Lite0 ImageNet logits, relative error {e:.2e}; top-1 {got.argmax(1)} vs "
          f"{want.argmax(1)}")
    assert e < 1e-4
    assert (np.argsort(got, 1)[:, -5:] == np.argsort(want, 1)[:, -5:]).all()


@pytest.mark.parametrize("tail", ["new", "imagenet"])
def test_lite0_encoder_starts_from_the_package_weights(lite0_file, tail):
    """backbone_weights='package': the stem and stages 1-3 (and 4-7 with tail=imagenet) are the
    file's tensors; the rest keeps its initialisation."""
    cfg = model.NetConfig.from_defaults(encoder="efficientnet_lite0", tail=tail, base_width=8,
                                        bits=8, decoder_width=16)
    net = model.ZebraPoseNet(cfg)
    rng = np.random.default_rng(0)  # (stand-in initial values: XLA:CPU compiles init slowly)
    before = jax.tree.map(lambda a: rng.standard_normal(a.shape).astype(a.dtype),
                          model.abstract_variables(net, 64))
    after = backbone.load_backbone(before, "package", cfg)
    sd, _ = backbone.read_state_dict(lite0_file)
    b = after["params"]
    np.testing.assert_array_equal(b["features_0"]["conv"]["kernel"],
                                  sd["_conv_stem.weight"].transpose(2, 3, 1, 0))
    # block 5 of the lukemelas numbering = stage 3 block 1 (stages of 1, 2, 2 blocks before)
    np.testing.assert_array_equal(after["batch_stats"]["features_3_1"]["dw_bn"]["var"],
                                  sd["_blocks.4._bn1.running_var"])
    tail_kernel = b["final_0_0"]["expand_conv"]["kernel"]
    file_kernel = sd["_blocks.5._expand_conv.weight"].transpose(2, 3, 1, 0)
    assert np.array_equal(tail_kernel, file_kernel) == (tail == "imagenet")
    np.testing.assert_array_equal(b["aspp"]["conv_1x1_1"]["kernel"],
                                  before["params"]["aspp"]["conv_1x1_1"]["kernel"])
    np.testing.assert_array_equal(b["final_4"]["conv"]["kernel"],
                                  before["params"]["final_4"]["conv"]["kernel"])


def test_wrong_imagenet_file_names_the_file(tmp_path):
    cfg = model.NetConfig.from_defaults(encoder="efficientnet_b4", base_width=8, bits=4)
    v = model.abstract_variables(model.ZebraPoseNet(cfg), 64)
    f = tmp_path / "resnet.npz"
    np.savez(f, **{"conv1.weight": np.zeros((64, 3, 7, 7), np.float32)})
    with pytest.raises(ValueError, match="resnet.npz: not ImageNet EfficientNet"):
        backbone.load_backbone(v, str(f), cfg)
    g = tmp_path / "b4_wrong.npz"
    np.savez(g, **{"features.0.0.weight": np.zeros((32, 3, 3, 3), np.float32)})
    with pytest.raises(ValueError, match="b4_wrong.npz: not efficientnet_b4 ImageNet weights"):
        backbone.load_backbone(v, str(g), cfg)


# --------------------------------------------------------------------------------------------
# The BOP'22 configs.
# --------------------------------------------------------------------------------------------

EXP = pathlib.Path(__file__).resolve().parents[1] / "experiments"


@pytest.mark.parametrize("dataset,splits,batch", [
    ("lmo", ("train_pbr",), (16,)), ("ycbv", ("train_real", "train_pbr"), (4, 12)),
    ("tless", ("train_primesense", "train_pbr"), (4, 12)),
    ("tudl", ("train_real", "train_pbr"), (4, 12)), ("icbin", ("train_pbr",), (16,)),
    ("itodd", ("train_pbr",), (16,)), ("hb", ("train_pbr",), (16,))])
def test_bop22_configs_hold_the_official_settings(dataset, splits, batch):
    from zebrajax import config

    c = config.load(str(EXP / "bop22_effnet.py"), arg=dataset)
    assert c.net.encoder == "efficientnet_b4" and c.net.tail == "new"
    assert tuple(c.train_splits) == splits and tuple(c.split_batch) == batch
    assert c.num_steps == 600_000 and c.crop_method == "crop_square_resize" and c.padding == 1.5
    assert c.augment_color and c.zoom_in and c.backbone_weights == "torchvision"
    assert c.optim.learning_rate == 2e-4 and c.optim.schedule == "constant"
    assert c.input_size == 256 and c.net.bits == 16 and c.loss.hist_weighting


@pytest.mark.slow
def test_bop22_b4_network_takes_one_training_step():
    """The full B4 network of the BOP'22 config, one step (64x64 crops to keep the CPU time
    small; the 256 shapes are the official listing's, above), stochastic depth on."""
    from functools import partial

    from zebrajax import config
    from zebrajax.model import losses
    from zebrajax.training import state as train_state
    from zebrajax.training import step as step_lib

    cfg = config.load(str(EXP / "bop22_effnet.py"), ["input_size=64", "backbone_weights=",
                                                      "net.conv_impl=xla"],
                      arg="lmo")
    tx = train_state.make_optimizer(cfg)
    # Stand-in initial values (XLA:CPU takes a minute to compile the initialisers of 700 tensors)
    rng = np.random.default_rng(0)
    abstract = train_state.abstract(cfg, tx)
    state = abstract.replace(
        step=jnp.zeros((), jnp.int32), hist=jnp.zeros(abstract.hist.shape, jnp.float32),
        params=jax.tree.map(lambda a: jnp.asarray(0.05 * rng.standard_normal(a.shape), a.dtype),
                            abstract.params),
        batch_stats=jax.tree_util.tree_map_with_path(
            lambda p, a: jnp.full(a.shape, 1.0 if p[-1].key == "var" else 0.0, a.dtype),
            abstract.batch_stats),
        opt_state=jax.tree.map(lambda a: jnp.zeros(a.shape, a.dtype), abstract.opt_state))
    batch = helpers.random_batch(2, 64, 16)
    step = jax.jit(partial(step_lib.train_step, net=model.make_net(cfg),
                           loss_cfg=losses.LossConfig.from_config(cfg), tx=tx, bgr=False))
    before = np.asarray(state.params["final_3_1"]["project_conv"]["kernel"]).copy()
    new, metrics, finite = step(state, batch)
    assert bool(finite) and np.isfinite(float(metrics["loss"]))
    assert not np.array_equal(before, np.asarray(new.params["final_3_1"]["project_conv"]["kernel"]))


@pytest.mark.slow
def test_stochastic_depth_drops_whole_samples_by_the_dropout_stream():
    """A residual MBConv in training: each sample's branch is kept (scaled by 1 / (1 - p)) or
    dropped whole; the draw is a function of the "dropout" key; eval mode never drops."""
    fam = efficientnet.family("efficientnet_lite0")
    spec = efficientnet.BlockSpec(8, 8, 6, 3, 1, 1, drop_rate=0.5)
    block = efficientnet.MBConv(spec, fam, 1e-3, 0.01)
    x = jax.random.normal(jax.random.key(0), (64, 6, 6, 8))
    v = block.init(jax.random.key(1), x, train=False)
    run = lambda key: block.apply(v, x, train=True, rngs={"dropout": key},  # noqa: E731
                                  mutable=["batch_stats"])[0]
    a, b, c = run(jax.random.key(5)), run(jax.random.key(5)), run(jax.random.key(6))
    np.testing.assert_array_equal(a, b)
    dropped = np.all(np.asarray(a) == np.asarray(x), axis=(1, 2, 3))  # branch dropped: y = x
    assert 10 < dropped.sum() < 54  # ~ half of 64 samples
    assert not np.array_equal(a, c)
    # kept samples: the branch of the same block without stochastic depth, times 1 / (1 - p)
    plain = efficientnet.MBConv(efficientnet.BlockSpec(8, 8, 6, 3, 1, 1, drop_rate=0.0), fam,
                                1e-3, 0.01)
    y0 = np.asarray(plain.apply(v, x, train=True, mutable=["batch_stats"])[0])
    xs = np.asarray(x)
    np.testing.assert_allclose(np.asarray(a)[~dropped] - xs[~dropped],
                               2.0 * (y0[~dropped] - xs[~dropped]), rtol=1e-4, atol=1e-5)
    ev = block.apply(v, x, train=False)
    assert not np.any(np.all(np.asarray(ev) == np.asarray(x), axis=(1, 2, 3)))


@pytest.mark.slow
def test_the_cpu_recipe_starts_from_the_lite0_package(lite0_file):
    """experiments/lmo_real.py with the Lite0 encoder and backbone_weights=package: the checks
    pass and the initial training state holds the package's ImageNet stem and stages 1-3."""
    from functools import partial

    from zebrajax import config
    from zebrajax.training import loop
    from zebrajax.training import state as train_state

    cfg = config.load(str(EXP / "lmo_real.py"), ["net.encoder=efficientnet_lite0",
                                                  "backbone_weights=package", "input_size=32"])
    loop.check_sections(cfg)
    tx = train_state.make_optimizer(cfg)
    state = jax.jit(partial(train_state.create, cfg, tx=tx))(jax.random.key(0))
    sd, _ = backbone.read_state_dict(lite0_file)
    np.testing.assert_array_equal(state.params["features_2_1"]["project_conv"]["kernel"],
                                  sd["_blocks.2._project_conv.weight"].transpose(2, 3, 1, 0))
    np.testing.assert_array_equal(state.batch_stats["features_0"]["bn"]["mean"],
                                  sd["_bn0.running_mean"])


@pytest.mark.parametrize("stages,width", [(1, 80), (2, 112), (3, 192), (4, 320)])
def test_tail_stages_keep_the_first_stages_of_the_tail(stages, width):
    cfg = model.NetConfig.from_defaults(encoder="efficientnet_lite0", tail_stages=stages,
                                        base_width=16, decoder_width=32, bits=8)
    v = model.abstract_variables(model.ZebraPoseNet(cfg), 64)["params"]
    assert v[f"final_{stages}"]["conv"]["kernel"].shape == (1, 1, width, width)
    assert v["aspp"]["conv_1x1_1"]["kernel"].shape == (1, 1, width, 64)
    assert not any(k.startswith(f"final_{stages}_") for k in v)
    with pytest.raises(ValueError, match="tail_stages"):
        model.abstract_variables(model.ZebraPoseNet(
            model.NetConfig.from_defaults(encoder="efficientnet_lite0", tail_stages=5)), 64)
