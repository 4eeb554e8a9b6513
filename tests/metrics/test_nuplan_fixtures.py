"""Golden tests: nuPlan's own metric test scenes (../shared/fixtures/nuplan-metrics) with the
statistics nuPlan's metrics produced for them.

Statistics are compared in nuPlan's order and the way nuPlan's ``metric_statistic_test`` compares
them (``np.isclose(expected, actual, atol=1e-2)``; the stored values are 2-decimal roundings, some
of statistics of the already rounded series); time series must equal the expected values after
rounding to 2 decimals. Metric parameters are those of the matching nuPlan test.

Every fixture folder, and whether it is used:

- USED (ego states only): ego_acceleration, ego_jerk, ego_lat_acceleration, ego_lat_jerk,
  ego_lon_acceleration, ego_lon_jerk, ego_mean_speed, ego_yaw_rate, ego_yaw_acceleration. The P90
  of the two 5-sample yaw scenes differs from nuPlan's (``test_p90_follows_current_numpy``).
- CHECKED, NOT GOLDEN: ego_is_comfortable. nuPlan's test never runs the six sub-metrics, so its
  expected False is their default ``within_bound_status``; we assert the scene is comfortable.
- USED (geometry only): no_ego_at_fault_collision/{no_collision, active_front_collision,
  active_rear_collision, stopped_ego_collision, stopped_track_collision}; the at-fault verdict of
  these classes does not depend on the map.
- USED WITH A STAND-IN LANE CONTEXT: no_ego_at_fault_collision/{active_lateral_collision,
  multiple_collisions}. The lateral verdict needs the map; nuPlan's tests state it (ego changing
  lanes -> at fault; ego not changing lanes -> not at fault), reproduced with an empty map (ego
  outside every lane) and with one lane around the ego (``lane_around``).
- USED (geometry only): time_to_collision_within_bound, all 5 scenes; the result is the same
  whether or not the ego counts as inside its lane.
- USED: ego_progress_along_expert_route/ego_no_route (the "no usable route -> ratio 1" branch).
- SKIPPED, need the Las Vegas map: the 3 other ego_progress_along_expert_route scenes and
  ego_is_making_progress (progress along map roadblock baselines); drivable_area_compliance (3,
  drivable-area layers); driving_direction_compliance (3, lane baselines);
  speed_limit_compliance (2, lane speed limits); ego_lane_change (also not part of the CLS).
- SKIPPED, not part of the CLS: ego_expert_l2_error, ego_expert_l2_error_with_yaw (expert
  comparisons) and the open-loop planner_expert_* (4) and planner_miss_rate_within_bound.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from diffplan.errors import DataError
from diffplan.metrics import (
    CollisionType,
    EgoAcceleration,
    EgoIsComfortable,
    EgoJerk,
    EgoLatAcceleration,
    EgoLatJerk,
    EgoLonAcceleration,
    EgoLonJerk,
    EgoMeanSpeed,
    EgoProgressAlongExpertRoute,
    EgoYawAcceleration,
    EgoYawRate,
    Metric,
    MetricResult,
    NoEgoAtFaultCollisions,
    TimeToCollisionWithinBound,
)
from diffplan.metrics.collisions import collisions
from tests.metrics.fixture_scene import FixtureScene, lane_around, load_fixture

STAT_KINDS = ("BOOLEAN", "COUNT", "MAX", "MIN", "MEAN", "P90", "VALUE", "RATIO")

# fixture -> metric with the parameters nuPlan's test uses
GOLDEN: dict[str, Callable[[FixtureScene], Metric]] = {
    "ego_acceleration/ego_acceleration": lambda fx: EgoAcceleration(),
    "ego_jerk/ego_jerk": lambda fx: EgoJerk(max_abs_mag_jerk=7.0),
    "ego_lat_acceleration/ego_lat_acceleration": lambda fx: EgoLatAcceleration(max_abs_lat_accel=10.0),
    "ego_lat_jerk/ego_lat_jerk": lambda fx: EgoLatJerk(),
    "ego_lon_acceleration/ego_lon_acceleration": lambda fx: EgoLonAcceleration(min_lon_accel=0.0, max_lon_accel=10.0),
    "ego_lon_jerk/ego_lon_jerk": lambda fx: EgoLonJerk(max_abs_lon_jerk=8.0),
    "ego_mean_speed/ego_mean_speed": lambda fx: EgoMeanSpeed(),
    "ego_yaw_rate/ego_yaw_rate": lambda fx: EgoYawRate(max_abs_yaw_rate=5.0),
    "ego_yaw_acceleration/ego_yaw_acceleration": lambda fx: EgoYawAcceleration(max_abs_yaw_accel=3.0),
    **{f"no_ego_at_fault_collision/{n}": (lambda fx: NoEgoAtFaultCollisions())
       for n in ("no_collision", "active_front_collision", "active_rear_collision", "stopped_ego_collision",
                 "stopped_track_collision", "active_lateral_collision", "multiple_collisions")},
    **{f"time_to_collision_within_bound/{n}": (lambda fx: TimeToCollisionWithinBound(**fx.metric_parameters))
       for n in ("ego_stopped", "in_collision", "no_collisions", "no_relevant_tracks",
                 "time_to_collision_above_threshold")},
    "ego_progress_along_expert_route/ego_no_route": lambda fx: EgoProgressAlongExpertRoute(),
}
# nuPlan's verdict on "ego within its lane" for the lateral scenes, from its test docstrings
EGO_IN_LANE = {"no_ego_at_fault_collision/multiple_collisions"}
# P90 of a 5-sample series: numpy >= 2.1 fixed 'closest_observation' (numpy#26656, PR #26769)
P90_CHANGED = {"ego_yaw_rate/ego_yaw_rate", "ego_yaw_acceleration/ego_yaw_acceleration"}


def _load(root: Path, key: str) -> FixtureScene:
    path = root / "nuplan-metrics" / f"{key}.json"
    fx = load_fixture(path)
    return load_fixture(path, lane_around(fx.log)) if key in EGO_IN_LANE else fx


def _kind(stat_name: str) -> str:
    """nuPlan's statistic type from our (nuPlan-named) statistic."""
    head = stat_name.split("_")[0]
    if head in ("max", "min", "p90"):
        return head.upper()
    if head in ("avg", "mean"):
        return "MEAN"
    if head == "number":
        return "COUNT"
    if stat_name.endswith("_value") or stat_name.endswith("_along_route") or stat_name.endswith("_score"):
        return "VALUE"
    if stat_name.endswith("_ratio"):
        return "RATIO"
    return "BOOLEAN"


