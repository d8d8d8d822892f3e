"""Faults of a working day (issue 38): two writers on one folder, a full disk, messages that fit.

- the folder lock: a second process is refused at once with the folder and the holder named; a
  lock left by a SIGKILLed process is taken over with a warning; re-entrant in one process;
- a full disk: every write helper leaves the previous file whole and no partial file, and names
  the folder and the bytes; synthesis and the records build stopped by a full disk resume, with
  the same command, to the same bytes as an uninterrupted run; a checkpoint that does not fit
  (a real size-limited tmpfs where the machine allows mounting one) leaves the previous one
  loadable and the resumed run equals the uninterrupted one.

(The two train commands on one workdir, and the takeover after SIGKILL with a bit-identical
resume: ``tests/test_train.py::test_sigkill_and_resume_equals_uninterrupted``.)
"""

import errno
import hashlib
import os
import pathlib
import signal
import subprocess
import sys
import time

import jax
import numpy as np
import pytest

from zebrajax import storage
from tests import helpers


def fits(msg: str, *paths) -> bool:
    """One line of at most 160 characters, where each path counts as at most 60 (a user's
    paths are as long as they are)."""
    return "\n" not in msg and len(msg) - sum(max(0, len(str(p)) - 60) for p in paths) <= 160


HOLD = ("import sys, time; from zebrajax import storage\n"
        "with storage.folder_lock(sys.argv[1], 'holder'):\n"
        "    print('held', flush=True); time.sleep(60)\n")


def _holder(folder):
    p = subprocess.Popen([sys.executable, "-c", HOLD, str(folder)], stdout=subprocess.PIPE,
                         text=True)
    assert p.stdout.readline().strip() == "held"
    return p


def test_a_second_writer_is_refused_and_a_dead_holders_lock_taken_over(tmp_path, capsys):
    folder = tmp_path / "run"
    p = _holder(folder)
    try:
        t0 = time.perf_counter()
        with pytest.raises(storage.FolderLocked) as e:
            with storage.folder_lock(str(folder), "train"):
                pass
        assert time.perf_counter() - t0 < 1.0
        msg = str(e.value)
        assert str(folder) in msg and f"pid {p.pid}" in msg and "holder" in msg
        assert fits(msg, folder)
    finally:
        p.send_signal(signal.SIGKILL)
        p.wait()
    capsys.readouterr()
    with storage.folder_lock(str(folder), "train"):  # the kernel dropped the dead one's flock
        err = capsys.readouterr().err
        assert f"taking over the lock of {folder} left by pid {p.pid}" in err
        assert storage.holds_lock(str(folder))
        with storage.folder_lock(str(folder), "synthesize"):  # re-entrant in one process
            pass
        assert storage.holds_lock(str(folder))
    assert not storage.holds_lock(str(folder))
    assert (folder / storage.LOCK_FILE).read_text() == ""  # a clean exit names nobody
    with storage.folder_lock(str(folder), "train"):
        assert "taking over" not in capsys.readouterr().err


