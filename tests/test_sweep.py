"""zebrajax.sweep: points in their own workdirs, evaluations without retraining, collected tables,
and a SIGKILL in the middle of a sweep resumed from the interrupted point's checkpoint."""

import json
import os
import pathlib
import signal
import subprocess
import sys
import time

import cv2
import numpy as np
import pytest

from zebrajax import sweep
from zebrajax.evaluation import report

ROOT = pathlib.Path(__file__).resolve().parents[1]
from tests import helpers  # noqa: E402
from tests.test_train import TINY  # noqa: E402

SWEEP_FILE = '''
import os

from zebrajax import config

SWEEP_EVAL = {{"solvers": ("ransac_epnp", "magsac"), "bits_used": (4, 8)}}


def get_config(arg=None):
    return config.load({ycbv!r}, {tiny!r} + ["dataset_root={root}", "synthetic.test_images=3",
                                             "checkpoint_every={ckpt}", "log_every=1"])


def sweep(arg=None):
    yield {{"name": "radix-2", "net.radix": 2, "num_steps": 3}}
    yield {{"name": "radix-4", "net.radix": 4, "loss.hist_weighting": False, "num_steps": {steps2}}}
'''


def _write_sweep(tmp_path, steps2=3, ckpt=3, name="tiny_sweep.py", one_point=False):
    path = tmp_path / name
    text = SWEEP_FILE.format(ycbv=str(ROOT / "experiments" / "ycbv.py"), tiny=TINY,
                             root=str(tmp_path / "data"), steps2=steps2, ckpt=ckpt)
    if one_point:  # radix-2 alone
        text = "\n".join(l for l in text.splitlines() if '"radix-4"' not in l) + "\n"
    path.write_text(text)
    return str(path)


def _lines(p):
    return p.read_text().splitlines()


@pytest.mark.slow
def test_sweep_trains_points_evaluates_and_collects(tmp_path, capsys):
    cfg_path = _write_sweep(tmp_path)
    wd = tmp_path / "sw"
    assert sweep.main([cfg_path, "--workdir", str(wd)]) == 0
    for name in ("radix-2", "radix-4"):
        assert (wd / name / "obj_000001" / "checkpoints" / "3").is_dir()
    rows = list(csv_rows(wd / "results.csv"))
    # 2 points x 2 solvers x bits used (4, 8: both radices give them in whole digits).
    assert len(rows) == 8
    assert {(r["point"], r["solver"], int(r["bits_used"])) for r in rows} == {
        (p, s, b) for p in ("radix-2", "radix-4") for s in ("ransac_epnp", "magsac") for b in (4, 8)}
    # Every collected number is the one its evaluation wrote.
    for r in rows:
        res = json.loads((wd / r["point"] / "eval" / f"{r['solver']}_bits{r['bits_used']}"
                          / "results.json").read_text())
        assert float(r["add_s_recall"]) == pytest.approx(res["mean"]["add_s_recall"], abs=1e-4)
        assert res["ignore_bits"] == 8 - int(r["bits_used"]) and res["solver"] == r["solver"]
    # Truncation is the evaluation's ignore_bits: recomputed directly it gives the same numbers.
    point = sweep.load_sweep(cfg_path)[0]
    direct = report.run(point["config"], str(wd / "radix-2"), solver="ransac_epnp",
                          ignore_bits=4, out_dir=str(tmp_path / "direct"), progress=False,
                          labels=False)
    coll = [r for r in rows if r["point"] == "radix-2" and r["solver"] == "ransac_epnp"
            and r["bits_used"] == "4"][0]
    assert float(coll["auc_add_s"]) == pytest.approx(direct["mean"]["auc_add_s"], abs=1e-4)
    md = (wd / "results.md").read_text()
    assert "| point | ransac_epnp | magsac |" in md and "| radix-4 |" in md
    assert "| point | 4 | 8 |" in md and "Error rate per bit position" in md
    full = json.loads((wd / "radix-2" / "eval" / "ransac_epnp_bits8" / "results.json").read_text())
    collected = json.loads((wd / "results.json").read_text())["per_bit_error"]["radix-2"]
    np.testing.assert_allclose(collected, full["objects"]["1"]["per_bit_error"])
    for png in ("bits_used.png", "bit_errors.png", "points.png"):
        img = cv2.imread(str(wd / png))
        assert img is not None and img.shape[0] > 100 and img.std() > 0


