"""metrics: hand-computed cases and closed forms."""

import math

import numpy as np
import pytest

from zebrajax.evaluation import metrics
from zebrajax.formats import bop, results


def _rz(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


RING = np.array([[50 * math.cos(2 * math.pi * k / 36), 50 * math.sin(2 * math.pi * k / 36), 0.0]
                 for k in range(36)])


def test_add_closed_forms():
    I = np.eye(3)
    assert metrics.add(I, [3, 4, 0], I, [0, 0, 0], RING) == pytest.approx(5.0)
    # Rotation by a about the ring's axis: every point moves by the chord 2 r sin(a / 2).
    a = 0.3
    assert metrics.add(_rz(a), np.zeros(3), I, np.zeros(3), RING) == pytest.approx(
        2 * 50 * math.sin(a / 2))
    assert metrics.te([1, 2, 3], [1, 2, 5]) == pytest.approx(2.0)
    assert metrics.re(_rz(math.radians(30)), I) == pytest.approx(30.0)


def test_adi_is_zero_for_a_symmetry_and_nearest_otherwise():
    I = np.eye(3)
    step = 2 * math.pi / 36
    assert metrics.adi(_rz(5 * step), np.zeros(3), I, np.zeros(3), RING) == pytest.approx(0, abs=1e-9)
    assert metrics.add(_rz(5 * step), np.zeros(3), I, np.zeros(3), RING) > 40
    assert metrics.adi(I, [0, 0, 7.0], I, np.zeros(3), RING) == pytest.approx(7.0)
    # Two points, estimate shifted: each GT point's nearest estimated point by hand.
    pts = np.array([[0.0, 0, 0], [10.0, 0, 0]])
    # Estimated points at x = 4 and 14: GT 0 -> 4 (4 mm), GT 10 -> 14 (4 mm, closer than 4 at 6).
    assert metrics.adi(I, [4.0, 0, 0], I, np.zeros(3), pts) == pytest.approx(4.0)
    assert metrics.adi(I, [8.0, 0, 0], I, np.zeros(3), pts) == pytest.approx((8 + 2) / 2)


def test_mssd_mspd_with_symmetries():
    I = np.eye(3)
    info = bop.ModelInfo(1, 100.0, np.zeros(3), np.ones(3), (),
                         ({"axis": np.array([0, 0, 1.0]), "offset": np.zeros(3)},))
    syms = bop.symmetry_transforms(info, max_sym_disc_step=math.pi / 18)  # 18 steps of 20 deg
    R_est = _rz(math.radians(40))
    assert metrics.mssd(R_est, np.zeros(3), I, np.zeros(3), RING, syms) == pytest.approx(0, abs=1e-9)
    no_sym = [{"R": I, "t": np.zeros((3, 1))}]
    assert metrics.mssd(R_est, np.zeros(3), I, np.zeros(3), RING, no_sym) == pytest.approx(
        2 * 50 * math.sin(math.radians(20)))
    # MSPD of a pure shift dx at depth z: f dx / z pixels for every point.
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    assert metrics.mspd(I, [2.0, 0, 1000], I, [0, 0, 1000], K, np.zeros((1, 3)), no_sym) == pytest.approx(1.0)


def test_recall_is_strict():
    assert metrics.recall([9.99, 10.0, np.nan, 3], 100.0) == pytest.approx(0.5)


def test_vocap_worked_example_and_closed_form():
    # bop-format.md §7.3: errors 20 mm, 50 mm and one failure -> 0.600.
    assert metrics.vocap_auc([0.02, 0.05, 10.0]) == pytest.approx(0.6)
    assert metrics.vocap_auc([0.2, 0.3]) == 0.0
    assert metrics.vocap_auc([0.1]) == pytest.approx(1.0)  # exactly 0.1 is kept
    rng = np.random.default_rng(0)
    for _ in range(20):
        e = np.where(rng.random(30) < 0.2, 5.0, rng.uniform(0, 0.12, 30))
        n = len(e)
        d = np.sort(e[e <= 0.1])
        m = len(d)
        prev = np.concatenate([[0.0], d[:-1]])
        closed = (np.sum((d - prev) * np.arange(1, m + 1) / n) + (0.1 - d[-1]) * m / n) / 0.1
        assert metrics.vocap_auc(e) == pytest.approx(closed, rel=1e-12)


def test_bop_thresholds_are_the_toolkits():
    th = metrics.bop_thresholds()
    assert len(th["mssd"]) == 10 and th["mssd"][2] == 0.15000000000000002
    assert th["mspd"].tolist() == list(range(5, 51, 5))


def test_bop_csv_round_trip(tmp_path):
    rows = [{"scene_id": 2, "im_id": 3, "obj_id": 1, "score": 0.9, "R": np.eye(3),
             "t": np.array([1.5, -2.0, 600.0]), "time": 0.25}]
    p = str(tmp_path / "zebrajax_lmo-test.csv")
    results.write_bop_csv(p, rows)
    text = open(p).read().splitlines()
    assert text[0] == "scene_id,im_id,obj_id,score,R,t,time"
    assert len(text[1].split(",")) == 7
    back = results.read_bop_csv(p)
    np.testing.assert_allclose(back[0]["t"], rows[0]["t"])
    np.testing.assert_allclose(back[0]["R"], np.eye(3))
    with open(p, "w", encoding="utf-8-sig") as f:  # a BOM (as merge_csv.py writes) is tolerated
        f.write("\n".join(text) + "\n")
    assert results.read_bop_csv(p)[0]["im_id"] == 3
