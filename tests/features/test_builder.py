"""Feature builder: the frame (Eq. 1), both entry points, masks on empty scenes, bad input."""

from __future__ import annotations

from dataclasses import fields, replace

import numpy as np
import pytest

from diffplan.errors import DataError
from diffplan.features.batch import FeatureConfig, PlanningFeatures, collate
from diffplan.features.builder import Frame, build_features, features_from_scenario, features_from_sim
from diffplan.features.snapshot import (
    log_dynamics,
    planner_view,
    snapshot_from_scenario,
    snapshot_from_sim,
    subject_vehicle,
)
from diffplan.geometry import to_global, wrap_angle
from diffplan.planning.interface import PlannerInitialization, PlannerInput
from diffplan.scenario.datatypes import AgentType, LaneMap, LightState, Scenario, TrafficLights
from diffplan.sim.simulator import SimWorld, history_input
from tests.features.hand_scenes import DT, circle, log_of, path_track, straight, tracks
from tests.scenes import road_scenario

TARGETS = {"ego_future", "ego_future_valid", "agent_future", "agent_future_valid", "lane_change_soon"}


def sim_input_from_log(scn: Scenario, subject: str, step: int) -> tuple[PlannerInitialization, PlannerInput]:
    """The simulator's view had the subject driven its logged track (rear-axle EgoStates.from_track)."""
    init, inp = planner_view(scn, subject, step)
    assert len(inp.ego_history) == min(step, 20) + 1 and inp.agents.num_agents == scn.tracks.num_agents - 1
    return init, inp


def assert_same_features(a: PlanningFeatures, b: PlanningFeatures, skip: set[str] = TARGETS) -> None:
    for f in fields(PlanningFeatures):
        if f.name in skip:
            continue
        x, y = getattr(a, f.name), getattr(b, f.name)
        assert x.shape == y.shape and x.dtype == y.dtype, f.name
        if x.dtype.kind == "f":
            np.testing.assert_allclose(x, y, atol=1e-4, rtol=1e-5, err_msg=f.name)
        else:
            np.testing.assert_array_equal(x, y, err_msg=f.name)


def curvy_scene() -> Scenario:
    """The subject accelerates along a bend from lane L0 into the left lane L1; others around it."""
    t = np.arange(171) * DT
    s = 5.0 * t + 0.15 * t**2
    subject = path_track(20 + s, 1.75 + 1.75 * np.tanh((t - 8.0) / 1.5))
    lights = TrafficLights(("L0_1", "L1_1"), np.stack([np.full(171, int(LightState.RED), np.int8),
                                                       np.full(171, int(LightState.GREEN), np.int8)]))
    tr = tracks([subject, straight(60, 3.5, 8.0), straight(5, 0.0, 9.0), circle(80, 20, 15, 5.0)],
                types=[AgentType.VEHICLE, AgentType.VEHICLE, AgentType.CYCLIST, AgentType.PEDESTRIAN])
    return replace(log_of(tr, lights=lights, ego_id="a0"), route=("L0_0", "L0_1", "L0_2", "L0_3"))


# ------------------------------------------------------------------ frame (Eq. 1)

def test_frame_hand_computed_and_round_trip() -> None:
    f = Frame(10.0, 5.0, np.pi / 2)  # at (10, 5) facing +y
    pts = np.array([[10.0, 15.0], [0.0, 5.0], [12.0, 5.0]])
    np.testing.assert_allclose(f.points(pts), [[10, 0], [0, 10], [0, -2]], atol=1e-12)
    np.testing.assert_allclose(f.vectors(np.array([[0.0, 3.0]])), [[3.0, 0.0]], atol=1e-12)
    np.testing.assert_allclose(f.headings(np.array([np.pi, -np.pi / 2])), [np.pi / 2, -np.pi], atol=1e-12)
    rng = np.random.default_rng(0)
    for _ in range(5):
        x, y, th = rng.uniform(-1e3, 1e3), rng.uniform(-1e3, 1e3), rng.uniform(-np.pi, np.pi)
        p = rng.uniform(-200, 200, (50, 2)) + np.array([x, y])
        np.testing.assert_allclose(to_global(Frame(x, y, th).points(p), np.array([x, y]), th), p, atol=1e-9)


