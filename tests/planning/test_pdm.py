"""PDM-Closed: proposals, forecast, scorer terms on hand-computed scenes, emergency brake, and
closed-loop behaviour on straight roads (stop behind a car, stop at a red light, swerve past a
cone only when that scores higher)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import shapely
from scipy.signal import savgol_filter

from diffplan.errors import DataError
from diffplan.geometry import box_corners
from diffplan.planning.interface import PlannerInput, Trajectory
from diffplan.planning.pdm import (
    PDMClosedPlanner,
    PDMConfig,
    PDMObservation,
    PDMScorerConfig,
    PDMStep,
    build_observation,
)
from diffplan.planning.pdm.observation import box_distance, ego_box
from diffplan.planning.pdm.planner import (
    brake_trajectory,
    needs_emergency_brake,
    offset_like,
    start_offroad_tolerance,
)
from diffplan.planning.pdm.proposals import ProposalPath, idm_propagate
from diffplan.planning.pdm.scorer import (
    EgoRollouts,
    PDMScores,
    ScoringMap,
    _savgol,
    aggregate,
    comfort,
    convex_overlap,
    driving_direction,
    ego_areas,
    open_route_end,
    past_route_end,
    rects_overlap,
    score_proposals,
)
from diffplan.scenario.datatypes import AgentTracks, AgentType, LightState, Metadata, Scenario
from diffplan.sim.datatypes import EgoStates, VehicleParameters
from diffplan.sim.simulator import RunResult, SimConfig, SimWorld, ego_to_states, logged_vehicle, run_scenario
from tests.scenes import constant_velocity_tracks, road_scenario, straight_lanes

DT = 0.1
VEH = VehicleParameters()  # front 4.049, rear 1.127 from the rear axle, width 2.297
ROAD = straight_lanes()  # lanes L0_* (y in [-1.75, 1.75]) and L1_* (y in [1.75, 5.25]) along x in [0, 400]
ROUTE = ("L0_0", "L0_1", "L0_2", "L0_3")
CFG = PDMConfig()
FIELDS = ("x", "y", "heading", "vx", "vy", "length", "width")


def first_input(scn: Scenario) -> tuple[PDMClosedPlanner, PlannerInput]:
    """A planner initialised on ``scn`` and its input at the first simulation step."""
    world = SimWorld(scn)
    state = world.initial_state()
    planner = PDMClosedPlanner()
    planner.initialize(world.initialization())
    inp = PlannerInput(iteration=0, time_s=0.0, ego_history=ego_to_states([state.ego]), agents=world.observe(state),
                       traffic_lights=world.lights(state))
    return planner, inp


def straight(v: np.ndarray, y: float | np.ndarray = 0.0, x0: float = 10.0) -> EgoRollouts:
    """Rollouts along +x with speeds v (B, T) (rear axle at x0 at step 0, lateral offsets y)."""
    v = np.atleast_2d(np.asarray(v, dtype=np.float64))
    x = x0 + np.concatenate([np.zeros((len(v), 1)), np.cumsum(v[:, :-1] * DT, axis=1)], axis=1)
    ax = np.concatenate([np.diff(v, axis=1) / DT, np.zeros((len(v), 1))], axis=1)
    ax[:, -1] = ax[:, -2]
    yy = np.broadcast_to(np.reshape(y, (-1, 1)), v.shape).astype(np.float64)
    return EgoRollouts(x=x, y=yy, heading=np.zeros_like(x), v=v, ax=ax, ay=np.zeros_like(x))


def observe(objects: list[tuple[float, float, float, float]], types: list[AgentType] | None = None,
            red: dict[str, shapely.Geometry] | None = None, collided: frozenset[str] = frozenset(),
            ego: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> PDMObservation:
    tracks = constant_velocity_tracks(objects, steps=1, types=types) if objects else AgentTracks(
        ids=np.zeros(0, str), types=np.zeros(0, np.int8), **{f: np.zeros((0, 1)) for f in FIELDS},
        valid=np.zeros((0, 1), bool))
    return build_observation(tracks, np.array(ego), VEH, red or {}, collided, CFG)


def scoring_map(route: tuple[str, ...] = (*ROUTE, "L1_0", "L1_1", "L1_2", "L1_3"), tolerance: float = 0.0
                ) -> ScoringMap:
    xy = np.stack([np.linspace(0, 400, 81), np.zeros(81)], axis=-1)
    return ScoringMap.build(ROAD, route, xy, tolerance)


# ---------------------------------------------------------------- proposals


def test_fifteen_proposals_have_the_offsets_and_target_speeds() -> None:
    scn = road_scenario([(20.0, 0.0, 0.0, 10.0)])
    planner, inp = first_input(scn)
    traj = planner.compute_trajectory(inp).validate()
    step = planner.last_step
    assert step is not None and not step.emergency_brake
    p = step.proposals
    assert len(p) == 15 and p.poses.shape == (15, 41, 3)
    np.testing.assert_array_equal(p.lateral, np.repeat([0, 1, 2], 5))
    np.testing.assert_allclose(p.target_velocity, np.tile([3.0, 6.0, 9.0, 12.0, 15.0], 3))  # 15 m/s lane limit
    offsets = np.broadcast_to(np.repeat([0.0, -1.0, 1.0], 5)[:, None], (15, 41))
    np.testing.assert_allclose(p.poses[:, :, 1], offsets, atol=1e-9)  # paths at 0 and -1 / +1 m (right / left)
    np.testing.assert_allclose(p.poses[:, :, 2], 0.0, atol=1e-9)
    # road_scenario starts 2 s into its log; the ego is simulated with its logged box
    rear_x = 20.0 + 2.0 * 10.0 - logged_vehicle(scn).rear_axle_to_center
    np.testing.assert_allclose(p.progress[:, 0], rear_x)  # the paths start at the start of L0_0 (x = 0)
    # free road: the slower targets decelerate from 10 m/s, the faster accelerate (never past a_max)
    assert (p.velocity[:3, -1] < 10.0).all() and (p.velocity[3:5, -1] > 10.0).all()
    assert np.diff(p.velocity, axis=1).max() <= CFG.idm.accel_max * DT + 1e-12
    assert traj.poses.shape == (80, 3) and traj.speeds is not None


def test_idm_step_matches_hand_computation() -> None:
    # v = 10, leader 30 m ahead (rear length 0) at 5 m/s, target 15: s* = 1 + 15 + 10*5/(2*sqrt(4.5))
    s_star = 1.0 + 10 * 1.5 + 10 * 5 / (2 * np.sqrt(1.5 * 3.0))
    accel = 1.5 * (1 - (10 / 15) ** 10 - (s_star / 30.0) ** 2)
    prog, v = idm_propagate(np.array([100.0]), np.array([10.0]), np.array([[130.0, 5.0, 0.0]]), np.array([15.0]),
                            CFG.idm, 10.0, DT)
    assert prog[0] == pytest.approx(101.0) and v[0] == pytest.approx(10 + DT * accel)
    # a leader 0.5 m ahead: the gap is clamped at 1 m and the braking at -3 m/s^2
    _, v = idm_propagate(np.array([0.0]), np.array([10.0]), np.array([[0.5, 0.0, 0.0]]), np.array([15.0]),
                         CFG.idm, 10.0, DT)
    assert v[0] == pytest.approx(10.0 - 0.3)


def test_offset_path_and_projection_on_a_curve() -> None:
    t = np.linspace(0, np.pi / 2, 60)
    xy = 20.0 * np.stack([np.sin(t), 1 - np.cos(t)], axis=-1)  # quarter circle, radius 20, turning left
    base = ProposalPath.from_poses(np.column_stack([xy, t]))
    left = base.offset(1.0)
    np.testing.assert_allclose(np.hypot(left.poses[:, 0], left.poses[:, 1] - 20.0), 19.0, atol=1e-9)
    assert left.length == pytest.approx(19.0 * np.pi / 2, rel=1e-3)
    pts = np.random.default_rng(0).uniform(-5, 25, size=(50, 2))
    line = shapely.LineString(xy)
    np.testing.assert_allclose(base.project(pts), shapely.line_locate_point(line, shapely.points(pts)), atol=1e-9)


# ---------------------------------------------------------------- forecast


def test_forecast_moves_agents_at_constant_velocity_and_keeps_static_objects() -> None:
    obs = observe([(10.0, 0.0, 0.0, 5.0), (20.0, 3.5, np.pi, -2.0), (15.0, -3.0, 0.0, 0.0), (90.0, 0.0, 0.0, 1.0)],
                  types=[AgentType.VEHICLE, AgentType.VEHICLE, AgentType.STATIC, AgentType.VEHICLE])
    assert obs.ids == ("a2", "a0", "a1")  # static first, the agent 90 m away is beyond the 50 m radius
    assert obs.corners.shape == (41, 3, 4, 2)  # samples at 0, 0.2, ..., 8 s
    centers = obs.corners.mean(axis=2)
    np.testing.assert_allclose(centers[5, 1], [10.0 + 5.0 * 1.0, 0.0])  # sample 5 = 1.0 s
    # heading pi with velocity -2 along it: moving backwards (towards +x) at 2 m/s
    np.testing.assert_allclose(centers[10, 2], [20.0 + 2.0 * 2.0, 3.5], atol=1e-9)
    np.testing.assert_allclose(centers[40, 0], [15.0, -3.0])
    assert list(obs.sample(np.array([0, 1, 2, 3, 80, 95]))) == [0, 0, 1, 1, 40, 40]


def test_only_the_nearest_fifty_vehicles_are_kept() -> None:
    x = np.linspace(-40.0, 40.0, 55)
    obs = observe([(float(xi), 10.0, 0.0, 1.0) for xi in x])
    dist = np.hypot(x - VEH.rear_axle_to_center, 10.0)
    assert set(obs.ids) == {f"a{i}" for i in np.argsort(dist)[:50]}


def test_objects_touching_the_ego_and_red_lanes_around_it_are_remembered() -> None:
    red = {"L0_0": ROAD.lanes["L0_0"].polygon, "L0_1": ROAD.lanes["L0_1"].polygon}
    obs = observe([(4.0, 0.5, 0.0, 0.0), (30.0, 0.0, 0.0, 0.0)], red=red, ego=(20.0, 0.0, 0.0))
    assert obs.collided == frozenset({"red_light_L0_0"})  # wholly inside L0_0; a1 is 30 m away, a0 behind
    obs = observe([(24.0, 0.5, 0.0, 0.0)], red=red, ego=(20.0, 0.0, 0.0))
    assert "a0" in obs.collided and obs.ignored[obs.ids.index("a0")]
    later = observe([(24.0, 0.5, 0.0, 0.0)], collided=obs.collided, ego=(20.0, 0.0, 0.0))
    assert "a0" not in later.ids  # never looked at again


# ---------------------------------------------------------------- scorer geometry


def test_rectangle_and_segment_overlap_agree_with_shapely() -> None:
    rng = np.random.default_rng(1)
    n = 400
    ca, cb = rng.uniform(0, 6, (n, 2)), rng.uniform(0, 6, (n, 2))
    ha, hb = rng.uniform(-np.pi, np.pi, n), rng.uniform(-np.pi, np.pi, n)
    sa, sb = rng.uniform(0.3, 2.5, (n, 2)), rng.uniform(0.3, 2.5, (n, 2))
    a = box_corners(ca[:, 0], ca[:, 1], ha, 2 * sa[:, 0], 2 * sa[:, 1])
    b = box_corners(cb[:, 0], cb[:, 1], hb, 2 * sb[:, 0], 2 * sb[:, 1])
    expect = shapely.intersects(shapely.polygons(a), shapely.polygons(b))
    assert 0.2 < expect.mean() < 0.8
    np.testing.assert_array_equal(rects_overlap(ca, ha, sa, cb, hb, sb), expect)
    np.testing.assert_array_equal(convex_overlap(a, b), expect)
    segments = a[:, [0, 3]]
    np.testing.assert_array_equal(convex_overlap(segments, b),
                                  shapely.intersects(shapely.linestrings(segments), shapely.polygons(b)))


def test_savgol_matrices_reproduce_scipy() -> None:
    x = np.random.default_rng(2).normal(size=(6, 41))
    for window, order, deriv in ((41, 2, 0), (8, 2, 0), (41, 2, 1), (5, 2, 1), (5, 3, 2)):
        np.testing.assert_allclose(_savgol(x, window, order, deriv, DT),
                                   savgol_filter(x, window, order, deriv=deriv, delta=DT, axis=-1), atol=1e-9)


def test_ego_areas_multiple_lanes_and_off_road() -> None:
    roll = straight(np.full((3, 11), 5.0), y=np.array([0.0, 1.75, -0.8]))
    areas = ego_areas(ego_box(roll.x, roll.y, roll.heading, VEH), scoring_map())
    assert not areas.multiple_lanes[0].any() and areas.multiple_lanes[1].all()  # centred on the lane line
    # right edge at -0.8 - 1.1485 = -1.9485, beyond the road edge at -1.75
    assert not areas.non_drivable[:2].any() and areas.non_drivable[2].all()
    assert not areas.oncoming.any()


# ---------------------------------------------------------------- scorer terms


def test_driving_through_a_stopped_car_scores_zero_from_the_first_contact() -> None:
    v = np.stack([np.full(41, 10.0), np.zeros(41)])
    roll = straight(v)
    obs = observe([(40.0, 0.0, 0.0, 0.0)])  # rear bumper at x = 37.75
    s = score_proposals(roll, obs, scoring_map(), VEH, CFG)
    # front bumper 10 + 4.049 + 10 t reaches 37.75 first at t = 2.4 s (step 24)
    np.testing.assert_array_equal(s.no_collision, [0.0, 1.0])
    np.testing.assert_array_equal(s.collision_step, [24.0, np.inf])
    assert s.total[0] == 0.0 and s.best == 1
    static = score_proposals(roll, observe([(40.0, 0.0, 0.0, 0.0)], types=[AgentType.STATIC]), scoring_map(), VEH, CFG)
    assert static.no_collision[0] == 0.5


def test_contacts_that_are_not_the_egos_fault() -> None:
    # the ego (rear bumper at 8.873) creeps at 0.5 m/s; a car from behind at 10 m/s runs into it
    roll = straight(np.full((1, 41), 0.5))
    s = score_proposals(roll, observe([(2.0, 0.0, 0.0, 10.0)]), scoring_map(), VEH, CFG)
    assert s.no_collision[0] == 1.0 and np.isinf(s.collision_step[0])
    # the ego stands still: whatever hits it is not its fault
    s = score_proposals(straight(np.zeros((1, 41))), observe([(19.0, 0.0, np.pi, 2.0)]), scoring_map(), VEH, CFG)
    assert s.no_collision[0] == 1.0


def test_leaving_the_drivable_area_beyond_the_tolerance() -> None:
    roll = straight(np.full((3, 41), 5.0), y=np.array([0.0, -0.8, -1.2]))  # 0, 0.1985 and 0.5985 m off
    s = score_proposals(roll, observe([]), scoring_map(), VEH, CFG)
    np.testing.assert_array_equal(s.drivable_area, [1.0, 0.0, 0.0])
    tolerant = PDMConfig(scorer=PDMScorerConfig(drivable_area_tolerance_m=0.3))
    s = score_proposals(roll, observe([]), scoring_map(tolerance=0.3), VEH, tolerant)
    np.testing.assert_array_equal(s.drivable_area, [1.0, 1.0, 0.0])


def test_an_open_route_end_leaves_the_cut_map_unjudged() -> None:
    # the road (and the route centreline) ends at x = 400; rear axle at 370: at 10 m/s the front
    # bumper passes the end at t = (400 - 374.049) / 10 = 2.6 s, at 5 m/s it stays on the road
    roll = straight(np.stack([np.full(41, 10.0), np.full(41, 5.0)]), x0=370.0)
    pdm = score_proposals(roll, observe([]), scoring_map(), VEH, CFG)
    np.testing.assert_array_equal(pdm.drivable_area, [0.0, 1.0])  # PDM: past the end is off-road
    assert pdm.best == 1
    opened = PDMConfig(scorer=PDMScorerConfig(open_route_end_width_m=4.0))
    s = score_proposals(roll, observe([]), scoring_map(), VEH, opened)
    np.testing.assert_array_equal(s.drivable_area, [1.0, 1.0])
    np.testing.assert_array_equal(s.driving_direction, [1.0, 1.0])
    assert s.best == 0  # it reaches the end first (progress is clamped there)
    # off to the side of the cut stays off-road: in the left lane (y = 3.5) the box reaches 4.65 m
    # from the tangent line, beyond a width of 4 m but not of 5 m
    side = straight(np.full((1, 41), 10.0), y=3.5, x0=370.0)
    assert score_proposals(side, observe([]), scoring_map(), VEH, opened).drivable_area[0] == 0.0
    wide = PDMConfig(scorer=PDMScorerConfig(open_route_end_width_m=5.0))
    assert score_proposals(side, observe([]), scoring_map(), VEH, wide).drivable_area[0] == 1.0
    np.testing.assert_array_equal(past_route_end(np.array([[399.0, 0.0], [401.0, 3.9], [401.0, -4.1]]),
                                                 scoring_map().centerline, 4.0), [False, True, False])
    with pytest.raises(ValueError, match="open_route_end_width_m"):
        PDMScorerConfig(open_route_end_width_m=0.0)


def test_the_open_route_end_closes_when_the_ego_comes_near() -> None:
    # same road and rollouts: the box centre starts at 370 + (4.049 - 1.127) / 2 = 371.461, 28.539 m
    # before the end; the cut stays unjudged while the ego is farther away than open_route_end_until_m
    roll = straight(np.stack([np.full(41, 10.0), np.full(41, 5.0)]), x0=370.0)
    for until, drivable in ((28.0, [1.0, 1.0]), (29.0, [0.0, 1.0])):
        cfg = PDMConfig(scorer=PDMScorerConfig(open_route_end_width_m=4.0, open_route_end_until_m=until))
        s = score_proposals(roll, observe([]), scoring_map(), VEH, cfg)
        np.testing.assert_array_equal(s.drivable_area, drivable)
        assert open_route_end(ego_box(roll.x, roll.y, roll.heading, VEH), scoring_map(), cfg.scorer) == (
            4.0 if until == 28.0 else None)
    with pytest.raises(ValueError, match="open_route_end_until_m"):
        PDMScorerConfig(open_route_end_width_m=4.0, open_route_end_until_m=-1.0)


def test_progress_is_normalised_by_the_best_surviving_proposal() -> None:
    ones = np.ones(3)
    _, progress, weighted, total = aggregate(np.array([1.0, 1.0, 0.0]), ones, ones, np.array([10.0, 20.0, 30.0]),
                                             ones, ones, CFG.scorer)
    np.testing.assert_allclose(progress, [0.5, 1.0, 0.0])  # the 30 m proposal collides: 20 m is the best
    np.testing.assert_allclose(weighted, [(5 * 0.5 + 5 + 2) / 12, 1.0, (5 * 0 + 5 + 2) / 12])
    np.testing.assert_allclose(total, [(5 * 0.5 + 5 + 2) / 12, 1.0, 0.0])
    _, progress, _, _ = aggregate(np.array([1.0, 0.5, 0.0]), ones, ones, np.array([0.05, 0.01, 0.02]), ones, ones,
                                  CFG.scorer)
    np.testing.assert_allclose(progress, [1.0, 1.0, 0.0])  # nobody gets 0.1 m: every survivor scores 1


def test_time_to_collision_projects_the_ego_ahead() -> None:
    v = np.clip(5.0 - 5.0 * np.arange(11) * DT, 0.0, None)  # 5 -> 0 m/s in 1 s: 2.75 m driven
    roll = straight(np.stack([v, v]), y=np.array([0.0, 3.5]))
    # car rears 3 m beyond the front bumper in each lane, shifted so lane 1's gap is 5 m
    obs = observe([(10 + 4.049 + 3.0 + 2.25, 0.0, 0.0, 0.0), (10 + 4.049 + 5.0 + 2.25, 3.5, 0.0, 0.0)])
    s = score_proposals(roll, obs, scoring_map(), VEH, CFG)
    np.testing.assert_array_equal(s.no_collision, [1.0, 1.0])  # neither reaches its car
    # at t = 0 the front projected 0.9 s ahead is at 14.049 + 4.5 > 17.049; in lane 1 the projection
    # peaks at 14.049 + 4.556 < 19.049
    np.testing.assert_array_equal(s.ttc, [0.0, 1.0])
    np.testing.assert_array_equal(s.ttc_step, [0.0, np.inf])


def test_driving_direction_counts_the_longest_stretch_off_the_route() -> None:
    t = 41
    centers = np.zeros((3, t, 2))
    centers[:, :, 0] = np.cumsum(np.full((3, t), 0.15), axis=1)
    centers[2, :, 0] = np.cumsum(np.full(t, 0.4))
    oncoming = np.zeros((3, t), bool)
    oncoming[0, 5:25] = True  # one stretch of 20 steps x 0.15 m = 3 m -> 0.5
    oncoming[1, 5:15] = oncoming[1, 20:30] = True  # two stretches of 1.5 m -> 1
    oncoming[2, 5:25] = True  # 20 x 0.4 = 8 m -> 0
    np.testing.assert_array_equal(driving_direction(centers, oncoming, CFG.scorer), [0.5, 1.0, 0.0])
    # through the scorer: in lane 1 when only lane 0 is on the route, 4 s at 1 m/s (4 m) and 0.4 m/s
    roll = straight(np.stack([np.full(41, 1.0), np.full(41, 0.4)]), y=3.5)
    s = score_proposals(roll, observe([]), scoring_map(route=ROUTE), VEH, CFG)
    np.testing.assert_array_equal(s.driving_direction, [0.5, 1.0])


def test_comfort_bounds() -> None:
    v = np.stack([10.0 + 1.0 * np.arange(41) * DT, 10.0 + 3.0 * np.arange(41) * DT])  # 1 and 3 m/s^2
    np.testing.assert_array_equal(comfort(straight(v), DT), [1.0, 0.0])  # 3 > 2.40 m/s^2


def test_red_lights_stop_proposals_but_are_not_scored_unless_asked() -> None:
    red = {"L0_1": ROAD.lanes["L0_1"].polygon}  # x in [100, 200]
    roll = straight(np.full((1, 41), 10.0), x0=80.0)  # enters the red lane at step 16
    obs = observe([], red=red, ego=(80.0, 0.0, 0.0))
    assert score_proposals(roll, obs, scoring_map(), VEH, CFG).no_collision[0] == 1.0
    strict = PDMConfig(scorer=PDMScorerConfig(red_light_is_collision=True))
    s = score_proposals(roll, obs, scoring_map(), VEH, strict)
    assert s.no_collision[0] == 0.5 and s.collision_step[0] == 16.0  # 80 + 4.049 + 10 t >= 100


def test_output_keeps_the_simulated_sideways_approach_with_idm_timing() -> None:
    path = ProposalPath.from_poses(np.stack([np.arange(0.0, 20.0), np.ones(20), np.zeros(20)], axis=-1))
    sim = np.array([[1.0, 0.2, 0.3], [2.0, 0.5, 0.2], [3.0, 0.8, 0.1]])
    out = offset_like(path, np.array([1.5, 2.5, 3.5, 4.5, 5.5]), sim)
    np.testing.assert_allclose(out[:, 0], [1.5, 2.5, 3.5, 4.5, 5.5])
    np.testing.assert_allclose(out[:, 1], [0.2, 0.5, 0.8, 0.8, 0.8])  # the last offset is held
    np.testing.assert_allclose(out[:, 2], [0.3, 0.2, 0.1, 0.0, 0.0])


# ---------------------------------------------------------------- emergency brake


def _scores(collision_step: list[float], total: list[float]) -> PDMScores:
    n = len(total)
    ones = np.ones(n)
    return PDMScores(ones, ones, ones, ones, ones, ones, ones, ones, ones, np.asarray(total),
                     np.asarray(collision_step, dtype=np.float64), np.full(n, np.inf))


def test_emergency_brake_rule() -> None:
    assert needs_emergency_brake(_scores([np.inf, 19.0], [0.1, 0.9]), 4.0, CFG)  # 1.9 s and 4 m/s
    assert not needs_emergency_brake(_scores([np.inf, 21.0], [0.1, 0.9]), 4.0, CFG)  # 2.1 s
    assert not needs_emergency_brake(_scores([np.inf, 5.0], [0.1, 0.9]), 5.5, CFG)  # too fast
    assert not needs_emergency_brake(_scores([5.0, np.inf], [0.1, 0.9]), 1.0, CFG)  # the best is safe


def _ego(v: float, a: float) -> EgoStates:
    one = np.ones(1)
    return EgoStates(x=10 * one, y=2 * one, heading=0.5 * one, vx=v * one, vy=0 * one, ax=a * one, ay=0 * one,
                     yaw_rate=0 * one, steering_angle=0 * one)


def test_brake_trajectory_is_pdms_pd_law() -> None:
    traj = brake_trajectory(_ego(4.0, 0.0), VEH, CFG)
    cv = 1.1 * (4.0 - 4.05)  # -10 v clipped at -4.05
    t = np.arange(1, 81) * DT
    np.testing.assert_allclose(traj.poses[:, 0], 10 + cv * t * np.cos(0.5))
    np.testing.assert_allclose(traj.poses[:, 1], 2 + cv * t * np.sin(0.5))
    slow = brake_trajectory(_ego(0.1, -0.5), VEH, CFG)  # -4 v - a = 0.1
    assert slow.speeds is not None
    np.testing.assert_allclose(slow.speeds, 0.1)


def test_emergency_brake_when_a_stopped_car_is_too_close() -> None:
    # at the first step the ego (box centre 18, front bumper 20.588) is 1.9 m behind a stopped car's rear
    planner, inp = first_input(road_scenario([(10.0, 0.0, 0.0, 4.0), (24.75, 0.0, 0.0, 0.0)]))
    traj = planner.compute_trajectory(inp)
    step = planner.last_step
    assert step is not None and step.emergency_brake
    assert step.scores.collision_step[step.chosen] * DT <= 2.0
    np.testing.assert_allclose(traj.poses, brake_trajectory(inp.ego_history, VEH, CFG).poses)
    # the same gap at 6 m/s is above the brake's speed limit: the best proposal is driven
    planner, inp = first_input(road_scenario([(10.0, 0.0, 0.0, 6.0), (28.75, 0.0, 0.0, 0.0)]))
    planner.compute_trajectory(inp)
    assert planner.last_step is not None and not planner.last_step.emergency_brake


# ---------------------------------------------------------------- closed loop


def _min_gap(run: RunResult) -> float:
    """Smallest distance between the ego box and any other agent's box over the run."""
    ego = shapely.polygons(run.log.ego.corners(VEH))
    a = run.log.agents
    gaps = [shapely.distance(ego, shapely.polygons(box_corners(a.x[i], a.y[i], a.heading[i], a.length[i],
                                                                a.width[i])))[a.valid[i]].min()
            for i in range(a.num_agents)]
    return float(min(gaps, default=np.inf))


