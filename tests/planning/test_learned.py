"""The learned planner: frame conversion by hand, loading, and closed loop in the simulator."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from diffplan.errors import CheckpointError, DiffplanError
from diffplan.evaluation.planners import PlannerSpec, build_planner
from diffplan.features.batch import PlanningBatch
from diffplan.model.config import PlannerModelConfig, preset
from diffplan.model.planner_model import INVALID_SCORE, PlannerModel, PlannerOutput
from diffplan.planning.learned import RECORDED_CANDIDATES, LearnedPlanner, motion_headings, subject_to_world
from diffplan.sim.datatypes import VehicleParameters
from diffplan.sim.simulator import SimConfig, run_scenario
from diffplan.training.checkpoint import save_weights
from tests.learned_run import CFG, untrained_run
from tests.scenes import road_scenario


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A RUN directory as training leaves it (untrained weights)."""
    return untrained_run(tmp_path_factory.mktemp("run"))


def test_subject_frame_to_world_rear_axle_by_hand() -> None:
    vehicle = VehicleParameters()
    d = vehicle.rear_axle_to_center  # 5.176 / 2 - 1.127 = 1.461
    assert d == pytest.approx(1.461)
    origin = np.array([10.0, 5.0, np.pi / 2])  # box centre now, heading north
    traj = np.array([[2.0, 0.0, 0.0, 3.0],  # 2 m ahead: centre (10, 7), heading north
                     [0.0, 1.0, np.pi / 2, -1.0]])  # 1 m to the left (west), turned west
    poses, speeds = subject_to_world(traj, origin, vehicle)
    np.testing.assert_allclose(poses[0], [10.0, 7.0 - d, np.pi / 2], atol=1e-12)
    np.testing.assert_allclose(poses[1], [9.0 + d, 5.0, -np.pi], atol=1e-12)  # heading wrapped to [-pi, pi)
    np.testing.assert_allclose(speeds, [3.0, 0.0])  # no reversing


class _Straight(PlannerModel):
    """Plans 'keep the current speed straight ahead' in the subject frame (an oracle for frames)."""

    def forward(self, batch: PlanningBatch, semantic: torch.Tensor | None = None,
                semantic_mask: torch.Tensor | None = None) -> PlannerOutput:
        out = super().forward(batch)
        v = batch.ego_state[:, 3:4]
        t = torch.arange(1, 81, dtype=torch.float32)[None] * 0.1
        best = torch.stack([v * t, torch.zeros_like(t * v), torch.zeros_like(t * v), v.expand(-1, 80)], -1)
        return dataclasses.replace(out, best=best)


def test_closed_loop_follows_the_model_plan_in_world_coordinates() -> None:
    """With a perfect controller the ego executes the plan's first pose: a wrong frame (e.g. the
    box centre taken as the rear axle) would make it jump or drift every step."""
    torch.manual_seed(0)
    planner = LearnedPlanner(_Straight(CFG))
    scenario = road_scenario([(0.0, 0.0, 0.0, 8.0), (40.0, 3.5, 0.0, 8.0)])
    result = run_scenario(scenario, planner, SimConfig(controller="perfect"))
    assert result.failure == ""
    ego = result.log.ego
    steps = np.arange(len(ego))
    start = ego.x[0]
    np.testing.assert_allclose(ego.x, start + 8.0 * 0.1 * steps, atol=1e-3)
    np.testing.assert_allclose(ego.y, 0.0, atol=1e-6)
    np.testing.assert_allclose(ego.heading, 0.0, atol=1e-6)


