"""PLUTO's rule-based post-processing of the learned planner (``post=pdm``): the choice on hand-made
candidates, the score formula, the option, and closed loop through the evaluator."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from diffplan.errors import DiffplanError
from diffplan.evaluation.planners import PlannerSpec, build_planner
from diffplan.evaluation.runner import evaluate
from diffplan.features.batch import PlanningBatch
from diffplan.geometry import wrap_angle
from diffplan.model.planner_model import INVALID_SCORE, PlannerModel, PlannerOutput
from diffplan.planning.interface import PlannerInput, Trajectory
from diffplan.planning.learned import LearnedPlanner, subject_to_world
from diffplan.planning.post_pdm import (
    REF_FREE,
    REFINED,
    Candidates,
    PostConfig,
    candidate_plans,
    combine,
    limit_acceleration,
    top_candidates,
)
from diffplan.scenario.datatypes import Scenario
from diffplan.sim.simulator import SimConfig, SimWorld, history_input, run_scenario
from tests.learned_run import CFG, untrained_run
from tests.scenes import road_scenario

T = CFG.features.future_steps
TIME = np.arange(1, T + 1) * 0.1
V0 = 8.0


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A RUN directory as training leaves it (untrained weights)."""
    return untrained_run(tmp_path_factory.mktemp("run"))


def plan(x: np.ndarray, y: np.ndarray | None = None) -> np.ndarray:
    """A subject-frame plan (T, 4) through box-centre positions x (T,), y (T,) (heading and speed
    from the differences; the box centre is at the origin now)."""
    y = np.zeros_like(x) if y is None else y
    xy = np.stack([x, y], axis=-1)
    d = np.diff(np.concatenate([[[0.0, 0.0]], xy]), axis=0)
    return np.column_stack([xy, np.arctan2(d[:, 1], d[:, 0]), np.linalg.norm(d, axis=-1) / 0.1])


CRUISE = plan(V0 * TIME)  # keeps 8 m/s straight ahead
DECEL = V0**2 / (2 * 15.0)  # 2.13 m/s²: stops after 15 m
STOP = plan(np.where(TIME < V0 / DECEL, V0 * TIME - DECEL * TIME**2 / 2, 15.0))
SWERVE = plan(V0 * TIME, 0.5 * TIME**2)  # 8 m to the left after 4 s: off the two-lane road


class _Scripted(PlannerModel):
    """Returns hand-made candidates on one reference line (the rest of the output from the net)."""

    def __init__(self, plans: list[np.ndarray], logits: list[float], ref_free: np.ndarray) -> None:
        super().__init__(CFG)
        self.plans = torch.tensor(np.stack(plans), dtype=torch.float32)[None, None]  # (1, 1, M, T, 4)
        self.logits = torch.tensor(logits, dtype=torch.float32)[None, None]  # (1, 1, M)
        self.free = torch.tensor(ref_free, dtype=torch.float32)[None]

    def forward(self, batch: PlanningBatch, semantic: torch.Tensor | None = None,
                semantic_mask: torch.Tensor | None = None) -> PlannerOutput:
        out = super().forward(batch)
        best = int(self.logits.argmax())
        return dataclasses.replace(out, trajectories=self.plans, scores=self.logits, ref_free=self.free,
                                   best=self.plans[:, 0, best], best_index=torch.tensor([best]))


def first_step(scenario: Scenario, planner: LearnedPlanner) -> tuple[PlannerInput, Trajectory]:
    world = SimWorld(scenario)
    planner.initialize(world.initialization())
    state = world.initial_state()
    inp = history_input(world, [state], [world.observe(state)])
    return inp, planner.compute_trajectory(inp).validate()


def origin_of(inp: PlannerInput, planner: LearnedPlanner) -> np.ndarray:
    assert planner._init is not None
    centre = inp.ego_now.center(planner._init.vehicle)[0]
    return np.array([centre[0], centre[1], float(inp.ego_now.heading[0])])


