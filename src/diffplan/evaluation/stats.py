"""Confidence intervals for closed-loop scores: a score is a claim only with its interval.

A benchmark score is the mean of per-scenario scores (× 100). Its uncertainty over the choice of
scenarios is the spread of that mean when the scenarios are resampled with replacement: the
percentile bootstrap (Efron & Tibshirani 1993, ch. 13), 10,000 resamples, with a fixed seed so a
summary is reproducible. Two planners are compared on the *same* scenarios by the paired
bootstrap of the per-scenario difference (B − A): resampling scenarios, not the two score lists
independently, removes the variation both planners share (easy and hard scenarios), which is
what makes a few points of difference testable on a few hundred scenarios.

A learned planner is also a draw over training seeds. When each planner is a group of seeds, the
two-level bootstrap (``seeds_and_scenarios_difference``) resamples both: the seeds of each group
(with replacement, jointly when seed i of one group shares its training with seed i of the other)
and, independently, the scenarios; each resample is the difference of the two groups' means over
the drawn seeds and scenarios. Its interval is wider than the seed-averaged paired one by what the
seeds disagree on, so "B > A by more than the seed spread" becomes a tested statement. With three
seeds the seed level has few distinct resamples, so the interval is coarse; it is the stratified
bootstrap of Agarwal et al. (NeurIPS 2021, "Deep RL at the edge of the statistical precipice"),
with scenarios in place of tasks.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
N_RESAMPLES = 10_000
LEVEL = 0.95


@dataclass(frozen=True)
class Interval:
    """A mean with its percentile-bootstrap interval at ``level``; n the number of scenarios."""

    mean: float
    low: float
    high: float
    n: int
    level: float = LEVEL

    def __str__(self) -> str:
        if self.n == 0:
            return "-"
        return f"{self.mean:.2f} [{self.low:.2f}, {self.high:.2f}]"

    @property
    def excludes_zero(self) -> bool:
        """A difference's interval lies wholly above or below 0 (and holds scenarios)."""
        return self.n > 0 and (self.low > 0.0 or self.high < 0.0)

    def as_dict(self) -> dict[str, float | int]:
        return {"mean": self.mean, "low": self.low, "high": self.high, "n": self.n, "level": self.level}


