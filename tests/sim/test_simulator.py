"""The simulator: determinism, planner failures, reactive IDM agents, red lights."""

from __future__ import annotations

import numpy as np
import pytest

from diffplan.planning.idm_planner import IDMPlanner
from diffplan.planning.interface import Planner, PlannerInitialization, PlannerInput, Trajectory
from diffplan.planning.log_replay import LogReplayPlanner
from diffplan.scenario.datatypes import LightState
from diffplan.sim.simulator import SimConfig, run_scenario
from tests.scenes import StandStill, road_scenario


class Broken(Planner):
    name = "broken"

    def __init__(self, mode: str) -> None:
        self.mode = mode

    def initialize(self, init: PlannerInitialization) -> None:
        pass

    def compute_trajectory(self, inp: PlannerInput) -> Trajectory:
        if inp.iteration == 5 and self.mode == "raise":
            raise ValueError("boom")
        poses = np.zeros((80, 3)) if self.mode != "short" else np.zeros((3, 3))
        if self.mode == "nan" and inp.iteration == 5:
            poses[0, 0] = np.nan
        e = inp.ego_now
        poses[:, 0] += e.x[0]
        return Trajectory(poses=poses)


def test_log_replay_follows_the_log_and_run_is_deterministic() -> None:
    scn = road_scenario([(0, 0, 0, 10.0), (60, 3.5, 0, 10.0)])
    a = run_scenario(scn, LogReplayPlanner(scn))
    b = run_scenario(scn, LogReplayPlanner(scn))
    assert a.failure == "" and len(a.log.ego) == 151
    np.testing.assert_array_equal(a.log.ego.x, b.log.ego.x)
    expert = a.log.expert()
    assert np.abs(a.log.ego.x - expert.x).max() < 0.3
    assert np.abs(a.log.ego.y - expert.y).max() < 1e-6


def test_planner_failures_are_recorded_not_raised() -> None:
    scn = road_scenario([(0, 0, 0, 10.0)])
    for mode, text in (("raise", "raised ValueError"), ("nan", "non-finite"), ("short", "needs >=")):
        r = run_scenario(scn, Broken(mode))
        assert text in r.failure
        assert len(r.log.ego) == len(r.log.timestamps) < 151


def test_reactive_agent_stops_behind_a_standing_ego() -> None:
    # ego stands at x = 20 m; an agent 60 m behind at 10 m/s must stop behind it
    scn = road_scenario([(20, 0, 0, 0.0), (-60, 0, 0, 10.0)])
    r = run_scenario(scn, StandStill(), SimConfig(mode="reactive"))
    ego_rear = r.log.ego.x - 1.127
    agent_front = r.log.agents.x[0] + 4.5 / 2
    gap = ego_rear - agent_front
    assert gap.min() > 0.5  # IDM min gap 1 m, never a collision
    assert r.log.agents.vx[0, -1] < 0.1
    # in non-reactive mode the same agent replays the log and drives through the ego
    r = run_scenario(scn, StandStill(), SimConfig(mode="nonreactive"))
    assert (r.log.ego.x - 1.127 - (r.log.agents.x[0] + 2.25)).min() < 0


def test_reactive_agent_stops_at_red_light() -> None:
    scn = road_scenario([(180, 3.5, 0, 0.0), (100, 0, 0, 10.0)], lights={"L0_2": LightState.RED},
                        route=("L1_0", "L1_1", "L1_2", "L1_3"))
    r = run_scenario(scn, StandStill(), SimConfig(mode="reactive"))
    front = r.log.agents.x[0] + 2.25
    assert front.max() <= 200.0 + 0.5  # lane L0_2 starts at x = 200
    assert r.log.agents.vx[0, -1] < 0.5


def test_idm_planner_follows_a_slower_lead_without_collision() -> None:
    scn = road_scenario([(0, 0, 0, 10.0), (40, 0, 0, 5.0)])
    r = run_scenario(scn, IDMPlanner())
    gap = r.log.agents.x[0] - 2.25 - (r.log.ego.x + 4.049)
    assert r.failure == ""
    assert gap.min() > 1.0
    assert abs(r.log.ego.vx[-1] - 5.0) < 1.0