def test_features_are_in_the_subject_frame() -> None:
    # subject at (100, 50) heading 30 deg; an agent 12 m ahead and 3 m to its left, same heading
    th = np.radians(30.0)
    fwd, left = np.array([np.cos(th), np.sin(th)]), np.array([-np.sin(th), np.cos(th)])
    t = np.arange(171) * DT
    sub = path_track(100 + 6 * t * fwd[0], 50 + 6 * t * fwd[1])
    other_xy = np.array([100.0, 50.0]) + 12 * fwd + 3 * left
    oth = path_track(other_xy[0] - 6 * 2.0 * fwd[0] + 8 * t * fwd[0], other_xy[1] - 6 * 2.0 * fwd[1] + 8 * t * fwd[1])
    # shift both in time so that both sit at those poses at step 20
    sub = {k: v if k not in ("x", "y") else v - (v[20] - (100.0 if k == "x" else 50.0)) for k, v in sub.items()}
    oth = {k: v if k not in ("x", "y") else v - (v[20] - other_xy[0 if k == "x" else 1]) for k, v in oth.items()}
    scn = log_of(tracks([sub, oth]), lane_map=LaneMap(lanes={}), ego_id="a0")
    feats = features_from_scenario(scn, "a0", 20)
    np.testing.assert_allclose(feats.agent_history[0, -1, :2], [12.0, 3.0], atol=1e-4)
    np.testing.assert_allclose(feats.agent_history[0, -1, 2], 0.0, atol=1e-5)
    np.testing.assert_allclose(feats.agent_history[0, -1, 3:5], [8.0, 0.0], atol=1e-3)
    np.testing.assert_allclose(feats.ego_history[-1, :3], 0.0, atol=1e-5)
    np.testing.assert_allclose(feats.ego_future[9, :2], [6.0, 0.0], atol=1e-3)  # 1 s ahead at 6 m/s
    # and back to the world (Eq. 1 inverted)
    back = to_global(feats.agent_future[0, :, :2].astype(np.float64), np.array([100.0, 50.0]), th)
    np.testing.assert_allclose(back, np.stack([oth["x"][21:101], oth["y"][21:101]], -1), atol=1e-3)


# ------------------------------------------------------------------ the two entry points

def test_log_dynamics_are_central_differences() -> None:
    scn = curvy_scene()
    tr, k = scn.tracks, 80
    veh = subject_vehicle(4.5, 2.0)
    v, a, w, steer = log_dynamics(tr, 0, k, veh)
    assert v == pytest.approx(np.hypot(tr.vx[0, k], tr.vy[0, k]))
    assert w == pytest.approx(float(wrap_angle(tr.heading[0, k + 1] - tr.heading[0, k - 1])) / 0.2)
    # the centre speed grows by 0.3 m/s^2 plus a bend; the rear-axle acceleration is close to it
    assert a == pytest.approx(0.3, abs=0.05)
    assert steer == pytest.approx(np.arctan(3.089 * w / v), abs=2e-3)
    # wrapping: a heading crossing +-pi gives the small yaw rate, not ~ 2 pi / 0.2
    flip = replace(tr, heading=tr.heading.copy())
    flip.heading[0, k - 1:k + 2] = [np.pi - 0.01, -np.pi + 0.01, -np.pi + 0.03]
    assert log_dynamics(flip, 0, k, veh)[2] == pytest.approx(0.04 / 0.2)


