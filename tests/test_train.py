"""Training: the real experiment config shrunk to CPU size; checkpoints; resume after SIGKILL;
NaN stop."""

import json
import os
import pathlib
import signal
import subprocess
import sys
import time
from functools import partial

import jax
import numpy as np
import pytest

from zebrajax import config
from zebrajax import storage
from zebrajax import predict
from zebrajax import train
from zebrajax.evaluation import scoring, validation
from zebrajax.model import checkpoint
from zebrajax.model import losses
from zebrajax.model import network as model
from zebrajax.training import logger
from zebrajax.training import loop
from zebrajax.training import state as train_state
from zebrajax.training import step as step_lib
from tests import helpers

ROOT = pathlib.Path(__file__).resolve().parents[1]
TINY = ["input_size=32", "net.base_width=8", "net.blocks=1,1,1,1", "net.bits=8",
        "objects=1", "train_splits=train_pbr", "split_batch=4", "num_workers=0",
        "synthetic.demo=true", "synthetic.images=6", "synthetic.test_images=0",
        "synthetic.width=320", "synthetic.height=240", "synthetic.max_objects=4",
        "backbone_weights="]  # (the paper configs download ImageNet weights)


def _cfg(root, extra=()):
    return config.load(str(ROOT / "experiments" / "ycbv.py"),
                       TINY + [f"dataset_root={root}"] + list(extra))


def _final_state(cfg, workdir):
    tx = train_state.make_optimizer(cfg)
    template = train_state.abstract(cfg, tx)
    mngr = checkpoint.manager(workdir)
    variables, train_items, data_state, cfg_json = checkpoint.restore_training(
        mngr, template.variables, template.train_items)
    mngr.close()
    return train_state.TrainState.from_items(variables, train_items), data_state, cfg_json


