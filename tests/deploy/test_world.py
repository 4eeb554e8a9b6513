"""World-node rules without processes: trajectory shifting, the brake fallback, contact, rollouts,
and scenarios found by reference exactly as the evaluator extracts them."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from diffplan.deploy.config import ScenarioLibrary, ScenarioRef
from diffplan.deploy.world_node import brake_trajectory, ego_collides, load_rollout, save_rollout, shift_trajectory
from diffplan.errors import DataError
from diffplan.evaluation.scenarios import load_scenarios
from diffplan.metrics import score_log
from diffplan.planning.idm_planner import IDMPlanner
from diffplan.planning.interface import Trajectory
from diffplan.scenario.io import save_scenario
from diffplan.sim.controller import BicycleState
from diffplan.sim.simulator import SimConfig, SimWorld, run_scenario
from tests.deploy.conftest import free_road


def ego_at(x: float, y: float, heading: float, v: float) -> BicycleState:
    z = np.zeros(1)
    return BicycleState(x=np.array([x]), y=np.array([y]), heading=np.array([heading]), v=np.array([v]), accel=z,
                        steering=z, steering_rate=z, yaw_rate=z, yaw_accel=z)


def test_a_held_plan_is_tracked_from_the_current_iteration() -> None:
    poses = np.stack([np.arange(1, 81.0), np.zeros(80), np.zeros(80)], axis=-1)
    traj = Trajectory(poses=poses, speeds=np.arange(80.0))
    part = shift_trajectory(traj, planned_at=5, now=7)
    assert part is not None and part.speeds is not None
    assert part.poses[0, 0] == 3.0 and len(part.poses) == 78 and part.speeds[0] == 2.0
    assert shift_trajectory(traj, 5, 75) is not None  # 10 poses left: still enough for the tracker
    assert shift_trajectory(traj, 5, 76) is None
    assert shift_trajectory(traj, 5, 4) is None  # a plan from the future is never used


def test_fallback_brakes_at_the_set_deceleration_to_a_stop() -> None:
    traj = brake_trajectory(ego_at(10.0, 5.0, 0.0, 10.0), None, decel=2.5)
    assert traj.speeds is not None
    t = np.arange(1, 81) * 0.1
    assert np.allclose(traj.speeds, np.maximum(10.0 - 2.5 * t, 0.0))
    assert np.isclose(traj.poses[9, 0], 10.0 + 10.0 * 1.0 - 0.5 * 2.5 * 1.0)  # 8.75 m after 1 s
    assert np.isclose(traj.poses[-1, 0], 10.0 + 10.0**2 / (2 * 2.5))  # stops after v^2 / 2a = 20 m
    assert np.allclose(traj.poses[:, 1], 5.0) and np.allclose(traj.poses[:, 2], 0.0)


def test_fallback_follows_the_rest_of_the_last_plan() -> None:
    # the rest of a plan: 5 m east, then north; braking from 5 m/s at 1 m/s^2 covers 12.5 m
    path = np.array([[5.0, 0.0, 0.0], [5.0, 5.0, np.pi / 2], [5.0, 10.0, np.pi / 2]])
    traj = brake_trajectory(ego_at(0.0, 0.0, 0.0, 5.0), path, decel=1.0)
    end = traj.poses[-1]
    assert np.allclose(end[:2], [5.0, 7.5]) and np.isclose(end[2], np.pi / 2)
    still = brake_trajectory(ego_at(1.0, 2.0, 0.3, 0.0), path, decel=1.0)
    assert np.allclose(still.poses[:, :2], [1.0, 2.0]) and np.allclose(still.poses[:, 2], 0.3)


def test_contact_of_the_ego_box_with_an_agent() -> None:
    world = SimWorld(free_road(), SimConfig(mode="reactive"))
    state = world.initial_state()
    agents = world.observe(state)  # the lead car 60 m ahead
    assert ego_collides(state, agents, world) is None
    ego_centre_x = float(state.ego.x[0]) + world.cfg.vehicle.rear_axle_to_center
    touching = replace(agents, x=np.full_like(agents.x, ego_centre_x + 4.5))  # 2.59 + 2.25 > 4.5 m apart
    assert ego_collides(state, touching, world) == "a1"
    clear = replace(agents, x=np.full_like(agents.x, ego_centre_x + 5.0))
    assert ego_collides(state, clear, world) is None


def test_rollout_archive_round_trip_scores_the_same(tmp_path: Path) -> None:
    scn = free_road()
    run = run_scenario(scn, IDMPlanner(), SimConfig(mode="reactive", steps=30))
    path = save_rollout(run.log, tmp_path / "r.npz")
    back = load_rollout(path, scn)
    for f in ("x", "y", "heading", "vx", "ax", "yaw_rate", "steering_angle"):
        assert np.array_equal(getattr(back.ego, f), getattr(run.log.ego, f))
    assert np.array_equal(back.agents.x, run.log.agents.x) and list(back.agents.ids) == list(run.log.agents.ids)
    assert score_log(back).score == score_log(run.log).score
    with pytest.raises(DataError, match="rollout is not of scenario"):
        load_rollout(path, replace(scn, id="other"))
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(DataError, match="not a readable rollout"):
        load_rollout(tmp_path / "bad.npz", scn)


@pytest.fixture(scope="module")
def sumo_data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from diffplan.scenario import sumo_gen

    out = tmp_path_factory.mktemp("sumo")
    sumo_gen.generate("cross", out, minutes=1.0, seed=0)
    return out


def test_library_cuts_the_same_scenarios_as_the_evaluator(sumo_data: Path) -> None:
    expected = load_scenarios([sumo_data], progress=False)
    lib = ScenarioLibrary()
    for want in (expected[0], expected[len(expected) // 2], expected[-1]):
        got = lib.get(ScenarioRef(want.id, (str(sumo_data),)))
        assert (got.id, got.route, got.current_step, got.metadata) == (want.id, want.route, want.current_step,
                                                                       want.metadata)
        assert list(got.tracks.ids) == list(want.tracks.ids) and np.array_equal(got.tracks.x, want.tracks.x)
        assert list(got.map.lanes) == list(want.map.lanes)
        assert np.array_equal(got.traffic_lights.states, want.traffic_lights.states)
    with pytest.raises(DataError, match="no closed-loop scenario with this id") as info:
        lib.get(ScenarioRef("cross_s0-nobody-00000", (str(sumo_data),)))
    assert info.value.value == "cross_s0-nobody-00000"


def test_library_reads_a_native_scenario_archive(tmp_path: Path) -> None:
    path = save_scenario(free_road(), tmp_path / "road.npz")
    got = ScenarioLibrary().get(ScenarioRef("road", (str(path),)))
    assert got.id == "road" and np.array_equal(got.tracks.x, free_road().tracks.x)
