"""Comfort metrics: nuPlan's low-level ego dynamics statistics and ``ego_is_comfortable``.

Each low-level metric reports max / min / mean / p90 of its per-step value and, when it has
bounds, whether every value lies strictly inside them (nuPlan's ``WithinBoundMetricBase``). As in
nuPlan, ``ego_yaw_acceleration`` is bounded from above only (nuPlan passes just
``max_within_bound_threshold``), and a metric whose bounds are both 0 / None checks nothing.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np
from numpy.typing import NDArray

from diffplan.metrics.base import MetricResult, register
from diffplan.metrics.kinematics import acceleration, jerk, yaw_acceleration, yaw_rate
from diffplan.sim.datatypes import SimulationLog


def series_statistics(name: str, values: NDArray[np.float64]) -> dict[str, float]:
    """nuPlan's MAX, MIN, MEAN, P90 (closest observation) of a time series."""
    return {
        f"max_{name}": float(np.nanmax(values)),
        f"min_{name}": float(np.nanmin(values)),
        f"avg_{name}": float(np.nanmean(values)),
        f"p90_{name}": float(np.nanpercentile(values, 90, method="closest_observation")),
    }


@dataclass(frozen=True)
class WithinBoundMetric(ABC):
    """A per-step ego quantity with optional open bounds (lower, upper); never scored."""

    quantity: ClassVar[str] = ""
    unit: ClassVar[str] = ""

    @property
    @abstractmethod
    def name(self) -> str: ...

    @property
    def bounds(self) -> tuple[float | None, float | None]:
        return None, None

    @abstractmethod
    def values(self, log: SimulationLog) -> NDArray[np.float64]: ...

    def within_bounds(self, values: NDArray[np.float64]) -> bool | None:
        """True iff lower < v < upper for every step; None when nothing is bounded."""
        lo, hi = self.bounds
        if not lo and not hi:  # nuPlan treats a 0.0 pair like no bounds at all
            return None
        lo = -np.inf if lo is None else lo
        hi = np.inf if hi is None else hi
        return bool(np.all((values > lo) & (values < hi)))

    def __call__(self, log: SimulationLog) -> MetricResult:
        v = self.values(log)
        stats = series_statistics(self.name, v)
        ok = self.within_bounds(v)
        failure = ""
        if ok is not None:
            stats[f"abs_{self.name}_within_bounds"] = float(ok)
            if not ok:
                failure = self.describe_violation(log, v)
        return MetricResult(self.name, None, stats, failure, np.array(v))

    def describe_violation(self, log: SimulationLog, v: NDArray[np.float64]) -> str:
        lo, hi = self.bounds
        lo_f = -np.inf if lo is None else lo
        hi_f = np.inf if hi is None else hi
        excess = np.maximum(lo_f - v, v - hi_f)
        k = int(np.argmax(excess))
        return (f"{self.quantity} {v[k]:.2f} {self.unit} outside ({lo_f:g}, {hi_f:g}) "
                f"at t={log.timestamps[k]:.1f} s")


@dataclass(frozen=True)
class EgoLonAcceleration(WithinBoundMetric):
    min_lon_accel: float = -4.05
    max_lon_accel: float = 2.40
    quantity: ClassVar[str] = "longitudinal acceleration"
    unit: ClassVar[str] = "m/s^2"

    @property
    def name(self) -> str:
        return "ego_lon_acceleration"

    @property
    def bounds(self) -> tuple[float | None, float | None]:
        return self.min_lon_accel, self.max_lon_accel

    def values(self, log: SimulationLog) -> NDArray[np.float64]:
        return acceleration(log, "x")


@dataclass(frozen=True)
class EgoLatAcceleration(WithinBoundMetric):
    max_abs_lat_accel: float = 4.89
    quantity: ClassVar[str] = "lateral acceleration"
    unit: ClassVar[str] = "m/s^2"

    @property
    def name(self) -> str:
        return "ego_lat_acceleration"

    @property
    def bounds(self) -> tuple[float | None, float | None]:
        return -self.max_abs_lat_accel, self.max_abs_lat_accel

    def values(self, log: SimulationLog) -> NDArray[np.float64]:
        return acceleration(log, "y")


@dataclass(frozen=True)
class EgoAcceleration(WithinBoundMetric):
    """Magnitude of the rear-axle acceleration (statistics only)."""

    quantity: ClassVar[str] = "acceleration"
    unit: ClassVar[str] = "m/s^2"

    @property
    def name(self) -> str:
        return "ego_acceleration"

    def values(self, log: SimulationLog) -> NDArray[np.float64]:
        return acceleration(log, "magnitude")