@pytest.mark.slow
def test_a_rerun_redoes_only_what_is_missing_or_unreadable(tmp_path, capsys):
    """One point (the collection of two is the test above): a rerun trains and evaluates nothing
    again, a new solver only evaluates, a results.json that a kill left truncated is redone with
    a warning naming it (and a killed writer's temporary beside it swept), and a different sweep
    in the same workdir is refused."""
    cfg_path = _write_sweep(tmp_path, one_point=True)
    wd = tmp_path / "sw"
    assert sweep.main([cfg_path, "--workdir", str(wd)]) == 0
    metrics = _lines(wd / "radix-2" / "obj_000001" / "metrics.jsonl")
    stamp = os.path.getmtime(wd / "radix-2" / "eval" / "magsac_bits4" / "results.json")
    assert sweep.main([cfg_path, "--workdir", str(wd), "--solvers", "ransac_epnp,gc_ransac",
                       "--bits-used", "8"]) == 0
    assert _lines(wd / "radix-2" / "obj_000001" / "metrics.jsonl") == metrics
    assert os.path.getmtime(wd / "radix-2" / "eval" / "magsac_bits4" / "results.json") == stamp
    assert (wd / "radix-2" / "eval" / "gc_ransac_bits8" / "results.json").is_file()
    assert {r["solver"] for r in csv_rows(wd / "results.csv")} == {"ransac_epnp", "gc_ransac"}
    victim = wd / "radix-2" / "eval" / "magsac_bits4" / "results.json"
    want = json.loads(victim.read_text())
    victim.write_text(victim.read_text()[:100])
    stale = helpers.temporary_beside(victim, helpers.dead_pid())
    stale.write_text("half")
    capsys.readouterr()
    assert sweep.main([cfg_path, "--workdir", str(wd), "--solvers", "ransac_epnp,magsac",
                       "--bits-used", "4,8"]) == 0
    err = capsys.readouterr().err
    assert str(victim) in err and "redoing" in err
    again = json.loads(victim.read_text())["mean"]
    for k in ("add_s_recall", "auc_add_s", "instances"):
        assert again[k] == pytest.approx(want["mean"][k]), k
    assert not stale.exists()
    assert _lines(wd / "radix-2" / "obj_000001" / "metrics.jsonl") == metrics  # not retrained
    # the same point with another step count: another sweep, refused
    other = tmp_path / "other.py"
    other.write_text(pathlib.Path(cfg_path).read_text().replace('"num_steps": 3', '"num_steps": 4'))
    assert other.read_text() != pathlib.Path(cfg_path).read_text()
    assert sweep.main([str(other), "--workdir", str(wd)]) == 2


def csv_rows(path):
    import csv

    with open(path) as f:
        yield from csv.DictReader(f)


def test_sweep_config_errors_name_the_point(tmp_path):
    bad = tmp_path / "bad.py"
    bad.write_text(SWEEP_FILE.format(ycbv=str(ROOT / "experiments" / "ycbv.py"), tiny=TINY,
                                     root=str(tmp_path / "d"), steps2=3, ckpt=3)
                   .replace('"net.radix": 2,', '"net.radixx": 2,').replace("{{", "{").replace("}}", "}"))
    with pytest.raises(ValueError, match="point 0"):
        sweep.load_sweep(str(bad))


@pytest.mark.parametrize("name,arg,points", [("ablation_radix", "cpu", 4), ("ablation_radix", None, 4),
                                             ("ablation_bits", "cpu", 4), ("ablation_bits", None, 6)])
def test_shipped_sweeps_build(name, arg, points):
    pts = sweep.load_sweep(str(ROOT / "experiments" / f"{name}.py"), arg)
    assert len(pts) == points and len({p["name"] for p in pts}) == points
    if name == "ablation_radix":
        assert [p["config"].net.radix for p in pts] == [2, 4, 16, 256]
        assert all(not p["config"].loss.hist_weighting for p in pts)
        assert all(p["config"].net.bits == (8 if arg == "cpu" else 16) for p in pts)
    else:  # every code length has its own encodings and labels
        assert len({p["config"].codes_dir for p in pts}) == points // 2
        assert {p["config"].loss.hist_weighting for p in pts} == {True, False}