def test_motion_headings_are_the_plans_direction_of_motion() -> None:
    """By hand: a fast straight plan whose headings are off keeps its positions and gets heading
    0; a fast plan around a circle gets the circle's tangent at each point, also at the first
    (from the origin) and the last; a slow plan keeps the model's headings, and one in between
    (7.5 m/s: half-way from 5 to 10 m/s) gets half the turn."""
    t = np.arange(1, 81) * 0.1
    straight = np.stack([20.0 * t, np.zeros_like(t), np.full_like(t, -0.01), np.full_like(t, 20.0)], -1)
    out = motion_headings(straight)
    np.testing.assert_allclose(out[:, 2], 0.0, atol=1e-12)
    np.testing.assert_array_equal(out[:, [0, 1, 3]], straight[:, [0, 1, 3]])
    assert straight[0, 2] == -0.01  # the input is not changed
    radius, v = 40.0, 12.0
    h = v * t / radius  # the tangent's direction; the circle starts at the origin heading 0
    circle = np.stack([radius * np.sin(h), radius - radius * np.cos(h), np.zeros_like(t), np.full_like(t, v)], -1)
    np.testing.assert_allclose(motion_headings(circle)[:-1, 2], h[:-1], atol=1e-12)  # a chord's direction
    assert motion_headings(circle)[-1, 2] == pytest.approx(h[-1], abs=2e-4)  # one-sided, second order
    slow = np.stack([4.9 * t, np.zeros_like(t), np.full_like(t, 0.2), np.zeros_like(t)], -1)
    np.testing.assert_allclose(motion_headings(slow)[:, 2], 0.2, atol=1e-12)
    between = np.stack([7.5 * t, np.zeros_like(t), np.full_like(t, -0.01), np.zeros_like(t)], -1)
    np.testing.assert_allclose(motion_headings(between)[:, 2], -0.005, atol=1e-9)
    batch = motion_headings(np.stack([straight, circle]))  # (K, T, 4) candidates at once
    np.testing.assert_allclose(batch[1], motion_headings(circle))


class _Skewed(_Straight):
    """Positions straight ahead, headings 0.01 rad to the right of them."""

    def forward(self, batch: PlanningBatch, semantic: torch.Tensor | None = None,
                semantic_mask: torch.Tensor | None = None) -> PlannerOutput:
        out = super().forward(batch)
        return dataclasses.replace(out, best=out.best.index_fill(-1, torch.tensor([2]), -0.01))


@pytest.mark.parametrize(("heading", "drift"), [("model", True), ("motion", False)])
def test_headings_from_motion_keep_the_tracker_on_the_plans_path(heading: str, drift: bool) -> None:
    """The LQR tracker steers by the plan's headings: with the model's skewed ones the ego leaves
    the planned line, with the ones its positions imply it stays on it."""
    torch.manual_seed(0)
    planner = LearnedPlanner(_Skewed(CFG), heading=heading)
    scenario = road_scenario([(0.0, 0.0, 0.0, 10.0)])
    result = run_scenario(scenario, planner, SimConfig(steps=100))
    assert result.failure == ""
    lateral = np.abs(result.log.ego.y).max()
    assert (lateral > 0.3) if drift else (lateral < 0.05), lateral


def test_learned_planner_runs_closed_loop_from_a_run_directory(run_dir: Path) -> None:
    scenario = road_scenario([(0.0, 0.0, 0.0, 8.0), (30.0, 0.0, 0.0, 6.0), (5.0, 3.5, 0.0, 9.0)])
    planner = build_planner(PlannerSpec("learned", str(run_dir), (("threads", "1"),)), scenario)
    assert isinstance(planner, LearnedPlanner) and planner.cfg == CFG
    result = run_scenario(scenario, planner, SimConfig(steps=30))
    assert result.failure == ""
    assert len(result.log.timestamps) == 31
    out = planner.last_output
    assert out is not None and out.best.shape == (1, 80, 4) and int(out.best_index[0]) >= 0  # a reference line
    assert np.isfinite(result.planner_ms).all()


def test_the_loaded_model_equals_the_saved_one(run_dir: Path) -> None:
    torch.manual_seed(0)
    original = PlannerModel(CFG)
    planner = LearnedPlanner.from_checkpoint(str(run_dir / "model.safetensors"))
    for k, v in original.state_dict().items():
        assert torch.equal(planner.model.state_dict()[k], v), k
    assert not planner.model.training