@pytest.mark.parametrize("case", ["stopped car ahead", "off the road"])
def test_the_higher_logit_candidate_that_crashes_is_not_driven(case: str) -> None:
    """The model prefers a candidate that hits a stopped car 30 m ahead (or leaves the road); PLUTO's
    rules pick the one that stops before the car (or stays on the road), and the executed plan is
    that candidate's own plan in world coordinates. The reference-free trajectory is the bad one too."""
    torch.manual_seed(0)
    if case == "stopped car ahead":
        # the ego starts at x = 16 (the scenario's current step is 2 s in), the car 30 m ahead of it
        scenario = road_scenario([(0.0, 0.0, 0.0, V0), (16.0 + 30.0, 0.0, 0.0, 0.0)])
        bad, good = CRUISE, STOP
    else:
        scenario = road_scenario([(0.0, 0.0, 0.0, V0)])
        bad, good = SWERVE, CRUISE
    model = _Scripted([bad, good], [2.0, 0.0], ref_free=bad)
    plain = LearnedPlanner(model, heading="model")  # the scripted plans' own headings, compared below
    inp, traj = first_step(scenario, plain)
    origin = origin_of(inp, plain)
    np.testing.assert_allclose(traj.poses, subject_to_world(bad, origin, plain._init.vehicle)[0],  # type: ignore[union-attr]
                               atol=1e-5)  # the model's float32

    planner = LearnedPlanner(model, post="pdm", heading="model")
    inp, traj = first_step(scenario, planner)
    step = planner.last_post
    assert step is not None and not step.emergency_brake
    np.testing.assert_array_equal(step.candidates.index, [0, 1, REF_FREE])
    assert step.chosen_index == 1
    term = "no_collision" if case == "stopped car ahead" else "drivable_area"
    np.testing.assert_array_equal(getattr(step.scores, term), [0.0, 1.0, 0.0])
    assert step.rule_scores[1] > 0.3
    poses, speeds = subject_to_world(good, origin, planner._init.vehicle)  # type: ignore[union-attr]
    np.testing.assert_allclose(traj.poses, poses, atol=1e-5)  # the plan itself, not its simulated rollout
    np.testing.assert_allclose(traj.speeds, speeds, atol=1e-5)  # type: ignore[arg-type]
    assert len(planner.post_ms) == 1


def test_final_score_is_rule_score_plus_weighted_softmax_over_the_top_k() -> None:
    logits = np.array([1.0, 3.0, INVALID_SCORE, 2.0, 0.5])  # a padded query is never a candidate
    index, prob = top_candidates(logits, top_k=3, ref_free_prob=0.25)
    np.testing.assert_array_equal(index, [1, 3, 0, REF_FREE])
    e = np.exp([3.0, 2.0, 1.0])
    np.testing.assert_allclose(prob, [*(e / e.sum()), 0.25])
    index, prob = top_candidates(np.full(4, INVALID_SCORE), top_k=20, ref_free_prob=0.25)
    np.testing.assert_array_equal(index, [REF_FREE])  # no reference line: the ref-free one alone
    np.testing.assert_allclose(prob, [0.25])
    np.testing.assert_allclose(combine(np.array([0.5, 0.9, 0.0]), np.array([0.7, 0.1, 0.25]), 0.3),
                               [0.5 + 0.21, 0.9 + 0.03, 0.075])
    cfg = PostConfig()
    assert (cfg.top_k, cfg.ref_free_prob, cfg.learned_weight, cfg.pdm.proposal_steps) == (20, 0.25, 0.3, 40)


def _along(x: np.ndarray, y: np.ndarray, heading: np.ndarray, speeds: np.ndarray) -> Candidates:
    poses = np.stack([x, y, heading], axis=-1)[None]
    return Candidates(poses=poses, speeds=speeds[None], prob=np.ones(1), index=np.zeros(1, np.intp))


