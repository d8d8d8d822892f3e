"""model: the official tensor list, the transposed convolution, output shapes, one full step."""

import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from zebrajax.model import interop
from zebrajax.model import network as model

REF = pathlib.Path(__file__).resolve().parents[1].parent / "shared" / "reference"


def _shapes(net, size=256):
    return jax.eval_shape(lambda k: model.init_variables(net, k, size), jax.random.key(0))


def _reference(name):
    path = REF / name
    if not path.is_file():
        pytest.skip(f"official state-dict listing not found at {path}; skipping")
    return interop.read_reference_tsv(path)


@pytest.mark.parametrize("radix,bits,tsv,total", [
    (2, 16, "official_state_dict.tsv", 29_112_977),
    (4, 16, "official_state_dict_r4.tsv", 29_118_113)])
def test_every_official_tensor_has_its_shape(radix, bits, tsv, total):
    ref = _reference(tsv)
    net = model.ZebraPoseNet(model.NetConfig.from_defaults(bits=bits, radix=radix))
    v = _shapes(net)
    assert model.count_params(v["params"]) == total
    ours = interop.to_official(jax.tree.map(lambda s: np.zeros(s.shape, s.dtype), v))
    canonical = {k: s for k, s in ref.items()
                 if interop.canonical(k) == k and not k.endswith("num_batches_tracked")}
    assert set(ours) == set(canonical)
    for k, shape in canonical.items():
        assert ours[k].shape == shape, k
    # Every alias resolves to a tensor of the same shape.
    for k, shape in ref.items():
        if not k.endswith("num_batches_tracked"):
            assert canonical[interop.canonical(k)] == shape
    n_bn = sum(1 for k in canonical if k.endswith("running_mean"))
    assert n_bn == 48


def test_radix_256_parameter_count():
    v = _shapes(model.ZebraPoseNet(model.NetConfig.from_defaults(bits=16, radix=256)))
    assert model.count_params(v["params"]) == 29_272_193  # zebrapose-reference §5.2
    v = _shapes(model.ZebraPoseNet(model.NetConfig.from_defaults(bits=16, radix=16)))
    assert model.count_params(v["params"]) == 29_128_385


def test_transposed_conv_matches_pytorch_definition():
    """UpBlock's ConvTranspose == PyTorch ConvTranspose2d(3, stride 2, pad 1, output_padding 1),
    written out as its scatter-add definition."""
    import flax.linen as nn

    rng = np.random.default_rng(0)
    H, W, ci, co = 5, 4, 3, 2
    x = rng.normal(size=(1, H, W, ci)).astype(np.float32)
    w_torch = rng.normal(size=(ci, co, 3, 3)).astype(np.float32)  # (in, out, kh, kw)
    s, p, op, k = 2, 1, 1, 3
    Ho, Wo = (H - 1) * s - 2 * p + k + op, (W - 1) * s - 2 * p + k + op
    ref = np.zeros((1, Ho, Wo, co))
    for y in range(H):
        for xx in range(W):
            for ky in range(k):
                for kx in range(k):
                    oy, ox = y * s - p + ky, xx * s - p + kx
                    if 0 <= oy < Ho and 0 <= ox < Wo:
                        ref[0, oy, ox] += x[0, y, xx] @ w_torch[:, :, ky, kx]
    conv = nn.ConvTranspose(co, (3, 3), strides=(2, 2), padding=((1, 2), (1, 2)),
                            transpose_kernel=True, use_bias=False)
    # interop's layout rule for this kernel: torch (in, out, kh, kw) -> flax (kh, kw, out, in).
    kernel = interop.to_flax_layout(("deconv", "kernel"), w_torch)
    y = conv.apply({"params": {"kernel": kernel}}, x)
    assert y.shape == (1, 2 * H, 2 * W, co)
    np.testing.assert_allclose(np.asarray(y), ref, rtol=1e-5, atol=1e-5)


@pytest.fixture(scope="module")
def tiny():
    net = model.ZebraPoseNet(model.NetConfig.from_defaults(bits=8, base_width=8, blocks=(1, 1, 1, 1)))
    return net, jax.jit(lambda k: model.init_variables(net, k, 64))(jax.random.key(0))


