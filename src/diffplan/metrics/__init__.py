"""nuPlan's closed-loop metrics and the CLS score, computed from a :class:`SimulationLog` alone.

>>> results = compute_metrics(log)           # every registered metric, by name
>>> cls = score_log(log)                     # ScenarioScore; aggregate([...]) -> benchmark score
"""

from __future__ import annotations

from collections.abc import Iterable

from diffplan.metrics import collisions, comfort, direction, drivable, progress, speed_limit, ttc
from diffplan.metrics.base import METRICS, Metric, MetricResult, check_log, register
from diffplan.metrics.collisions import Collision, CollisionType, NoEgoAtFaultCollisions
from diffplan.metrics.comfort import (
    EgoAcceleration,
    EgoIsComfortable,
    EgoJerk,
    EgoLatAcceleration,
    EgoLatJerk,
    EgoLonAcceleration,
    EgoLonJerk,
    EgoMeanSpeed,
    EgoYawAcceleration,
    EgoYawRate,
)
from diffplan.metrics.direction import DrivingDirectionCompliance
from diffplan.metrics.drivable import DrivableAreaCompliance
from diffplan.metrics.progress import EgoIsMakingProgress, EgoProgressAlongExpertRoute
from diffplan.metrics.score import (
    CLS_METRICS,
    BenchmarkSummary,
    ScenarioScore,
    aggregate,
    score_scenario,
    summarize,
)
from diffplan.metrics.speed_limit import SpeedLimitCompliance
from diffplan.metrics.ttc import TimeToCollisionWithinBound
from diffplan.sim.datatypes import SimulationLog

del collisions, comfort, direction, drivable, progress, speed_limit, ttc  # imported to fill METRICS


def compute_metrics(log: SimulationLog, names: Iterable[str] | None = None) -> dict[str, MetricResult]:
    """Run the registered metrics (all, or ``names``) on one log."""
    check_log(log)
    chosen = list(METRICS) if names is None else list(names)
    unknown = [n for n in chosen if n not in METRICS]
    if unknown:
        raise KeyError(f"unknown metric(s) {unknown}; known: {sorted(METRICS)}")
    return {n: METRICS[n](log) for n in chosen}


def score_log(log: SimulationLog) -> ScenarioScore:
    """The CLS of one simulated scenario."""
    results = compute_metrics(log, CLS_METRICS)
    return score_scenario(results, log.scenario.id, log.scenario.metadata.scenario_type)


__all__ = [
    "CLS_METRICS", "METRICS", "BenchmarkSummary", "Collision", "CollisionType", "DrivableAreaCompliance",
    "DrivingDirectionCompliance", "EgoAcceleration", "EgoIsComfortable", "EgoIsMakingProgress", "EgoJerk",
    "EgoLatAcceleration", "EgoLatJerk", "EgoLonAcceleration", "EgoLonJerk", "EgoMeanSpeed",
    "EgoProgressAlongExpertRoute", "EgoYawAcceleration", "EgoYawRate", "Metric", "MetricResult",
    "NoEgoAtFaultCollisions", "ScenarioScore", "SpeedLimitCompliance", "TimeToCollisionWithinBound", "aggregate",
    "check_log", "compute_metrics", "register", "score_log", "score_scenario", "summarize",
]
