"""experiments/lmo_real_gpu.py: the table-top synthesis fed to the full-size network, one step
(demo objects at 320x240 and 64 px crops keep it to a CPU minute; the paper net's 256 shapes are
checked in test_model)."""

import json
import pathlib

import pytest

from zebrajax import config
from zebrajax.training import loop

ROOT = pathlib.Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_the_gpu_recipe_takes_a_step(tmp_path):
    cfg = config.load(str(ROOT / "experiments" / "lmo_real_gpu.py"), [
        f"dataset_root={tmp_path / 'data'}", "synthetic.demo=true", "synthetic.models=",
        "objects=1", "dataset=demo", "synthetic.images=3", "synthetic.test_images=0",
        "synthetic.width=320", "synthetic.height=240", "synthetic.workers=1", "num_workers=0",
        "input_size=64", "split_batch=2", "num_steps=1", "checkpoint_every=1", "log_every=1",
        "backbone_weights=",  # (the real config downloads ImageNet weights)
        # scikit-image's photos stand in for the recipe's ufoai ones (an apt package, not pip)
        "synthetic.backgrounds=skimage", "train_backgrounds=skimage"])
    assert cfg.net.base_width == 64 and tuple(cfg.net.blocks) == (3, 4, 6, 3)
    assert cfg.synthetic.views == "table" and cfg.synthetic.distractors > 0
    assert cfg.synthetic.camera_effects and cfg.augment_color and cfg.synthetic.camera_exposure
    assert cfg.train_background_p == 0.5
    out = loop.train_all(cfg, str(tmp_path / "run"), progress=False)
    assert out[1]["step"] == 1 and out[1]["loss"] > 0
    rec = json.loads((tmp_path / "data" / "train_pbr" / "synthesis.json").read_text())
    assert rec["config"]["views"] == "table" and rec["config"]["distractors"] > 0


def test_the_gpu_recipe_is_the_paper_network_on_lmo_real_scenes():
    """Without a step: the paper's network and schedule (as the docstring states them) fed with
    the table-top scenes of experiments/lmo_real.py, whose synthesizer it shares field by field
    (all but the image counts and the rendering processes)."""
    gpu = config.load(str(ROOT / "experiments" / "lmo_real_gpu.py"))
    cpu = config.load(str(ROOT / "experiments" / "lmo_real.py"))
    assert gpu.net.encoder == "resnet34" and gpu.input_size == 256 and gpu.net.bits == 16
    assert gpu.net.base_width == 64 and tuple(gpu.net.blocks) == (3, 4, 6, 3)
    assert tuple(gpu.split_batch) == (32,) and gpu.optim.learning_rate == 2e-4
    assert gpu.loss.mask_loss == "bce" and gpu.synthetic.images == 20_000
    assert tuple(gpu.objects) == tuple(cpu.objects) == (1, 5, 6, 8, 9, 10, 11, 12)
    differ = {k for k in gpu.synthetic if gpu.synthetic[k] != cpu.synthetic[k]}
    assert differ <= {"images", "test_images", "workers"}, differ
    assert gpu.dataset_root != cpu.dataset_root  # its own scenes, not lmo_real's folder