class _FailAfter:
    """``storage._write_file`` that fails with ENOSPC from its (n+1)-th call on, half-writing
    the file first (as a real full disk does)."""

    def __init__(self, n):
        self.n, self.calls = n, 0
        self.real = storage._write_file

    def __call__(self, path, data):
        self.calls += 1
        if self.calls > self.n:
            with open(path, "wb") as f:
                f.write(data[: len(data) // 2])
            raise OSError(errno.ENOSPC, "No space left on device", path)
        self.real(path, data)


def test_write_helpers_keep_the_old_file_and_name_folder_and_bytes(tmp_path, monkeypatch):
    path = tmp_path / "out" / "result.json"
    storage.write_json(str(path), {"a": 1})
    monkeypatch.setattr(storage, "_write_file", _FailAfter(0))
    with pytest.raises(storage.DiskFull) as e:
        storage.write_json(str(path), {"a": list(range(100))})
    msg = str(e.value)
    need = len(storage.json.dumps({"a": list(range(100))}, indent=1))
    assert str(path.parent) in msg and f"{need} bytes" in msg and "rerun" in msg
    assert fits(msg, path.parent) and e.value.errno == errno.ENOSPC
    assert storage.json.loads(path.read_text()) == {"a": 1}  # the old file, whole
    assert sorted(p.name for p in path.parent.iterdir()) == ["result.json"]  # no partial file
    img = np.zeros((8, 8, 3), np.uint8)
    with pytest.raises(storage.DiskFull, match="frame.png") as e:
        storage.write_image(str(tmp_path / "frame.png"), img)
    assert not list(tmp_path.glob("frame*"))
    # picklable, so a worker process's full disk reaches the parent with its message
    import pickle
    again = pickle.loads(pickle.dumps(e.value))
    assert isinstance(again, storage.DiskFull) and "frame.png" in str(again)


def test_other_os_errors_pass_through(tmp_path, monkeypatch):
    def denied(path, data):
        raise PermissionError(errno.EACCES, "Permission denied", path)
    monkeypatch.setattr(storage, "_write_file", denied)
    with pytest.raises(PermissionError):
        storage.write_text(str(tmp_path / "x.txt"), "x")


def _digest(root: pathlib.Path, skip=("synthesis.json",)) -> str:
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        if p.is_file() and p.name not in skip and ".tmp" not in p.name and p.name != \
                storage.LOCK_FILE:
            h.update(p.relative_to(root).as_posix().encode())
            h.update(p.read_bytes())
    return h.hexdigest()


def _synth(out, n=6):
    from zebrajax.rendering import synthesis
    cfg = synthesis.SynthConfig.from_defaults(demo=True, width=160, height=120,
                                              images_per_scene=3, workers=1)
    return synthesis.synthesize(cfg, str(out), n, progress=False, flush=1)


def test_synthesis_stopped_by_a_full_disk_resumes_to_the_same_files(tmp_path, monkeypatch):
    _synth(tmp_path / "a")
    fail = _FailAfter(12)
    monkeypatch.setattr(storage, "_write_file", fail)
    with pytest.raises(storage.DiskFull) as e:
        _synth(tmp_path / "b")
    assert str(tmp_path / "b") in str(e.value)
    monkeypatch.setattr(storage, "_write_file", fail.real)  # space freed
    _synth(tmp_path / "b")
    assert _digest(tmp_path / "a" / "train_pbr") == _digest(tmp_path / "b" / "train_pbr")


@pytest.fixture
def small_disk(tmp_path):
    """A 64 MB tmpfs (a real file system that fills up), where the machine lets us mount."""
    mnt = tmp_path / "disk"
    mnt.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64m", "tmpfs", str(mnt)],
                       capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a size-limited tmpfs here ({r.stderr.strip()[:80]}); "
                    "the injected-failure tests cover the same code")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)


def _fill(folder: pathlib.Path) -> pathlib.Path:
    """Fill the file system of ``folder`` to the last byte; returns the ballast file."""
    ballast = folder / "ballast"
    with open(ballast, "wb") as f:
        try:
            while True:
                f.write(b"\0" * (1 << 20))
                f.flush()
        except OSError as e:
            assert e.errno == errno.ENOSPC
    return ballast


@pytest.mark.slow
def test_a_checkpoint_that_does_not_fit_keeps_the_previous_and_the_rerun_resumes(
        tmp_path, small_disk, monkeypatch):
    from zebrajax.model import checkpoint
    from zebrajax.training import loop
    from tests.test_train import _cfg, _final_state

    cfg = _cfg(tmp_path / "data", ["num_steps=6", "checkpoint_every=2", "log_every=2"])
    loop.train_all(cfg, str(tmp_path / "ref"), progress=False)  # uninterrupted
    real_save, calls = checkpoint.save, []
    ballast = []

    def save(mngr, step, *a, **k):  # the disk fills up just before the checkpoint of step 4
        calls.append(step)
        if step == 4:
            mngr.wait_until_finished()  # (the disk fills after step 2's save is on disk)
            ballast.append(_fill(small_disk))
        return real_save(mngr, step, *a, **k)

    monkeypatch.setattr(checkpoint, "save", save)
    run = small_disk / "run"
    with pytest.raises(storage.DiskFull) as e:
        loop.train_all(cfg, str(run), progress=False)
    ckpts = run / "obj_000001" / "checkpoints"
    assert str(ckpts) in str(e.value) and "checkpoint 4" in str(e.value)
    assert sorted(p.name for p in ckpts.iterdir()) == ["2"]  # nothing half-written left
    mngr = checkpoint.manager(str(run / "obj_000001"))
    tx_free = _final_state(cfg, str(run / "obj_000001"))[0]
    assert int(tx_free.step) == 2  # the previous checkpoint loads
    mngr.close()
    ballast[0].unlink()  # space freed: the same call resumes
    monkeypatch.setattr(checkpoint, "save", real_save)
    loop.train_all(cfg, str(run), progress=False)
    a, da, _ = _final_state(cfg, str(tmp_path / "ref" / "obj_000001"))
    b, db, _ = _final_state(cfg, str(run / "obj_000001"))
    assert int(b.step) == 6 and da == db
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_temporaries_are_unique_hidden_and_beside_the_target(tmp_path, monkeypatch):
    seen = []
    real = storage._write_file

    def spy(path, data):
        seen.append(path)
        real(path, data)

    monkeypatch.setattr(storage, "_write_file", spy)
    target = tmp_path / "sub" / "results.json"
    for i in range(3):
        storage.write_json(str(target), {"i": i})
    assert len(set(seen)) == 3  # a new temporary each time: two writers never share one
    for p in seen:
        name = pathlib.Path(p).name
        assert pathlib.Path(p).parent == target.parent and name.startswith(".results.json.")
        assert name.endswith(storage.TMP_SUFFIX) and f".{os.getpid()}." in name
    assert sorted(p.name for p in target.parent.iterdir()) == ["results.json"]
    assert storage.json.loads(target.read_text()) == {"i": 2}