@pytest.mark.parametrize("step", [20, 70, 140])
def test_both_entry_points_give_identical_features(step: int) -> None:
    scn = curvy_scene()
    init, inp = sim_input_from_log(scn, "a0", step)
    from_log = features_from_scenario(scn, "a0", step)
    from_sim = features_from_sim(init, inp)
    assert_same_features(from_log, from_sim)
    if step == 70:  # entering the lane change: the dynamics channels are exercised, not zeros
        assert abs(from_log.ego_state[5]) > 0.02 and abs(from_log.ego_state[6]) > 0.005
    assert from_sim.ego_future_valid.sum() == 0 and from_log.ego_future_valid.sum() == min(80, 170 - step)


def test_entry_points_agree_on_the_simulators_own_input() -> None:
    """The PlannerInput the simulator builds at its first step (a straight, slip-free road)."""
    scn = road_scenario([(20.0, 0.0, 0.0, 8.0), (45.0, 0.0, 0.0, 6.0), (10.0, 3.5, 0.0, 9.0)],
                        lights={"L0_0": LightState.RED})
    world = SimWorld(scn)
    world = SimWorld(scn, replace(world.cfg, vehicle=subject_vehicle(4.5, 2.0)))  # the tracks' box size
    state = world.initial_state()
    inp = history_input(world, [state], [world.observe(state)])
    from_sim = features_from_sim(world.initialization(), inp)
    assert_same_features(features_from_scenario(scn, "a0", scn.current_step), from_sim)
    assert from_sim.agent_valid[:, -1].sum() == 2 and int(from_sim.light_ahead) == LightState.RED


# ------------------------------------------------------------------ contents

def test_agents_lanes_reference_lines_and_labels() -> None:
    scn = curvy_scene()
    f = features_from_scenario(scn, "a0", 20)
    # agents: nearest first, types kept, all observed now
    assert f.agent_valid[:3, -1].all() and not f.agent_valid[3:].any()
    d = np.hypot(f.agent_history[:3, -1, 0], f.agent_history[:3, -1, 1])
    assert (np.diff(d) >= 0).all()
    assert sorted(f.agent_type[:3].tolist()) == sorted([AgentType.VEHICLE, AgentType.CYCLIST, AgentType.PEDESTRIAN])
    # reference lines: the route lane and its left neighbour, 1 m spacing from the subject's projection
    assert f.ref_valid.sum() == 2
    spacing = np.linalg.norm(np.diff(f.ref_points[0][f.ref_point_valid[0]], axis=0), axis=-1)
    np.testing.assert_allclose(spacing, 1.0, atol=1e-4)
    assert abs(f.ref_points[0, 0, 1]) < 0.1 and f.ref_point_valid[0].sum() == 120
    assert abs(abs(f.ref_points[1, 0, 1]) - 3.5) < 0.1
    np.testing.assert_allclose(f.ref_speed_limit[f.ref_point_valid], 15.0)
    # lanes: on-route flags, lights, speed limits
    assert f.lane_valid.any() and (f.lane_on_route[f.lane_valid]).all()  # every lane is a route lane or neighbour
    assert (f.lane_has_speed_limit[f.lane_valid]).all()
    # L0_1 (red) starts 69 m ahead at step 20: beyond the 50 m look-ahead; 45 m ahead at step 60
    assert int(f.light_ahead) == LightState.UNKNOWN
    assert int(features_from_scenario(scn, "a0", 60).light_ahead) == LightState.RED
    assert f.adjacent_lanes.tolist() == [True, False]  # on the right lane: a left neighbour only
    assert bool(f.lane_change_soon) is False  # the lane change happens ~6 s later
    assert bool(features_from_scenario(scn, "a0", 50).lane_change_soon) is True