def test_stops_behind_a_stopped_car_without_collision() -> None:
    scn = road_scenario([(10.0, 0.0, 0.0, 10.0), (60.0, 0.0, 0.0, 0.0)], steps=101)  # 25 m gap at the start
    run = run_scenario(scn, PDMClosedPlanner(), SimConfig(steps=80))
    assert run.failure == ""
    assert _min_gap(run) > 0.0
    assert abs(run.log.ego.vx[-1]) < 0.1 and run.log.ego.vx.min() > -0.1
    assert run.log.ego.corners(VEH)[:, :, 0].max() < 60.0 - 2.25  # front bumper behind the car's rear


def test_stops_before_a_red_light() -> None:
    scn = road_scenario([(50.0, 0.0, 0.0, 10.0)], steps=101, lights={"L0_1": LightState.RED})  # 27 m to go
    run = run_scenario(scn, PDMClosedPlanner(), SimConfig(steps=80))
    assert run.failure == ""
    front = run.log.ego.corners(VEH)[:, :, 0].max(axis=1)
    assert front.max() < 100.0 and front[-1] > 90.0  # stops within 10 m of the stop line
    assert abs(run.log.ego.vx[-1]) < 0.1


class Recorder(PDMClosedPlanner):
    """Keeps every step's decision."""

    def __init__(self) -> None:
        super().__init__()
        self.steps: list[PDMStep] = []

    def compute_trajectory(self, inp: PlannerInput) -> Trajectory:
        traj = super().compute_trajectory(inp)
        assert self.last_step is not None
        self.steps.append(self.last_step)
        return traj