def test_a_writer_killed_mid_write_leaves_the_old_file_and_its_temporary_is_swept(tmp_path):
    target = tmp_path / "out" / "results.json"
    storage.write_json(str(target), {"old": True})
    code = ("import sys, time\n"
            "from zebrajax import storage\n"
            "def slow(path, data):\n"
            "    with open(path, 'wb') as f:\n"
            "        f.write(data[:len(data) // 2]); f.flush()\n"
            "        print('half', flush=True); time.sleep(60)\n"
            "storage._write_file = slow\n"
            "storage.write_json(sys.argv[1], {'new': list(range(1000))})\n")
    victim = subprocess.Popen([sys.executable, "-c", code, str(target)], stdout=subprocess.PIPE,
                              text=True)
    assert victim.stdout.readline().strip() == "half"
    victim.send_signal(signal.SIGKILL)
    victim.wait()
    left = [p for p in target.parent.iterdir() if p.name != "results.json"]
    assert len(left) == 1 and left[0].name.endswith(storage.TMP_SUFFIX)  # the half file
    assert storage.json.loads(target.read_text()) == {"old": True}  # whole, the old one
    # a live writer's temporary is kept, a dead one's removed
    live = helpers.temporary_beside(target.parent / "other.json", os.getpid(), "abcd")
    live.write_text("being written")
    dead = helpers.temporary_beside(target.parent / "x.json", helpers.dead_pid(), "efgh")
    dead.write_text("left by a kill")
    removed = storage.sweep_temporaries(str(tmp_path))
    assert sorted(pathlib.Path(p).name for p in removed) == sorted([left[0].name, dead.name])
    assert live.exists() and not dead.exists() and not left[0].exists()


def test_taking_over_a_dead_holder_s_lock_sweeps_its_temporaries(tmp_path, capsys):
    p = _holder(tmp_path)
    half = helpers.temporary_beside(tmp_path / "scene" / "gt.json", p.pid, "zz")
    half.parent.mkdir()
    half.write_text("{")
    p.send_signal(signal.SIGKILL)
    p.wait()
    with storage.folder_lock(str(tmp_path), "next"):
        assert not half.exists()
    assert "taking over" in capsys.readouterr().err


def test_read_json_result_redoes_an_unreadable_file(tmp_path, capsys):
    path = tmp_path / "results.json"
    assert storage.read_json_result(str(path)) is None  # absent: to do, no warning
    assert capsys.readouterr().err == ""
    storage.write_json(str(path), {"mean": {"add_s_recall": 0.5}})
    assert storage.read_json_result(str(path)) == {"mean": {"add_s_recall": 0.5}}
    for broken in ('{"mean": {"add_s', ""):  # killed mid-write by an old writer; a full disk
        path.write_text(broken)
        assert storage.read_json_result(str(path)) is None
        err = capsys.readouterr().err
        assert str(path) in err and "redoing" in err and fits(err.strip(), path)


def test_write_figure_is_atomic(tmp_path, monkeypatch):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(2, 2), dpi=50)
    ax.plot([0, 1], [1, 0])
    path = tmp_path / "plot.png"
    storage.write_figure(str(path), fig)
    import cv2
    assert cv2.imread(str(path)).shape == (100, 100, 3)
    monkeypatch.setattr(storage, "_write_file", _FailAfter(0))
    with pytest.raises(storage.DiskFull):
        storage.write_figure(str(tmp_path / "other.png"), fig)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["plot.png"]
    plt.close(fig)
