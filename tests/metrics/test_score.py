"""The CLS formula on hand-made metric values, and its aggregation (nuPlan's weighted average)."""

from __future__ import annotations

import pytest

from diffplan.metrics import CLS_METRICS, MetricResult, ScenarioScore, aggregate, score_log, score_scenario, summarize
from diffplan.scenario.datatypes import AgentType
from tests.metrics.test_hand_scenes import const, ego_states, line, make_log


def _results(**scores: float | None) -> dict[str, MetricResult]:
    """All CLS metrics at 1 unless given; a failure text for every score below 1."""
    out = {}
    for m in CLS_METRICS:
        s = scores.get(m, 1.0)
        out[m] = MetricResult(m, s, {}, f"{m} failed" if s is not None and s < 1 else "")
    return out


def test_perfect_scenario_scores_one() -> None:
    s = score_scenario(_results(), "s0", "t")
    assert s.score == 1.0 and s.failure == "" and dict(s.failures) == {}


def test_weighted_part() -> None:
    # (5 * 0.5 + 5 * 1 + 4 * 0.8 + 2 * 0) / 16
    s = score_scenario(_results(ego_progress_along_expert_route=0.5, speed_limit_compliance=0.8,
                                ego_is_comfortable=0.0), "s0")
    assert s.score == pytest.approx(10.7 / 16)
    assert set(s.failures) == {"ego_progress_along_expert_route", "speed_limit_compliance", "ego_is_comfortable"}
    assert s.failure == ""  # nothing was zeroed


def test_multipliers_scale_the_weighted_part() -> None:
    # one static-object collision (0.5) and some backwards driving (0.5): 0.25 x (5 + 0 + 4 + 2) / 16
    s = score_scenario(_results(no_ego_at_fault_collisions=0.5, driving_direction_compliance=0.5,
                                time_to_collision_within_bound=0.0), "s0")
    assert s.score == pytest.approx(0.25 * 11.0 / 16)


@pytest.mark.parametrize("metric", ["no_ego_at_fault_collisions", "drivable_area_compliance",
                                    "ego_is_making_progress", "driving_direction_compliance"])
def test_each_multiplier_zeroes_and_is_named(metric: str) -> None:
    s = score_scenario(_results(**{metric: 0.0}), "s0")
    assert s.score == 0.0
    assert s.failure == f"{metric}: {metric} failed"


def test_two_zeroing_multipliers_are_both_named() -> None:
    s = score_scenario(_results(drivable_area_compliance=0.0, ego_is_making_progress=0.0), "s0")
    assert s.failure.startswith("drivable_area_compliance") and "ego_is_making_progress" in s.failure


def test_unscored_weighted_metric_leaves_the_weights() -> None:
    # speed limit without a score: (5 * 1 + 5 * 0 + 2 * 1) / 12, as nuPlan skips None columns
    s = score_scenario(_results(speed_limit_compliance=None, time_to_collision_within_bound=0.0), "s0")
    assert s.score == pytest.approx(7.0 / 12)


def test_missing_metric_is_refused() -> None:
    results = _results()
    del results["ego_is_comfortable"]
    with pytest.raises(ValueError, match="ego_is_comfortable"):
        score_scenario(results, "s0")


def _scores() -> list[ScenarioScore]:
    return [
        score_scenario(_results(), "a", "left_turn"),
        score_scenario(_results(ego_is_comfortable=0.0), "b", "left_turn"),  # 14 / 16
        score_scenario(_results(no_ego_at_fault_collisions=0.0), "c", "stop"),
        score_scenario(_results(time_to_collision_within_bound=0.0), "d", "stop"),  # 11 / 16
        score_scenario(_results(speed_limit_compliance=0.5), "e", "follow"),  # 14 / 16
    ]


def test_aggregate_is_mean_times_100() -> None:
    assert aggregate(_scores()) == pytest.approx(100 * (1 + 14 / 16 + 0 + 11 / 16 + 14 / 16) / 5)
    with pytest.raises(ValueError):
        aggregate([])


def test_summary_matches_nuplans_per_type_weighted_average() -> None:
    scores = _scores()
    summary = summarize(scores)
    assert summary.num_scenarios == 5
    assert dict(summary.per_type) == {
        "follow": (pytest.approx(100 * 14 / 16), 1),
        "left_turn": (pytest.approx(100 * (1 + 14 / 16) / 2), 2),
        "stop": (pytest.approx(100 * (0 + 11 / 16) / 2), 2),
    }
    # nuPlan's final score: sum over types of type score x scenario count / total
    nuplan = sum(score * n for score, n in summary.per_type.values()) / summary.num_scenarios
    assert summary.score == pytest.approx(nuplan)
    assert summary.metric_means["no_ego_at_fault_collisions"] == pytest.approx(0.8)
    assert summary.metric_means["speed_limit_compliance"] == pytest.approx(0.9)


def test_score_log_end_to_end() -> None:
    n = 101
    clean = make_log(ego_states(line(10.0, 8.0, n), const(1.75, n), speed=const(8.0, n)))
    assert score_log(clean).score == 1.0
    # the same drive into a standing car
    car = ("parked", AgentType.VEHICLE, const(60.0, n), const(1.75, n), 0.0, 4.5, 2.0)
    crash = make_log(ego_states(line(10.0, 8.0, n), const(1.75, n), speed=const(8.0, n)), [car])
    s = score_log(crash)
    assert s.score == 0.0 and s.scenario_type == "hand"
    assert s.failure.startswith("no_ego_at_fault_collisions: at-fault collision with vehicle 'parked'")
    assert s.metric_scores["time_to_collision_within_bound"] == 0.0  # TTC is 0 at an at-fault collision