def test_choice_follows_the_score_table_behind_a_slow_car() -> None:
    # ego lane blocked by a car at 2 m/s, the left lane free
    scn = road_scenario([(10.0, 0.0, 0.0, 10.0), (60.0, 0.0, 0.0, 2.0)], steps=61)
    planner = Recorder()
    run = run_scenario(scn, planner, SimConfig(steps=40))
    assert run.failure == ""
    for step in planner.steps:
        total = step.scores.total
        assert step.chosen == int(np.argmax(total))
        lateral = step.proposals.lateral
        if lateral[step.chosen] != 0:  # an offset path only when it beats every centreline proposal
            assert total[step.chosen] > total[lateral == 0].max()
    assert _min_gap(run) > 0.0


def test_swerves_past_a_cone_only_because_it_scores_higher() -> None:
    # a cone 0.5 m wide reaching 0.85 m into the ego lane from the right: the centreline and the
    # right path are blocked, the path 1 m to the left clears it
    scn = road_scenario([(10.0, 0.0, 0.0, 8.0), (60.0, -1.1, 0.0, 0.0)], steps=81,
                        types=[AgentType.VEHICLE, AgentType.STATIC])
    length, width = scn.tracks.length.copy(), scn.tracks.width.copy()
    length[1], width[1] = 0.5, 0.5
    scn = replace(scn, tracks=replace(scn.tracks, length=length, width=width)).validate()
    planner = Recorder()
    run = run_scenario(scn, planner, SimConfig(steps=60))
    assert run.failure == ""
    assert _min_gap(run) > 0.0
    assert run.log.ego.x[-1] - VEH.rear_length > 60.25  # the rear bumper is past it
    near = [s for s in planner.steps if 30.0 < s.rollouts.x[0, 0] < 55.0]
    assert near and all(s.proposals.lateral[s.chosen] == 2 for s in near)
    assert all(s.scores.total[s.chosen] > s.scores.total[s.proposals.lateral == 0].max() for s in near)


