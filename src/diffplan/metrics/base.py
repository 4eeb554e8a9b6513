"""What every metric returns, what a metric is, the name registry and a per-log cache.

A metric is a small frozen object with a ``name`` that maps a :class:`SimulationLog` to a
:class:`MetricResult`. Several metrics share intermediate results (the collisions feed TTC and
the score; the lanes the ego occupies feed four metrics), so those are computed once per log by
functions wrapped in :func:`per_log`.
"""

from __future__ import annotations

import functools
import types
import weakref
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Protocol, TypeVar

import numpy as np
from numpy.typing import NDArray

from diffplan.errors import DataError
from diffplan.sim.datatypes import SimulationLog

T = TypeVar("T")
G = TypeVar("G", bound=np.generic)


@dataclass(frozen=True, eq=False)
class MetricResult:
    """One metric on one log.

    ``score`` is in [0, 1], or None for the low-level metrics nuPlan does not score.
    ``statistics`` holds nuPlan's statistics in nuPlan's order (booleans as 1.0 / 0.0).
    ``failure`` says why the score (or, for low-level metrics, the bound check) failed; it is
    empty when nothing failed. ``time_series`` (T,) is the per-step value where one exists.
    """

    name: str
    score: float | None
    statistics: Mapping[str, float] = field(default_factory=dict)
    failure: str = ""
    time_series: NDArray[np.float64] | None = None

    def __post_init__(self) -> None:
        # read-only view so a result cannot be edited after the fact
        object.__setattr__(self, "statistics", types.MappingProxyType(dict(self.statistics)))


class Metric(Protocol):
    """A named function of a simulation log."""

    @property
    def name(self) -> str: ...

    def __call__(self, log: SimulationLog) -> MetricResult: ...


METRICS: dict[str, Metric] = {}
"""Every registered metric with its default (nuPlan CLS) parameters, by name."""


def register(metric: Metric) -> Metric:
    """Add a metric to :data:`METRICS`; names are unique."""
    if metric.name in METRICS:
        raise ValueError(f"metric {metric.name!r} is already registered")
    METRICS[metric.name] = metric
    return metric


def per_log(fn: Callable[[SimulationLog], T]) -> Callable[[SimulationLog], T]:
    """Memoise a function of one log for as long as the log object lives (identity-keyed).

    Logs are treated as immutable: editing a log's arrays after a metric ran leaves stale results.
    """
    store: weakref.WeakKeyDictionary[SimulationLog, T] = weakref.WeakKeyDictionary()

    @functools.wraps(fn)
    def wrapper(log: SimulationLog) -> T:
        try:
            return store[log]
        except KeyError:
            value = fn(log)
            store[log] = value
            return value

    return wrapper


def log_name(log: SimulationLog) -> str:
    """How errors name a log (it is not a file, so the scenario id stands in for the path)."""
    return f"SimulationLog[{log.scenario.id}]"


def check_log(log: SimulationLog) -> None:
    """Reject logs the metrics cannot evaluate, naming the field and value."""
    name = log_name(log)
    t = log.timestamps
    if t.ndim != 1 or t.shape[0] < 2:
        raise DataError(name, "timestamps", t.shape, "need a 1-D array of at least 2 steps")
    if not bool(np.isfinite(t).all()) or not bool((np.diff(t) > 0).all()):
        raise DataError(name, "timestamps", t[:5].tolist(), "must be finite and strictly increasing")
    if len(log.ego) != t.shape[0]:
        raise DataError(name, "ego", len(log.ego), f"ego has {len(log.ego)} states for {t.shape[0]} timestamps")
    for f in ("x", "y", "heading", "vx", "vy", "ax", "ay", "yaw_rate"):
        arr = getattr(log.ego, f)
        if not bool(np.isfinite(arr).all()):
            raise DataError(name, f"ego.{f}", arr[~np.isfinite(arr)][:3].tolist(), "non-finite ego state")
    if log.agents.num_agents and log.agents.num_steps != t.shape[0]:
        raise DataError(name, "agents", log.agents.num_steps,
                        f"agents have {log.agents.num_steps} steps for {t.shape[0]} timestamps")


def readonly(a: NDArray[G]) -> NDArray[G]:
    """Mark a cached array read-only so one metric cannot corrupt another's input."""
    a.flags.writeable = False
    return a


def time_step(log: SimulationLog) -> float:
    """Mean step (s), as nuPlan takes it."""
    return float(np.mean(np.diff(log.timestamps)))