@pytest.mark.slow
def test_smoke_train_checkpoint_and_skip(tmp_path):
    cfg = _cfg(tmp_path / "data", ["num_steps=4", "checkpoint_every=2", "log_every=1"])
    res = train.train_and_evaluate(cfg, str(tmp_path / "run"), progress=False)
    wd = tmp_path / "run" / "obj_000001"
    assert res[1]["step"] == 4 and np.isfinite(res[1]["loss"])
    steps = sorted(int(p.name) for p in (wd / "checkpoints").iterdir() if p.name.isdigit())
    assert steps == [2, 4]
    rows = [json.loads(l) for l in (wd / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [1, 2, 3, 4]
    assert len(rows[0]["hist"]) == 8 and all(np.isfinite(r["loss"]) for r in rows)
    assert any(p.name.startswith("events.out.tfevents") for p in (wd / "tb").iterdir())
    state, data_state, cfg_json = _final_state(cfg, str(wd))
    assert int(state.step) == 4 and np.asarray(state.hist).shape == (8,)
    assert np.asarray(state.hist).sum() > 0  # the EMA histogram is in the checkpoint
    assert cfg_json["net"]["bits"] == 8 and json.dumps(data_state)
    # Reading a workdir's config creates nothing: no best/ where validation never saved one.
    assert checkpoint.read_config(str(wd))["net"]["bits"] == 8
    assert checkpoint.read_config(str(wd), checkpoint.BEST) is None
    assert not (wd / checkpoint.BEST).exists()
    # Re-running a finished object does nothing.
    again = train.train_and_evaluate(cfg, str(tmp_path / "run"), progress=False)
    assert again[1]["status"] == "finished"


@pytest.mark.slow
def test_nan_loss_stops_and_keeps_the_last_good_checkpoint(tmp_path):
    good = _cfg(tmp_path / "data", ["num_steps=2", "checkpoint_every=2", "log_every=2"])
    train.train_and_evaluate(good, str(tmp_path / "run"), progress=False)
    # Resume with a learning rate that blows the weights up: the run must stop with a message
    # and save nothing after the good step-2 checkpoint.
    bad = _cfg(tmp_path / "data", ["num_steps=8", "checkpoint_every=2", "log_every=2",
                                   "optim.learning_rate=1e38"])
    with pytest.raises(loop.TrainingDiverged, match="NaN/inf"):
        train.train_and_evaluate(bad, str(tmp_path / "run"), progress=False,
                                 allow_config_change=("optim.learning_rate",))
    wd = tmp_path / "run" / "obj_000001"
    steps = sorted(int(p.name) for p in (wd / "checkpoints").iterdir() if p.name.isdigit())
    assert steps == [2]
    state, _, _ = _final_state(bad, str(wd))
    leaves = [np.asarray(x) for x in jax.tree.leaves(state.params)]
    assert all(np.all(np.isfinite(x)) for x in leaves)


def _run(workdir, data_root, steps, env, extra=()):
    args = [sys.executable, "-m", "zebrajax.train", str(ROOT / "experiments" / "ycbv.py"),
            "--workdir", str(workdir)] + TINY + [f"dataset_root={data_root}", f"num_steps={steps}",
                                                 "checkpoint_every=10", "log_every=10"] + list(extra)
    return subprocess.Popen(args, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)


MULTI = ("objects=1,2", "objects_per_network=all")


@pytest.mark.slow
@pytest.mark.parametrize("layout", ["one", "all"])
def test_sigkill_and_resume_equals_uninterrupted(tmp_path, layout):
    """One object's network, and a two-object network (mixed batches, per-object histograms)."""
    data_root = tmp_path / "data"
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    steps = 40 if layout == "one" else 30  # a checkpoint every 10: killed after one
    extra = MULTI if layout == "all" else ()
    sub = "obj_000001" if layout == "one" else checkpoint.MULTI_DIR
    # The uninterrupted reference (it also prepares the shared dataset).
    ref = _run(tmp_path / "ref", data_root, steps, env, extra)
    out, err = ref.communicate(timeout=600)
    assert ref.returncode == 0, err.decode()[-3000:]
    # Killed with SIGKILL once a checkpoint exists, then resumed with the same command.
    victim = _run(tmp_path / "killed", data_root, steps, env, extra)
    if layout == "one":  # the same command in a second terminal: refused at once, by name
        lock = tmp_path / "killed" / storage.LOCK_FILE
        deadline = time.time() + 120
        while time.time() < deadline and not (lock.is_file() and lock.read_text()):
            time.sleep(0.02)
        # The victim waits (SIGSTOP, holding its lock) while the second command runs: its 40
        # tiny steps take less than the second's start, and it must still be training after.
        victim.send_signal(signal.SIGSTOP)
        try:
            t0 = time.perf_counter()
            second = _run(tmp_path / "killed", data_root, steps, env, extra)
            _, err2 = second.communicate(timeout=120)
        finally:
            victim.send_signal(signal.SIGCONT)
        err2 = err2.decode().strip()
        assert second.returncode == 1 and time.perf_counter() - t0 < 60, err2[-2000:]
        line = err2.splitlines()[-1]
        assert line.startswith("error: ") and f"pid {victim.pid}" in line, err2[-2000:]
        assert str(tmp_path / "killed") in line and "Traceback" not in err2
    ckpts = tmp_path / "killed" / sub / "checkpoints"
    deadline = time.time() + 300
    while time.time() < deadline:
        done = [p for p in ckpts.glob("*") if p.name.isdigit() and (p / "commit_success.txt").exists()] \
            if ckpts.is_dir() else []
        if done or victim.poll() is not None:
            break
        time.sleep(0.02)
    assert victim.poll() is None, "training finished before it could be killed"
    victim.send_signal(signal.SIGKILL)
    victim.wait()
    killed_at = max(int(p.name) for p in ckpts.glob("*") if p.name.isdigit())
    assert killed_at < steps
    resumed = _run(tmp_path / "killed", data_root, steps, env, extra)
    out, err = resumed.communicate(timeout=600)
    assert resumed.returncode == 0, err.decode()[-3000:]
    assert f"taking over the lock of {tmp_path / 'killed'} left by pid {victim.pid}" in \
        err.decode()
    cfg = _cfg(data_root, [f"num_steps={steps}"] + list(extra))
    a, da, _ = _final_state(cfg, str(tmp_path / "ref" / sub))
    b, db, _ = _final_state(cfg, str(tmp_path / "killed" / sub))
    assert int(a.step) == int(b.step) == steps
    if layout == "all":  # both objects were seen: each histogram row is set, and they differ
        h = np.asarray(a.hist)
        assert h.shape == (2, 8) and np.isfinite(h).all() and not np.allclose(h[0], h[1])
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert da == db


@pytest.mark.slow
def test_full_size_paper_network_one_step():
    """The paper's network (all widths and blocks of experiments/ycbv.py) takes one training step
    (at 64x64 crops to keep the CPU time small; the 256 shapes are checked in test_model)."""
    cfg = config.load(str(ROOT / "experiments" / "ycbv.py"), ["input_size=64", "backbone_weights="])
    assert tuple(cfg.net.blocks) == (3, 4, 6, 3) and cfg.net.base_width == 64
    tx = train_state.make_optimizer(cfg)
    state = jax.jit(partial(train_state.create, cfg, tx=tx))(jax.random.key(0))
    batch = helpers.random_batch(2, 64, 16)
    step = jax.jit(partial(step_lib.train_step, net=model.make_net(cfg),
                           loss_cfg=losses.LossConfig.from_config(cfg), tx=tx, bgr=False))
    before = np.asarray(state.params["layer5_2"]["conv2"]["kernel"]).copy()
    new, metrics, finite = step(state, batch)
    assert bool(finite) and np.isfinite(float(metrics["loss"]))
    assert np.asarray(metrics["hist"]).shape == (16,)
    assert not np.array_equal(before, np.asarray(new.params["layer5_2"]["conv2"]["kernel"]))


def test_cosine_schedule_matches_the_closed_form():
    cfg = config.load(str(ROOT / "experiments" / "quickstart.py"),
                      ["optim.schedule=cosine", "optim.learning_rate=2e-3", "optim.warmup_steps=50",
                       "optim.final_lr_fraction=0.1", "num_steps=1050"])
    lr = train_state.learning_rate(cfg)
    peak, end, w, n = 2e-3, 2e-4, 50, 1050
    for step in (0, 10, 50, 300, 550, 1049, 1050):
        if step < w:
            want = peak * step / w
        else:  # cosine from peak (step w) to end (step n)
            want = end + 0.5 * (peak - end) * (1 + np.cos(np.pi * (step - w) / (n - w)))
        assert float(lr(step)) == pytest.approx(want, rel=1e-5, abs=1e-9), step
    const = config.load(str(ROOT / "experiments" / "quickstart.py"),
                        ["optim.schedule=constant", "optim.learning_rate=3e-4"])
    assert train_state.learning_rate(const) == 3e-4
    with pytest.raises(ValueError, match="schedule"):
        train_state.learning_rate(config.load(str(ROOT / "experiments" / "quickstart.py"),
                                              ["optim.schedule=linear"]))


@pytest.mark.slow
def test_validation_keeps_the_best_checkpoint(tmp_path):

    extra = ["num_steps=6", "checkpoint_every=2", "log_every=2", "val_every=2",
             "val_split=val_pbr", "synthetic.val_images=3", "val_max_images=3",
             "optim.learning_rate=3e-3"]
    cfg = _cfg(tmp_path / "data", extra)
    res = train.train_and_evaluate(cfg, str(tmp_path / "run"), progress=False)
    wd = tmp_path / "run" / "obj_000001"
    rows = [json.loads(l) for l in (wd / "metrics.jsonl").read_text().splitlines()]
    vals = [(r["step"], r["validation"]) for r in rows if "validation" in r]
    assert [s for s, _ in vals] == [2, 4, 6]
    # The best is the first step of the highest (recall, AUC), recomputed from the log.
    top = max(vals, key=lambda sv: (sv[1]["add_s_recall"], sv[1]["auc_add_s_or_add"], -sv[0]))
    best = json.loads((wd / "best.json").read_text())
    assert best["step"] == top[0] and res[1]["best"]["step"] == top[0]
    assert best["split"] == "val_pbr" and best["instances"] == top[1]["instances"] > 0
    kept = sorted(int(p.name) for p in (wd / "best").iterdir() if p.name.isdigit())
    assert kept == [top[0]]
    # The kept network scores what was logged when evaluated again from the files.
    pred = predict.load(str(wd), which="best")
    assert pred.checkpoint == {"which": "best", "step": top[0], "workdir": str(wd)}
    assert predict.load(str(wd), which="auto").checkpoint["which"] == "best"
    assert predict.load(str(wd / "best")).checkpoint["which"] == "best"
    assert predict.load(str(wd)).checkpoint == {"which": "last", "step": 6, "workdir": str(wd)}
    vcfg = _cfg(tmp_path / "data", extra + ["test_split=val_pbr"])
    again = scoring.evaluate_object(vcfg, 1, str(wd), pred, pictures_max=0, progress=False,
                                     use_labels=False, max_images=3)["summary"]
    for k in ("add_s_recall", "auc_add_s_or_add", "instances"):
        assert again[k] == pytest.approx(top[1][k]), k


@pytest.mark.slow
def test_validation_needs_its_split(tmp_path):
    cfg = _cfg(tmp_path / "data", ["num_steps=2", "val_every=1", "val_split=val_pbr"])
    with pytest.raises(FileNotFoundError, match="val_pbr"):
        train.train_and_evaluate(cfg, str(tmp_path / "run"), progress=False)


def test_logger_drops_a_half_written_row(tmp_path):
    (tmp_path / "metrics.jsonl").write_text('{"step": 1, "loss": 2.0}\n{"step": 2, "lo')
    log = logger.MetricsWriter(str(tmp_path))
    log.jsonl.write(json.dumps({"step": 2, "loss": 1.5}) + "\n")
    log.close()
    rows = [json.loads(l) for l in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert rows == [{"step": 1, "loss": 2.0}, {"step": 2, "loss": 1.5}]


@pytest.mark.slow
def test_checkpoints_of_the_old_layout_still_load(tmp_path):
    """A checkpoint written before variables and optimizer state were split (one "state" item
    holding the whole train state, with its unused rng field) still loads for inference and
    resumes training exactly like the same checkpoint in the new layout."""
    import shutil

    import orbax.checkpoint as ocp

    data = tmp_path / "data"
    cfg2 = _cfg(data, ["num_steps=2", "checkpoint_every=2", "log_every=1"])
    new = tmp_path / "new"
    train.train_and_evaluate(cfg2, str(new), progress=False)
    wd = new / "obj_000001"
    state, data_state, cfg_json = _final_state(cfg2, str(wd))
    old = tmp_path / "old" / "obj_000001"
    old.mkdir(parents=True)
    shutil.copy(wd / checkpoint.ENCODING_FILE, old / checkpoint.ENCODING_FILE)
    legacy = {"step": state.step, "params": state.params, "batch_stats": state.batch_stats,
              "opt_state": state.opt_state, "hist": state.hist,
              "rng": np.zeros(2, np.uint32)}
    mngr = ocp.CheckpointManager(str(old / "checkpoints"),
                                 options=ocp.CheckpointManagerOptions(create=True))
    mngr.save(2, args=ocp.args.Composite(state=ocp.args.StandardSave(legacy),
                                         data=ocp.args.JsonSave(data_state),
                                         config=ocp.args.JsonSave(cfg_json)))
    mngr.wait_until_finished()
    mngr.close()
    assert sorted(os.listdir(old / "checkpoints" / "2")).count("state") == 1
    a, b = predict.load(str(wd)), predict.load(str(old))
    assert b.checkpoint["step"] == 2
    for x, y in zip(jax.tree.leaves(a.variables), jax.tree.leaves(b.variables)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    cfg4 = _cfg(data, ["num_steps=4", "checkpoint_every=2", "log_every=1"])
    train.train_and_evaluate(cfg4, str(new), progress=False)
    train.train_and_evaluate(cfg4, str(tmp_path / "old"), progress=False)
    s_new, _, _ = _final_state(cfg4, str(wd))
    s_old, _, _ = _final_state(cfg4, str(old))
    assert int(s_old.step) == 4
    for x, y in zip(jax.tree.leaves(s_new), jax.tree.leaves(s_old)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@pytest.mark.slow
def test_multi_object_network_trains_validates_and_loads_like_per_object_ones(tmp_path):
    """objects_per_network=all: one workdir, both objects' encodings, best/ chosen over both
    objects, and the run folder loads as a router, as a folder of per-object networks does."""
    extra = ["num_steps=4", "checkpoint_every=2", "log_every=2", "val_every=2",
             "val_split=val_pbr", "synthetic.val_images=3", "val_max_images=3", *MULTI]
    cfg = _cfg(tmp_path / "data", extra)
    res = train.train_and_evaluate(cfg, str(tmp_path / "run"), progress=False)
    wd = tmp_path / "run" / checkpoint.MULTI_DIR
    assert set(res) == {1, 2} and res[1] is res[2] and not (tmp_path / "run" / "obj_000001").exists()
    for o in (1, 2):
        assert (wd / "encodings" / f"obj_{o:06d}.npz").is_file()
    rows = [json.loads(l) for l in (wd / "metrics.jsonl").read_text().splitlines()]
    assert np.asarray(rows[0]["hist"], float).shape == (2, 8)
    vals = [r["validation"] for r in rows if "validation" in r]
    assert len(vals) == 2
    best = json.loads((wd / "best.json").read_text())
    summary = validation.Validator(cfg, str(wd), (1, 2)).score(predict.load(str(wd)).select(1).variables)
    assert set(summary["per_object"]) == {"1", "2"}
    assert summary["add_s_recall"] == pytest.approx(
        np.mean([summary["per_object"][o]["add_s_recall"] for o in ("1", "2")]))
    assert best["step"] in (2, 4)
    router = predict.load(str(tmp_path / "run"))
    assert isinstance(router, predict.ObjectRouter) and router.objects == (1, 2)
    assert router.select(2).head == 1 and router.select(1).checkpoint["step"] == 4
    one = predict.load(str(tmp_path / "run"), obj_id=2, which="best")
    assert one.obj_id == 2 and one.checkpoint["which"] == "best"
    with pytest.raises(ValueError, match="not obj 3"):
        predict.load(str(wd), obj_id=3)
    # A folder of per-object networks loads the same way.
    per = _cfg(tmp_path / "data", ["num_steps=2", "checkpoint_every=2", "log_every=2",
                                   "objects=1,2"])
    train.train_and_evaluate(per, str(tmp_path / "per"), progress=False)
    routed = predict.load(str(tmp_path / "per"))
    assert routed.objects == (1, 2) and routed.select(2).head is None
    assert routed.select(2).checkpoint["workdir"] == str(tmp_path / "per" / "obj_000002")


def test_local_inputs_are_checked_before_any_download(tmp_path, capsys, monkeypatch):
    """train experiments/lmo.py with a missing dataset_root: the error names the folder, not
    the ImageNet weights it would have downloaded first (the download is made to fail)."""
    from zebrajax.model import weights

    def no_download(*a, **k):
        raise AssertionError("weights resolved before the local inputs were checked")

    monkeypatch.setattr(weights, "resolve", no_download)
    missing = tmp_path / "no_such_lmo"
    rc = train.main([str(ROOT / "experiments" / "lmo.py"), f"dataset_root={missing}",
                     "--workdir", str(tmp_path / "run")])
    err = capsys.readouterr().err
    assert rc == 1 and err.strip() == f"error: dataset_root not found: {missing}"
    (missing / "models").mkdir(parents=True)
    rc = train.main([str(ROOT / "experiments" / "lmo.py"), f"dataset_root={missing}",
                     "--workdir", str(tmp_path / "run")])
    assert rc == 1 and "training split not found" in capsys.readouterr().err