def busy_road(steps: int = 171) -> Scenario:
    """30 agents around the ego on a 600 m two-lane road: a queue ahead in the ego lane, traffic in
    the left lane, pedestrians on the right verge and static objects on the left verge."""
    starts = [(30.0, 0.0, 0.0, 10.0)]
    types = [AgentType.VEHICLE]
    for i in range(8):
        starts.append((60.0 + 18 * i, 0.0, 0.0, 8.0))
        types.append(AgentType.VEHICLE)
    for i in range(12):
        starts.append((-20.0 + 16 * i, 3.5, 0.0, 11.0))
        types.append(AgentType.VEHICLE)
    for i in range(5):
        starts.append((10.0 + 20 * i, -4.0, 0.0, 1.4))
        types.append(AgentType.PEDESTRIAN)
    for i in range(5):
        starts.append((20.0 + 25 * i, 6.5, 0.0, 0.0))
        types.append(AgentType.STATIC)
    tracks = constant_velocity_tracks(starts, steps, types)
    return Scenario(id="busy", timestamps=np.arange(steps, dtype=np.float64) * DT, tracks=tracks,
                    map=straight_lanes(600.0, segments=6),
                    metadata=Metadata(source="synthetic", recording="busy"), ego_id="a0",
                    route=tuple(f"L0_{i}" for i in range(6)), current_step=20).validate()