def test_bad_checkpoints_and_options_give_clear_errors(run_dir: Path, tmp_path: Path) -> None:
    with pytest.raises(CheckpointError, match="no such weights file"):
        LearnedPlanner.from_checkpoint(str(tmp_path / "missing"))
    with pytest.raises(DiffplanError, match="unknown learned planner options: colour"):
        LearnedPlanner.from_checkpoint(str(run_dir), colour="red")
    with pytest.raises(DiffplanError, match="heading='true' must be one of model, motion"):
        LearnedPlanner.from_checkpoint(str(run_dir), heading="true")
    assert LearnedPlanner.from_checkpoint(str(run_dir), heading="Motion").heading == "motion"
    assert LearnedPlanner.from_checkpoint(str(run_dir)).heading == "model"  # the default
    motion = tmp_path / "motion.safetensors"  # a checkpoint of the standard profile: its own default
    save_weights(motion, PlannerModel(CFG).state_dict(), dataclasses.replace(CFG, plan_heading="motion"))
    assert LearnedPlanner.from_checkpoint(str(motion)).heading == "motion"
    assert LearnedPlanner.from_checkpoint(str(motion), heading="model").heading == "model"
    assert LearnedPlanner(PlannerModel(dataclasses.replace(CFG, plan_heading="motion"))).heading == "motion"
    assert preset("standard").plan_heading == "motion" and preset("tiny").plan_heading == "model"
    with pytest.raises(DiffplanError, match=r"plan_heading.*'sideways'.*one of model, motion"):
        dataclasses.replace(CFG, plan_heading="sideways")
    with pytest.raises(DiffplanError, match="threads='many'"):
        LearnedPlanner.from_checkpoint(str(run_dir), threads="many")
    with pytest.raises(DiffplanError, match="refine_speed_form='fast': one of paper, one_sided, route"):
        LearnedPlanner.from_checkpoint(str(run_dir), refine="true", refine_speed_form="fast")
    bad = tmp_path / "bad"
    bad.mkdir()
    other = dataclasses.replace(CFG, dim=64)
    save_weights(bad / "model.safetensors", PlannerModel(CFG).state_dict(), other)  # config does not match
    with pytest.raises(CheckpointError, match="do not match the model config"):
        LearnedPlanner.from_checkpoint(str(bad))
    data = (run_dir / "model.safetensors").read_bytes()
    (bad / "model.safetensors").write_bytes(data[:200])
    with pytest.raises(CheckpointError, match="corrupted or truncated"):
        LearnedPlanner.from_checkpoint(str(bad))
    with pytest.raises(DiffplanError, match="needs --checkpoint"):
        build_planner(PlannerSpec("learned"), road_scenario([(0.0, 0.0, 0.0, 5.0)]))
    assert PlannerModelConfig.from_json(CFG.to_json()) == CFG


def test_the_refinements_speed_form_can_be_chosen_at_inference(run_dir: Path) -> None:
    default = LearnedPlanner.from_checkpoint(str(run_dir), refine="true")
    assert default.refinement is not None and default.refinement.refiner.residual_config.speed_form == "paper"
    route = LearnedPlanner.from_checkpoint(str(run_dir), refine="true", refine_speed_form="route")
    assert route.refinement is not None and route.refinement.refiner.residual_config.speed_form == "route"
    assert route.cfg.refine_speed_form == "route"
    for name, value in default.model.state_dict().items():  # the same weights
        assert torch.equal(value, route.model.state_dict()[name])


def test_the_refinements_heading_hold_can_be_chosen_at_inference(run_dir: Path) -> None:
    held = LearnedPlanner.from_checkpoint(str(run_dir), refine="true", refine_hold_heading_below="1")
    assert held.cfg.refine_hold_heading_below == 1.0
    assert held.refinement is not None and held.refinement.refiner.residual_config.hold_heading_below == 1.0
    with pytest.raises(DiffplanError, match="refine_hold_heading_below"):
        LearnedPlanner.from_checkpoint(str(run_dir), refine="true", refine_hold_heading_below="-1")


