"""SIGKILL in the middle of synthesis and of label rendering, then the same command: the same
files as an uninterrupted run, byte for byte."""

import hashlib
import json
import os
import pathlib
import signal
import subprocess
import sys
import time

import pytest

from tests import helpers

from zebrajax.surface import folder

N = 24
SYNTH = ["--demo", "--images", str(N), "--width", "320", "--height", "240",
         "--images-per-scene", "8", "--views", "table", "--set", "distractors=3", "occluders=1"]


def _run(args, kill_when=None):
    """Run a zebrajax module; with ``kill_when``, SIGKILL it as soon as that returns True."""
    p = subprocess.Popen([sys.executable, "-m"] + args, stdout=subprocess.DEVNULL,
                         stderr=subprocess.PIPE, start_new_session=True)
    if kill_when is None:
        _, err = p.communicate(timeout=600)
        assert p.returncode == 0, err.decode()[-2000:]
        return False
    while p.poll() is None:
        if kill_when():
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
            return True
        time.sleep(0.05)
    return False


def _digest(root: pathlib.Path, skip=("synthesis.json",)) -> str:
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        if p.is_file() and p.name not in skip and ".tmp" not in p.name:
            h.update(p.relative_to(root).as_posix().encode())
            h.update(p.read_bytes())
    return h.hexdigest()


@pytest.mark.slow
def test_killed_synthesis_and_labels_resume_to_the_same_files(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    _run(["zebrajax.synthesize", "--out", str(a)] + SYNTH)
    rgb = lambda: len(list((b / "train_pbr").rglob("rgb/*.jpg")))  # noqa: E731
    killed = _run(["zebrajax.synthesize", "--out", str(b)] + SYNTH,
                  kill_when=lambda: 3 <= rgb())
    assert killed and rgb() < N  # it really stopped part-way
    _run(["zebrajax.synthesize", "--out", str(b)] + SYNTH)
    assert _digest(a / "train_pbr") == _digest(b / "train_pbr")

    for root in (a, b):
        folder.encode_folder(folder.find_models(str(root / "models")), str(root / "zebrajax_codes"),
                             bits=8, progress=False)
    labels = ["zebrajax.render_labels", "--split", "train_pbr"]
    _run(labels + ["--dataset-root", str(a)])
    maps = lambda: len(list((b / "train_pbr_codes").rglob("*.png")))  # noqa: E731
    killed = _run(labels + ["--dataset-root", str(b)], kill_when=lambda: maps() >= 4)
    n_a = len(list((a / "train_pbr_codes").rglob("*.png")))
    assert killed and maps() < n_a
    _run(labels + ["--dataset-root", str(b)])
    skip = ("synthesis.json", "encodings.json")  # (absolute paths of the two roots)
    assert _digest(a / "train_pbr_codes", skip) == _digest(b / "train_pbr_codes", skip)


def test_what_a_kill_leaves_between_flushes_is_redone(tmp_path, capfd):
    """In process, the state a SIGKILL leaves between two flushes of the records: the last image's
    files on disk (here cut in half) but not in scene_gt*.json, the dead writer's lock and its
    temporary beside them. The same call takes the lock over, sweeps the temporary, redoes that
    image, and the split equals an uninterrupted one byte for byte."""
    import socket

    from zebrajax import storage
    from zebrajax.rendering import synthesis

    cfg = synthesis.SynthConfig.from_defaults(
        width=160, height=120, K=(150.0, 0.0, 80.0, 0.0, 150.0, 60.0, 0.0, 0.0, 1.0),
        min_objects=2, max_objects=2, images_per_scene=8, demo=True, workers=1)
    a, b = tmp_path / "a", tmp_path / "b"
    synthesis.synthesize(cfg, str(a), 3, seed=5, progress=False)
    synthesis.synthesize(cfg, str(b), 3, seed=5, progress=False)
    scene = b / "train_pbr" / "000000"
    for name in ("scene_gt", "scene_camera", "scene_gt_info"):
        p = scene / f"{name}.json"
        records = json.loads(p.read_text())
        del records["2"]
        p.write_text(json.dumps(records))
    rgb = scene / "rgb" / "000002.jpg"
    whole = rgb.read_bytes()
    rgb.write_bytes(whole[: len(whole) // 2])
    dead = helpers.dead_pid()
    (b / storage.LOCK_FILE).write_text(json.dumps(
        {"pid": dead, "host": socket.gethostname(), "command": "synthesize train_pbr"}))
    stale = helpers.temporary_beside(rgb, dead)
    stale.write_bytes(b"half")
    capfd.readouterr()
    stats = synthesis.synthesize(cfg, str(b), 3, seed=5, progress=False)
    assert f"taking over the lock of {b} left by pid {dead}" in capfd.readouterr().err
    assert stats["skipped"] == 2  # images 0 and 1 are kept, image 2 is drawn again
    assert not stale.exists() and rgb.read_bytes() == whole
    assert _digest(a / "train_pbr") == _digest(b / "train_pbr")
