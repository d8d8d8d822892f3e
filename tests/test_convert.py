"""convert: official ZebraPose state dicts -> zebrajax variables and workdirs.

With PyTorch (the ``torch`` extra): a PyTorch twin of the official network (``torch_twin``), whose
state-dict keys and shapes are asserted equal to ``official_state_dict.tsv``, with random weights
and BatchNorm statistics, is converted and both networks run on the same random input in eval
mode.  Relative error = max|zebrajax - torch| / max|torch|, per output (mask logits, code
logits); it must be < 1e-4.  Without PyTorch, the same paths run on ``.npz`` / ``.safetensors``
state dicts made with ``zebrajax.interop.to_official`` from random Flax variables.
"""

import json
import pathlib
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from zebrajax import convert
from zebrajax import predict
from zebrajax.model import backbone
from zebrajax.model import interop
from zebrajax.model import network as model
from zebrajax.model import official
from zebrajax.surface import encoding
from zebrajax.surface import official as official_codes

REF = pathlib.Path(__file__).resolve().parents[1].parent / "shared" / "reference"
TORCH_REASON = "PyTorch is not installed (pip install 'zebrajax[torch]'); skipping the PyTorch twin"
MEAN = np.array([0.485, 0.456, 0.406], np.float32)  # ImageNet RGB statistics
STD = np.array([0.229, 0.224, 0.225], np.float32)
SMALL = model.NetConfig.from_defaults(bits=4, base_width=8, blocks=(1, 1, 1, 1))  # tiny, for CPU-fast paths
K = np.array([[500.0, 0, 80], [0, 500.0, 60], [0, 0, 1]])


