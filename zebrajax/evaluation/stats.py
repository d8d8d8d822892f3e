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


@dataclasses.dataclass(frozen=True)
class Plateau:
    """Where a curve over an ordered axis (ADD(-S) against bits used) flattens: ``gaps[x]`` is the
    paired difference curve[x] - curve[full] over seeds; ``from_interval`` the smallest x from
    which every gap's 95 % interval reaches 0 (no point from x on can be told from the full
    code), ``from_mean`` the smallest x from which every mean gap is within ``tol`` of it."""

    full: int
    from_interval: int
    from_mean: int
    tol: float
    gaps: dict  # {x: Summary}

    def as_dict(self) -> dict:
        return {"full": self.full, "from_interval": self.from_interval,
                "from_mean": self.from_mean, "tol": self.tol,
                "gaps": {str(x): s.as_dict() for x, s in sorted(self.gaps.items())}}


def plateau(curve: Mapping[int, Mapping], full: int | None = None, tol: float = 0.01,
            level: float = 0.95) -> Plateau:
    """:class:`Plateau` of ``curve`` ({x: {seed: value}}), against ``curve[full]`` (default: the
    largest x).  A gap with one seed has no interval: it counts as reaching 0 where its value
    does."""
    xs = sorted(curve)
    if not xs:
        raise ValueError("an empty curve has no plateau")
    full = xs[-1] if full is None else full
    if full not in curve:
        raise ValueError(f"the curve has no point at x={full} (it has {xs})")
    gaps = {x: paired(curve[full], curve[x], level) for x in xs if x <= full}

    def start(ok) -> int:
        first = full
        for x in reversed([x for x in xs if x <= full]):
            if not ok(gaps[x]):
                break
            first = x
        return first

    reaches = start(lambda g: (g.mean if g.n < 2 else g.hi) >= 0.0)
    near = start(lambda g: g.mean >= -tol)
    return Plateau(full, reaches, near, tol, gaps)
