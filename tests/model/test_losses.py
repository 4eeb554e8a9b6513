"""Target selection on hand-made reference lines, the loss terms by hand, and overfitting."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
import pytest
import torch

from diffplan.features.batch import PlanningBatch, collate
from diffplan.geometry import project_to_polyline
from diffplan.model.config import preset
from diffplan.model.losses import (
    LossOutput,
    LossWeights,
    Refinement,
    Targets,
    compute_losses,
    prediction_loss,
    project_onto_lines,
    select_targets,
    trajectory_loss,
    velocity_loss,
)
from diffplan.model.planner_model import PlannerModel, PlannerOutput
from tests.model.synthetic import random_features


def _lines(*polylines: np.ndarray, s: int = 120) -> tuple[torch.Tensor, torch.Tensor]:
    """Pad polylines into (1, R, S, 2) with their point masks."""
    pts = torch.zeros(1, len(polylines), s, 2)
    valid = torch.zeros(1, len(polylines), s, dtype=torch.bool)
    for i, pl in enumerate(polylines):
        pts[0, i, :len(pl)] = torch.as_tensor(pl, dtype=torch.float32)
        valid[0, i, :len(pl)] = True
    return pts, valid


def _straight(y: float, n: int = 120) -> np.ndarray:
    return np.stack([np.arange(n, dtype=float), np.full(n, y)], -1)


def _arc(radius: float, n: int = 120) -> np.ndarray:
    """A left-turning circle arc from (0, 0) heading +x at 1 m spacing."""
    phi = np.arange(n) / radius
    return np.stack([radius * np.sin(phi), radius * (1 - np.cos(phi))], -1)


def test_projection_agrees_with_the_numpy_frenet_projection() -> None:
    rng = np.random.default_rng(0)
    arc, straight = _arc(25.0, 60), _straight(3.5, 80)
    pts, valid = _lines(arc, straight)
    for _ in range(20):
        p = np.array([rng.uniform(5, 20), rng.uniform(-3, 8)])
        s, d, dist = project_onto_lines(torch.tensor(p[None], dtype=torch.float32), pts, valid)
        for r, pl in enumerate((arc, straight)):
            s_ref, d_ref, _ = project_to_polyline(p[None], pl)
            assert float(s[0, r]) == pytest.approx(float(s_ref[0]), abs=2e-3)
            assert float(d[0, r]) == pytest.approx(float(d_ref[0]), abs=2e-3)
            assert float(dist[0, r]) == pytest.approx(abs(float(d_ref[0])), abs=2e-3)


def _batch_with(endpoint_xy: tuple[float, float], lines: list[np.ndarray], valid_lines: list[bool] | None = None,
                valid_steps: int = 80) -> PlanningBatch:
    f = random_features(np.random.default_rng(0), num_ref_lines=0)
    b = collate([f])
    pts, pvalid = _lines(*lines)
    rv = torch.tensor([valid_lines or [True] * len(lines)])
    fut = torch.zeros(1, 80, 4)
    t = torch.arange(1, 81) / 80
    fut[0, :, 0], fut[0, :, 1] = endpoint_xy[0] * t, endpoint_xy[1] * t
    fut_valid = torch.arange(80)[None] < valid_steps
    zeros = torch.zeros(1, len(lines), 120)
    return dataclasses.replace(b, ref_points=pts, ref_point_valid=pvalid & rv[..., None], ref_valid=rv,
                               ref_heading=zeros, ref_speed_limit=zeros, ego_future=fut, ego_future_valid=fut_valid)


@pytest.mark.parametrize(("endpoint", "line", "mode"), [
    ((35.0, 3.2), 1, 1),  # 0.3 m from the left line; 35 m / 20 m bins (M = 6, 120 m lines)
    ((119.0, 0.1), 0, 5),
    ((150.0, 0.0), 0, 5),  # beyond the end: the last bin
    ((-5.0, 0.4), 0, 0),  # behind the start: the first bin
    ((59.9, 1.6), 0, 2),  # nearer to the right line (1.6 < 1.9)
])
def test_target_line_and_mode_on_straight_lines(endpoint: tuple[float, float], line: int, mode: int) -> None:
    batch = _batch_with(endpoint, [_straight(0.0), _straight(3.5)])
    tg = select_targets(batch, num_modes=6, ref_length=120.0)
    assert (int(tg.line[0]), int(tg.mode[0]), bool(tg.valid[0])) == (line, mode, True)


def test_target_mode_follows_arc_length_on_a_curved_line() -> None:
    radius = 20.0
    phi = 1.3  # the expert ends on the arc, 26 m along it
    end = (radius * math.sin(phi), radius * (1 - math.cos(phi)))
    batch = _batch_with(end, [_straight(-3.5), _arc(radius)])
    tg = select_targets(batch, num_modes=12, ref_length=120.0)  # PLUTO's 10 m bins
    assert int(tg.line[0]) == 1 and int(tg.mode[0]) == 2
    assert float(tg.s[0]) == pytest.approx(radius * phi, abs=0.05)
    assert abs(float(tg.d[0])) < 0.05


def test_target_ignores_padded_lines_uses_the_last_real_step_and_flags_missing_lines() -> None:
    # a padded line passes exactly through the endpoint: it must not be chosen
    batch = _batch_with((40.0, 7.0), [_straight(0.0), _straight(7.0)], valid_lines=[True, False])
    assert int(select_targets(batch, 6, 120.0).line[0]) == 0
    # only the first 30 steps are real: the endpoint is step 29 at x = 90 * 30/80 = 33.75
    batch = _batch_with((90.0, 0.0), [_straight(0.0)], valid_steps=30)
    tg = select_targets(batch, 6, 120.0)
    assert float(tg.s[0]) == pytest.approx(33.75, abs=1e-3) and int(tg.mode[0]) == 1
    no_lines = _batch_with((40.0, 0.0), [_straight(0.0)], valid_lines=[False])
    assert not bool(select_targets(no_lines, 6, 120.0).valid[0])
    no_future = _batch_with((40.0, 0.0), [_straight(0.0)], valid_steps=0)
    assert not bool(select_targets(no_future, 6, 120.0).valid[0])


def test_trajectory_loss_by_hand() -> None:
    target = torch.zeros(1, 80, 4)
    traj = target.clone()
    traj[..., 0] = 0.5  # SmoothL1(0.5) = 0.5 * 0.5^2 = 0.125
    traj[..., 2] = 2 * math.pi - 0.1  # wraps to -0.1: 0.5 * 0.01 = 0.005
    traj[..., 3] = 3.0  # |3| - 0.5 = 2.5
    valid = torch.ones(1, 80, dtype=torch.bool)
    assert float(trajectory_loss(traj, target, valid)) == pytest.approx(0.125 + 0.005 + 2.5, rel=1e-5)
    # steps that are not real do not count, whatever they hold
    traj[:, 40:] = 1e6
    valid[:, 40:] = False
    assert float(trajectory_loss(traj, target, valid)) == pytest.approx(0.125 + 0.005 + 2.5, rel=1e-5)


def test_velocity_loss_by_hand_prices_jitter_the_position_loss_hardly_sees() -> None:
    t = torch.arange(1, 81, dtype=torch.float32) * 0.1
    target = torch.zeros(1, 80, 4)
    target[0, :, 0] = 1.0 * t  # 1 m/s along x
    valid = torch.ones(1, 80, dtype=torch.bool)
    assert float(velocity_loss(target, target, valid)) == 0.0
    # the first point 0.1 m too far: 2 m/s then 0 m/s against 1 m/s, SmoothL1(±1) = 0.5 each
    jump = target.clone()
    jump[0, 0, 0] += 0.1
    assert float(velocity_loss(jump, target, valid)) == pytest.approx((0.5 + 0.5) / 80, rel=1e-5)
    # ±0.1 m of alternating jitter on every point: 2 m/s steps (SmoothL1(2) = 1.5) but a position
    # error of SmoothL1(0.1) = 0.005 per step
    jitter = target.clone()
    jitter[0, :, 0] += 0.1 * (-1.0) ** torch.arange(80)
    assert float(trajectory_loss(jitter, target, valid)) == pytest.approx(0.005, rel=1e-4)
    first = 0.5 * 1.0 ** 2  # step 1: 0.2 m in 0.1 s, 1 m/s too fast
    assert float(velocity_loss(jitter, target, valid)) == pytest.approx((first + 79 * 1.5) / 80, rel=1e-5)
    # relative: the same jitter on a 30 m/s motorway plan is 2 / 30 of the speed (SmoothL1: 0.5 ·
    # (2/30)^2), at walking speed (below the 1 m/s floor) it counts as in m/s
    fast, slow = target.clone(), target.clone()
    fast[0, :, 0] = 30.0 * t
    slow[0, :, 0] = 0.5 * t
    for base, per_step in ((fast, 0.5 * (2 / 30) ** 2), (slow, 1.5)):
        shaky = base.clone()
        shaky[0, :, 0] += 0.1 * (-1.0) ** torch.arange(80)
        first = 0.5 * (1.0 / max(float(base[0, 0, 0]) / 0.1, 1.0)) ** 2  # step 1: 1 m/s too fast
        assert float(velocity_loss(shaky, base, valid, form="relative")) == pytest.approx(
            (first + 79 * per_step) / 80, rel=1e-4)
    with pytest.raises(ValueError, match="one of absolute, relative"):
        velocity_loss(target, target, valid, form="percent")
    # a step that is not real removes both pairs it belongs to
    valid[0, 10] = False
    jump = target.clone()
    jump[0, 10, 0] = 1e6
    assert float(velocity_loss(jump, target, valid)) == 0.0


def _model_and_batch(n: int = 4, seed: int = 0) -> tuple[PlannerModel, PlanningBatch]:
    torch.manual_seed(seed)
    cfg = dataclasses.replace(preset("tiny"), dim=32, num_modes=4, fourier_bands=8, ego_state_dropout=0.0)
    rng = np.random.default_rng(seed)
    return PlannerModel(cfg), collate([random_features(rng) for _ in range(n)])


def _losses(model: PlannerModel, out: PlannerOutput, batch: PlanningBatch, **kw: Any) -> LossOutput:
    return compute_losses(out, batch, model.cfg.num_modes, model.cfg.ref_length, **kw)


def _eval_losses(model: PlannerModel, batch: PlanningBatch, **kw: Any) -> tuple[PlannerOutput, LossOutput]:
    """The model's output on ``batch`` in eval mode, without gradients, and its losses."""
    model.eval()
    with torch.no_grad():
        out = model(batch)
        return out, _losses(model, out, batch, **kw)


