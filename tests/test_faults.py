"""Faults: a damaged newest checkpoint is reported with its path and the previous intact step
is used, by inference and by a resumed training run; a resumed run with a changed config names
the changed fields before reading any array."""

import pathlib
import shutil

import pytest

from zebrajax import predict
from zebrajax.training import loop
from tests.test_train import _cfg

STEPS = ["checkpoint_every=2", "log_every=2"]


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A tiny network trained 4 steps (checkpoints at 2 and 4), copied by each test."""
    root = tmp_path_factory.mktemp("faults")
    loop.train_all(_cfg(root / "data", ["num_steps=4"] + STEPS), str(root / "run"), progress=False)
    return root


def _copy(trained, tmp_path):
    shutil.copytree(trained / "run", tmp_path / "run")
    return tmp_path / "run" / "obj_000001"


def _damage(step_dir: pathlib.Path) -> None:
    """Delete the array data files of the step's variables (as a full disk or a partial copy
    would leave them): Orbax's OCDBT data folders ``d/``."""
    files = [p for p in (step_dir / "variables").rglob("*") if p.is_file() and p.parent.name == "d"]
    assert files, sorted(map(str, (step_dir / "variables").rglob("*")))
    for f in files:
        f.unlink()


@pytest.mark.slow
def test_a_damaged_newest_checkpoint_falls_back_to_the_previous(trained, tmp_path, capfd):
    wd = _copy(trained, tmp_path)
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
    loop.train_all(_cfg(trained / "data", ["num_steps=6"] + STEPS), str(tmp_path / "run"),
                   progress=False)
    err = capfd.readouterr().err
    assert "damaged" in err and (ckpts / "damaged_4").is_dir()
    steps = sorted(int(p.name) for p in ckpts.iterdir() if p.name.isdigit())
    assert steps[-1] == 6 and 4 in steps  # step 4 written anew
    assert predict.load(str(wd)).checkpoint["step"] == 6


@pytest.mark.slow
def test_resuming_with_a_changed_config_names_the_fields(trained, tmp_path, capfd):
    _copy(trained, tmp_path)
    more = ["num_steps=6"] + STEPS
    run = str(tmp_path / "run")
    with pytest.raises(ValueError, match="optim.learning_rate: 0.0002 -> 0.001") as e:
        loop.train_all(_cfg(trained / "data", more + ["optim.learning_rate=1e-3"]), run,
                       progress=False)
    assert "--allow-config-change optim.learning_rate" in str(e.value)
    with pytest.raises(ValueError, match="net.base_width: 8 -> 16"):  # named, not a shape error
        loop.train_all(_cfg(trained / "data", more + ["net.base_width=16"]), run, progress=False)
    capfd.readouterr()
    # bookkeeping fields and num_steps (constant learning rate) may change; named ones too
    loop.train_all(_cfg(trained / "data", more + ["optim.learning_rate=1e-3", "log_every=1"]),
                   run, progress=False, allow_config_change=("optim.learning_rate",))
    assert "optim.learning_rate changed from 0.0002 to 0.001" in capfd.readouterr().err


@pytest.mark.slow
@pytest.mark.parametrize("mask_loss", ["l1", "bce"])
def test_a_collapsed_mask_restarts_from_another_initialisation(tmp_path, capfd, monkeypatch,
                                                               mask_loss):
    """A network whose logged mask fraction is 0 early starts again from another
    initialisation (the attempt set aside); the restarted one trains to the end.  With the BCE
    mask loss (no fixed point at an empty mask) the guard is off: one attempt."""
    import zebrajax.training.loop as loop_mod

    wd = tmp_path / "run" / "obj_000001"
    attempts, real_init, real_step = [], loop_mod.restore_or_init, loop_mod.train_step

    def restore_or_init(*args, **kw):
        attempts.append(kw.get("attempt", args[-1] if len(args) > 7 else 0))
        return real_init(*args, **kw)

    def step(state, batch, **kw):  # (traced once per attempt: the first one "collapses")
        new, metrics, finite = real_step(state, batch, **kw)
        if loop_mod.attempt_of(str(wd)) == 0:
            metrics = {**metrics, "pred_mask_fraction": 0.0 * metrics["pred_mask_fraction"]}
        return new, metrics, finite

    monkeypatch.setattr(loop_mod, "restore_or_init", restore_or_init)
    monkeypatch.setattr(loop_mod, "train_step", step)
    cfg = _cfg(tmp_path / "data", ["num_steps=4", "log_every=1", "checkpoint_every=4",
                                   "collapse_window=2", "collapse_restarts=1",
                                   f"loss.mask_loss={mask_loss}"])
    out = loop.train_all(cfg, str(tmp_path / "run"), progress=False)
    err = capfd.readouterr().err
    if mask_loss == "bce":
        assert "is empty at step" not in err and not (wd / "collapsed_0").exists()
        assert out[1]["step"] == 4 and attempts == [0]
        return
    assert "predicted mask of the batch is empty at step 1" in err
    assert (wd / "collapsed_0").is_dir()
    assert out[1]["step"] == 4 and (wd / "checkpoints" / "4").is_dir()
    assert attempts == [0, 1]  # attempt 1 folds its number into the initialisation key


def test_which_config_changes_a_resume_refuses():
    """zebrajax.training.resume without training: the saved config against changed ones, each
    expected verdict written out here (result-changing fields refused by name, bookkeeping
    fields free, num_steps free under a constant learning rate only, named fields allowed)."""
    import json

    from zebrajax.training import resume

    base = ["num_steps=4"]
    saved = json.loads(_cfg("/tmp/unused", base).to_json())  # as the checkpoint stores it
    assert resume.check(saved, _cfg("/tmp/unused", base)) == {}
    free = base + ["log_every=7", "checkpoint_every=3", "num_workers=2", "pnp.solver=magsac",
                   "synthetic.workers=3", "net.conv_impl=xla"]
    assert resume.changed_fields(saved, _cfg("/tmp/unused", free)) == {}
    # num_steps under the constant schedule the tiny config uses: free
    assert resume.changed_fields(saved, _cfg("/tmp/unused", ["num_steps=9"])) == {}
    changed = resume.changed_fields(
        saved, _cfg("/tmp/unused", base + ["optim.learning_rate=1e-3", "net.base_width=16"]))
    assert changed == {"optim.learning_rate": (2e-4, 1e-3), "net.base_width": (8, 16)}
    with pytest.raises(ValueError, match=r"\(net.base_width: 8 -> 16; optim.learning_rate: "
                                         r"0.0002 -> 0.001\).*--allow-config-change "
                                         r"net.base_width,optim.learning_rate$"):
        resume.check(saved, _cfg("/tmp/unused", base + ["optim.learning_rate=1e-3",
                                                        "net.base_width=16"]), where="run")
    allowed = resume.check(saved, _cfg("/tmp/unused", base + ["optim.learning_rate=1e-3"]),
                           allowed=("optim.learning_rate",))
    assert allowed == {"optim.learning_rate": (2e-4, 1e-3)}
    # under a cosine schedule the step count sets the learning rates: refused
    cos = base + ["optim.schedule=cosine"]
    saved_cos = json.loads(_cfg("/tmp/unused", cos).to_json())
    with pytest.raises(ValueError, match="num_steps: 4 -> 9"):
        resume.check(saved_cos, _cfg("/tmp/unused", cos[1:] + ["num_steps=9"]))
