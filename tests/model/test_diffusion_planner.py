"""Diffusion Planner as ``architecture`` diffusion: shapes, the VP-SDE's closed forms, DPM-Solver++
against analytic denoisers, the denoising loss, training, the closed loop through
``LearnedPlanner``, a checkpoint round trip and the config's refusals."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import pytest
import torch

from diffplan.errors import CheckpointError, DataError, DiffplanError
from diffplan.features.batch import PlanningBatch
from diffplan.model.config import DIFFUSION_OVERRIDES, PlannerModelConfig, preset
from diffplan.model.diffusion_planner import (
    BETA_MAX,
    BETA_MIN,
    T_MIN,
    DiffusionOutput,
    DiffusionPlanner,
    Widths,
    alpha_sigma,
    clean_futures,
    current_states,
    diffuse,
    dpm_solver_pp,
    log_snr,
    normalise_state,
    plan_from_states,
    time_of_log_snr,
)
from diffplan.model.losses import compute_losses, denoising_losses
from diffplan.model.planner_model import PlannerModel, agent_pose, count_parameters
from diffplan.planning.learned import LearnedPlanner
from diffplan.scenario.datatypes import DT
from diffplan.sim.simulator import SimConfig, run_scenario
from diffplan.training.checkpoint import check_weights_fit
from diffplan.training.module import TRAIN_PRESETS, PlannerModule, TrainConfig
from tests.model.synthetic import drive_after_round_trip, random_batch, seeded_model, train_steps
from tests.scenes import road_scenario

CFG = dataclasses.replace(preset("diffusion-tiny"), dim=32, diffusion_steps=4, diffusion_neighbors=3)


def _model(cfg: PlannerModelConfig = CFG, seed: int = 0) -> PlannerModel:
    return seeded_model(cfg, seed)


def _batch(n: int = 3, seed: int = 0) -> PlanningBatch:
    return random_batch(CFG.features, n, seed)


def _random_zero_init_layers(model: PlannerModel, seed: int = 5) -> None:
    """Random weights in the zero-initialised layers (adaLN-Zero), so the DiT's output depends on its input."""
    assert model.diffusion is not None
    torch.manual_seed(seed)
    with torch.no_grad():
        for name, p in model.diffusion.dit.named_parameters():
            if "adaln" in name or "final_proj.4" in name:
                p.normal_(std=0.05)


def test_shapes_one_mode_and_deterministic_sampling() -> None:
    model, batch = _model(), _batch()
    _random_zero_init_layers(model)
    assert isinstance(model.diffusion, DiffusionPlanner) and model.refinement is None and model.plantf is None
    assert not hasattr(model, "decoder")  # none of PLUTO's modules is built
    with torch.no_grad():
        out, again = model(batch), model(batch)
    b, t, p = 3, CFG.features.future_steps, 1 + CFG.diffusion_neighbors
    assert isinstance(out, DiffusionOutput)
    assert out.trajectories.shape == (b, 1, 1, t, 4) and out.scores.shape == (b, 1, 1)
    assert out.denoised.shape == out.target.shape == (b, p, t, 4) and out.target_valid.shape == (b, p, t)
    assert out.prediction.shape == (b, CFG.features.num_agents, t, 3)
    assert torch.equal(out.best, out.ref_free) and torch.equal(out.best, out.trajectories[:, 0, 0])
    assert out.best_index.tolist() == [0, 0, 0] and out.target_rule == "winner"
    assert all(bool(torch.isfinite(getattr(out, f)).all()) for f in ("best", "prediction", "denoised"))
    # the same initial noise every call: the same plan; another seed: another plan
    assert torch.equal(out.best, again.best) and torch.equal(out.prediction, again.prediction)
    other = _model(dataclasses.replace(CFG, diffusion_seed=7))
    other.load_state_dict(model.state_dict())
    with torch.no_grad():
        assert not torch.equal(other(batch).best, out.best)
    # agents beyond the denoised neighbours hold their latest pose
    held = agent_pose(batch.agent_history, batch.agent_valid)[:, p - 1:]
    assert torch.equal(out.prediction[:, p - 1:], held.unsqueeze(2).expand(-1, -1, t, -1))


def test_the_plan_is_the_ego_state_with_speeds_from_its_positions() -> None:
    xy = torch.tensor([[[1.0, 0.0], [2.0, 0.0], [2.0, 3.0]]])
    heading = torch.tensor([[0.0, 0.5, math.pi / 2]])
    plan = plan_from_states(normalise_state(xy, heading))
    assert torch.allclose(plan[..., 0:2], xy, atol=1e-6) and torch.allclose(plan[..., 2], heading, atol=1e-6)
    assert torch.allclose(plan[0, :, 3], torch.tensor([1.0, 1.0, 3.0]) / DT, atol=1e-4)