def _at_target(out: PlannerOutput, tg: Targets) -> torch.Tensor:
    """Each sample's trajectory at its target (line, mode)."""
    return out.trajectories[torch.arange(out.trajectories.shape[0]), tg.line, tg.mode]


def test_velocity_term_enters_the_total_only_with_its_weight() -> None:
    model, batch = _model_and_batch()
    out, plain = _eval_losses(model, batch)
    weighted = _losses(model, out, batch, weights=LossWeights(velocity=2.0))
    assert plain.velocity is None and "velocity" not in plain.scalars()
    by_hand = velocity_loss(_at_target(out, weighted.targets), batch.ego_future, batch.ego_future_valid)
    assert weighted.velocity is not None and float(weighted.velocity) == pytest.approx(float(by_hand), rel=1e-6)
    assert float(weighted.total) == pytest.approx(float(plain.total) + 2.0 * float(by_hand), rel=1e-5)


def test_classification_loss_is_cross_entropy_at_the_target_query() -> None:
    model, batch = _model_and_batch()
    out, loss = _eval_losses(model, batch)
    tg = loss.targets
    flat = out.scores.reshape(4, -1)
    label = tg.line * model.cfg.num_modes + tg.mode
    by_hand = -(flat.log_softmax(-1)[torch.arange(4), label]).mean()
    assert float(loss.cls) == pytest.approx(float(by_hand), rel=1e-5)
    # padded lines have (numerically) zero probability
    assert float(flat.softmax(-1)[:, 2 * model.cfg.num_modes:].sum()) == 0.0
    assert float(loss.plan) == pytest.approx(float(trajectory_loss(
        _at_target(out, tg), batch.ego_future, batch.ego_future_valid)), rel=1e-6)


