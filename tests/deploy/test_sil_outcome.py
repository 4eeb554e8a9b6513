"""The SIL's success rule (``diffplan.deploy.sil.outcome``) on logs of the in-process closed loop."""

from __future__ import annotations

from diffplan.deploy.sil import SUCCESS_PROGRESS, outcome
from diffplan.deploy.world_node import END_COLLISION, END_COMPLETED
from diffplan.planning.log_replay import LogReplayPlanner
from diffplan.scenario.datatypes import Scenario
from diffplan.sim.simulator import SimConfig, run_scenario
from tests.scenes import StandStill, road_scenario


def free_road() -> Scenario:
    """The ego at 10 m/s, a lead car 60 m ahead at the same speed."""
    return road_scenario([(0, 0, 0, 10.0), (60, 0, 0, 10.0)])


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
    assert outcome(log) == done  # no end given: a log without contact ran its course


def test_an_ego_that_stops_while_the_expert_drives_on_is_stuck_and_fails() -> None:
    scn = free_road()
    log = run_scenario(scn, StandStill(), SimConfig(mode="reactive", steps=80)).log
    o = outcome(log, END_COMPLETED)
    assert o.stuck and not o.success
    assert o.progress_ratio < SUCCESS_PROGRESS