@pytest.mark.slow
def test_sigkill_mid_sweep_resumes_the_interrupted_point(tmp_path):
    cfg_path = _write_sweep(tmp_path, steps2=60, ckpt=5)
    wd = tmp_path / "sw"
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    cmd = [sys.executable, "-m", "zebrajax.sweep", cfg_path, "--workdir", str(wd)]
    victim = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    ckpts = wd / "radix-4" / "obj_000001" / "checkpoints"
    deadline = time.time() + 400
    while time.time() < deadline and victim.poll() is None:
        done = [p for p in ckpts.glob("*") if p.name.isdigit() and (p / "commit_success.txt").exists()
                and int(p.name) >= 10] if ckpts.is_dir() else []
        if done:
            break
        time.sleep(0.02)
    assert victim.poll() is None, "the sweep finished before it could be killed: " + \
        victim.stderr.read().decode()[-2000:]
    victim.send_signal(signal.SIGKILL)
    victim.wait()
    killed_at = max(int(p.name) for p in ckpts.glob("*") if p.name.isdigit())
    assert 10 <= killed_at < 60
    first = wd / "radix-2" / "obj_000001"
    first_metrics = _lines(first / "metrics.jsonl")
    first_ckpts = sorted(p.name for p in (first / "checkpoints").iterdir())
    first_eval = os.path.getmtime(wd / "radix-2" / "eval" / "magsac_bits8" / "results.json")
    assert not (wd / "radix-4" / "eval").exists()
    second_log = wd / "radix-4" / "obj_000001" / "metrics.jsonl"
    before = [json.loads(l)["step"] for l in _lines(second_log)]
    assert before == list(range(1, len(before) + 1)) and len(before) >= killed_at
    again = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, timeout=600)
    assert again.returncode == 0, again.stderr.decode()[-3000:]
    # The finished point was neither retrained nor re-evaluated.
    assert _lines(first / "metrics.jsonl") == first_metrics
    assert sorted(p.name for p in (first / "checkpoints").iterdir()) == first_ckpts
    assert os.path.getmtime(wd / "radix-2" / "eval" / "magsac_bits8" / "results.json") == first_eval
    # The interrupted one went on from its newest checkpoint (not from step 0) to the end.
    after = [json.loads(l)["step"] for l in _lines(second_log)][len(before):]
    assert after == list(range(killed_at + 1, 61))
    assert len(list(csv_rows(wd / "results.csv"))) == 8


def test_bits_sweep_codes_live_under_the_command_line_dataset_root(tmp_path):
    """The documented ``dataset_root=...`` override reaches every point's encodings folder."""
    from zebrajax.data import prepare

    pts = sweep.load_sweep(str(ROOT / "experiments" / "ablation_bits.py"), None,
                           [f"dataset_root={tmp_path}"])
    dirs = {prepare.codes_dir(p["config"]) for p in pts}
    assert dirs == {str(tmp_path / f"zebrajax_codes_{b}") for b in (8, 12, 16)}


SEEDED_SWEEP = '''
from zebrajax import config

SWEEP_EVAL = {{"solvers": ("ransac_epnp",), "bits_used": (4, 8), "seeds": (0, 1)}}


def get_config(arg=None):
    return config.load({ycbv!r}, {tiny!r} + ["dataset_root={root}", "synthetic.test_images=3",
                                             "checkpoint_every=3", "log_every=1", "num_steps=3"])


def sweep(arg=None):
    yield {{"name": "hier", "loss.hist_weighting": True}}
    yield {{"name": "bce", "loss.hist_weighting": False}}
'''


