"""The resumable benchmarks (learning curve, resolution ceiling) resume point by point: a
finished point's results.json is read, an absent one is evaluated, and one that a kill or a full
disk left unreadable is evaluated again with a warning naming it (never taken as done), with a
dead writer's temporary swept first."""

import json
import pathlib

import pytest

from tests import helpers
from tests.helpers import load_benchmark
from zebrajax import storage
from zebrajax.evaluation import report


def _module(name):
    return load_benchmark(name)


def _fake_run(calls):
    def run(cfg, workdir, detections, *args, out_dir=None, **kw):
        calls.append(out_dir)
        result = {"mean": {"add_s_recall": 0.25}, "objects": {}}
        storage.write_json(str(pathlib.Path(out_dir) / "results.json"), result)
        return result
    return run


def _point(mod, name, out):
    if name == "learning_curve":
        return mod._point("experiments/quickstart.py", None, "runs/x", str(out), [], None, 100)
    return mod._point("experiments/quickstart.py", None, str(out), [], None)


@pytest.mark.parametrize("name", ["learning_curve", "resolution_ceiling"])
def test_a_point_left_unreadable_is_redone(tmp_path, monkeypatch, capsys, name):
    mod = _module(name)
    calls = []
    monkeypatch.setattr(report, "run", _fake_run(calls))
    monkeypatch.chdir(pathlib.Path(__file__).resolve().parents[1])
    out = tmp_path / "1000_real"
    first = _point(mod, name, out)  # absent: evaluated
    assert calls == [str(out)] and first["mean"]["add_s_recall"] == 0.25
    assert _point(mod, name, out) == first and len(calls) == 1  # finished: read, not redone
    (out / "results.json").write_text('{"mean": {"add_s_rec')  # what a kill mid-write leaves
    stale = helpers.temporary_beside(out / "results.json", helpers.dead_pid(), "q")
    stale.write_text("{")
    capsys.readouterr()
    again = _point(mod, name, out)
    assert len(calls) == 2 and again == first  # redone to the uninterrupted result
    err = capsys.readouterr().err
    assert str(out / "results.json") in err and "redoing" in err
    assert not stale.exists()
    assert json.loads((out / "results.json").read_text()) == first