def test_forward_noising_matches_the_closed_form() -> None:
    t = torch.linspace(T_MIN, 1.0, 7, dtype=torch.float64)
    # α_t = exp(-½ ∫_0^t β(s) ds) with β(s) = β_min + s (β_max - β_min), integrated numerically
    s = torch.linspace(0.0, 1.0, 20_001, dtype=torch.float64)
    beta = BETA_MIN + s * (BETA_MAX - BETA_MIN)
    integral = torch.cumulative_trapezoid(beta, s, dim=0)
    idx = (t * 20_000).round().long()
    alpha, sigma = alpha_sigma(t)
    assert torch.allclose(alpha, torch.exp(-0.5 * integral[idx - 1]), rtol=1e-6)
    assert torch.allclose(alpha**2 + sigma**2, torch.ones_like(t))
    assert torch.allclose(time_of_log_snr(log_snr(t)), t, atol=1e-10)
    # diffuse(): mean α x_0 and std σ over many draws
    x0 = torch.full((2, 200_000), 1.5, dtype=torch.float64)
    tt = torch.tensor([0.3, 0.9], dtype=torch.float64)
    torch.manual_seed(0)
    xt = diffuse(x0, tt, torch.randn_like(x0))
    a, sg = alpha_sigma(tt)
    assert torch.allclose(xt.mean(1), 1.5 * a, atol=0.01) and torch.allclose(xt.std(1), sg, atol=0.01)


def test_training_feeds_the_dit_the_noised_clean_futures() -> None:
    model, batch = _model(), _batch()
    assert model.diffusion is not None
    seen: list[tuple[torch.Tensor, torch.Tensor]] = []
    forward = model.diffusion.dit.forward

    def spy(x: torch.Tensor, t: torch.Tensor, *rest: object) -> torch.Tensor:
        seen.append((x.detach().clone(), t.detach().clone()))
        return forward(x, t, *rest)  # type: ignore[arg-type]

    model.diffusion.dit.forward = spy  # type: ignore[method-assign]
    model.train()
    torch.manual_seed(11)
    out = model(batch)
    (x, t), = seen
    torch.manual_seed(11)
    t_again = torch.rand(3) * (1.0 - T_MIN) + T_MIN  # the draws in the model's order: t, then ε
    target, _ = clean_futures(batch, CFG.diffusion_neighbors)
    noise = torch.randn_like(target)
    current, exists = current_states(batch, CFG.diffusion_neighbors)
    assert torch.equal(t, t_again) and torch.equal(out.target, target)
    assert torch.allclose(x[:, :, 1:], diffuse(target, t, noise), atol=1e-6)
    assert torch.equal(x[:, :, 0], current)  # the current state is never noised
    assert bool(exists[:, 0].all()) and torch.allclose(current[:, 0], torch.tensor([-0.5, 0.0, 1.0, 0.0]))


def test_dpm_solver_with_the_exact_x0_recovers_the_clean_sample() -> None:
    torch.manual_seed(0)
    x0 = torch.randn(5, 3, 4, dtype=torch.float64)
    for steps in (2, 4, 10):
        out = dpm_solver_pp(lambda x, t: x0.expand_as(x), torch.randn_like(x0), steps)
        assert torch.allclose(out, x0, atol=1e-12)
    # the correction (the current state) holds in the result
    fixed = torch.zeros(5, 3, 1, dtype=torch.float64)

    def impose(x: torch.Tensor) -> torch.Tensor:
        return torch.cat([fixed, x[..., 1:]], dim=-1)

    out = dpm_solver_pp(lambda x, t: x0.expand_as(x), torch.randn_like(x0), 10, impose)
    assert torch.equal(out[..., :1], fixed) and torch.allclose(out[..., 1:], x0[..., 1:], atol=1e-12)