def test_zero_agents_zero_lanes_no_route_have_defined_masks() -> None:
    cfg = FeatureConfig()
    alone = log_of(tracks([straight(0, 0, 5.0)]), lane_map=LaneMap(lanes={}), ego_id="a0")
    f = features_from_scenario(alone, "a0", 30)
    f.validate(cfg)
    assert not f.agent_valid.any() and not f.agent_future_valid.any() and not f.lane_valid.any()
    assert not f.ref_valid.any() and not f.ref_point_valid.any() and not f.crosswalk_valid.any()
    assert (f.agent_history == 0).all() and (f.lane_points == 0).all()
    assert int(f.light_ahead) == LightState.UNKNOWN and f.adjacent_lanes.tolist() == [False, False]
    assert (f.lane_light == LightState.UNKNOWN).all()
    on_road = log_of(tracks([straight(20, 0, 5.0)]), ego_id="a0")
    g = features_from_scenario(on_road, "a0", 30, route=())
    assert g.lane_valid.any() and not g.lane_on_route.any() and not g.ref_valid.any()
    # early steps: the history before the log is padded invalid
    h = features_from_scenario(on_road, "a0", 5, route=())
    assert h.ego_history_valid.tolist() == [False] * 15 + [True] * 6
    assert (h.ego_history[:15] == 0).all()
    batch = collate([f, g, h])
    assert batch.batch_size == 3 and tuple(batch.lane_points.shape) == (3, cfg.num_lanes, 3, cfg.lane_points, 2)


def test_crosswalks_are_resampled_rings() -> None:
    base = log_of(tracks([straight(20, 0, 5.0)]), ego_id="a0")
    cw = np.array([[40.0, -5.0], [44.0, -5.0], [44.0, 5.0], [40.0, 5.0]])
    scn = replace(base, map=replace(base.map, crosswalks=(cw, cw + np.array([500.0, 0.0]))))
    f = features_from_scenario(scn, "a0", 20)
    assert f.crosswalk_valid.tolist() == [True] + [False] * 5  # the far one is outside the radius
    ring = f.crosswalk_points[0]
    np.testing.assert_allclose(ring[0], ring[-1], atol=1e-5)  # closed
    x0 = 20 + 5 * 2.0
    assert ring[:, 0].min() == pytest.approx(40 - x0, abs=1e-4) and ring[:, 1].max() == pytest.approx(5.0, abs=1e-4)


# ------------------------------------------------------------------ bad input

def test_bad_input_names_the_problem() -> None:
    scn = curvy_scene()
    with pytest.raises(DataError, match="subject_id"):
        snapshot_from_scenario(scn, "nobody", 20)
    with pytest.raises(DataError, match="step"):
        snapshot_from_scenario(scn, "a0", 500)
    hidden = replace(scn, tracks=replace(scn.tracks, valid=scn.tracks.valid.copy()))
    hidden.tracks.valid[0, 30] = False
    with pytest.raises(DataError, match="not observed"):
        snapshot_from_scenario(hidden, "a0", 30)
    with pytest.raises(DataError, match="route"):
        snapshot_from_scenario(scn, "a0", 20, route=("L0_0", "no_such_lane"))
    init, inp = sim_input_from_log(scn, "a0", 40)
    short = replace(inp, agents=inp.agents.slice_time(0, 5))
    with pytest.raises(DataError, match=r"agents\.num_steps"):
        snapshot_from_sim(init, short)
    with pytest.raises(DataError, match="ego_history"):
        snapshot_from_sim(init, replace(inp, ego_history=inp.ego_history.select(slice(0, 0))))
    snap = snapshot_from_sim(init, inp)
    with pytest.raises(DataError, match="dynamics"):
        replace(snap, dynamics=np.zeros(3)).validate()


def test_build_features_validates_against_a_custom_config() -> None:
    cfg = FeatureConfig(num_agents=2, history_steps=11, future_steps=30, num_lanes=5, lane_points=7, num_ref_lines=2,
                        ref_points=40)
    f = build_features(snapshot_from_scenario(curvy_scene(), "a0", 60), cfg)
    f.validate(cfg)
    assert f.agent_history.shape == (2, 11, 7) and f.ego_future.shape == (30, 4) and f.ref_points.shape == (2, 40, 2)
    assert f.agent_valid[:, -1].all()
