"""config: experiment files, typed overrides, locked keys."""

import pathlib

import pytest

from zebrajax import config
from zebrajax.training import loop
from zebrajax.model import network as model

EXP = pathlib.Path(__file__).resolve().parents[1] / "experiments"


def test_paper_configs():
    y = config.load(str(EXP / "ycbv.py"))
    assert len(y.objects) == 21 and y.split_batch == (4, 28) and config.batch_size(y) == 32
    assert y.optim.learning_rate == 2e-4 and y.num_steps == 380_000
    assert (y.input_size, y.net.bits, y.net.radix) == (256, 16, 2)
    assert (y.loss.sharpness, y.loss.center, y.loss.code_weight, y.loss.ema) == (3.0, 0.51, 3.0, 0.05)
    assert y.min_visib_fract == 0.2 and y.crop_method == "crop_resize"
    # the official inference path: RANSAC/EPnP, 2 image px, 150 iterations, no extra refinement
    assert (y.pnp.solver, y.pnp.threshold, y.pnp.threshold_units, y.pnp.iterations,
            y.pnp.refine) == ("ransac_epnp", 2.0, "image", 150, "none")
    lmo = config.load(str(EXP / "lmo.py"))
    assert lmo.objects == (1, 5, 6, 8, 9, 10, 11, 12) and lmo.split_batch == (8, 24)
    bop = config.load(str(EXP / "lmo.py"), arg="bop")
    assert bop.train_splits == ("train_pbr",) and bop.crop_method == "crop_square_resize"
    q = config.load(str(EXP / "quickstart.py"))
    assert q.synthetic.demo and q.synthetic.images > 0


def test_typed_overrides():
    c = config.load(str(EXP / "ycbv.py"), ["num_steps=10", "optim.learning_rate=1e-3",
                                            "objects=2,15", "loss.hist_weighting=false",
                                            "net.blocks=1,1,1,1", "dataset_root=/x"])
    assert c.num_steps == 10 and isinstance(c.num_steps, int)
    assert c.optim.learning_rate == 1e-3
    assert c.objects == (2, 15) and c.net.blocks == (1, 1, 1, 1)
    assert c.loss.hist_weighting is False and c.dataset_root == "/x"


def test_mistyped_overrides_are_errors():
    with pytest.raises(KeyError, match="num_step"):
        config.load(str(EXP / "ycbv.py"), ["num_step=10"])
    with pytest.raises(KeyError, match="no section 'optimizer'"):
        config.load(str(EXP / "ycbv.py"), ["optimizer.lr=1"])
    with pytest.raises(ValueError, match="expected an int"):
        config.load(str(EXP / "ycbv.py"), ["num_steps=ten"])
    with pytest.raises(ValueError, match="key=value"):
        config.load(str(EXP / "ycbv.py"), ["num_steps"])
    with pytest.raises(ValueError, match="histogram weighting exists only for binary codes"):
        loop.check_sections(config.load(str(EXP / "ycbv.py"), ["net.radix=4"]))
    with pytest.raises(ValueError, match="unknown crop method 'crop'"):
        loop.check_sections(config.load(str(EXP / "ycbv.py"), ["crop_method=crop"]))
    with pytest.raises(ValueError, match="synthetic.views"):
        loop.check_sections(config.load(str(EXP / "ycbv.py"), ["synthetic.views=below"]))
    with pytest.raises(FileNotFoundError, match="nope.py"):
        config.load("nope.py")
    c = config.load(str(EXP / "ycbv.py"))
    with pytest.raises(AttributeError):
        c.not_a_field = 1  # locked


def test_network_fields_reach_the_model_and_old_configs_keep_the_paper_defaults():

    c = config.load(str(EXP / "ycbv.py"), ["net.decoder_width=32", "net.aspp_rates=2,4,6"])
    n = model.NetConfig.from_config(c)
    assert (n.decoder_width, n.decoder_features, n.aspp_rates) == (32, 32, (2, 4, 6))
    assert model.NetConfig.from_config(config.load(str(EXP / "ycbv.py"))) == model.NetConfig.from_defaults(bits=16)
    # A config saved before these fields existed (a workdir's JSON), restored onto base().
    old = {"net": {"bits": 8, "radix": 2, "base_width": 16, "blocks": [1, 1, 1, 1]}}
    n = model.NetConfig.from_config(config.restore(old))
    assert (n.blocks, n.decoder_features, n.aspp_rates) == ((1, 1, 1, 1), 64, (6, 12, 18))


def test_restore_lays_a_saved_config_over_the_defaults():
    import json

    c = config.load(str(EXP / "quickstart.py"))
    saved = json.loads(c.to_json())  # what a checkpoint holds: tuples are lists
    assert isinstance(saved["zoom_scale"], list)
    r = config.restore(saved)
    assert r.to_dict() == c.to_dict() and isinstance(r.zoom_scale, tuple)
    # Fields missing from an old checkpoint keep base()'s defaults; JSON ints fill float fields.
    del saved["pnp"], saved["zoom_shift"], saved["net"]["aspp_rates"]
    saved["padding"] = 1
    r = config.restore(saved)
    b = config.base()
    assert r.pnp.to_dict() == b.pnp.to_dict() and r.zoom_shift == b.zoom_shift == 0.25
    assert r.net.aspp_rates == (6, 12, 18) and r.padding == 1.0 and r.net.decoder_width == 32
    with pytest.raises(KeyError, match="net.depth"):
        config.restore({"net": {"depth": 3}})  # a field this version does not know
    with pytest.raises(ValueError, match="net.bits"):
        config.restore({"net": {"bits": "sixteen"}})
    with pytest.raises(ValueError, match="objects"):
        config.restore({"objects": 1})
    with pytest.raises(ValueError, match="split_batch"):
        config.restore({"split_batch": [8]})  # validated: two train_splits


@pytest.mark.parametrize("seed,data_seed,want", [(3, -1, 3), (3, 0, 0), (0, 7, 7)])
def test_data_seed_sets_the_scenes_and_encodings(monkeypatch, tmp_path, seed, data_seed, want):
    """data_seed (-1 = seed) seeds the synthesized splits (train, test + 10,000) and the surface
    encodings; seed alone is left to the network and the batches."""
    from zebrajax.data import prepare

    calls = []
    monkeypatch.setattr(prepare.synthesis, "synthesize",
                        lambda s, root, n, split, seed, progress: calls.append((split, seed)))
    monkeypatch.setattr(prepare.folder, "find_models", lambda d: {1: "m.ply"})
    monkeypatch.setattr(prepare.folder, "encode_folder",
                        lambda wanted, out, bits, seed, progress: calls.append(("encode", seed)))
    monkeypatch.setattr(prepare.labels_lib, "run", lambda *a, **k: None)
    cfg = config.base()
    cfg.dataset_root, cfg.seed, cfg.data_seed = str(tmp_path), seed, data_seed
    cfg.train_splits, cfg.split_batch, cfg.test_split = ("train_pbr",), (4,), "test"
    cfg.synthetic.demo, cfg.synthetic.images, cfg.synthetic.test_images = True, 2, 1
    (tmp_path / "train_pbr").mkdir()
    prepare.prepare(cfg, progress=False)
    assert calls == [("train_pbr", want), ("test", want + 10_000), ("encode", want)]


def test_data_seed_errors():
    cfg = config.base()
    cfg.data_seed = -2
    with pytest.raises(ValueError, match="data_seed"):
        config.validate(cfg)
