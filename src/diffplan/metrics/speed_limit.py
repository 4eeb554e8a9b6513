"""nuPlan's ``speed_limit_compliance``.

Per step, overspeed = max(0, ego speed - limit of the lane the ego centre is in). In an
intersection lane nuPlan takes the highest limit of the lanes entering and leaving it; a step
whose limit is unknown (NaN anywhere in that set) or that is off every lane counts as no
violation. Score = 1 without violations, else max(0, 1 - sum(overspeed) * dt /
(max_overspeed_value_threshold * duration)), duration = last minus first time stamp.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from diffplan.metrics.base import MetricResult, register, time_step
from diffplan.metrics.direction import ego_center_lanes
from diffplan.scenario.datatypes import LaneMap
from diffplan.sim.datatypes import SimulationLog


def lane_speed_limit(lanes: LaneMap, ids: tuple[str, ...]) -> float:
    """Limit (m/s) that applies to an ego in ``ids`` (NaN when unknown)."""
    if not ids:
        return float("nan")
    first = lanes.lanes[ids[0]]
    if not first.is_intersection:
        return first.speed_limit
    around = [n for i in ids for n in lanes.lanes[i].predecessors + lanes.lanes[i].successors]
    # an isolated intersection lane has nothing to borrow from: use its own limit
    limits = [lanes.lanes[n].speed_limit for n in around] or [lanes.lanes[i].speed_limit for i in ids]
    return float("nan") if bool(np.isnan(limits).any()) else float(max(limits))


def overspeed(log: SimulationLog) -> NDArray[np.float64]:
    """(T,) m/s above the applicable limit, 0 where within it or where the limit is unknown."""
    lanes = log.scenario.map
    limits = np.array([lane_speed_limit(lanes, ids) for ids in ego_center_lanes(log)])
    over = log.ego.speed - limits
    return np.where(np.isfinite(over) & (over > 0), over, 0.0)


def _violation_windows(over: NDArray[np.float64], t: NDArray[np.float64]) -> list[tuple[float, float, float]]:
    """(max depth, mean depth, duration) of each run of violating steps (nuPlan's windows)."""
    windows = []
    start = None
    for k in range(len(over) + 1):
        violating = k < len(over) and over[k] > 0
        if violating and start is None:
            start = k
        elif not violating and start is not None:
            end = min(k, len(over) - 1)  # closes at the first compliant step, or the last step
            depths = over[start:k]
            windows.append((float(depths.max()), float(depths.mean()), float(t[end] - t[start])))
            start = None
    return windows


@dataclass(frozen=True)
class SpeedLimitCompliance:
    max_overspeed_value_threshold: float = 2.23

    @property
    def name(self) -> str:
        return "speed_limit_compliance"

    def __call__(self, log: SimulationLog) -> MetricResult:
        over = overspeed(log)
        windows = _violation_windows(over, log.timestamps)
        if not windows:
            return MetricResult(self.name, 1.0, {self.name: 1.0}, "", over)
        durations = np.array([w[2] for w in windows])
        means = np.array([w[1] for w in windows])
        mean = float((means * durations).sum() / durations.sum()) if durations.sum() > 0 else float(means.mean())
        stats = {f"number_of_violations_of_{self.name}": float(len(windows)),
                 f"max_violation_of_{self.name}": max(w[0] for w in windows),
                 f"min_violation_of_{self.name}": min(w[0] for w in windows),
                 f"mean_violation_of_{self.name}": mean,
                 self.name: 0.0}
        duration = float(log.timestamps[-1] - log.timestamps[0])
        threshold = max(self.max_overspeed_value_threshold, 1e-3)
        score = max(0.0, 1.0 - float(over.sum()) * time_step(log) / (threshold * duration))
        k = int(np.argmax(over))
        failure = f"{over[k]:.1f} m/s over the speed limit at t={log.timestamps[k]:.1f} s ({len(windows)} violation(s))"
        return MetricResult(self.name, score, stats, failure, over)


register(SpeedLimitCompliance())
