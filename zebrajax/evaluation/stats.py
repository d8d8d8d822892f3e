"""Seed statistics for sweeps: mean, standard deviation and a 95 % interval over seeds, and the
paired difference of two variants run at the same seeds.

The interval is Student's t interval of the mean, ``mean +- t_{0.975, n-1} s / sqrt(n)`` with
``s`` the sample standard deviation (n - 1 in the denominator): with 3 seeds t = 4.303, so an
interval is wide unless the seeds agree.  A paired difference takes the per-seed differences
b - a of the seeds both variants have and gives their t interval: the seed's own effect (data,
initialisation) cancels, which is what makes small differences visible at few seeds.  "Holds"
means the interval lies on the claimed side of 0, "reversed" on the other side, and "cannot be
told apart" that it contains 0.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable, Mapping

from scipy import stats as scipy_stats


@dataclasses.dataclass(frozen=True)
class Summary:
    """Values over seeds: count, mean, sample standard deviation, 95 % t interval."""

    n: int
    mean: float
    std: float  # sample standard deviation (ddof 1); nan for one value
    lo: float  # the 95 % interval of the mean; nan for one value
    hi: float

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def summary(values: Iterable[float], level: float = 0.95) -> Summary:
    """:class:`Summary` of ``values`` (at least one; NaN values are an error)."""
    v = [float(x) for x in values]
    if not v:
        raise ValueError("no values to summarise")
    if any(math.isnan(x) for x in v):
        raise ValueError(f"NaN among the values {v}")
    n = len(v)
    mean = sum(v) / n
    if n == 1:
        return Summary(1, mean, float("nan"), float("nan"), float("nan"))
    std = math.sqrt(sum((x - mean) ** 2 for x in v) / (n - 1))
    half = float(scipy_stats.t.ppf(0.5 + level / 2, n - 1)) * std / math.sqrt(n)
    return Summary(n, mean, std, mean - half, mean + half)


def paired(a: Mapping, b: Mapping, level: float = 0.95) -> Summary:
    """:func:`summary` of b[s] - a[s] over the seeds ``s`` that both ``a`` and ``b`` have
    ({seed: value} each); an error where they share none."""
    common = sorted(set(a) & set(b))
    if not common:
        raise ValueError(f"no common seeds: {sorted(a)} vs {sorted(b)}")
    return summary([float(b[s]) - float(a[s]) for s in common], level)


def verdict(diff: Summary, claimed_sign: int = 1) -> str:
    """"holds", "reversed" or "cannot be told apart": where the interval of a difference lies
    against the claimed sign (+1: b > a, -1: b < a)."""
    if diff.n < 2 or math.isnan(diff.lo):
        return "cannot be told apart"
    lo, hi = diff.lo * claimed_sign, diff.hi * claimed_sign
    if claimed_sign < 0:
        lo, hi = hi, lo
    if lo > 0:
        return "holds"
    if hi < 0:
        return "reversed"
    return "cannot be told apart"
