"""The closed loop at a deployment's timing: replanning every few steps, plans driving late."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from diffplan.planning.interface import Planner, PlannerInitialization, PlannerInput, Trajectory
from diffplan.scenario.datatypes import Scenario
from diffplan.sim.simulator import SimConfig, run_scenario
from diffplan.sim.timing import PlanSchedule, ReplanTiming, shift_trajectory
from tests.scenes import road_scenario

K = 80


class Marked(Planner):
    """Drives straight on at the current speed; ``speeds[n]`` = the planning iteration + n / 1000,
    so each executed step says which plan it came from and how far that plan was shifted."""

    name = "marked"

    def __init__(self, poses: int = K) -> None:
        self.poses = poses
        self.calls: list[int] = []

    def initialize(self, init: PlannerInitialization) -> None:
        self.calls = []

    def compute_trajectory(self, inp: PlannerInput) -> Trajectory:
        self.calls.append(inp.iteration)
        e = inp.ego_now
        x, y, h, v = float(e.x[0]), float(e.y[0]), float(e.heading[0]), float(e.vx[0])
        t = np.arange(1, self.poses + 1) * 0.1
        poses = np.stack([x + v * t * np.cos(h), y + v * t * np.sin(h), np.full_like(t, h)], axis=-1)
        return Trajectory(poses=poses, speeds=inp.iteration + np.arange(self.poses) / 1000,
                          start_pose=np.array([x, y, h]))


def scene() -> Scenario:
    return road_scenario([(0, 0, 0, 10.0), (200, 3.5, 0, 10.0)])


@pytest.mark.parametrize("period,latency", [(1, 0), (2, 0), (2, 2), (3, 2), (2, 5)])
def test_each_step_drives_the_newest_plan_whose_latency_has_passed_shifted_to_that_step(period: int,
                                                                                       latency: int) -> None:
    planner = Marked()
    run = run_scenario(scene(), planner, SimConfig(steps=30, timing=ReplanTiming(period, latency)))
    assert not run.failure
    assert planner.calls == list(range(0, 30, period))
    assert len(run.planner_ms) == len(planner.calls) and len(run.plans) == 30
    for j, plan in enumerate(run.plans):
        # by hand: plans made at 0, p, 2p, ...; the one from i drives from i + latency on (the first at once)
        expected_i = max([0] + [i for i in range(0, j + 1, period) if i + latency <= j])
        assert plan.speeds is not None
        made_at, shift = int(np.rint(plan.speeds[0])), int(np.rint((plan.speeds[0] % 1) * 1000))
        assert (made_at, shift) == (expected_i, j - expected_i), j
        assert len(plan.poses) == K - shift
        assert (plan.start_pose is not None) == (shift == 0)  # a shifted plan starts at the ego


def test_nuplans_timing_calls_the_planner_every_step_and_drives_its_plan_unchanged() -> None:
    class Keep(Marked):
        def __init__(self) -> None:
            super().__init__()
            self.made: list[Trajectory] = []

        def compute_trajectory(self, inp: PlannerInput) -> Trajectory:
            self.made.append(super().compute_trajectory(inp))
            return self.made[-1]

    planner = Keep()
    run = run_scenario(scene(), planner, SimConfig(steps=20))
    assert SimConfig().timing.is_default
    assert all(a is b for a, b in zip(run.plans, planner.made, strict=True))


def test_a_plan_that_runs_out_before_the_next_one_drives_ends_the_run_with_the_reason() -> None:
    run = run_scenario(scene(), Marked(poses=12), SimConfig(steps=30, timing=ReplanTiming(2, 2)))
    # the plan of step 0 drives steps 0-3 (the one of step 2 drives from 4): 12 - 3 < 10 poses at step 3
    assert len(run.plans) == 3 and run.failure.startswith("the plan made at t=0.0 s ran out at t=0.3 s")
    assert "replanning every 0.2 s, plans driving 0.2 s after their input" in run.failure


def test_shift_keeps_the_candidates_and_drops_what_was_timed_to_the_planning_step() -> None:
    poses = np.stack([np.arange(20.0), np.zeros(20), np.zeros(20)], -1)
    traj = Trajectory(poses=poses, speeds=np.arange(20.0), start_pose=np.zeros(3), candidates=poses[None],
                      predictions=object(), semantic=object())  # type: ignore[arg-type]
    assert shift_trajectory(traj, 4, 4) is traj
    part = shift_trajectory(traj, 4, 7)
    assert part is not None and part.poses[0, 0] == 3.0 and part.speeds is not None and part.speeds[0] == 3.0
    assert part.start_pose is None and part.predictions is None and part.semantic is None
    assert part.candidates is traj.candidates
    assert shift_trajectory(traj, 4, 14) is not None and shift_trajectory(traj, 4, 15) is None  # 10 poses left
    assert shift_trajectory(traj, 4, 3) is None  # a plan from a later step


def test_timing_of_a_deployment() -> None:
    # the world node's latency runs from a state's publication, right after the tick that made it,
    # to the tick that first drives the plan: just under one tick drives the plan from its own step
    assert ReplanTiming.of_deployment(10.0, 5.0, 0.095) == ReplanTiming(2, 0)
    assert ReplanTiming.of_deployment(10.0, 5.0, 0.195) == ReplanTiming(2, 1)
    assert ReplanTiming.of_deployment(10.0, 5.0, 0.2) == ReplanTiming(2, 1)
    assert ReplanTiming.of_deployment(10.0, 5.0, 0.278) == ReplanTiming(2, 2)
    assert ReplanTiming.of_deployment(10.0, 10.0, 0.0) == ReplanTiming()
    with pytest.raises(ValueError, match="latency_s nan"):
        ReplanTiming.of_deployment(10.0, 5.0, float("nan"))


@pytest.mark.parametrize("kw,match", [({"period_steps": 0}, "period_steps must be >= 1, got 0"),
                                      ({"latency_steps": -1}, "latency_steps must be >= 0, got -1"),
                                      ({"period_steps": 1.5}, "period_steps must be an integer, got 1.5")])
def test_bad_timings_are_refused_with_the_field(kw: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        ReplanTiming(**kw)


def test_evaluate_at_the_sils_timing_records_it_and_refuses_a_bad_one(tmp_path: Path) -> None:
    from tests.features.hand_scenes import log_of, straight, tracks, write_sumo_recording

    write_sumo_recording(log_of(tracks([straight(0, 0, 8.0)])), tmp_path / "data", "rec")

    def evaluate(*extra: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run([sys.executable, "-m", "diffplan.cli", "evaluate", "--planner", "idm", "--data",
                               str(tmp_path / "data"), "--animate", "0", "--no-rollouts", *extra],
                              capture_output=True, text=True, timeout=300)

    bad = evaluate("--replan-every", "0", "-o", str(tmp_path / "bad"))
    assert bad.returncode == 2 and "Traceback" not in bad.stderr
    assert "--replan-every / --plan-latency: ReplanTiming.period_steps must be >= 1, got 0" in bad.stderr
    assert not (tmp_path / "bad").exists()
    ok = evaluate("--replan-every", "2", "--plan-latency", "2", "-o", str(tmp_path / "o"))
    assert ok.returncode == 0, ok.stderr
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert s["timing"] == {"period_steps": 2, "latency_steps": 2} and s["num_scenarios"] >= 1
    assert "replanning every 0.2 s" in ok.stdout


def marks(run_plans: tuple[Trajectory, ...]) -> list[tuple[int, int]]:
    """(the step each executed plan was made at, how far it was shifted), per step (see ``Marked``)."""
    out = []
    for plan in run_plans:
        assert plan.speeds is not None
        out.append((int(np.rint(plan.speeds[0])), int(np.rint((plan.speeds[0] % 1) * 1000))))
    return out


def test_a_recorded_schedule_replays_each_plan_from_its_own_step_and_goes_on_at_its_rate() -> None:
    # a deployed episode's record: plans from steps 0, 2, 3 (replaced by 5's before it drove), 5 and 8,
    # driving from 0, 3, -, 5 and 10; past step 8 the rate and median latency: every 2 steps, 1 late
    sched = PlanSchedule(((0, 0), (2, 3), (3, None), (5, 5), (8, 10)), then=ReplanTiming(2, 1))
    planner = Marked()
    run = run_scenario(scene(), planner, SimConfig(steps=16, timing=sched))
    assert not run.failure
    assert planner.calls == [0, 2, 3, 5, 8, 10, 12, 14]  # the plan of step 3 is made, though it never drives
    # by hand: step j drives the newest plan whose drive step is <= j, shifted by j - its step
    made_for = [0, 0, 0, 2, 2, 5, 5, 5, 5, 5, 8, 10, 10, 12, 12, 14]
    assert marks(run.plans) == [(i, j - i) for j, i in enumerate(made_for)]
    assert "5 plans to t=0.8 s, driving 0.0-0.2 s after their input" in sched.describe()


def test_a_regular_record_runs_exactly_as_its_regular_timing() -> None:
    regular = ReplanTiming(2, 1)
    record = [[i, 0 if i == 0 else i + 1] for i in range(0, 20, 2)]
    runs = [run_scenario(scene(), Marked(), SimConfig(steps=30, timing=t))
            for t in (regular, PlanSchedule.from_record(record, then=regular))]
    assert marks(runs[0].plans) == marks(runs[1].plans)
    assert np.array_equal(runs[0].log.ego.x, runs[1].log.ego.x)  # the same code path: bit for bit


def test_the_world_nodes_record_becomes_a_schedule() -> None:
    # step 0 is republished until the first plan comes: two plans from it, the second drove
    sched = PlanSchedule.from_record([[0, -1], [0, 0], [2, 3], [4, -1], [6, 6]], then=ReplanTiming(2, 0))
    assert sched.plans == ((0, 0), (2, 3), (4, None), (6, 6)) and sched.delays() == [0, 1, 0]
    assert sched.replans_at(4) and not sched.replans_at(5) and sched.replans_at(8) and not sched.replans_at(9)
    assert sched.drives_from(4) is None and sched.drives_from(8) == 8
    with pytest.raises(ValueError, match=r"record entry \[3\]: expected \[input step, first step driven\]"):
        PlanSchedule.from_record([[0, 0], [3]])


@pytest.mark.parametrize("plans,match", [
    ((), "must start with the plan of step 0 driving at once"),
    (((0, 1),), "must start with the plan of step 0 driving at once"),
    (((0, 0), (3, 4), (2, 5)), "strictly increasing; got 2 after 3"),
    (((0, 0), (3, 2)), "the plan made at step 3 first drove at 2"),
    (((0, 0), (2, 4), (3, 4)), "the plan made at step 3 first drove at 4; it must be an integer >= 3 and after "
                               "the previous plan's 4"),
])
def test_bad_schedules_are_refused_with_the_plan(plans: tuple, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        PlanSchedule(plans)