def test_busy_road_runs_without_incident() -> None:
    run = run_scenario(busy_road(81), PDMClosedPlanner(), SimConfig(steps=60))
    assert run.failure == ""
    assert _min_gap(run) > 0.0
    assert run.log.ego.x[-1] - run.log.ego.x[0] > 40.0  # kept moving with the queue (8 m/s ahead)


# ---------------------------------------------------------------- bad input


def test_a_route_that_leads_nowhere_is_a_data_error() -> None:
    planner, inp = first_input(road_scenario([(20.0, 0.0, 0.0, 10.0)], route=()))
    with pytest.raises(DataError, match="route"):
        planner.compute_trajectory(inp)


def test_config_is_validated() -> None:
    with pytest.raises(ValueError, match="proposal_steps"):
        PDMConfig(proposal_steps=90)
    with pytest.raises(ValueError, match="speed_limit_fractions"):
        PDMConfig(speed_limit_fractions=(0.0, 1.0))


# ---------------------------------------------------------------- where the map ends


def test_stops_with_the_front_bumper_before_the_end_of_the_route() -> None:
    # the route (and the map) ends at x = 400; PDM's path-end leader is the rear axle's, so its
    # "rear length" must reach the front bumper or the ego stops with its nose off the map
    scn = road_scenario([(360.0, 0.0, 0.0, 6.0)], steps=171)
    run = run_scenario(scn, PDMClosedPlanner(), SimConfig())
    assert run.failure == ""
    front = run.log.ego.corners(run.log.vehicle)[:, :, 0].max(axis=1)
    assert abs(run.log.ego.vx[-1]) < 0.1
    assert front[-1] > 396.0 and front.max() < 400.0 - 0.5  # min gap 1 m, IDM creeps up to it