def _compare(result: MetricResult, fx: FixtureScene, skip_p90: bool = False) -> None:
    ours = list(result.statistics.items())
    expected = fx.expected[0]
    assert len(ours) == len(expected), f"{len(ours)} statistics {ours} vs expected {expected}"
    for (name, value), (kind, want) in zip(ours, expected):
        assert kind in STAT_KINDS
        assert _kind(name) == kind, f"{name} is not a {kind}"
        if skip_p90 and kind == "P90":
            continue
        assert np.isclose(want, value, atol=1e-2), f"{name}: {value} vs nuPlan {want}"
    if fx.expected_series is not None and result.time_series is not None:
        assert np.array_equal(np.round(result.time_series, 2), np.array(fx.expected_series))


@pytest.mark.parametrize("key", sorted(GOLDEN))
def test_matches_nuplan(fixtures_root: Path, key: str) -> None:
    fx = _load(fixtures_root, key)
    metric = GOLDEN[key](fx)
    _compare(metric(fx.log), fx, skip_p90=key in P90_CHANGED)


@pytest.mark.parametrize("key, kinds", [
    ("no_ego_at_fault_collision/no_collision", []),
    ("no_ego_at_fault_collision/active_front_collision", [CollisionType.ACTIVE_FRONT]),
    ("no_ego_at_fault_collision/active_lateral_collision", [CollisionType.ACTIVE_LATERAL]),
    ("no_ego_at_fault_collision/active_rear_collision", [CollisionType.ACTIVE_REAR]),
    ("no_ego_at_fault_collision/stopped_track_collision", [CollisionType.STOPPED_TRACK]),
    ("no_ego_at_fault_collision/stopped_ego_collision", [CollisionType.STOPPED_EGO]),
    ("no_ego_at_fault_collision/multiple_collisions",
     [CollisionType.ACTIVE_LATERAL, CollisionType.ACTIVE_FRONT, CollisionType.ACTIVE_FRONT]),
])
def test_collision_classes_match_nuplan(fixtures_root: Path, key: str, kinds: list[CollisionType]) -> None:
    """The classes nuPlan's test asserts for each scene, in time order."""
    fx = _load(fixtures_root, key)
    assert [c.kind for c in collisions(fx.log)] == kinds


@pytest.mark.parametrize("key", sorted(P90_CHANGED))
def test_p90_follows_current_numpy(fixtures_root: Path, key: str) -> None:
    """nuPlan's P90 of these 5 values is the largest one (numpy < 2.1 'closest_observation'
    was off by one); Hyndman & Fan definition 3 gives the 4th smallest: n p - 1/2 = 4 is an
    integer and even, so X(4). The other statistics are checked in ``test_matches_nuplan``."""
    fx = _load(fixtures_root, key)
    result = GOLDEN[key](fx)(fx.log)
    series = np.sort(np.asarray(result.time_series))
    p90 = next(v for k, v in result.statistics.items() if k.startswith("p90_"))
    assert len(series) == 5
    assert p90 == series[3]
    assert dict(fx.expected[0]).get("P90") == pytest.approx(round(float(series[4]), 2))


def test_comfortable_scene_is_comfortable(fixtures_root: Path) -> None:
    """The scene's accelerations are 0-1 m/s^2 with a constant heading, well inside every
    bound; nuPlan's expected False only reflects sub-metrics its test never computed."""
    fx = _load(fixtures_root, "ego_is_comfortable/ego_is_comfortable")
    result = EgoIsComfortable()(fx.log)
    assert result.score == 1.0 and result.failure == ""
    assert fx.expected[0] == (("BOOLEAN", 0.0),)


def test_bad_fixture_is_a_data_error(tmp_path: Path, fixtures_root: Path) -> None:
    src = (fixtures_root / "nuplan-metrics" / "ego_mean_speed" / "ego_mean_speed.json").read_text()
    bad = tmp_path / "bad.json"
    bad.write_text(src.replace('"velocity": [10.0, 0.0]', '"velocity": [10.0]', 1))
    with pytest.raises(DataError, match=r"ego\[0\]\.velocity"):
        load_fixture(bad)