@pytest.mark.slow
def test_small_config_shapes_and_modes(tiny):
    net, v = tiny
    x = jnp.asarray(np.random.default_rng(0).normal(size=(2, 64, 48, 3)), jnp.float32)
    out = jax.jit(net.apply)(v, x)
    assert out["mask"].shape == (2, 32, 24) and out["codes"].shape == (2, 32, 24, 8)
    out_t, upd = jax.jit(lambda v, x: net.apply(v, x, train=True, mutable=["batch_stats"]))(v, x)
    assert not np.allclose(np.asarray(out_t["mask"]), np.asarray(out["mask"]))  # batch statistics
    changed = jax.tree.map(lambda a, b: bool(np.any(np.asarray(a) != np.asarray(b))),
                           upd["batch_stats"], v["batch_stats"])
    assert all(jax.tree.leaves(changed))
    net4 = model.ZebraPoseNet(model.NetConfig.from_defaults(bits=8, radix=16, base_width=8, blocks=(1, 1, 1, 1)))
    out4 = jax.eval_shape(net4.init_with_output, jax.random.key(0), x)[0]
    assert out4["codes"].shape == (2, 32, 24, 2, 16)
    with pytest.raises(ValueError, match="multiples of 8"):
        jax.eval_shape(net.apply, v, jnp.zeros((1, 60, 60, 3)))


def test_decoder_width_narrows_only_the_upsampling_blocks():
    x = jnp.zeros((1, 64, 64, 3), jnp.float32)

    def shapes(**kw):
        net = model.ZebraPoseNet(model.NetConfig.from_defaults(bits=8, base_width=8, blocks=(1, 1, 1, 1), **kw))
        v = jax.eval_shape(net.init, jax.random.key(0), x)
        return {"/".join(str(getattr(k, "key", k)) for k in path): leaf.shape
                for path, leaf in jax.tree_util.tree_flatten_with_path(v["params"])[0]}

    paper, default, narrow = shapes(), shapes(decoder_width=32), shapes(decoder_width=12)
    assert default == paper  # 4 x base_width = 32 is the default
    differ = {k for k in paper if paper[k] != narrow[k]}
    assert differ and all(k.startswith(("upsample_", "conv_1x1_4")) for k in differ), differ
    # upsample_1 reads the 4w = 32 ASPP features and writes 12; upsample_2 reads 12 + 8 (x_64).
    # (A transposed kernel is stored (kh, kw, out, in).)
    assert narrow["upsample_1/deconv/kernel"] == (3, 3, 12, 32)
    assert narrow["upsample_2/deconv/kernel"] == (3, 3, 12, 12 + 8)
    assert narrow["upsample_2/conv2/kernel"] == (3, 3, 12, 12)
    assert narrow["conv_1x1_4/kernel"] == (1, 1, 12 + 8, 1 + 8)  # + x_128 (w = 8)


def test_official_round_trip(tiny):
    net, v = tiny
    sd = interop.to_official(v)
    sd["net.resnet.resnet.1.num_batches_tracked"] = np.array(3)
    # An alias key replaces its canonical twin.
    sd["net.resnet.resnet_layer_1.0.weight"] = sd.pop("net.resnet.resnet.0.weight")
    back = interop.from_official(sd, v)
    same = jax.tree.map(lambda a, b: np.array_equal(np.asarray(a), np.asarray(b)), back, dict(v))
    assert all(jax.tree.leaves(same))
    del sd["net.aspp.conv_1x1_4.bias"]
    with pytest.raises(ValueError, match="missing net.aspp.conv_1x1_4.bias"):
        interop.from_official(sd, v)


def test_torch_default_init_bounds(tiny):
    net, v = tiny
    k = np.asarray(v["params"]["layer4_0"]["conv1"]["kernel"])  # fan_in = 3 * 3 * 16
    bound = 1 / np.sqrt(3 * 3 * 16)
    assert np.abs(k).max() <= bound and np.abs(k).max() > 0.9 * bound
    b = np.asarray(v["params"]["conv_1x1_4"]["bias"])
    assert np.abs(b).max() <= 1 / np.sqrt(40)  # head fan_in: 4*8 + 8 channels