def test_every_step_carries_the_models_top_candidates_in_the_world_frame(run_dir: Path) -> None:
    """Recorded candidates: the top queries by score, then the reference-free plan, as world poses."""
    planner = LearnedPlanner.from_checkpoint(str(run_dir))
    run = run_scenario(road_scenario([(0.0, 0.0, 0.0, 8.0), (30.0, 3.5, 0.0, 6.0)], steps=60), planner, SimConfig())
    assert run.failure == "" and len(run.plans) == run.log.num_steps - 1
    out = planner.last_output
    last = run.plans[-1].candidates
    valid = int((out.scores[0] > INVALID_SCORE).sum())  # queries on real reference lines
    assert last is not None and last.shape == (min(valid, RECORDED_CANDIDATES) + 1, 80, 3)
    e = run.log.ego.select(slice(-2, -1))  # the state the last plan was made from
    centre = e.center(run.log.vehicle)[0]
    origin = np.array([centre[0], centre[1], float(e.heading[0])])
    ref_free, _ = subject_to_world(out.ref_free[0].numpy(), origin, run.log.vehicle)
    np.testing.assert_allclose(last[-1], ref_free, atol=1e-9)
    scores = out.scores[0].reshape(-1).numpy()
    best, _ = subject_to_world(out.trajectories[0].reshape(-1, 80, 4)[int(np.argmax(scores))].numpy(), origin,
                               run.log.vehicle)
    np.testing.assert_allclose(last[0], best, atol=1e-9)
    # the predictions: the head's futures of the agents seen now, rotated into the world (box centres)
    pred = run.plans[-1].predictions
    seen = planner.last_batch.agent_valid[0, :, -1].numpy()
    assert pred is not None and len(pred.xy) == int(seen.sum()) >= 1
    sub = out.prediction[0].numpy()[seen]
    c, s = np.cos(origin[2]), np.sin(origin[2])
    np.testing.assert_allclose(pred.xy[..., 0], origin[0] + c * sub[..., 0] - s * sub[..., 1], atol=1e-5)
    np.testing.assert_allclose(pred.xy[..., 1], origin[1] + s * sub[..., 0] + c * sub[..., 1], atol=1e-5)


@pytest.mark.parametrize("device", ["bogus", "cuda:7", "meta", "cuda:x"])
def test_bad_device_option_is_one_clear_line(run_dir: Path, device: str) -> None:
    if device == "cuda:7" and torch.cuda.device_count() > 7:
        pytest.skip("this machine has 8 GPUs")
    with pytest.raises(DiffplanError, match=rf"option device='{device}'") as info:
        LearnedPlanner.from_checkpoint(str(run_dir), device=device)
    assert "\n" not in str(info.value)


def test_checkpoint_config_is_validated_and_sized_before_building(run_dir: Path, tmp_path: Path,
                                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    """A config read from the weights file that is out of range, or declares a model far larger than
    the weights present, is refused before any module is built."""
    import diffplan.planning.learned as learned

    built: list[PlannerModelConfig] = []
    real = learned.PlannerModel

    def spy(cfg: PlannerModelConfig) -> PlannerModel:
        built.append(cfg)
        return real(cfg)

    monkeypatch.setattr(learned, "PlannerModel", spy)
    from safetensors.torch import load_file, save_file

    weights = load_file(str(run_dir / "model.safetensors"))
    bad = {"heads": 0, "dim": 4096, "features.num_agents": 10**7, "features.query_radius": float("nan"),
           "encoder_layers": 48, "refine": 1}
    for key, value in bad.items():
        cfg = CFG.to_dict()
        scope, _, name = key.partition(".")
        if name:
            cfg[scope][name] = value
        else:
            cfg[key] = value
        path = tmp_path / "model.safetensors"
        save_file(weights, str(path), metadata={"model_config": json.dumps(cfg)})
        with pytest.raises(CheckpointError) as info:
            LearnedPlanner.from_checkpoint(str(path))
        assert "\n" not in str(info.value)
        assert (key.split(".")[-1] in str(info.value)) or "declares at least" in str(info.value), (key, info.value)
    assert built == []