def test_acceleration_limit_retimes_a_plan_along_its_own_path() -> None:
    t = np.arange(1, 81) * 0.1
    # from 2 m/s the plan jumps to 10 m/s: re-timed, it follows the envelope 2 t + t² (2 m/s²),
    # which stays behind 10 t until it meets it at 8 s; each step's speed is its mean, 2 + 2 t - 0.1
    jump = _along(10.0 * t, np.zeros(80), np.zeros(80), np.full(80, 10.0))
    out = limit_acceleration(jump, np.zeros(3), 2.0, 2.0, 0.1)
    np.testing.assert_allclose(out.poses[0, :, 0], 2.0 * t + t ** 2, atol=1e-9)
    np.testing.assert_allclose(out.speeds[0, :79], 2.0 + 2.0 * t[:79] - 0.1, atol=1e-9)
    assert out.speeds[0, 79] == 10.0  # the point at 8 s is on time: the plan's own speed
    assert np.all(out.poses[0, :, 0] <= jump.poses[0, :, 0] + 1e-9)  # later, never sooner
    np.testing.assert_array_equal(out.poses[0, :, 1:], 0.0)
    # ±0.1 m of jitter on a 25 m/s plan from 25 m/s: only the points ahead of 25 t + t² move, and
    # the plan loses no speed (a per-step speed limit would ratchet down on every short step)
    x = 25.0 * t + 0.1 * (-1.0) ** np.arange(80)
    out = limit_acceleration(_along(x, np.zeros(80), np.zeros(80), np.full(80, 25.0)), np.zeros(3), 25.0, 2.0, 0.1)
    np.testing.assert_allclose(out.poses[0, :, 0], np.minimum(x, 25.0 * t + t ** 2), atol=1e-9)
    assert out.poses[0, -1, 0] == pytest.approx(x[-1])
    # a plan within the limit, and one that brakes hard, are driven as planned
    for v in (np.full(80, 5.0), np.maximum(5.0 - 0.6 * np.arange(1, 81), 0.0)):
        x = np.cumsum(v * 0.1)
        plan = _along(x, np.zeros(80), np.zeros(80), v)
        kept = limit_acceleration(plan, np.zeros(3), 5.0, 2.0, 0.1)
        np.testing.assert_allclose(kept.poses, plan.poses, atol=1e-9)
        np.testing.assert_allclose(kept.speeds[0], v, atol=1e-9)
    # on a 20 m arc the re-timed poses stay on the arc (chord error at 1 m spacing: 6 mm) with
    # the arc's heading, and the ego starting from rest covers 2 · 4² / 2 = 16 m in 4 s
    phi = 10.0 * t / 20.0
    arc = _along(20.0 * np.sin(phi), 20.0 * (1 - np.cos(phi)), phi, np.full(80, 10.0))
    out = limit_acceleration(arc, np.zeros(3), 0.0, 2.0, 0.1)
    r = np.hypot(out.poses[0, :, 0], out.poses[0, :, 1] - 20.0)
    np.testing.assert_allclose(r, 20.0, atol=7e-3)
    along = 20.0 * np.unwrap(np.arctan2(out.poses[0, :, 0], 20.0 - out.poses[0, :, 1]))  # 64 m: past a half turn
    np.testing.assert_allclose(out.poses[0, :, 2], wrap_angle(along / 20.0), atol=1e-3)  # wrapped to [-π, π)
    assert along[39] == pytest.approx(16.0, abs=0.01)
    with pytest.raises(ValueError, match="max_accel_mps2"):
        PostConfig(max_accel_mps2=0.0)


