"""The SIL's success rule (``diffplan.deploy.sil.outcome``) on logs of the in-process closed loop."""

from __future__ import annotations

import numpy as np

from diffplan.deploy.sil import SUCCESS_PROGRESS, outcome
from diffplan.deploy.world_node import END_COLLISION, END_COMPLETED
from diffplan.planning.interface import Planner, PlannerInitialization, PlannerInput, Trajectory
from diffplan.planning.log_replay import LogReplayPlanner
from diffplan.scenario.datatypes import FUTURE_STEPS, Scenario
from diffplan.sim.simulator import SimConfig, run_scenario
from tests.scenes import road_scenario


def free_road() -> Scenario:
    """The ego at 10 m/s, a lead car 60 m ahead at the same speed."""
    return road_scenario([(0, 0, 0, 10.0), (60, 0, 0, 10.0)])


class StandStill(Planner):
    """Plans to stay where the ego is (after braking to a stop)."""

    name = "stand-still"

    def initialize(self, init: PlannerInitialization) -> None:
        pass

    def compute_trajectory(self, inp: PlannerInput) -> Trajectory:
        e = inp.ego_now
        pose = np.array([e.x[0], e.y[0], e.heading[0]])
        return Trajectory(poses=np.tile(pose, (FUTURE_STEPS, 1)), speeds=np.zeros(FUTURE_STEPS))


def test_the_expert_driving_its_log_succeeds_unless_the_episode_ended_in_a_collision() -> None:
    scn = free_road()
    log = run_scenario(scn, LogReplayPlanner(scn), SimConfig(mode="reactive", steps=80, controller="perfect")).log
    done = outcome(log, END_COMPLETED)
    assert done.success and not done.collided and not done.at_fault and not done.stuck
    assert done.progress_ratio == 1.0
    assert done.traversal_s is not None and 0.0 < done.traversal_s <= 8.0
    hit = outcome(log, END_COLLISION)
    assert not hit.success and hit.collided and hit.traversal_s is None
    assert hit.score == done.score  # the end only enters the verdict, not nuPlan's score


def test_an_ego_that_stops_while_the_expert_drives_on_is_stuck_and_fails() -> None:
    scn = free_road()
    log = run_scenario(scn, StandStill(), SimConfig(mode="reactive", steps=80)).log
    o = outcome(log, END_COMPLETED)
    assert o.stuck and not o.success
    assert o.progress_ratio < SUCCESS_PROGRESS