def test_a_start_a_few_centimetres_off_the_map_does_not_zero_every_proposal() -> None:
    # lane L0 spans y in [-1.75, 1.75]; the 2.0 m wide ego centred at y = -0.77 starts 2 cm off the
    # road. PDM's no-margin check would score every proposal 0 and pick the slowest
    scn = road_scenario([(10.0, -0.77, 0.0, 10.0)])
    planner, inp = first_input(scn)
    planner.compute_trajectory(inp)
    step = planner.last_step
    assert step is not None
    centre = step.proposals.lateral == 0
    assert step.scores.drivable_area[centre].min() == 1.0 and step.scores.total.max() > 0.5
    assert step.proposals.target_velocity[step.chosen] > 0.2 * 15.0


def test_start_offroad_tolerance() -> None:
    veh = VehicleParameters.scaled_to(4.5, 2.0)
    rear = veh.rear_axle_to_center
    assert start_offroad_tolerance(ROAD, np.array([10.0 - rear, 0.0, 0.0]), veh) == 0.0
    assert start_offroad_tolerance(ROAD, np.array([10.0 - rear, -0.77, 0.0]), veh) == pytest.approx(0.03)
    # a start the metric already fails (>= 0.3 m off) gets no margin
    assert start_offroad_tolerance(ROAD, np.array([10.0 - rear, -1.2, 0.0]), veh) == 0.0


