"""Faults: a damaged newest checkpoint is reported with its path and the previous intact step
is used, by inference and by a resumed training run."""

import pathlib

import pytest

from zebrajax import predict
from zebrajax.training import loop
from tests.test_train import _cfg


def _damage(step_dir: pathlib.Path) -> None:
    """Delete the array data files of the step's variables (as a full disk or a partial copy
    would leave them): Orbax's OCDBT data folders ``d/``."""
    files = [p for p in (step_dir / "variables").rglob("*") if p.is_file() and p.parent.name == "d"]
    assert files, sorted(map(str, (step_dir / "variables").rglob("*")))
    for f in files:
        f.unlink()


def test_a_damaged_newest_checkpoint_falls_back_to_the_previous(tmp_path, capfd):
    cfg = _cfg(tmp_path / "data", ["num_steps=4", "checkpoint_every=2", "log_every=2"])
    loop.train_all(cfg, str(tmp_path / "run"), progress=False)
    wd = tmp_path / "run" / "obj_000001"
    ckpts = wd / "checkpoints"
    assert sorted(int(p.name) for p in ckpts.iterdir() if p.name.isdigit()) == [2, 4]
    _damage(ckpts / "4")
    capfd.readouterr()
    pred = predict.load(str(wd))
    err = capfd.readouterr().err
    assert pred.checkpoint["step"] == 2
    assert str(ckpts / "4") in err and "damaged" in err
    with pytest.raises(ValueError, match=str(ckpts / "4")):  # an explicit step: an error
        predict.load(str(ckpts / "4"))
    # Training resumes from step 2, moves step 4 aside and trains to the end again.
    cfg6 = _cfg(tmp_path / "data", ["num_steps=6", "checkpoint_every=2", "log_every=2"])
    loop.train_all(cfg6, str(tmp_path / "run"), progress=False)
    err = capfd.readouterr().err
    assert "damaged" in err and (ckpts / "damaged_4").is_dir()
    steps = sorted(int(p.name) for p in ckpts.iterdir() if p.name.isdigit())
    assert steps[-1] == 6 and 4 in steps  # step 4 written anew
    assert predict.load(str(wd)).checkpoint["step"] == 6


def test_resuming_with_a_changed_config_names_the_fields(tmp_path, capfd):
    cfg = _cfg(tmp_path / "data", ["num_steps=2", "checkpoint_every=2", "log_every=2"])
    loop.train_all(cfg, str(tmp_path / "run"), progress=False)
    more = ["num_steps=4", "checkpoint_every=2", "log_every=2"]
    with pytest.raises(ValueError, match="optim.learning_rate: 0.0002 -> 0.001") as e:
        loop.train_all(_cfg(tmp_path / "data", more + ["optim.learning_rate=1e-3"]),
                       str(tmp_path / "run"), progress=False)
    assert "--allow-config-change optim.learning_rate" in str(e.value)
    with pytest.raises(ValueError, match="net.base_width: 8 -> 16"):  # named, not a shape error
        loop.train_all(_cfg(tmp_path / "data", more + ["net.base_width=16"]),
                       str(tmp_path / "run"), progress=False)
    capfd.readouterr()
    # bookkeeping fields and num_steps (constant learning rate) may change; named ones too
    loop.train_all(_cfg(tmp_path / "data", more + ["optim.learning_rate=1e-3", "log_every=1"]),
                   str(tmp_path / "run"), progress=False,
                   allow_config_change=("optim.learning_rate",))
    assert "optim.learning_rate changed from 0.0002 to 0.001" in capfd.readouterr().err