def test_the_ego_is_simulated_with_its_logged_box() -> None:
    from dataclasses import replace

    from diffplan.geometry import box_corners
    from diffplan.sim.datatypes import VehicleParameters

    scn = road_scenario([(0, 0, 0, 10.0), (60, 3.5, 0, 10.0)])
    tr = scn.tracks
    length, width = np.array(tr.length, copy=True), np.array(tr.width, copy=True)
    length[0], width[0] = 4.0, 1.8  # a small car, not nuPlan's 5.18 x 2.30 m Pacifica
    scn = replace(scn, tracks=replace(tr, length=length, width=width))
    run = run_scenario(scn, LogReplayPlanner(scn))
    v = run.log.vehicle
    assert (v.length, v.width) == pytest.approx((4.0, 1.8))
    assert v.wheelbase == pytest.approx(VehicleParameters().wheelbase * 4.0 / VehicleParameters().length)
    # at the start the simulated box is the logged box
    c = scn.current_step
    logged = box_corners(tr.x[0, c], tr.y[0, c], tr.heading[0, c], np.float64(4.0), np.float64(1.8))
    np.testing.assert_allclose(np.sort(run.log.ego.corners(v)[0], axis=0), np.sort(logged, axis=0), atol=1e-6)
    # "config" keeps the configured vehicle
    fixed = run_scenario(scn, LogReplayPlanner(scn), SimConfig(ego_size="config"))
    assert fixed.log.vehicle == VehicleParameters()


def test_log_replay_replays_the_logged_box_of_the_simulated_vehicle() -> None:
    from dataclasses import replace

    scn = road_scenario([(0, 0, 0, 10.0), (60, 3.5, 0, 10.0)])
    tr = scn.tracks
    length = np.array(tr.length, copy=True)
    length[0] = 4.0
    scn = replace(scn, tracks=replace(tr, length=length))
    run = run_scenario(scn, LogReplayPlanner(scn))
    # the box centre of the replayed ego stays on the logged centre (a Pacifica-based replay of a
    # 4 m car is off by 2 cm here)
    centre = run.log.ego.center(run.log.vehicle)
    logged_x = tr.x[0, scn.current_step:scn.current_step + len(centre)]
    assert np.abs(centre[:, 0] - logged_x).max() < 1e-6


def _creep_then_pull_away(seed: int = 0):
    """A drone-style log: the ego creeps at 0.1 m/s for 8 s with +-0.03 rad of heading noise (a
    tracked box at a standstill), then pulls away straight at 2 m/s^2."""
    from dataclasses import replace

    scn = road_scenario([(0, 0, 0, 0.0), (60, 3.5, 0, 10.0)])
    tr = scn.tracks
    t = np.arange(tr.num_steps) * 0.1
    t_go = 10.0  # the current step is at 2 s: 8 s of creeping in the run
    speed = np.where(t < t_go, 0.1, 0.1 + 2.0 * (t - t_go))
    x, vx, heading = (np.array(a, dtype=np.float64, copy=True) for a in (tr.x, tr.vx, tr.heading))
    x[0] = np.concatenate([[0.0], np.cumsum(speed[:-1] * 0.1)])
    vx[0] = speed
    noise = np.random.default_rng(seed).uniform(-0.03, 0.03, tr.num_steps)
    heading[0] = np.where(t < t_go, noise, 0.0)
    return replace(scn, tracks=replace(tr, x=x, vx=vx, heading=heading))


def test_a_logged_standstill_does_not_start_the_ego_at_full_lock() -> None:
    from diffplan.sim.datatypes import EgoStates, VehicleParameters

    scn = _creep_then_pull_away()
    e = EgoStates.from_track(scn.tracks, 0, VehicleParameters())
    c = scn.current_step
    # the heading noise is no curvature: a creeping car's wheels are straight
    assert np.abs(e.steering_angle[c:c + 70]).max() == 0.0
    # while a steady circle of radius 20 m gives the bicycle's angle arctan(L / R)
    steps = 100
    th = np.arange(steps) * 0.1 * 5.0 / 20.0
    from diffplan.scenario.datatypes import AgentTracks

    circle = AgentTracks(ids=np.array(["a"]), types=np.zeros(1, np.int8), x=20 * np.sin(th)[None],
                         y=(20 - 20 * np.cos(th))[None], heading=th[None], vx=(5 * np.cos(th))[None],
                         vy=(5 * np.sin(th))[None], length=np.full((1, steps), 4.5),
                         width=np.full((1, steps), 2.0), valid=np.ones((1, steps), bool))
    v = VehicleParameters()
    steer = EgoStates.from_track(circle, 0, v).steering_angle
    np.testing.assert_allclose(steer[10:-10], np.arctan(v.wheelbase / 20.0), rtol=2e-2)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_log_replay_through_the_lqr_stays_on_a_noisy_creeping_log(seed: int) -> None:
    # Before the fixes the tracker started at full lock (yaw-rate noise / lateral axle speed) and
    # only followed the log's curvature from its own pose: the car turned round when it pulled away.
    scn = _creep_then_pull_away(seed)
    run = run_scenario(scn, LogReplayPlanner(scn))
    expert = run.log.expert()
    assert np.abs(run.log.ego.y - expert.y).max() < 0.3
    assert np.abs(run.log.ego.heading).max() < 0.1