def rel_err(a, b) -> float:
    """max|a - b| / max|b|."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.abs(a - b).max() / np.abs(b).max())


def _reference(name):
    path = REF / name
    if not path.is_file():
        pytest.skip(f"official state-dict listing not found at {path}; skipping")
    return interop.read_reference_tsv(path)


def tiny_encoding(bits: int, seed: int = 0) -> encoding.SurfaceEncoding:
    """A stand-in surface encoding (random prefix tables), enough for the predictor."""
    rng = np.random.default_rng(seed)
    return encoding.SurfaceEncoding(
        vertices=rng.normal(size=(8, 3)).astype(np.float32) * 50,
        faces=np.array([[0, 1, 2]], np.int32), vertex_codes=np.zeros(8, np.uint32),
        face_codes=np.zeros(1, np.uint32), bits=bits, seed=seed,
        centers=tuple((rng.normal(size=(2**j, 3)) * 50).astype(np.float32)
                      for j in range(1, bits + 1)))


def official_dict(variables, seed: int = 0) -> dict:
    """``to_official`` plus what the official files add: the aliased keys and the BN
    ``num_batches_tracked`` counters."""
    sd = interop.to_official(variables)
    for alias, target in interop.ALIASES:
        sd.update({alias + k[len(target):]: v for k, v in list(sd.items()) if k.startswith(target)})
    for k in [k for k in sd if k.endswith(".running_mean")]:
        sd[k[: -len("running_mean")] + "num_batches_tracked"] = np.array(seed + 7, np.int64)
    return sd


@pytest.fixture(scope="module")
def small_net():
    """(net, variables with random weights and BN statistics) of the tiny network."""
    rng = np.random.default_rng(2)

    def fill(path, s):
        name = path[-1].key
        if name == "kernel":  # fan-in scaled, so that activations stay O(1)
            fan_in = np.prod(s.shape[:-1])
            return (rng.standard_normal(s.shape) / np.sqrt(fan_in)).astype(np.float32)
        if name in ("scale", "var"):
            return (0.5 + rng.random(s.shape)).astype(np.float32)
        return (0.2 * rng.standard_normal(s.shape)).astype(np.float32)  # biases, means

    template = official.template_variables(SMALL, 64)  # shapes only: no init to compile
    return model.ZebraPoseNet(SMALL), jax.tree.map_with_path(fill, template)


def _tree_equal(a, b) -> bool:
    la, lb = jax.tree.leaves_with_path(a), jax.tree.leaves_with_path(b)
    return [p for p, _ in la] == [p for p, _ in lb] and all(
        np.array_equal(np.asarray(x), np.asarray(y)) for (_, x), (_, y) in zip(la, lb))


# --------------------------------------------------------------------------------------------
# Without PyTorch.
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("tsv,radix", [("official_state_dict.tsv", 2),
                                       ("official_state_dict_r4.tsv", 4)])
def test_network_is_read_from_the_official_listing(tsv, radix):
    ref = _reference(tsv)
    shapes = {k: jax.ShapeDtypeStruct(s, np.float32) for k, s in ref.items()}
    cfg = official.infer_net_config(shapes, tsv)
    assert (cfg.bits, cfg.radix, cfg.base_width, cfg.blocks) == (16, radix, 64, (3, 4, 6, 3))
    expected = official.expected_shapes(official.template_variables(cfg))
    canonical = {k: s for k, s in ref.items()
                 if interop.canonical(k) == k and not k.endswith("num_batches_tracked")}
    assert expected == canonical


@pytest.mark.slow
@pytest.mark.parametrize("fmt", ["npz", "safetensors"])
def test_state_dict_file_round_trip_without_torch(tmp_path, small_net, fmt):
    """interop.to_official of random variables -> file -> CLI -> predict.load: the same
    variables, raw outputs of the network, no encoding needed for raw_outputs."""
    net, variables = small_net
    sd = official_dict(variables)
    src = tmp_path / f"official.{fmt}"
    if fmt == "npz":
        np.savez(src, **{"module." + k: v for k, v in sd.items()})  # DataParallel prefix too
    else:
        st = pytest.importorskip("safetensors.numpy", reason="safetensors is not installed")
        st.save_file({k: np.ascontiguousarray(v) for k, v in sd.items()}, str(src))
    out = tmp_path / "obj_000003"
    assert convert.main(["--from-pytorch", str(src), "--out", str(out), "input_size=64"]) == 0
    pred = predict.load(str(out))
    assert pred.obj_id == 3 and pred.input_bgr and pred.config["input_bgr"]
    assert _tree_equal(pred.variables, variables)
    x = np.random.default_rng(0).standard_normal((2, 64, 64, 3)).astype(np.float32)
    mask, codes = pred.raw_outputs(x)
    ref = net.apply(variables, jnp.asarray(x), train=False)
    # jit vs eager: the same arithmetic up to float32 rounding.
    np.testing.assert_allclose(mask, np.asarray(ref["mask"]), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(codes, np.asarray(ref["codes"]), rtol=1e-5, atol=1e-6)
    assert mask.shape == (2, 32, 32) and codes.shape == (2, 32, 32, 4)
    with pytest.raises(ValueError, match="--codes"):
        pred.predict(np.zeros((120, 160, 3), np.uint8), K, [[30, 20, 60, 50]])


def test_predictor_feeds_bgr_normalised_with_rgb_statistics(tmp_path, small_net):
    """The official input convention: predict() on an RGB image == raw_outputs() on the crop
    with its channels reversed, normalised with the RGB ImageNet mean/std."""
    net, variables = small_net
    src = tmp_path / "official.npz"
    np.savez(src, **official_dict(variables))
    codes = tmp_path / "codes.npz"
    encoding.save(tiny_encoding(4), codes)
    out = tmp_path / "model"
    assert convert.main(["--from-pytorch", str(src), "--out", str(out), "--obj-id", "9",
                         "--codes", str(codes), "input_size=64"]) == 0
    assert (out / predict.ENCODING_FILE).read_bytes() == codes.read_bytes()
    pred = predict.load(str(out))
    assert pred.obj_id == 9 and pred.encoding.bits == 4
    image = np.random.default_rng(3).integers(0, 256, (120, 160, 3), dtype=np.uint8)
    box = [[30, 20, 60, 50]]
    timings = {}
    (pose,) = pred.predict(image, K, box, timings=timings)  # random weights: any pose or none
    mask, code_logits, _ = timings["outputs"]
    rois, _ = pred.crops(image, box)
    bgr = (rois[..., ::-1].astype(np.float32) / 255.0 - MEAN) / STD
    want_mask, want_codes = pred.raw_outputs(bgr)
    np.testing.assert_allclose(mask, want_mask, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(code_logits, want_codes, rtol=1e-5, atol=1e-5)
    rgb = (rois.astype(np.float32) / 255.0 - MEAN) / STD  # the test can tell the two apart
    assert np.abs(pred.raw_outputs(rgb)[1] - code_logits).max() > 1e-3


def test_official_code_table(tmp_path, small_net):
    """Class_CorresPoint*.txt -> an encoding: the leaf table, NaN classes from their parent
    prefix, coarser prefixes the NaN-skipping unweighted mean of their leaves."""
    rng = np.random.default_rng(4)
    pts = rng.normal(size=(16, 3)) * 40
    pts[5] = np.nan
    lines = ["16 2 4"] + [f"{i} " + ("-nan -nan -nan" if i == 5 else
                                    " ".join(f"{v:.6f}" for v in pts[i])) for i in range(16)]
    txt = tmp_path / "Class_CorresPoint000001.txt"
    txt.write_text("\n".join(lines) + "\n")
    enc = official_codes.read_official_codes(txt)
    assert enc.bits == 4 and not any(np.isnan(c).any() for c in enc.centers)
    leaves = np.round(pts, 6)
    np.testing.assert_allclose(enc.table(1)[0], np.nanmean(leaves[:8], axis=0), rtol=1e-5)
    np.testing.assert_allclose(enc.table(3)[2], leaves[4], rtol=1e-5)  # {4, 5}: 5 is empty
    np.testing.assert_allclose(enc.table(4)[5], leaves[4], rtol=1e-5)  # filled from its parent
    np.testing.assert_allclose(enc.table(4)[7], leaves[7], rtol=1e-5)
    # Through the CLI: the workdir's encoding.npz is a regular zebrajax encoding.
    net, variables = small_net
    src = tmp_path / "official.npz"
    np.savez(src, **official_dict(variables))
    out = tmp_path / "obj_000001"
    assert convert.main(["--from-pytorch", str(src), "--out", str(out), "--codes", str(txt),
                         "input_size=64"]) == 0
    np.testing.assert_array_equal(encoding.load(out / predict.ENCODING_FILE).table(4),
                                  enc.table(4))
    bad = tmp_path / "bad.txt"
    bad.write_text("16 4 2\n0 1 2 3\n")
    with pytest.raises(ValueError, match="bad.txt"):
        official_codes.read_official_codes(bad)


def test_errors_name_the_file_and_the_key(tmp_path, small_net, capsys):
    _, variables = small_net
    sd = official_dict(variables)

    def fails(d, match):
        src = tmp_path / "broken.npz"
        np.savez(src, **d)
        with pytest.raises(ValueError, match=match) as e:
            official.variables_from_state_dict(backbone.read_state_dict(src)[0], str(src))
        assert "broken.npz" in str(e.value)

    fails({k: v for k, v in sd.items() if k != "net.aspp.conv_3x3_2.bias"},
          "missing net.aspp.conv_3x3_2.bias")
    fails(dict(sd, **{"net.resnet.layer5.0.conv2.weight": np.zeros((64, 64, 3, 1), np.float32)}),
          r"net.resnet.layer5.0.conv2.weight has shape \(64, 64, 3, 1\)")
    fails(dict(sd, **{"net.aspp.extra.weight": np.zeros(3, np.float32)}),
          "unknown keys net.aspp.extra.weight")
    alias = "net.resnet.resnet_layer_1.0.weight"
    fails(dict(sd, **{alias: sd[alias] + 1}), f"{alias} differs from net.resnet.resnet.0.weight")
    fails({"conv1.weight": np.zeros((64, 3, 7, 7), np.float32)}, "backbone_weights")
    # The CLI prints the message and returns 1; a non-empty --out is refused.
    src = tmp_path / "ok.npz"
    np.savez(src, **sd)
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("")
    assert convert.main(["--from-pytorch", str(src), "--out", str(tmp_path / "full")]) == 1
    assert "new or empty folder" in capsys.readouterr().err
    assert convert.main(["--from-pytorch", str(src), "--out", str(tmp_path / "obj_000002"),
                         "--obj-id", "4"]) == 1
    assert "disagrees" in capsys.readouterr().err
    assert convert.main(["--from-pytorch", str(src), "--out", str(tmp_path / "o"),
                         "net.base_width=16"]) == 1
    assert "overrides change the network" in capsys.readouterr().err
    assert convert.main(["--from-pytorch", str(tmp_path / "nope.pth"), "--out",
                         str(tmp_path / "o2")]) == 1
    assert "nope.pth: weight file not found" in capsys.readouterr().err


def test_pth_without_torch_is_read_or_named(tmp_path, monkeypatch):
    """Without PyTorch a .pth is still read (zebrajax.model.pth); a file that is not one is an
    error naming the file, not an ImportError asking for torch."""
    src = tmp_path / "model.pth"
    src.write_bytes(b"not read")
    monkeypatch.setitem(sys.modules, "torch", None)  # import torch -> ImportError
    with pytest.raises(ValueError, match=r"model\.pth: .*not a PyTorch file"):
        backbone.read_state_dict(src)


# --------------------------------------------------------------------------------------------
# With PyTorch: the twin of the official network.
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def twin():
    """(torch twin in eval mode, its numpy state dict, input (1, 3, 256, 256), outputs)."""
    torch = pytest.importorskip("torch", reason=TORCH_REASON)
    from tests import torch_twin

    torch.manual_seed(0)
    net = torch_twin.randomize(torch_twin.BinaryCodeNet(), seed=0)
    x = np.random.default_rng(0).standard_normal((1, 3, 256, 256)).astype(np.float32)
    with torch.no_grad():
        mask, codes = net(torch.from_numpy(x))
    # NCHW -> the zebrajax layouts: mask (B, 128, 128), codes (B, 128, 128, 16).
    return net, torch_twin.numpy_state_dict(net), x, (mask.numpy()[:, 0],
                                                      codes.numpy().transpose(0, 2, 3, 1))


def test_twin_has_exactly_the_official_tensors(twin):
    ref = _reference("official_state_dict.tsv")
    sd = twin[0].state_dict()
    assert list(sd) == list(ref)  # the same keys, in the same order
    assert {k: tuple(v.shape) for k, v in sd.items()} == ref


@pytest.mark.slow
def test_converted_network_matches_pytorch(twin):
    _, sd, x, (mask_t, codes_t) = twin
    variables, cfg = official.variables_from_state_dict(sd, "twin")
    assert cfg == model.NetConfig.from_defaults()
    out = model.ZebraPoseNet(cfg).apply(variables, jnp.asarray(x.transpose(0, 2, 3, 1)),
                                        train=False)
    e_mask, e_codes = rel_err(out["mask"], mask_t), rel_err(out["codes"], codes_t)
    print(f"relative error (max|a-b|/max|b|): mask {e_mask:.2e}, codes {e_codes:.2e}")
    assert e_mask < 1e-4 and e_codes < 1e-4


@pytest.mark.slow
def test_cli_round_trip_of_a_published_style_checkpoint(twin, tmp_path):
    """torch.save({model_state_dict, optimizer_state_dict, iteration_step, best_score}) ->
    python -m zebrajax.convert -> predict.load -> raw_outputs == the twin's outputs; a bare
    state dict (with a DataParallel prefix) gives the same variables."""
    import torch

    net, sd, x, (mask_t, codes_t) = twin
    # as zebrapose/train.py saves: Adam's state after a step, and best_score an np.mean(...)
    # (a numpy.float64 in the pickle, which torch.load(weights_only=True) refuses)
    opt = torch.optim.Adam(net.parameters(), lr=0.0)  # a step that leaves the weights as they are
    g = torch.Generator().manual_seed(0)
    for p in net.parameters():
        p.grad = torch.randn(p.shape, generator=g)
    opt.step()
    opt.zero_grad()
    best = np.mean([0.81, 0.85])
    assert type(best) is np.float64
    src = tmp_path / "lmo_obj_5.pth"
    torch.save({"model_state_dict": net.state_dict(), "optimizer_state_dict": opt.state_dict(),
                "iteration_step": 380000, "best_score": best}, src)
    with pytest.raises(Exception, match="numpy"):
        torch.load(src, weights_only=True)
    codes = tmp_path / "codes.npz"
    encoding.save(tiny_encoding(16), codes)
    out = tmp_path / "obj_000005"
    assert convert.main(["--from-pytorch", str(src), "--out", str(out), "--codes", str(codes),
                         "crop_method=crop_resize"]) == 0
    pred = predict.load(str(out))
    assert pred.obj_id == 5 and pred.input_bgr and pred.crop_method == "crop_resize"
    assert pred.checkpoint["step"] == 380000
    info = json.loads((out / convert.CONVERTED_FILE).read_text())
    assert info["checkpoint_fields"]["best_score"] == float(best) and info["step"] == 380000
    mask, code_logits = pred.raw_outputs(x.transpose(0, 2, 3, 1))
    e_mask, e_codes = rel_err(mask, mask_t), rel_err(code_logits, codes_t)
    print(f"CLI round trip, relative error: mask {e_mask:.2e}, codes {e_codes:.2e}")
    assert e_mask < 1e-4 and e_codes < 1e-4

    bare = tmp_path / "bare.pth"
    torch.save({"module." + k: v for k, v in net.state_dict().items()}, bare)
    out2 = tmp_path / "bare_out"
    assert convert.main(["--from-pytorch", str(bare), "--out", str(out2)]) == 0
    pred2 = predict.load(str(out2))
    assert pred2.checkpoint["step"] == 0 and pred2.obj_id == 0
    assert _tree_equal(pred2.variables, pred.variables)
