"""nuPlan's closed-loop score (CLS) of one scenario and its aggregation over a benchmark.

score = no_ego_at_fault_collisions x drivable_area_compliance x ego_is_making_progress x
driving_direction_compliance x (5 progress + 5 TTC + 4 speed limit + 2 comfort) / 16
(``weighted_average_metric_aggregator.py``; a weighted metric whose score is None is left out of
both numerator and weights, as nuPlan does). The benchmark score is the mean over scenarios x 100,
which is what nuPlan's per-type weighted average reduces to.
"""

from __future__ import annotations

import types
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from diffplan.metrics.base import MetricResult

MULTIPLIERS: tuple[str, ...] = ("no_ego_at_fault_collisions", "drivable_area_compliance",
                                "ego_is_making_progress", "driving_direction_compliance")
WEIGHTS: Mapping[str, float] = types.MappingProxyType({
    "ego_progress_along_expert_route": 5.0,
    "time_to_collision_within_bound": 5.0,
    "speed_limit_compliance": 4.0,
    "ego_is_comfortable": 2.0,
})
CLS_METRICS: tuple[str, ...] = MULTIPLIERS + tuple(WEIGHTS)


@dataclass(frozen=True, eq=False)
class ScenarioScore:
    """The CLS of one scenario.

    ``metric_scores`` holds the score of each CLS metric (None where the metric did not score);
    ``failures`` the reason of each metric that scored below 1.
    """

    scenario_id: str
    scenario_type: str
    score: float
    metric_scores: Mapping[str, float | None]
    failures: Mapping[str, str]

    @property
    def failure(self) -> str:
        """The multiplier(s) that zeroed the score, with their reasons; empty if none did."""
        zeroing = [m for m in MULTIPLIERS if self.metric_scores.get(m) == 0.0]
        return "; ".join(f"{m}: {r}" if (r := self.failures.get(m, "")) else m for m in zeroing)


def score_scenario(results: Mapping[str, MetricResult], scenario_id: str, scenario_type: str = "") -> ScenarioScore:
    """Combine metric results (by name) into the CLS of one scenario."""
    missing = [m for m in CLS_METRICS if m not in results]
    if missing:
        raise ValueError(f"scenario {scenario_id}: CLS needs metric(s) {missing}")
    scores = {m: results[m].score for m in CLS_METRICS}
    factor = 1.0
    for m in MULTIPLIERS:
        s = scores[m]
        if s is not None:
            factor *= s
    weighted = [(WEIGHTS[m], s) for m in WEIGHTS if (s := scores[m]) is not None]
    total_w = sum(w for w, _ in weighted)
    average = sum(w * s for w, s in weighted) / total_w if total_w else 0.0
    failures = {m: results[m].failure for m in CLS_METRICS
                if (s := scores[m]) is not None and s < 1.0}
    return ScenarioScore(scenario_id, scenario_type, factor * average, types.MappingProxyType(scores),
                         types.MappingProxyType(failures))


def aggregate(scores: Iterable[ScenarioScore]) -> float:
    """Benchmark score: mean scenario score x 100."""
    values = [s.score for s in scores]
    if not values:
        raise ValueError("no scenario scores to aggregate")
    return 100.0 * float(np.mean(values))


@dataclass(frozen=True, eq=False)
class BenchmarkSummary:
    """Aggregate of many scenarios: overall score (x 100), per-metric mean scores (in [0, 1],
    over the scenarios where the metric scored) and per scenario type (score x 100, count)."""

    score: float
    num_scenarios: int
    metric_means: Mapping[str, float]
    per_type: Mapping[str, tuple[float, int]]


def summarize(scores: Sequence[ScenarioScore]) -> BenchmarkSummary:
    """nuPlan's aggregator view: overall, per metric and per scenario type."""
    overall = aggregate(scores)
    means = {}
    for m in CLS_METRICS:
        vals = [v for s in scores if (v := s.metric_scores.get(m)) is not None]
        if vals:
            means[m] = float(np.mean(vals))
    by_type: dict[str, list[float]] = {}
    for s in scores:
        by_type.setdefault(s.scenario_type, []).append(s.score)
    per_type = {k: (100.0 * float(np.mean(v)), len(v)) for k, v in sorted(by_type.items())}
    return BenchmarkSummary(overall, len(scores), types.MappingProxyType(means), types.MappingProxyType(per_type))