def bootstrap_mean(values: Sequence[float], scale: float = 100.0, resamples: int = N_RESAMPLES,
                   level: float = LEVEL, seed: int = 0) -> Interval:
    """The mean of ``values`` × ``scale`` and its percentile-bootstrap interval over the values."""
    x = np.asarray(values, dtype=np.float64) * scale
    if x.size == 0:
        return Interval(float("nan"), float("nan"), float("nan"), 0, level)
    if not np.isfinite(x).all():
        raise ValueError("bootstrap_mean: non-finite value among the scores")
    rng = np.random.default_rng(seed)
    means = np.empty(resamples)
    block = max(1, 2_000_000 // x.size)  # bounded memory: at most ~16 MB of indices at a time
    for lo in range(0, resamples, block):
        hi = min(resamples, lo + block)
        means[lo:hi] = x[rng.integers(0, x.size, size=(hi - lo, x.size))].mean(axis=1)
    alpha = (1.0 - level) / 2.0
    low, high = np.quantile(means, [alpha, 1.0 - alpha])
    return Interval(float(x.mean()), float(low), float(high), int(x.size), level)


@dataclass(frozen=True)
class PairedComparison:
    """B − A on the scenarios both planners ran: the mean difference with its interval, and how
    many scenarios B scored higher, lower or the same on."""

    difference: Interval
    better: int
    worse: int
    same: int
    only_a: tuple[str, ...] = ()
    only_b: tuple[str, ...] = ()

    @property
    def significant(self) -> bool:
        """The interval excludes 0."""
        return self.difference.excludes_zero


def paired_difference(a: Mapping[str, float], b: Mapping[str, float], scale: float = 100.0,
                      seed: int = 0, tolerance: float = 1e-9) -> PairedComparison:
    """Paired bootstrap of B − A over the scenario ids both hold (scores in [0, 1] by id)."""
    common = sorted(set(a) & set(b))
    diff = [b[k] - a[k] for k in common]
    return PairedComparison(
        difference=bootstrap_mean(diff, scale=scale, seed=seed),
        better=sum(d > tolerance for d in diff), worse=sum(d < -tolerance for d in diff),
        same=sum(abs(d) <= tolerance for d in diff),
        only_a=tuple(sorted(set(a) - set(b))), only_b=tuple(sorted(set(b) - set(a))))


def _uniform_counts(rng: np.random.Generator, n: int, size: int) -> FloatArray:
    """(size, n) weights of n draws with replacement from n items, as counts / n (each row sums to 1)."""
    return np.asarray(rng.multinomial(n, np.full(n, 1.0 / n), size=size), dtype=np.float64) / n


def seeds_and_scenarios_resamples(a: FloatArray, b: FloatArray, paired_seeds: bool = False,
                                  resamples: int = N_RESAMPLES, seed: int = 0) -> FloatArray:
    """(resamples,) bootstrap draws of mean(B) − mean(A) for score matrices a (Sa, N), b (Sb, N):
    seeds by rows, scenarios by columns (the same scenario order). Each draw resamples the rows of
    each group (the same draw for both when ``paired_seeds``; then Sa = Sb) and the columns."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if a.ndim != 2 or b.ndim != 2 or a.shape[1] != b.shape[1] or min(a.shape[0], b.shape[0]) == 0:
        raise ValueError(f"seeds_and_scenarios_resamples: score matrices {a.shape} and {b.shape} must be "
                         "(seeds, scenarios) with the same scenarios")
    if paired_seeds and a.shape[0] != b.shape[0]:
        raise ValueError(f"paired seeds need as many seeds on both sides: {a.shape[0]} and {b.shape[0]}")
    if not (np.isfinite(a).all() and np.isfinite(b).all()):
        raise ValueError("seeds_and_scenarios_resamples: non-finite value among the scores")
    n = a.shape[1]
    rng = np.random.default_rng(seed)
    out = np.empty(resamples)
    block = max(1, 2_000_000 // max(n, 1))
    for lo in range(0, resamples, block):
        k = min(resamples, lo + block) - lo
        wa = _uniform_counts(rng, a.shape[0], k)
        wb = wa if paired_seeds else _uniform_counts(rng, b.shape[0], k)
        per_scenario = wb @ b - wa @ a  # (k, N): each draw's seed-mean difference per scenario
        out[lo:lo + k] = (per_scenario * _uniform_counts(rng, n, k)).sum(axis=1)
    return out


def seeds_and_scenarios_difference(a: Sequence[Mapping[str, float]], b: Sequence[Mapping[str, float]],
                                   paired_seeds: bool = False, scale: float = 100.0,
                                   resamples: int = N_RESAMPLES, level: float = LEVEL, seed: int = 0) -> Interval:
    """B − A for two groups of seed runs (scores in [0, 1] by scenario id), on the scenarios every run
    holds, with the two-level percentile bootstrap over seeds and scenarios (module docstring). The
    mean is the seed-averaged paired difference; one run per side reduces to the paired bootstrap."""
    if not a or not b:
        raise ValueError("seeds_and_scenarios_difference: each side needs at least one run")
    common = sorted(set.intersection(*(set(r) for r in (*a, *b))))
    if not common:
        return Interval(float("nan"), float("nan"), float("nan"), 0, level)
    ma = np.array([[r[k] for k in common] for r in a]) * scale
    mb = np.array([[r[k] for k in common] for r in b]) * scale
    draws = seeds_and_scenarios_resamples(ma, mb, paired_seeds, resamples, seed)
    alpha = (1.0 - level) / 2.0
    low, high = np.quantile(draws, [alpha, 1.0 - alpha])
    return Interval(float(mb.mean() - ma.mean()), float(low), float(high), len(common), level)


def mean_std(values: Sequence[float]) -> tuple[float, float | None]:
    """Mean and sample standard deviation (ddof = 1; None for fewer than two values), the spread
    over seeds that results report beside a score."""
    arr = np.asarray(values, dtype=np.float64)
    if arr.size == 0:
        return float("nan"), None
    return float(arr.mean()), (float(arr.std(ddof=1)) if arr.size > 1 else None)


def mean_std_text(values: Sequence[float | None], digits: int = 2) -> str:
    """``mean ± std`` of the finite values (the single value alone; ``-`` when there is none)."""
    kept = [float(v) for v in values if v is not None and math.isfinite(float(v))]
    if not kept:
        return "-"
    mean, std = mean_std(kept)
    return f"{mean:.{digits}f}" if std is None else f"{mean:.{digits}f} ± {std:.{digits}f}"


__all__ = ["Interval", "PairedComparison", "bootstrap_mean", "mean_std", "mean_std_text", "paired_difference",
           "seeds_and_scenarios_difference", "seeds_and_scenarios_resamples"]