# ---------------------------------------------------------------- leader search against a plain reference


def reference_leaders(planner: PDMClosedPlanner, step: PDMStep, t: int) -> np.ndarray:
    """PDM's ``_update_leading_agents`` written out per proposal with fresh shapely geometry: the
    corridor objects (path ahead buffered by half the ego width), those whose centroid projects
    ahead of the proposal's progress at t - 1, the nearest by box distance; else the path end."""
    obs, props, veh = step.observation, step.proposals, planner._init.vehicle  # type: ignore[union-attr]
    k = min(t // obs.sample_res, obs.num_samples - 1)
    reach = float(props.target_velocity.max()) * CFG.trajectory_steps * CFG.dt
    out = np.zeros((len(props), 3))
    for b in range(len(props)):
        path = planner._paths[int(props.lateral[b])]
        start = float(props.progress[b, 0])
        corridor = path.substring(start, start + reach).buffer(veh.width / 2, cap_style="square")
        prev = float(props.progress[b, t - 1])
        pose = path.interpolate(np.array([prev]))[0]
        ego = shapely.Polygon(ego_box(pose[0], pose[1], pose[2], veh))
        best: tuple[float, int] | None = None
        for o in range(obs.num_objects):
            if obs.ignored[o]:
                continue
            poly = obs.polygons(np.array([k]), np.array([o]))[0]
            if not corridor.intersects(poly):
                continue
            s_obj = path.project(obs.centroids[k, o][None], start - veh.length, start + reach + veh.length)[0]
            if s_obj <= prev:
                continue
            d = float(ego.distance(poly))
            if best is None or d < best[0]:
                best = (d, o)
        if best is None:
            out[b] = (path.length, 0.0, veh.front_length)
        else:
            d, o = best
            out[b] = (prev + d, obs.speed[o] * np.cos(obs.heading[o] - pose[2]), 0.0)
    return out


@pytest.mark.parametrize("lights", [None, {"L0_1": LightState.RED, "L1_1": LightState.RED}])
def test_leaders_match_a_per_proposal_reference(lights: dict[str, LightState] | None) -> None:
    scn = busy_road(81)
    if lights:
        tl_ids = tuple(lights)
        scn = replace(scn, traffic_lights=type(scn.traffic_lights)(
            tl_ids, np.array([[int(lights[i])] * 81 for i in tl_ids], np.int8)))
    planner, inp = first_input(scn)
    planner.compute_trajectory(inp)
    step = planner.last_step
    assert step is not None and step.observation.num_objects > 15
    for t in (1, 2, 10, 24, 40):
        np.testing.assert_allclose(step.proposals.leader[:, t], reference_leaders(planner, step, t), rtol=0,
                                   atol=1e-9)


def test_box_distance_agrees_with_shapely() -> None:
    rng = np.random.default_rng(0)
    n = 400
    a = box_corners(rng.uniform(-3, 3, n), rng.uniform(-3, 3, n), rng.uniform(-np.pi, np.pi, n),
                    rng.uniform(1, 5, n), rng.uniform(0.5, 2.5, n))
    b = box_corners(rng.uniform(-6, 6, n), rng.uniform(-6, 6, n), rng.uniform(-np.pi, np.pi, n),
                    rng.uniform(1, 5, n), rng.uniform(0.5, 2.5, n))
    # plus boxes that touch along an edge or at a corner, and one inside another
    a = np.concatenate([a, box_corners(np.zeros(3), np.zeros(3), np.zeros(3), np.full(3, 4.0), np.full(3, 2.0))])
    b = np.concatenate([b, box_corners(np.array([4.0, 4.0, 0.5]), np.array([0.0, 2.0, 0.0]), np.zeros(3),
                                       np.array([4.0, 4.0, 1.0]), np.array([2.0, 2.0, 0.5]))])
    expected = shapely.distance(shapely.polygons(a), shapely.polygons(b))
    assert (expected == 0).sum() > 50 and (expected > 0).sum() > 50
    np.testing.assert_allclose(box_distance(a, b), expected, rtol=0, atol=1e-12)
