"""Seed statistics: closed forms from a t table, the interval's coverage by simulation, the
paired difference cancelling a per-seed offset."""

import math

import numpy as np
import pytest

from zebrajax.evaluation import stats

T975 = {1: 12.7062047, 2: 4.30265273, 3: 3.18244631, 9: 2.26215716}  # t table, 0.975 quantile


def test_summary_closed_form():
    s = stats.summary([1.0, 2.0, 3.0, 6.0])
    sd = math.sqrt((4 + 1 + 0 + 9) / 3)
    assert s.n == 4 and s.mean == 3.0 and abs(s.std - sd) < 1e-12
    half = T975[3] * sd / 2
    assert abs(s.lo - (3 - half)) < 1e-6 and abs(s.hi - (3 + half)) < 1e-6
    for n, t in T975.items():
        v = np.arange(n + 1, dtype=float)
        s = stats.summary(v)
        assert abs((s.hi - s.mean) - t * v.std(ddof=1) / math.sqrt(n + 1)) < 1e-6
    one = stats.summary([0.4])
    assert one.mean == 0.4 and math.isnan(one.std) and math.isnan(one.lo)


def test_interval_covers_the_mean_95_percent_of_the_time():
    rng = np.random.default_rng(0)
    trials = 4000
    hits = 0
    for _ in range(trials):
        s = stats.summary(rng.normal(0.3, 0.05, 3))
        hits += s.lo <= 0.3 <= s.hi
    assert abs(hits / trials - 0.95) < 0.015  # binomial sd 0.0034


def test_paired_difference_cancels_the_seed_effect():
    """Seeds move both variants alike (data, initialisation): unpaired intervals overlap, the
    paired one lies above 0."""
    seed_effect = {0: 0.10, 1: 0.30, 2: 0.20, 3: 0.05}
    a = {s: v for s, v in seed_effect.items()}
    b = {s: v + 0.02 + 0.002 * (-1) ** s for s, v in seed_effect.items()}
    b[7] = 0.9  # a seed only b has: left out
    sa, sb = stats.summary(a.values()), stats.summary([b[s] for s in seed_effect])
    assert sb.lo < sa.hi  # unpaired: cannot be told apart
    d = stats.paired(a, b)
    assert d.n == 4 and abs(d.mean - 0.02) < 1e-12 and d.lo > 0
    assert stats.verdict(d, +1) == "holds" and stats.verdict(d, -1) == "reversed"
    flat = stats.paired(a, {s: v + 0.01 * (-1) ** s for s, v in a.items()})
    assert stats.verdict(flat, +1) == "cannot be told apart"
    assert stats.verdict(stats.paired({0: 1.0}, {0: 2.0})) == "cannot be told apart"


def test_errors():
    with pytest.raises(ValueError, match="no values"):
        stats.summary([])
    with pytest.raises(ValueError, match="NaN"):
        stats.summary([1.0, float("nan")])
    with pytest.raises(ValueError, match="no common seeds"):
        stats.paired({0: 1.0}, {1: 1.0})


def _brute_plateau(curve, full, tol):
    """Independent: for each candidate start x, check every x' >= x by hand with the t table."""
    xs = sorted(x for x in curve if x <= full)
    seeds = sorted(curve[full])

    def gap(x):
        d = np.array([curve[x][s] - curve[full][s] for s in seeds])
        if len(d) < 2:
            return d.mean(), d.mean()
        return d.mean(), d.mean() + T975[len(d) - 1] * d.std(ddof=1) / math.sqrt(len(d))

    by_interval = min(x for x in xs if all(gap(y)[1] >= 0 for y in xs if y >= x))
    by_mean = min(x for x in xs if all(gap(y)[0] >= -tol for y in xs if y >= x))
    return by_interval, by_mean


def test_plateau_against_a_brute_force():
    rng = np.random.default_rng(3)
    for trial in range(200):
        n_seeds = int(rng.integers(1, 5))
        full = int(rng.integers(3, 10))
        knee = rng.uniform(1, full)
        offset = rng.uniform(0, 0.3, n_seeds)  # the seed's effect, common to every x
        curve = {x: {s: float(min(1.0, x / knee) * 0.6 + offset[s] + rng.normal(0, 0.01))
                     for s in range(n_seeds)} for x in range(1, full + 1)}
        pl = stats.plateau(curve, tol=0.01)
        assert pl.full == full
        assert (pl.from_interval, pl.from_mean) == _brute_plateau(curve, full, 0.01), trial
        g = pl.gaps[1]
        assert g.mean == pytest.approx(np.mean([curve[1][s] - curve[full][s]
                                                for s in range(n_seeds)]), abs=1e-12)


def test_plateau_reads_a_known_knee():
    """A noiseless curve rising to 8 bits then flat: flat from 8; a dip at 10 moves it past 10."""
    curve = {x: {s: 0.05 * min(x, 8) + 0.1 * s for s in range(3)} for x in range(2, 13)}
    pl = stats.plateau(curve)
    assert (pl.full, pl.from_interval, pl.from_mean) == (12, 8, 8)
    curve[10] = {s: v - 0.03 - 0.001 * s for s, v in curve[12].items()}
    assert stats.plateau(curve).from_interval == 11
    assert stats.plateau(curve, tol=0.04).from_mean == 8  # the 3.1-point dip is within 4
    with pytest.raises(ValueError, match="x=16"):
        stats.plateau(curve, full=16)