def test_dpm_solver_pp_solves_the_flow_of_gaussian_data() -> None:
    """x_0 ~ N(μ, s²): E[x_0 | x_t] is linear and the probability-flow ODE keeps the standardised
    value, so the sample from x_1 is known; second order is much closer to it than first."""
    mu, s = 0.7, 1.3

    def denoise(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        a, sg = alpha_sigma(t.reshape(-1, 1))
        return mu + a * s**2 * (x - a * mu) / (a**2 * s**2 + sg**2)

    x1 = torch.linspace(-2.0, 2.0, 9, dtype=torch.float64).reshape(9, 1)
    a1, s1 = alpha_sigma(torch.tensor(1.0, dtype=torch.float64))
    a0, s0 = alpha_sigma(torch.tensor(T_MIN, dtype=torch.float64))
    z = (x1 - a1 * mu) / torch.sqrt(a1**2 * s**2 + s1**2)
    exact = mu + a0 * s**2 * z / torch.sqrt(a0**2 * s**2 + s0**2)
    err2 = float((dpm_solver_pp(denoise, x1, 10) - exact).abs().max())
    err1 = float((dpm_solver_pp(denoise, x1, 10, order=1) - exact).abs().max())
    assert err2 < 0.1 and err2 < err1 / 4
    assert float((dpm_solver_pp(denoise, x1, 40) - exact).abs().max()) < 0.02


def test_the_denoising_loss_reads_real_steps_only() -> None:
    batch = _batch(n=2)
    target, valid = clean_futures(batch, 2)
    valid[:, 0, 40:] = False  # an ego future shorter than the horizon
    denoised = target + 0.5  # 4 channels x 0.25 = 1 per step
    denoised[:, 1:, :, 0] = target[:, 1:, :, 0] + 1.0  # neighbours: 1 + 3 x 0.25 = 1.75 per step
    denoised = torch.where(valid.unsqueeze(-1), denoised, torch.full_like(denoised, 1e3))  # padding: ignored
    zeros = torch.zeros(2, 80, 4)
    out = DiffusionOutput(trajectories=zeros[:, None, None], scores=torch.zeros(2, 1, 1), ref_free=zeros,
                          prediction=batch.agent_future, best=zeros, best_index=torch.zeros(2, dtype=torch.long),
                          scene_tokens=torch.zeros(2, 1, 4), scene_mask=torch.ones(2, 1, dtype=torch.bool),
                          target_rule="winner", denoised=denoised, target=target, target_valid=valid)
    loss = compute_losses(out, batch, num_modes=1, ref_length=120.0)
    assert float(loss.plan) == pytest.approx(1.0) and float(loss.pred) == pytest.approx(1.75)
    assert float(loss.total) == pytest.approx(2.75) and float(loss.cls) == float(loss.ref_free) == 0.0
    assert loss.scalars() == denoising_losses(out, batch).scalars()


def test_the_loss_falls_over_a_few_steps_through_the_training_module() -> None:
    torch.manual_seed(0)
    module = PlannerModule(CFG.to_dict(), TrainConfig().to_dict())
    batch = _batch(n=4)
    module.train()

    def loss_at_fixed_noise() -> float:
        torch.manual_seed(123)
        return float(module.losses(batch)[1].total.detach())

    first = loss_at_fixed_noise()
    train_steps(module, batch, 30)
    assert loss_at_fixed_noise() < 0.7 * first


def test_drives_a_closed_loop_scenario_and_survives_a_checkpoint_round_trip(tmp_path: Path) -> None:
    model = _model(seed=3)
    _random_zero_init_layers(model)
    planner, _ = drive_after_round_trip(model, CFG, "diffusion-tiny", tmp_path)
    assert planner.model.cfg.architecture == "diffusion"
    out = planner.last_output
    assert isinstance(out, DiffusionOutput) and out.best.shape == (1, 80, 4) and bool(torch.isfinite(out.best).all())
    scenario = road_scenario([(0.0, 0.0, 0.0, 8.0), (30.0, 0.0, 0.0, 6.0), (5.0, 3.5, 0.0, 9.0)])
    # PLUTO's post-processing sees the one sample and the reference-free (= the same) trajectory
    post = LearnedPlanner(model, post="pdm")
    assert run_scenario(scenario, post, SimConfig(steps=3)).failure == ""
    assert post.last_post is not None and len(post.last_post.candidates.index) == 2


def test_config_choices_and_refusals() -> None:
    tiny, small = preset("tiny"), preset("diffusion-tiny")
    assert small == tiny.with_overrides(DIFFUSION_OVERRIDES) and small.num_modes == 1
    assert (small.dim, small.encoder_layers, small.decoder_layers, small.heads) == (64, 2, 2, 4)
    paper = preset("diffusion")
    assert (paper.dim, paper.heads, paper.encoder_layers, paper.decoder_layers) == (192, 6, 3, 3)
    assert (paper.drop_path, paper.dropout, paper.mlp_ratio, paper.diffusion_steps, paper.diffusion_neighbors) == (
        0.1, 0.1, 4, 10, 10)
    # the public code's inner widths at its hidden size, scaled down with ours
    assert Widths.for_dim(192) == Widths(channels=128, tokens=64, route_channels=64, route_tokens=32, preproj=512)
    assert Widths.for_dim(64) == Widths(channels=40, tokens=24, route_channels=24, route_tokens=8, preproj=168)
    for cfg in (small, paper):  # the checkpoint loader's size bound admits the real weights ...
        check_weights_fit(cfg, count_parameters(PlannerModel(cfg)), "diffusion")
    with pytest.raises(CheckpointError, match="declares at least"):  # ... and refuses a larger config
        check_weights_fit(paper.with_overrides({"decoder_layers": 12}), count_parameters(PlannerModel(paper)), "p")
    refusals = {"num_modes": 6, "diffusion_neighbors": CFG.features.num_agents + 1, "diffusion_steps": 1,
                "diffusion_seed": -1, "refine": True, "semantic_dim": 16}
    for name, value in refusals.items():
        with pytest.raises(DataError, match=f"{name}={value!r}"):
            small.with_overrides({name: value})
    with pytest.raises(DataError, match="diffusion_steps"):
        small.with_overrides({"diffusion_steps": 2.5})
    with pytest.raises(DiffplanError, match="no reference-line queries"):  # nor refined at inference
        LearnedPlanner(_model(), refine=True)
    old = {k: v for k, v in tiny.to_dict().items() if not k.startswith("diffusion_")}  # from before the fields
    assert PlannerModelConfig.from_dict(old) == tiny
    assert TRAIN_PRESETS["diffusion-tiny"] == TRAIN_PRESETS["tiny"]
    assert TRAIN_PRESETS["diffusion"] == TRAIN_PRESETS["paper"]