@dataclass(frozen=True)
class EgoYawRate(WithinBoundMetric):
    max_abs_yaw_rate: float = 0.95
    quantity: ClassVar[str] = "yaw rate"
    unit: ClassVar[str] = "rad/s"

    @property
    def name(self) -> str:
        return "ego_yaw_rate"

    @property
    def bounds(self) -> tuple[float | None, float | None]:
        return -self.max_abs_yaw_rate, self.max_abs_yaw_rate

    def values(self, log: SimulationLog) -> NDArray[np.float64]:
        return yaw_rate(log)


@dataclass(frozen=True)
class EgoYawAcceleration(WithinBoundMetric):
    """Upper bound only, exactly as nuPlan checks it."""

    max_abs_yaw_accel: float = 1.93
    quantity: ClassVar[str] = "yaw acceleration"
    unit: ClassVar[str] = "rad/s^2"

    @property
    def name(self) -> str:
        return "ego_yaw_acceleration"

    @property
    def bounds(self) -> tuple[float | None, float | None]:
        return None, self.max_abs_yaw_accel

    def values(self, log: SimulationLog) -> NDArray[np.float64]:
        return yaw_acceleration(log)


@dataclass(frozen=True)
class EgoLonJerk(WithinBoundMetric):
    max_abs_lon_jerk: float = 4.13
    quantity: ClassVar[str] = "longitudinal jerk"
    unit: ClassVar[str] = "m/s^3"

    @property
    def name(self) -> str:
        return "ego_lon_jerk"

    @property
    def bounds(self) -> tuple[float | None, float | None]:
        return -self.max_abs_lon_jerk, self.max_abs_lon_jerk

    def values(self, log: SimulationLog) -> NDArray[np.float64]:
        return jerk(log, "x")


@dataclass(frozen=True)
class EgoLatJerk(WithinBoundMetric):
    """Lateral jerk (statistics only)."""

    quantity: ClassVar[str] = "lateral jerk"
    unit: ClassVar[str] = "m/s^3"

    @property
    def name(self) -> str:
        return "ego_lat_jerk"

    def values(self, log: SimulationLog) -> NDArray[np.float64]:
        return jerk(log, "y")


@dataclass(frozen=True)
class EgoJerk(WithinBoundMetric):
    """Derivative of the acceleration magnitude."""

    max_abs_mag_jerk: float = 8.37
    quantity: ClassVar[str] = "jerk"
    unit: ClassVar[str] = "m/s^3"

    @property
    def name(self) -> str:
        return "ego_jerk"

    @property
    def bounds(self) -> tuple[float | None, float | None]:
        return -self.max_abs_mag_jerk, self.max_abs_mag_jerk

    def values(self, log: SimulationLog) -> NDArray[np.float64]:
        return jerk(log, "magnitude")


@dataclass(frozen=True)
class EgoMeanSpeed:
    """Mean rear-axle speed over the log (not scored)."""

    @property
    def name(self) -> str:
        return "ego_mean_speed"

    def __call__(self, log: SimulationLog) -> MetricResult:
        return MetricResult(self.name, None, {"ego_mean_speed_value": float(np.mean(log.ego.speed))})


@dataclass(frozen=True)
class EgoIsComfortable:
    """1 iff all six bounded comfort metrics stay within their bounds."""

    lon_acceleration: EgoLonAcceleration = field(default_factory=EgoLonAcceleration)
    lat_acceleration: EgoLatAcceleration = field(default_factory=EgoLatAcceleration)
    yaw_rate: EgoYawRate = field(default_factory=EgoYawRate)
    yaw_acceleration: EgoYawAcceleration = field(default_factory=EgoYawAcceleration)
    lon_jerk: EgoLonJerk = field(default_factory=EgoLonJerk)
    jerk: EgoJerk = field(default_factory=EgoJerk)

    @property
    def name(self) -> str:
        return "ego_is_comfortable"

    def __call__(self, log: SimulationLog) -> MetricResult:
        parts: list[WithinBoundMetric] = [self.jerk, self.lat_acceleration, self.lon_acceleration,
                                          self.lon_jerk, self.yaw_acceleration, self.yaw_rate]
        failures = []
        for metric in parts:
            values = metric.values(log)
            inside = metric.within_bounds(values)
            if inside is None:  # nuPlan's np.all over within_bound_status counts None as a failure
                failures.append(f"{metric.name} has no bounds")
            elif not inside:
                failures.append(metric.describe_violation(log, values))
        ok = not failures
        return MetricResult(self.name, float(ok), {"ego_is_comfortable": float(ok)}, "; ".join(failures))


for _metric in (EgoLonAcceleration(), EgoLatAcceleration(), EgoAcceleration(), EgoYawRate(),
                EgoYawAcceleration(), EgoLonJerk(), EgoLatJerk(), EgoJerk(), EgoMeanSpeed(), EgoIsComfortable()):
    register(_metric)
