"""Hand-built scenes with answers worked out by hand, one per rule of each CLS metric.

The map: lane A (y in [0, 3.5], x in [0, 200], heading +x, 10 m/s) with its left neighbour B
(y in [3.5, 7], 15 m/s); A continues into the intersection connector C (x in [200, 230], no
limit of its own) and then lane D (x in [230, 300], 20 m/s). A shoulder polygon y in [-2, 0]
along A is drivable area that is not a lane. The ego (nuPlan's Pacifica) is 5.176 m x 2.297 m,
its centre 1.461 m ahead of the rear axle.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import shapely
from numpy.typing import NDArray

from diffplan.errors import DataError
from diffplan.metrics import (
    CollisionType,
    DrivableAreaCompliance,
    DrivingDirectionCompliance,
    EgoIsComfortable,
    EgoIsMakingProgress,
    EgoLonAcceleration,
    EgoProgressAlongExpertRoute,
    EgoYawRate,
    NoEgoAtFaultCollisions,
    SpeedLimitCompliance,
    TimeToCollisionWithinBound,
    compute_metrics,
)
from diffplan.metrics.collisions import collisions, corners_in_own_lanes, ego_in_own_lanes
from diffplan.metrics.progress import progress_along, route_path
from diffplan.metrics.ttc import time_to_collision
from diffplan.scenario.datatypes import AgentTracks, AgentType, Lane, LaneMap, Metadata, Scenario
from diffplan.sim.datatypes import EgoStates, SimulationLog, VehicleParameters

VEH = VehicleParameters()
D = VEH.rear_axle_to_center  # 1.461
HALF_L, HALF_W = VEH.length / 2, VEH.width / 2  # 2.588, 1.1485
DT = 0.1


def _lane(lid: str, x0: float, x1: float, y0: float, y1: float, **kw: object) -> Lane:
    xs = np.array([x0, x1])
    return Lane(id=lid, centerline=np.stack([xs, np.full(2, (y0 + y1) / 2)], axis=-1),
                left_boundary=np.stack([xs, np.full(2, y1)], axis=-1),
                right_boundary=np.stack([xs, np.full(2, y0)], axis=-1), **kw)  # type: ignore[arg-type]


def _map() -> LaneMap:
    lanes = [
        _lane("A", 0, 200, 0.0, 3.5, successors=("C",), left_neighbors=("B",), speed_limit=10.0),
        _lane("B", 0, 200, 3.5, 7.0, right_neighbors=("A",), speed_limit=15.0),
        _lane("C", 200, 230, 0.0, 3.5, predecessors=("A",), successors=("D",), is_intersection=True),
        _lane("D", 230, 300, 0.0, 3.5, predecessors=("C",), speed_limit=20.0),
    ]
    shoulder = shapely.box(0, -2.0, 200, 0.0)
    return LaneMap(lanes={lane.id: lane for lane in lanes}, drivable_areas=(shoulder,))


MAP = _map()


def ego_states(cx: NDArray[np.float64], cy: NDArray[np.float64], heading: NDArray[np.float64] | float = 0.0,
         speed: NDArray[np.float64] | None = None) -> EgoStates:
    """Ego states from box-centre positions; speed from the positions unless given."""
    n = len(cx)
    h = np.broadcast_to(np.asarray(heading, dtype=np.float64), (n,)).copy()
    x, y = cx - D * np.cos(h), cy - D * np.sin(h)
    v = np.hypot(np.gradient(x, DT), np.gradient(y, DT)) if speed is None else np.asarray(speed, dtype=float)
    z = np.zeros(n)
    return EgoStates(x=x, y=y, heading=h, vx=v, vy=z, ax=np.gradient(v, DT), ay=z.copy(), yaw_rate=np.gradient(h, DT),
                     steering_angle=z.copy())


def _tracks(rows: list[tuple[str, AgentType, NDArray[np.float64], NDArray[np.float64], float, float, float]],
            n: int) -> AgentTracks:
    """rows: (id, type, x (T,), y (T,), heading, length, width); velocity from the positions."""
    if not rows:
        e = np.zeros((0, n))
        return AgentTracks(ids=np.array([], dtype=np.str_), types=np.zeros(0, np.int8), x=e, y=e, heading=e,
                           vx=e, vy=e, length=e, width=e, valid=np.zeros((0, n), bool))
    x = np.stack([r[2] for r in rows])
    y = np.stack([r[3] for r in rows])
    full = np.ones((len(rows), n))
    return AgentTracks(ids=np.array([r[0] for r in rows]), types=np.array([r[1] for r in rows], dtype=np.int8),
                       x=x, y=y, heading=full * np.array([r[4] for r in rows])[:, None],
                       vx=np.gradient(x, DT, axis=1), vy=np.gradient(y, DT, axis=1),
                       length=full * np.array([r[5] for r in rows])[:, None],
                       width=full * np.array([r[6] for r in rows])[:, None], valid=full.astype(bool))


def make_log(ego: EgoStates, agents: list | None = None, lane_map: LaneMap = MAP, route: tuple[str, ...] = ("A",),
             expert: EgoStates | None = None) -> SimulationLog:
    n = len(ego)
    t = np.arange(n, dtype=np.float64) * DT
    ex = ego if expert is None else expert
    c = ex.center(VEH)
    one = np.ones((1, n))
    expert_track = AgentTracks(ids=np.array(["ego"]), types=np.array([0], np.int8), x=c[None, :, 0],
                               y=c[None, :, 1], heading=ex.heading[None], vx=np.gradient(c[:, 0], DT)[None],
                               vy=np.gradient(c[:, 1], DT)[None], length=one * VEH.length, width=one * VEH.width,
                               valid=one.astype(bool))
    scenario = Scenario(id="hand", timestamps=t, tracks=expert_track, map=lane_map,
                        metadata=Metadata(source="test", recording="hand", scenario_type="hand"), ego_id="ego",
                        route=route)
    return SimulationLog(scenario=scenario, timestamps=t, ego=ego, agents=_tracks(agents or [], n), vehicle=VEH)


def line(start: float, speed: float, n: int) -> NDArray[np.float64]:
    return start + speed * DT * np.arange(n, dtype=np.float64)


def const(value: float, n: int) -> NDArray[np.float64]:
    return np.full(n, float(value))


# ----------------------------------------------------------------------------- collisions

N = 20


def _collide(agents: list, ego_speed: float = 5.0, ego_y: float = 1.75, lane_map: LaneMap = MAP) -> SimulationLog:
    ego = ego_states(line(50.0, ego_speed, N), const(ego_y, N), speed=const(ego_speed, N))
    return make_log(ego, agents, lane_map=lane_map)


def test_stopped_ego_is_not_at_fault() -> None:
    # ego parked; a car drives into its back at 5 m/s
    log = _collide([("v", AgentType.VEHICLE, line(40.0, 5.0, N), const(1.75, N), 0.0, 4.5, 2.0)], ego_speed=0.0)
    (c,) = collisions(log)
    assert c.kind == CollisionType.STOPPED_EGO and not c.at_fault
    assert NoEgoAtFaultCollisions()(log).score == 1.0


def test_stopped_track_is_at_fault() -> None:
    log = _collide([("v", AgentType.VEHICLE, const(60.0, N), const(1.75, N), 0.0, 4.5, 2.0)])
    (c,) = collisions(log)
    assert c.kind == CollisionType.STOPPED_TRACK and c.at_fault
    # nuPlan's delta-v with equal masses against a standing car: half the ego speed
    assert c.energy == pytest.approx(2.5)
    result = NoEgoAtFaultCollisions()(log)
    assert result.score == 0.0
    assert "vehicle 'v'" in result.failure and "STOPPED_TRACK" in result.failure


def test_active_front_is_at_fault() -> None:
    # ego centre at 50 + 0.5 t, front at 52.588 + 0.5 t; lead rear at 56.75 + 0.2 t: contact at step 14
    log = _collide([("lead", AgentType.VEHICLE, line(59.0, 2.0, N), const(1.75, N), 0.0, 4.5, 2.0)])
    (c,) = collisions(log)
    assert c.kind == CollisionType.ACTIVE_FRONT and c.at_fault and c.step == 14
    assert NoEgoAtFaultCollisions()(log).score == 0.0


def test_active_rear_is_not_at_fault() -> None:
    log = _collide([("rear", AgentType.VEHICLE, line(40.0, 10.0, N), const(1.75, N), 0.0, 4.5, 2.0)])
    (c,) = collisions(log)
    assert c.kind == CollisionType.ACTIVE_REAR and not c.at_fault
    assert NoEgoAtFaultCollisions()(log).score == 1.0


def _side_swipe(ego_y: float) -> SimulationLog:
    # a car level with the ego (its front 1.3 m behind the ego front) drifts 0.5 m/s toward it
    y0 = ego_y + HALF_W + 1.0 + 0.3
    return _collide([("side", AgentType.VEHICLE, line(49.0, 5.0, N), line(y0, -5.0, N), 0.0, 4.5, 2.0)],
                    ego_y=ego_y)


def test_active_lateral_inside_own_lane_is_not_at_fault() -> None:
    log = _side_swipe(1.75)
    assert ego_in_own_lanes(log).all()
    (c,) = collisions(log)
    assert c.kind == CollisionType.ACTIVE_LATERAL and not c.at_fault
    assert NoEgoAtFaultCollisions()(log).score == 1.0


def test_active_lateral_straddling_two_lanes_is_at_fault() -> None:
    log = _side_swipe(3.5)  # centred on the A/B boundary
    assert not ego_in_own_lanes(log).any()
    (c,) = collisions(log)
    assert c.kind == CollisionType.ACTIVE_LATERAL and c.at_fault
    assert NoEgoAtFaultCollisions()(log).score == 0.0


def test_own_lane_rule() -> None:
    a, b, c = frozenset({"A"}), frozenset({"B"}), frozenset({"C"})
    assert corners_in_own_lanes(MAP, a, a, a, a)
    assert not corners_in_own_lanes(MAP, b, a, a, b)  # left corners in B: straddling neighbours
    assert corners_in_own_lanes(MAP, c, a, a, c)  # front corners already in the successor
    assert not corners_in_own_lanes(MAP, a, a, a, frozenset())  # one corner off every lane


def test_pedestrian_collision_scores_zero() -> None:
    # pedestrian crossing the lane at 0.3 m/s in the ego's path
    log = _collide([("p", AgentType.PEDESTRIAN, const(60.0, N), line(1.0, 0.3, N), np.pi / 2, 0.5, 0.5)])
    (c,) = collisions(log)
    assert c.kind == CollisionType.ACTIVE_FRONT and c.at_fault
    result = NoEgoAtFaultCollisions()(log)
    assert result.statistics["number_of_at_fault_collisions_with_VRUs"] == 1.0
    assert result.score == 0.0


@pytest.mark.parametrize("cones, score", [(1, 0.5), (2, 0.0)])
def test_static_objects_halve_then_zero(cones: int, score: float) -> None:
    rows = [(f"cone{i}", AgentType.STATIC, const(56.0 + 2.0 * i, N), const(1.75, N), 0.0, 0.5, 0.5)
            for i in range(cones)]
    log = _collide(rows)
    assert [c.kind for c in collisions(log)] == [CollisionType.STOPPED_TRACK] * cones
    result = NoEgoAtFaultCollisions()(log)
    assert result.statistics["number_of_at_fault_collisions_with_objects"] == cones
    assert result.score == score


def test_each_track_counts_once() -> None:
    # the ego rests against a standing car for many steps: one collision
    log = _collide([("v", AgentType.VEHICLE, const(56.0, N), const(1.75, N), 0.0, 4.5, 2.0)], ego_speed=1.0)
    assert len(collisions(log)) == 1


# ----------------------------------------------------------------------------- drivable area


@pytest.mark.parametrize("outside, score", [(0.29, 1.0), (0.31, 0.0)])
def test_drivable_area_threshold(outside: float, score: float) -> None:
    # on lane D (no shoulder): the right corners stick out below y = 0 by `outside`
    cy = -outside + HALF_W
    log = make_log(ego_states(const(260.0, 5), const(cy, 5), speed=const(0.0, 5)), route=("D",))
    result = DrivableAreaCompliance()(log)
    assert result.statistics["max_corner_distance_to_drivable_area"] == pytest.approx(outside)
    assert result.score == score


def test_shoulder_polygon_counts_as_drivable() -> None:
    log = make_log(ego_states(const(100.0, 5), const(-1.5 + HALF_W, 5), speed=const(0.0, 5)))
    assert DrivableAreaCompliance()(log).score == 1.0


# ----------------------------------------------------------------------------- driving direction


def _backing(distance: float, seconds: float, n: int = 80) -> SimulationLog:
    """Ego heading +x in lane A, reversing `distance` m at constant speed over `seconds` s."""
    k = round(seconds / DT)
    steps = np.concatenate([np.zeros(5), np.full(k, -distance / k), np.zeros(n - 5 - k - 1)])
    cx = 100.0 + np.concatenate([[0.0], np.cumsum(steps)])
    return make_log(ego_states(cx, const(1.75, n)))


@pytest.mark.parametrize("distance, score", [(1.5, 1.0), (4.0, 0.5), (7.0, 0.0)])
def test_driving_backwards_within_one_second(distance: float, score: float) -> None:
    result = DrivingDirectionCompliance()(_backing(distance, 1.0))
    assert result.statistics["min_progress_along_driving_direction_in_1_second_interval"] == pytest.approx(-distance)
    assert result.score == score


def test_slow_reversing_is_judged_per_window() -> None:
    # 7 m over 5 s: nuPlan's window sums n_horizon + 1 = 11 per-step moves of 0.14 m -> 1.54 m
    result = DrivingDirectionCompliance()(_backing(7.0, 5.0))
    assert result.statistics["min_progress_along_driving_direction_in_1_second_interval"] == pytest.approx(-1.54)
    assert result.score == 1.0


# ----------------------------------------------------------------------------- progress


def _progress_log(ego_dist: float, expert_dist: float, n: int = 51) -> SimulationLog:
    ego = ego_states(np.linspace(20.0, 20.0 + ego_dist, n), const(1.75, n))
    expert = ego_states(np.linspace(20.0, 20.0 + expert_dist, n), const(1.75, n))
    return make_log(ego, expert=expert, route=("A", "C", "D"))


@pytest.mark.parametrize("ego_dist, expert_dist, ratio, making", [
    (20.0, 40.0, 0.5, 1.0),
    (8.1, 40.0, 8.1 / 40.0, 1.0),   # just above the 0.2 threshold
    (7.9, 40.0, 7.9 / 40.0, 0.0),   # just below
    (1.0, 40.0, 2.0 / 40.0, 0.0),   # ego progress floored at 2 m
    (0.5, 1.0, 1.0, 1.0),           # both below 2 m: 2 / 2
    (50.0, 40.0, 1.0, 1.0),         # capped at 1
    (-3.0, 40.0, 0.0, 0.0),         # backwards by more than 2 m
])
def test_progress_ratio(ego_dist: float, expert_dist: float, ratio: float, making: float) -> None:
    log = _progress_log(ego_dist, expert_dist)
    result = EgoProgressAlongExpertRoute()(log)
    assert result.statistics["ego_total_progress_along_route"] == pytest.approx(ego_dist)
    assert result.statistics["expert_total_progress_along_route"] == pytest.approx(expert_dist)
    assert result.score == pytest.approx(ratio)
    assert EgoIsMakingProgress()(log).score == making


def test_progress_crosses_lanes_of_the_route() -> None:
    # 190 m -> 250 m runs from lane A through connector C into lane D
    log = make_log(ego_states(np.linspace(190.0, 250.0, 51), const(1.75, 51)), route=("A", "C", "D"))
    assert EgoProgressAlongExpertRoute()(log).statistics["ego_total_progress_along_route"] == pytest.approx(60.0)
    path = route_path(MAP, ("A", "C", "D"))
    assert path is not None and float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum()) == pytest.approx(300.0)


def test_progress_on_a_hairpin_stays_on_its_leg() -> None:
    # path east along y = 0, then back west along y = 4; the ego drifts to y = 2.1 on the first leg,
    # where the return leg is nearer: progress must still follow the first leg (50 m)
    path = np.array([[0.0, 0.0], [100.0, 0.0], [100.0, 4.0], [0.0, 4.0]])
    x = np.linspace(0.0, 50.0, 51)
    pts = np.stack([x, np.linspace(0.5, 2.1, 51)], axis=-1)
    assert progress_along(path, pts).sum() == pytest.approx(50.0)


def test_empty_route_gives_ratio_one() -> None:
    log = make_log(ego_states(const(20.0, 11), const(1.75, 11)), route=())
    result = EgoProgressAlongExpertRoute()(log)
    assert result.score == 1.0 and result.statistics["ego_expert_progress_along_route_ratio"] == 1.0


# ----------------------------------------------------------------------------- speed limit


def test_speed_limit_constant_overspeed() -> None:
    # 12 m/s in a 10 m/s lane for 101 steps (10 s): sum(2) * 0.1 / (2.23 * 10)
    n = 101
    log = make_log(ego_states(line(10.0, 12.0, n), const(1.75, n), speed=const(12.0, n)))
    result = SpeedLimitCompliance()(log)
    assert result.score == pytest.approx(1.0 - 2.0 * n * 0.1 / (2.23 * 10.0))
    assert result.statistics["number_of_violations_of_speed_limit_compliance"] == 1.0
    assert result.statistics["max_violation_of_speed_limit_compliance"] == pytest.approx(2.0)


def test_speed_limit_partial_overspeed() -> None:
    # 11 m/s for the first 31 steps, then 9 m/s: sum(1 * 31) * 0.1 / (2.23 * 10)
    n = 101
    v = np.where(np.arange(n) < 31, 11.0, 9.0)
    cx = 10.0 + np.concatenate([[0.0], np.cumsum(v[:-1] * DT)])
    result = SpeedLimitCompliance()(make_log(ego_states(cx, const(1.75, n), speed=v)))
    assert result.score == pytest.approx(1.0 - 3.1 / 22.3)
    assert result.statistics["mean_violation_of_speed_limit_compliance"] == pytest.approx(1.0)


@pytest.mark.parametrize("speed, score", [(18.0, 1.0), (21.0, 1.0 - 1.0 * 11 * 0.1 / (2.23 * 1.0))])
def test_intersection_lane_borrows_the_highest_adjacent_limit(speed: float, score: float) -> None:
    # in connector C (no limit): max(limit of A, limit of D) = 20 m/s
    n = 11
    log = make_log(ego_states(line(205.0, speed, n), const(1.75, n), speed=const(speed, n)), route=("C",))
    assert SpeedLimitCompliance()(log).score == pytest.approx(score)


def test_lane_without_limit_is_never_violated() -> None:
    lanes = dict(MAP.lanes)
    lanes["A"] = replace(lanes["A"], speed_limit=float("nan"))
    n = 11
    log = make_log(ego_states(line(10.0, 30.0, n), const(1.75, n), speed=const(30.0, n)), lane_map=LaneMap(lanes=lanes))
    assert SpeedLimitCompliance()(log).score == 1.0


# ----------------------------------------------------------------------------- time to collision


def _following(gap: float, lead_speed: float = 5.0, lead_ahead: bool = True, n: int = 2) -> SimulationLog:
    """Ego at 10 m/s in lane A; a 4.5 m car `gap` m ahead of its front (or behind its rear)."""
    ego = ego_states(line(50.0, 10.0, n), const(1.75, n), speed=const(10.0, n))
    if lead_ahead:
        x0 = 50.0 + HALF_L + gap + 2.25
    else:
        x0 = 50.0 - HALF_L - gap - 2.25
    car = ("car", AgentType.VEHICLE, line(x0, lead_speed, n), const(1.75, n), 0.0, 4.5, 2.0)
    return make_log(ego, [car])


@pytest.mark.parametrize("gap, ttc, score", [(5.8, 1.2, 1.0), (4.2, 0.9, 0.0)])
def test_ttc_of_a_closing_lead(gap: float, ttc: float, score: float) -> None:
    # closing at 5 m/s: first 0.1 s step k with 0.5 k >= gap
    log = _following(gap)
    assert time_to_collision(log)[0] == pytest.approx(ttc)
    assert TimeToCollisionWithinBound()(log).score == score


def test_ttc_ignores_a_track_behind() -> None:
    log = _following(1.0, lead_speed=20.0, lead_ahead=False)  # would hit the ego's rear in 0.1 s
    assert np.isinf(time_to_collision(log)).all()
    assert TimeToCollisionWithinBound()(log).score == 1.0


def test_ttc_beyond_horizon_is_inf() -> None:
    assert np.isinf(time_to_collision(_following(20.0))[0])  # 4 s away, horizon 3 s


# ----------------------------------------------------------------------------- comfort


def test_constant_acceleration_is_comfortable() -> None:
    n = 60
    v = 5.0 + 1.0 * DT * np.arange(n, dtype=np.float64)
    cx = 10.0 + np.concatenate([[0.0], np.cumsum(v[:-1] * DT)])
    log = make_log(ego_states(cx, const(1.75, n), speed=v))
    lon = EgoLonAcceleration()(log)
    assert lon.statistics["avg_ego_lon_acceleration"] == pytest.approx(1.0, abs=1e-6)
    assert EgoIsComfortable()(log).score == 1.0


def test_hard_acceleration_is_uncomfortable() -> None:
    n = 60
    v = 5.0 + 3.0 * DT * np.arange(n, dtype=np.float64)  # 3 m/s^2 > 2.40
    cx = 10.0 + np.concatenate([[0.0], np.cumsum(v[:-1] * DT)])
    result = EgoIsComfortable()(make_log(ego_states(cx, const(1.75, n), speed=v)))
    assert result.score == 0.0 and "longitudinal acceleration" in result.failure


def test_yaw_rate_from_heading_across_the_wrap() -> None:
    # heading turning at 1.2 rad/s through +-pi: the filter of a ramp returns its slope
    n = 30
    h = np.angle(np.exp(1j * (np.pi - 1.0 + 1.2 * DT * np.arange(n))))
    log = make_log(ego_states(const(100.0, n), const(1.75, n), heading=h, speed=const(0.0, n)))
    result = EgoYawRate()(log)
    assert result.time_series is not None and np.allclose(result.time_series, 1.2)
    assert result.statistics["abs_ego_yaw_rate_within_bounds"] == 0.0  # 1.2 > 0.95


def test_longitudinal_acceleration_uses_nuplans_centre_shift() -> None:
    # steady yaw rate 0.5 rad/s, zero rear-axle acceleration: nuPlan adds d * omega^2 = 1.461 * 0.25
    n = 30
    ego = ego_states(line(10.0, 5.0, n), const(1.75, n), speed=const(5.0, n))
    ego = replace(ego, yaw_rate=const(0.5, n), ax=const(0.0, n))
    lon = EgoLonAcceleration()(make_log(ego))
    assert lon.statistics["avg_ego_lon_acceleration"] == pytest.approx(D * 0.25)


# ----------------------------------------------------------------------------- the whole set


def test_clean_drive_passes_everything() -> None:
    n = 151
    log = make_log(ego_states(line(10.0, 8.0, n), const(1.75, n), speed=const(8.0, n)))
    results = compute_metrics(log)
    scored = {k: r.score for k, r in results.items() if r.score is not None}
    assert scored and all(s == 1.0 for s in scored.values()), scored
    assert all(r.failure == "" for r in results.values())


def test_inconsistent_log_is_a_data_error() -> None:
    log = make_log(ego_states(line(10.0, 8.0, 20), const(1.75, 20)))
    bad = replace(log, timestamps=log.timestamps[:10])
    with pytest.raises(DataError, match="ego"):
        compute_metrics(bad)
    with pytest.raises(DataError, match="timestamps"):
        compute_metrics(replace(log, timestamps=log.timestamps[::-1].copy()))