def test_the_refined_candidate_gets_the_probability_of_the_one_it_refined() -> None:
    trajs = torch.arange(2 * 3 * T * 4, dtype=torch.float32).reshape(1, 2, 3, T, 4)
    scores = torch.tensor([[[0.0, 2.0, 1.0], [INVALID_SCORE] * 3]])
    out = PlannerOutput(trajectories=trajs, scores=scores, ref_free=torch.full((1, T, 4), -1.0),
                        prediction=torch.zeros(1, 0, T, 3), best=trajs[:, 0, 1], best_index=torch.tensor([1]),
                        scene_tokens=torch.zeros(1, 1, 4), scene_mask=torch.ones(1, 1, dtype=torch.bool))
    refined = torch.full((1, T, 4), 7.0)
    plans, index, prob = candidate_plans(out, refined, PostConfig())
    np.testing.assert_array_equal(index, [1, 2, 0, REF_FREE, REFINED])
    e = np.exp([2.0, 1.0, 0.0])
    np.testing.assert_allclose(prob, [*(e / e.sum()), 0.25, e[0] / e.sum()])
    np.testing.assert_array_equal(plans[:3], trajs[0, 0, [1, 2, 0]].numpy())
    np.testing.assert_array_equal(plans[3], -1.0)
    np.testing.assert_array_equal(plans[4], 7.0)


def test_a_refining_planner_scores_the_refined_candidate_too() -> None:
    torch.manual_seed(0)
    planner = LearnedPlanner(PlannerModel(CFG), refine=True, post="pdm")
    first_step(road_scenario([(0.0, 0.0, 0.0, V0), (40.0, 3.5, 0.0, V0)]), planner)
    step = planner.last_post
    assert step is not None and step.candidates.index[-1] == REFINED
    best = np.flatnonzero(step.candidates.index == int(planner.last_output.best_index[0]))  # type: ignore[union-attr]
    assert step.candidates.prob[-1] == step.candidates.prob[best[0]]
    np.testing.assert_allclose(step.final, step.rule_scores + 0.3 * step.candidates.prob)


def test_post_option(run_dir: Path) -> None:
    assert LearnedPlanner.from_checkpoint(str(run_dir)).post == "none"
    assert LearnedPlanner.from_checkpoint(str(run_dir), post="none").post == "none"
    assert LearnedPlanner.from_checkpoint(str(run_dir), post="PDM").post == "pdm"
    with pytest.raises(DiffplanError, match=r"option post='bogus' must be one of none, pdm") as info:
        LearnedPlanner.from_checkpoint(str(run_dir), post="bogus")
    assert "\n" not in str(info.value)
    with pytest.raises(DiffplanError,
                       match=r"known: .*refine, refine_speed_form, refine_hold_heading_below, post, heading\)"):
        LearnedPlanner.from_checkpoint(str(run_dir), colour="red")
    with pytest.raises(DiffplanError, match="post='pluto'"):
        LearnedPlanner(PlannerModel(CFG), post="pluto")


def test_post_processed_plan_is_finite_without_agents(run_dir: Path) -> None:
    scenario = road_scenario([(0.0, 0.0, 0.0, V0)])
    planner = build_planner(PlannerSpec("learned", str(run_dir), (("post", "pdm"),)), scenario)
    assert isinstance(planner, LearnedPlanner)
    result = run_scenario(scenario, planner, SimConfig(steps=10))
    assert result.failure == ""
    assert planner.last_post is not None and len(planner.post_ms) == 10
    assert np.isfinite(planner.last_post.trajectory.poses).all()
    assert np.isfinite(planner.last_post.final).all()


def test_evaluate_runs_the_post_processed_learned_planner_closed_loop(run_dir: Path) -> None:
    """What ``diffplan evaluate --planner learned --checkpoint RUN --option post=pdm`` runs."""
    scenario = road_scenario([(0.0, 0.0, 0.0, V0), (60.0, 0.0, 0.0, 0.0), (5.0, 3.5, 0.0, 9.0)])
    spec = PlannerSpec("learned", str(run_dir), (("post", "pdm"), ("threads", "1")))
    (res,) = evaluate([scenario], spec, SimConfig(steps=40), progress=False)
    # untrained weights may still drive badly (a metric may zero the score); the planner itself
    # must run every step
    assert not res.failure.startswith("planner"), res.failure
    assert res.steps == 40 and np.isfinite(res.planner_ms_p50)
    assert 0.0 <= res.score <= 1.0 and np.isfinite(res.score)
