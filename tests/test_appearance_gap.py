"""benchmarks/appearance_gap.py's statistics against independent computations, and one run on
the shared real LM-O images (skipped where ../shared is absent)."""

import json
import pathlib
import subprocess
import sys

import cv2
import numpy as np
import pytest

from tests.helpers import load_benchmark

_PATH = pathlib.Path(__file__).resolve().parents[1] / "benchmarks" / "appearance_gap.py"
_REAL = (pathlib.Path(__file__).resolve().parents[2] / "shared" / "data" / "lmo-6D_Pose-yufu-wang"
         / "lmo")


@pytest.fixture(scope="module")
def gap():
    return load_benchmark("appearance_gap")


def test_bhattacharyya_equals_opencv_and_its_bounds(gap):
    rng = np.random.default_rng(0)
    a = rng.integers(0, 256, (500, 3)).astype(np.uint8)
    b = np.clip(a.astype(int) + 40, 0, 255).astype(np.uint8)
    ha, hb = gap.rgb_histogram(a), gap.rgb_histogram(b)
    assert ha.shape == (512,) and ha.sum() == pytest.approx(1.0)
    want = cv2.compareHist(ha.reshape(8, 8, 8), hb.reshape(8, 8, 8), cv2.HISTCMP_BHATTACHARYYA)
    assert gap.bhattacharyya(ha, hb) == pytest.approx(want, abs=1e-6)
    assert gap.bhattacharyya(ha, ha) == pytest.approx(0.0, abs=1e-6)
    black, white = np.zeros((10, 3), np.uint8), np.full((10, 3), 255, np.uint8)
    assert gap.bhattacharyya(gap.rgb_histogram(black), gap.rgb_histogram(white)) == 1.0


def test_pixel_stats_closed_forms(gap):
    img = np.zeros((40, 40, 3), np.uint8)
    img[:, :20] = (200, 100, 50)  # HSV: S = 255 * (1 - 50 / 200), V = 200
    img[:, 20:] = (255, 255, 255)  # grey, V 255: a highlight
    mask = np.zeros((40, 40), bool)
    mask[5:35, 3:12] = True  # the flat coloured half, beyond the blur's reach of its edge
    s = gap.pixel_stats(img, mask)
    assert s["saturation"] == pytest.approx(255 * (1 - 50 / 200), abs=1)
    assert s["value"] == 200 and s["contrast"] == 0 and s["gradient"] == 0 and s["detail"] == 0
    assert s["highlights"] == 0 and s["shadows"] == 0
    mask[:] = False
    mask[10:30, 10:30] = True  # across the edge: half highlights, a gradient at the edge
    s = gap.pixel_stats(img, mask)
    assert s["highlights"] == pytest.approx(0.5) and s["gradient"] > 0 and s["contrast"] > 0
    grey = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY).astype(float)[mask]
    assert s["contrast"] == pytest.approx(grey.std(), rel=1e-5)


def test_table_frame_is_a_rotation_with_the_mean_up_axis(gap):
    from zebrajax.formats.bop import GTInstance
    from zebrajax.rendering.scenes import random_rotation

    rng = np.random.default_rng(3)
    up = np.array([0.1, -0.8, -0.3])
    up /= np.linalg.norm(up)
    gts = []
    for _ in range(4):  # upright objects (model +z = up), any yaw
        R = random_rotation(rng)
        R[:, 2] = up
        x = np.cross(up, [1.0, 0, 0])
        x /= np.linalg.norm(x)
        c, s = np.cos(rng.uniform(0, 6)), np.sin(rng.uniform(0, 6))
        x = c * x + s * np.cross(up, x)
        R = np.stack([x, np.cross(up, x), up], 1)
        gts.append(GTInstance(1, R, rng.normal(size=3) * 100 + [0, 0, 800]))
    R_cw, centre = gap.table_frame(gts)
    np.testing.assert_allclose(R_cw.T @ R_cw, np.eye(3), atol=1e-12)
    assert np.linalg.det(R_cw) == pytest.approx(1.0)
    np.testing.assert_allclose(R_cw[:, 2], up, atol=1e-12)
    np.testing.assert_allclose(centre, np.mean([g.t for g in gts], 0))


def test_as_before_colours_decode_to_the_old_values(gap):
    from zebrajax.rendering.renderer import display_to_linear

    c = np.arange(256, dtype=np.uint8)
    old = c / 255.0  # what the shader got before the colour fix
    np.testing.assert_allclose(display_to_linear(gap._before_colours(c)), old, atol=0.012)


def test_a_run_on_the_shared_real_images(tmp_path):
    if not (_REAL / "test").is_dir():
        pytest.skip(f"{_REAL} not found: the real LM-O images live in ../shared")
    out = tmp_path / "gap"
    r = subprocess.run([sys.executable, str(_PATH), "--real", str(_REAL), "--objects", "1,9",
                        "--draws", "1", "--camera-exposure", "--out", str(out),
                        "--picture", str(out / "pic.png")], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    res = json.loads((out / "appearance_gap_camera.json").read_text())
    assert set(res["objects"]) == {"1", "9"}
    for row in res["objects"].values():
        assert row["instances"] >= 1 and 0 <= row["hist_distance"] <= 1
        assert all(len(row[k]) == 2 for k in ("saturation", "value", "contrast"))
    assert "| 1 |" in r.stdout and cv2.imread(str(out / "pic.png")) is not None
