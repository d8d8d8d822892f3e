"""The encode CLI and the demo objects."""

import json

import numpy as np
import pytest

from zebrajax import encode
from zebrajax.surface import demo
from zebrajax.surface import encoding


def test_demo_objects_are_valid_and_asymmetric():
    for obj_id in demo.DEMO_NAMES:
        m = demo.demo_mesh(obj_id)
        assert m.vertex_colors is not None and len(np.unique(m.vertex_colors, axis=0)) >= 3
        c = m.vertices - m.vertices.mean(0)
        evals = np.linalg.eigvalsh(c.T @ c / len(c))
        # Distinct principal moments: no rotational symmetry about a principal axis.
        assert np.min(np.diff(evals)) / evals.max() > 0.02
        np.testing.assert_allclose(0.5 * (m.vertices.min(0) + m.vertices.max(0)), 0, atol=1e-9)


def test_write_models_info(tmp_path):
    demo.write_models(tmp_path, obj_ids=(3,))
    info = json.loads((tmp_path / "models_info.json").read_text())["3"]
    m = demo.demo_mesh(3)
    v = m.vertices
    # Brute force over all vertex pairs, in row chunks.
    brute = max(np.sqrt(((v[i:i + 500, None] - v[None]) ** 2).sum(-1).max())
                for i in range(0, len(v), 500))
    assert info["diameter"] == pytest.approx(brute, abs=1e-3)
    assert info["size_x"] == pytest.approx(np.ptp(m.vertices[:, 0]))


def test_cli_encodes_skips_and_forces(tmp_path, capsys):
    models = tmp_path / "models"
    demo.write_models(models, obj_ids=(1, 3))
    out = tmp_path / "codes"
    assert encode.main(["--models", str(models), "--out", str(out), "--bits", "8"]) == 0
    first = capsys.readouterr().out
    assert "obj   1:" in first and "2^8 groups" in first
    enc = encoding.load(out / "obj_000001.npz")
    assert enc.bits == 8 and enc.vertices.shape[0] > 256
    mtime = (out / "obj_000001.npz").stat().st_mtime_ns
    assert encode.main(["--models", str(models), "--out", str(out), "--bits", "8"]) == 0
    assert "skipped" in capsys.readouterr().out
    assert (out / "obj_000001.npz").stat().st_mtime_ns == mtime
    # Other settings on an existing file: an error naming it, unless --force.
    assert encode.main(["--models", str(models), "--out", str(out), "--bits", "6"]) == 2
    assert "obj_000001.npz" in capsys.readouterr().err
    assert encode.main(["--models", str(models), "--out", str(out), "--bits", "6", "--force",
                        "--objects", "3"]) == 0
    assert encoding.load(out / "obj_000003.npz").bits == 6


def test_cli_errors(tmp_path, capsys):
    assert encode.main(["--models", str(tmp_path / "nope"), "--out", str(tmp_path)]) == 2
    assert "models folder not found" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert encode.main(["--models", str(tmp_path / "empty"), "--out", str(tmp_path)]) == 2
    assert "no obj_XXXXXX.ply" in capsys.readouterr().err


def test_cli_on_real_lmo(lmo_root, tmp_path, capsys):
    out = tmp_path / "codes"
    rc = encode.main(["--models", str(lmo_root / "models"), "--out", str(out), "--bits", "10",
                      "--objects", "1,9"])
    assert rc == 0
    assert sorted(p.name for p in out.iterdir()) == ["obj_000001.npz", "obj_000009.npz"]
    assert encode.main(["--models", str(lmo_root / "models"), "--out", str(out),
                        "--objects", "2"]) == 2
    assert "no model for obj ids [2]" in capsys.readouterr().err


def test_an_encoding_of_another_mesh_is_refused(tmp_path, capsys):
    """A codes folder shared between datasets: the same obj id with another mesh is an error
    naming both files, not a silent reuse."""
    import shutil

    a, b = tmp_path / "a", tmp_path / "b"
    demo.write_models(a, obj_ids=(1, 2))
    b.mkdir()
    shutil.copyfile(a / "obj_000002.ply", b / "obj_000001.ply")  # obj 1 of b is another mesh
    shutil.copyfile(a / "models_info.json", b / "models_info.json")
    out = tmp_path / "codes"
    assert encode.main(["--models", str(a), "--out", str(out), "--bits", "6",
                        "--objects", "1"]) == 0
    assert encoding.load(out / "obj_000001.npz").source_sha256  # recorded
    capsys.readouterr()
    assert encode.main(["--models", str(b), "--out", str(out), "--bits", "6",
                        "--objects", "1"]) == 2
    err = capsys.readouterr().err
    assert "another mesh" in err and "obj_000001.npz" in err and str(b) in err
    assert encode.main(["--models", str(a), "--out", str(out), "--bits", "6",
                        "--objects", "1"]) == 0  # its own mesh: skipped as before


def test_force_is_refused_for_an_encoding_that_labels_were_rendered_from(tmp_path, capsys):
    from zebrajax.rendering import labels

    models = tmp_path / "models"
    demo.write_models(models, obj_ids=(1,))
    out = tmp_path / "zebrajax_codes"
    assert encode.main(["--models", str(models), "--out", str(out), "--bits", "6"]) == 0
    labels._check_manifest(str(tmp_path / "train_pbr_codes"), {1: str(out / "obj_000001.npz")})
    capsys.readouterr()
    assert encode.main(["--models", str(models), "--out", str(out), "--bits", "8", "--force"]) == 2
    err = capsys.readouterr().err
    assert "--force refused" in err and "train_pbr_codes" in err
    assert encoding.load(out / "obj_000001.npz").bits == 6  # untouched
