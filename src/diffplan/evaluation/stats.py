"""Confidence intervals for closed-loop scores: a score is a claim only with its interval.

A benchmark score is the mean of per-scenario scores (× 100). Its uncertainty over the choice of
scenarios is the spread of that mean when the scenarios are resampled with replacement: the
percentile bootstrap (Efron & Tibshirani 1993, ch. 13), 10,000 resamples, with a fixed seed so a
summary is reproducible. Two planners are compared on the *same* scenarios by the paired
bootstrap of the per-scenario difference (B − A): resampling scenarios, not the two score lists
independently, removes the variation both planners share (easy and hard scenarios), which is
what makes a few points of difference testable on a few hundred scenarios.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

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
        d = self.difference
        return d.n > 0 and (d.low > 0.0 or d.high < 0.0)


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


__all__ = ["Interval", "PairedComparison", "bootstrap_mean", "mean_std", "mean_std_text", "paired_difference"]