@pytest.mark.slow
def test_seeds_axis_stats_and_rerun(tmp_path):
    """2 points x 2 seeds: each seed trains in its own folder on its own synthesized data, the
    table's mean / sd / interval and the paired difference are those of the per-seed rows
    (recomputed here with numpy and the t table), and a rerun trains and evaluates nothing."""
    path = tmp_path / "seeded.py"
    path.write_text(SEEDED_SWEEP.format(ycbv=str(ROOT / "experiments" / "ycbv.py"), tiny=TINY,
                                        root=str(tmp_path / "data")))
    wd = tmp_path / "sw"
    assert sweep.main([str(path), "--workdir", str(wd)]) == 0
    for point in ("hier", "bce"):
        for s in (0, 1):
            saved = json.loads((wd / point / f"seed-{s}" / "obj_000001" / "checkpoints" / "3"
                                / "config" / "metadata").read_text())
            assert saved["seed"] == s and saved["data_seed"] == s
            assert saved["dataset_root"] == f"{tmp_path / 'data'}_seed{s}"
    assert (tmp_path / "data_seed0").is_dir() and (tmp_path / "data_seed1").is_dir()
    rows = list(csv_rows(wd / "results.csv"))
    assert len(rows) == 2 * 2 * 2 and {r["seed"] for r in rows} == {"0", "1"}
    res = json.loads((wd / "results.json").read_text())
    val = {(r["point"], int(r["seed"]), int(r["bits_used"])): r["add_s_recall"]
           for r in res["rows"]}
    for e in res["seed_stats"]:
        v = np.array([val[(e["point"], s, e["bits_used"])] for s in (0, 1)])
        assert e["n"] == 2 and e["mean"] == pytest.approx(v.mean(), abs=1e-12)
        assert e["std"] == pytest.approx(v.std(ddof=1), abs=1e-12)
        assert e["hi"] - e["mean"] == pytest.approx(12.7062047 * v.std(ddof=1) / np.sqrt(2),
                                                    abs=1e-6)
        if e["point"] == "bce":
            d = np.array([val[("bce", s, e["bits_used"])] - val[("hier", s, e["bits_used"])]
                          for s in (0, 1)])
            assert e["vs_reference"]["mean"] == pytest.approx(d.mean(), abs=1e-12)
        else:
            assert "vs_reference" not in e
    md = (wd / "results.md").read_text()
    assert "mean +- sd [95 % interval]" in md and "Paired difference from hier" in md
    # Where the bits-used curve flattens: 4 bits paired by seed with the full 8.
    assert set(res["plateaus"]) == {"hier", "bce"} and "curve flattens" in md
    for point, pl in res["plateaus"].items():
        d = np.array([val[(point, s, 4)] - val[(point, s, 8)] for s in (0, 1)])
        assert pl["full"] == 8 and pl["gaps"]["4"]["mean"] == pytest.approx(d.mean(), abs=1e-12)
        hi = d.mean() + 12.7062047 * d.std(ddof=1) / np.sqrt(2)
        assert pl["from_interval"] == (4 if hi >= 0 else 8)
    # A rerun does no work and prints the same table.
    logs = {p: _lines(p) for p in wd.rglob("metrics.jsonl")}
    stamps = {p: os.path.getmtime(p) for p in wd.rglob("results.json") if "eval" in p.parts}
    assert sweep.main([str(path), "--workdir", str(wd)]) == 0
    assert (wd / "results.md").read_text() == md
    assert all(_lines(p) == v for p, v in logs.items())
    assert all(os.path.getmtime(p) == t for p, t in stamps.items())


@pytest.mark.parametrize("name,points", [("study_bits", 1), ("study_hier", 2), ("study_radix", 4)])
def test_studies_build_at_cpu_and_paper_size(name, points):
    """The seeded studies: 3 seeds; the CPU study in the quick start's world on its own data,
    the paper one on LM-O at ResNet-34 / 256 px."""
    path = str(ROOT / "experiments" / f"{name}.py")
    assert sweep.eval_spec(path)["seeds"] == (0, 1, 2)
    cpu, paper = sweep.load_sweep(path), sweep.load_sweep(path, "paper")
    assert len(cpu) == len(paper) == points
    assert cpu[0]["config"].dataset == "demo" and cpu[0]["config"].dataset_root == "runs/study_data"
    assert paper[0]["config"].dataset == "lmo" and paper[0]["config"].input_size == 256
    assert paper[0]["config"].net.encoder == "resnet34"
    s1 = sweep.seeded(cpu[0]["config"], 1)
    assert (s1.seed, s1.data_seed, s1.dataset_root) == (1, 1, "runs/study_data_seed1")
    if name == "study_radix":
        assert [p["config"].net.radix for p in cpu] == [2, 4, 16, 256]
        assert all(p["config"].net.bits == 8 for p in cpu)
        assert all(p["config"].net.bits == 16 for p in paper)
    if name == "study_bits":
        assert cpu[0]["config"].net.bits == 12 and paper[0]["config"].net.bits == 16


@pytest.mark.slow
@pytest.mark.parametrize("name,point", [("study_bits", 0), ("study_hier", 1), ("study_radix", 3)])
def test_paper_size_studies_take_a_step(tmp_path, name, point):
    """The paper-size network of each study (radix 256 for the radix study) takes one step on
    demo scenes (64 px crops keep it to a CPU minute)."""
    from zebrajax.training import loop

    p = sweep.load_sweep(str(ROOT / "experiments" / f"{name}.py"), "paper", [
        f"dataset_root={tmp_path / 'data'}", "synthetic.demo=true", "objects=1", "dataset=demo",
        "synthetic.images=3", "synthetic.test_images=0", "synthetic.width=320",
        "synthetic.height=240", "synthetic.workers=1", "num_workers=0", "input_size=64",
        "train_splits=train_pbr", "split_batch=2", "num_steps=1", "checkpoint_every=1",
        "log_every=1", "backbone_weights="])[point]
    cfg = p["config"]
    assert cfg.net.base_width == 64 and tuple(cfg.net.blocks) == (3, 4, 6, 3)
    out = loop.train_all(cfg, str(tmp_path / "run"), progress=False)
    assert out[1]["step"] == 1 and np.isfinite(out[1]["loss"])