def test_refinement_hook_replaces_the_target_trajectory() -> None:
    model, batch = _model_and_batch()
    seen: list[torch.Tensor] = []

    def perfect(traj: torch.Tensor, out: PlannerOutput, b: PlanningBatch) -> Refinement:
        seen.append(traj)
        return Refinement(trajectory=b.ego_future + 0.0 * traj, cost=torch.tensor(3.0))

    out = model(batch)
    loss = _losses(model, out, batch, refine=perfect)
    assert torch.equal(seen[0], _at_target(out, loss.targets))
    assert float(loss.plan.detach()) == 0.0 and float(loss.cost) == 3.0
    plain = _losses(model, out, batch)
    expected = float((plain.total - plain.plan).detach()) + 1e-2 * 3.0
    assert float(loss.total.detach()) == pytest.approx(expected, rel=1e-5)


def test_every_loss_decreases_when_overfitting_a_tiny_batch() -> None:
    model, batch = _model_and_batch(n=4, seed=1)
    opt = torch.optim.AdamW(model.parameters(), lr=2e-3)
    history = []
    for _ in range(40):
        out = model(batch)
        loss = _losses(model, out, batch)
        opt.zero_grad()
        loss.total.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 5.0)
        opt.step()
        history.append(loss.scalars())
    first, last = history[0], history[-1]
    assert last["total"] < 0.5 * first["total"]
    for term in ("plan", "pred", "ref_free", "cls"):
        assert last[term] < first[term], term


def test_prediction_loss_by_hand_and_padding_ignored() -> None:
    _, batch = _model_and_batch()
    real = batch.agent_future_valid.unsqueeze(-1)
    exact = torch.where(real, batch.agent_future, torch.full_like(batch.agent_future, 1e4))
    assert float(prediction_loss(exact, batch)) == 0.0
    shifted = exact + torch.tensor([0.5, 0.0, 2 * math.pi])  # 0.125 in x; a full turn is no heading error
    assert float(prediction_loss(shifted, batch)) == pytest.approx(0.125, rel=1e-4)
