"""PlanTF as ``architecture`` plantf: shapes, state dropout, no ego history, winner-takes-all
losses that train, the closed loop through ``LearnedPlanner`` and a checkpoint round trip."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from diffplan.errors import CheckpointError, DataError, DiffplanError
from diffplan.features.batch import PlanningBatch
from diffplan.model.config import PLANTF_OVERRIDES, PlannerModelConfig, preset
from diffplan.model.losses import compute_losses, winner_targets
from diffplan.model.planner_model import PlannerModel, PlannerOutput, count_parameters
from diffplan.model.plantf import PlanTF, StateAttentionEncoder
from diffplan.planning.learned import LearnedPlanner
from diffplan.sim.simulator import SimConfig, run_scenario
from diffplan.training.checkpoint import check_weights_fit
from diffplan.training.module import TRAIN_PRESETS, PlannerModule, TrainConfig
from tests.model.synthetic import drive_after_round_trip, random_batch, seeded_model, train_steps
from tests.scenes import road_scenario

CFG = dataclasses.replace(preset("plantf-tiny"), dim=32, fourier_bands=8, num_modes=4)


def _model(cfg: PlannerModelConfig = CFG, seed: int = 0) -> PlannerModel:
    return seeded_model(cfg, seed)


def _batch(n: int = 3, seed: int = 0) -> PlanningBatch:
    return random_batch(CFG.features, n, seed)


def test_shapes_and_the_best_mode() -> None:
    model, batch = _model(), _batch()
    assert isinstance(model.plantf, PlanTF) and model.refinement is None
    assert not hasattr(model, "decoder")  # none of PLUTO's modules is built
    with torch.no_grad():
        out = model(batch)
    b, m, t = 3, CFG.num_modes, CFG.features.future_steps
    assert out.trajectories.shape == (b, 1, m, t, 4) and out.scores.shape == (b, 1, m)
    assert out.prediction.shape == (b, CFG.features.num_agents, t, 3)
    assert out.best.shape == out.ref_free.shape == (b, t, 4) and out.target_rule == "winner"
    assert torch.equal(out.best_index, out.scores[:, 0].argmax(-1))
    assert torch.equal(out.best, out.trajectories[torch.arange(b), 0, out.best_index])
    assert torch.equal(out.ref_free, out.best)
    assert out.scene_tokens.shape[:2] == out.scene_mask.shape and bool(out.scene_mask[:, 0].all())
    assert all(bool(torch.isfinite(getattr(out, f)).all()) for f in ("trajectories", "scores", "prediction"))


def test_state_dropout_hides_kinematic_tokens_only_in_training() -> None:
    enc = StateAttentionEncoder(dataclasses.replace(CFG, ego_state_dropout=1.0))
    enc.train()
    hidden = enc.hidden_tokens(5, torch.device("cpu"))
    assert hidden is not None and hidden.shape == (5, 6)
    assert not bool(hidden[:, :3].any()) and bool(hidden[:, 3:].all())  # the pose stays visible
    enc.eval()
    assert enc.hidden_tokens(5, torch.device("cpu")) is None
    # with p = 1 in training the ego speed cannot reach the plan; in evaluation it does
    model, batch = _model(dataclasses.replace(CFG, ego_state_dropout=1.0)), _batch()
    faster = dataclasses.replace(batch, ego_state=batch.ego_state + torch.tensor([0, 0, 0, 5.0, 0, 0, 0]))
    model.train()
    assert torch.equal(model(batch).best, model(faster).best)  # no other randomness: drop_path 0, dropout 0
    model.eval()
    with torch.no_grad():
        assert not torch.equal(model(batch).best, model(faster).best)


def test_the_ego_history_is_never_read() -> None:
    model, batch = _model(), _batch()
    scrambled = dataclasses.replace(batch, ego_history=torch.randn_like(batch.ego_history) * 50,
                                    ego_history_valid=~batch.ego_history_valid)
    with torch.no_grad():
        a, b = model(batch), model(scrambled)
    assert torch.equal(a.trajectories, b.trajectories) and torch.equal(a.prediction, b.prediction)


def test_winner_takes_all_target_is_the_closest_mode() -> None:
    batch = _batch(n=2)
    traj = torch.zeros(2, 1, 3, 80, 4)
    traj[:, 0, 1, :, 0:2] = batch.ego_future[:, :, 0:2] + 0.5  # mode 1 is 0.7 m off everywhere
    traj[:, 0, 2, :, 0:2] = batch.ego_future[:, :, 0:2] + 3.0
    zeros = torch.zeros(2, 80, 4)
    out = PlannerOutput(trajectories=traj, scores=torch.zeros(2, 1, 3), ref_free=zeros, prediction=batch.agent_future,
                        best=zeros, best_index=torch.zeros(2, dtype=torch.long), scene_tokens=torch.zeros(2, 1, 4),
                        scene_mask=torch.ones(2, 1, dtype=torch.bool), target_rule="winner")
    targets = winner_targets(out, batch)
    assert targets.mode.tolist() == [1, 1] and targets.line.tolist() == [0, 0] and bool(targets.valid.all())
    loss = compute_losses(out, batch, num_modes=3, ref_length=120.0)
    assert float(loss.ref_free) == 0.0  # no reference-free head to train
    assert float(loss.cls) == pytest.approx(float(np.log(3.0)))  # uniform logits over 3 modes
    # each real step contributes SmoothL1(0.5) twice (x and y) = 0.125 x 2, plus the heading and speed errors
    heading_speed = torch.nn.functional.smooth_l1_loss(torch.zeros(2, 80, 2), batch.ego_future[..., 2:4],
                                                       reduction="none").sum(-1)
    w = batch.ego_future_valid.float()
    assert float(loss.plan) == pytest.approx(float(((0.25 + heading_speed) * w).sum() / w.sum()), rel=1e-5)


def test_losses_fall_over_a_few_steps_through_the_training_module() -> None:
    torch.manual_seed(0)
    module = PlannerModule(CFG.to_dict(), TrainConfig().to_dict())
    assert module.refine is None
    batch = _batch(n=4)
    module.train()
    first = float(module.losses(batch)[1].total.detach())
    train_steps(module, batch, 30)
    assert float(module.losses(batch)[1].total.detach()) < 0.7 * first


def test_drives_a_closed_loop_scenario_and_survives_a_checkpoint_round_trip(tmp_path: Path) -> None:
    planner, _ = drive_after_round_trip(_model(seed=3), CFG, "plantf-tiny", tmp_path)
    assert planner.model.cfg.architecture == "plantf"
    out = planner.last_output
    assert out is not None and out.best.shape == (1, 80, 4) and bool(torch.isfinite(out.best).all())
    assert 0 <= int(out.best_index[0]) < CFG.num_modes


def test_plutos_post_processing_chooses_among_plantfs_modes() -> None:
    planner = LearnedPlanner(_model(seed=1), post="pdm")
    scenario = road_scenario([(0.0, 0.0, 0.0, 8.0), (40.0, 3.5, 0.0, 8.0)])
    result = run_scenario(scenario, planner, SimConfig(steps=3))
    step = planner.last_post
    assert result.failure == "" and step is not None
    assert len(step.candidates.index) == CFG.num_modes + 1  # every mode and the reference-free (= best) one
    assert np.isfinite(step.final).all() and np.isfinite(step.trajectory.poses).all()


def test_config_choices_and_refusals() -> None:
    tiny, plantf = preset("tiny"), preset("plantf-tiny")
    assert plantf == tiny.with_overrides(PLANTF_OVERRIDES) and tiny.architecture == "pluto"
    assert (plantf.dim, plantf.encoder_layers, plantf.heads, plantf.ego_state_dropout) == (64, 2, 4, 0.75)
    paper = preset("plantf")
    assert (paper.dim, paper.encoder_layers, paper.heads, paper.num_modes, paper.drop_path) == (128, 4, 8, 6, 0.2)
    # the checkpoint loader's size bound admits PlanTF's real weights, whatever decoder_layers says
    # (PlanTF has no decoder), and still refuses a config larger than the weights
    for cfg in (plantf, paper, paper.with_overrides({"decoder_layers": 4})):
        check_weights_fit(cfg, count_parameters(PlannerModel(cfg)), "plantf")
    with pytest.raises(CheckpointError, match="declares at least"):
        check_weights_fit(paper.with_overrides({"encoder_layers": 12}), count_parameters(PlannerModel(paper)), "p")
    old = {k: v for k, v in tiny.to_dict().items() if k != "architecture"}  # a config from before the field
    assert PlannerModelConfig.from_dict(old).architecture == "pluto"
    with pytest.raises(DataError, match="architecture"):
        tiny.with_overrides({"architecture": "transformer"})
    with pytest.raises(DataError, match="refine"):
        plantf.with_overrides({"refine": True})
    with pytest.raises(DataError, match="semantic_dim"):
        plantf.with_overrides({"semantic_dim": 16})
    with pytest.raises(DiffplanError, match="no reference-line queries"):  # nor at inference
        LearnedPlanner(_model(), refine=True)
    # ``diffplan train --preset plantf-tiny`` has a training budget: the tiny one
    assert TRAIN_PRESETS["plantf-tiny"] == TRAIN_PRESETS["tiny"] and TRAIN_PRESETS["plantf"] == TRAIN_PRESETS["paper"]
