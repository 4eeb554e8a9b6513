"""Our LM against Theseus 0.2.3's ``LevenbergMarquardt`` on the identical problem from real data.

The reference objective is written here independently: one ``th.Vector(dof=4T)`` variable,
one ``th.AutoDiffCostFunction`` per residual group computing the residual formulas in plain
torch (Theseus differentiates them itself), a ``th.ScaleCostWeight`` per group from our weights,
``th.CholeskyDenseSolver`` and ``backward_mode="unroll"``. The agents' Frenet coordinates come
from ``diffplan.geometry.project_to_polyline`` (numpy), not from our torch projection.

Tolerances (float64): solutions max |ours - theseus| < 1e-6 m; gradients of a loss on the
solution w.r.t. the initial trajectory and the weights: max |diff| / max |theseus| < 1e-5.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from torch import Tensor

from diffplan.geometry import project_to_polyline
from diffplan.model.optimizer import GROUP_NAMES, CostWeights, LMConfig, RefinementProblem, TrajectoryRefiner
from diffplan.model.optimizer.residuals import ResidualConfig, tie_tolerance

from .optimizer_scenes import build_scenes

with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    th = pytest.importorskip("theseus")

SOLUTION_TOL = 1e-6
GRAD_TOL = 1e-5


# ---------------------------------------------------------------------------------------------
# reference residual formulas (plain torch, vmap-compatible; u is (B, 4T))
# ---------------------------------------------------------------------------------------------

def _wrap(a: Tensor) -> Tensor:
    return torch.remainder(a + math.pi, 2 * math.pi) - math.pi


def _states(u: Tensor, current: Tensor) -> Tensor:
    return torch.cat([current[:, None, :], u.reshape(u.shape[0], -1, 4)], dim=1)


def _project(p: Tensor, xy: Tensor, valid: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Foot (B, M, 2), arc length, signed offset and chosen segment (B, M) of p on the polyline.

    The segment choice is made on detached points (it is not differentiated).
    """
    a, ab = xy[:, :-1], xy[:, 1:] - xy[:, :-1]
    ok = (valid[:, :-1] * valid[:, 1:]) > 0.5
    len2 = torch.where(ok, (ab * ab).sum(-1), torch.ones_like(ok, dtype=xy.dtype))
    fixed = p.detach()
    rel = fixed[:, :, None, :] - a[:, None]
    t_all = (rel * ab[:, None]).sum(-1) / len2[:, None]
    foot_all = a[:, None] + t_all.clamp(0, 1)[..., None] * ab[:, None]
    gap = ((fixed[:, :, None, :] - foot_all) ** 2).sum(-1)
    gap = torch.where(ok[:, None], gap, torch.full_like(gap, math.inf))
    # ties (points beyond a shared segment end) go to the lowest index, within the same tolerance
    tol = tie_tolerance(gap.dtype)
    tie = gap <= gap.min(-1, keepdim=True).values * (1 + tol) + tol
    k = tie.to(torch.int8).argmax(-1)  # (B, M)
    count = ok.shape[1]
    order = torch.arange(count, device=xy.device).expand_as(ok)
    first = torch.where(ok, order, count).amin(-1, keepdim=True)
    last = torch.where(ok, order, -1).amax(-1, keepdim=True)
    ak = torch.gather(a, 1, k[..., None].expand(-1, -1, 2))
    abk = torch.gather(ab, 1, k[..., None].expand(-1, -1, 2))
    tk = ((p - ak) * abk).sum(-1) / torch.gather(len2, 1, k)
    extend = ((k == first) & (tk < 0)) | ((k == last) & (tk > 1))
    tk = torch.where(extend, tk, tk.clamp(0, 1))
    foot = ak + tk[..., None] * abk
    seg_len = torch.gather(len2, 1, k).sqrt()
    s0 = torch.cumsum(torch.where(ok, len2.sqrt(), torch.zeros_like(len2)), dim=1)
    s = torch.gather(s0, 1, k) - seg_len + tk * seg_len
    unit = abk / seg_len[..., None]
    d = unit[..., 0] * (p - foot)[..., 1] - unit[..., 1] * (p - foot)[..., 0]
    return foot, s, d, k


def _speed(u: Tensor, current: Tensor, xy: Tensor, valid: Tensor, limit: Tensor) -> Tensor:
    st = _states(u, current)
    gap = ((st[:, 1:, None, :2].detach() - xy[:, None]) ** 2).sum(-1)
    near = torch.where(valid[:, None] > 0.5, gap, torch.full_like(gap, math.inf)).argmin(-1)
    return st[:, 1:, 3] - torch.gather(limit, 1, near)


def _lane_position(u: Tensor, current: Tensor, xy: Tensor, valid: Tensor) -> Tensor:
    st = _states(u, current)
    foot, _, _, _ = _project(st[:, 1:, :2], xy, valid)
    return (st[:, 1:, :2] - foot).flatten(1)


def _lane_heading(steps: list[int]) -> Callable[..., Tensor]:
    def err(u: Tensor, current: Tensor, xy: Tensor, valid: Tensor, ref_heading: Tensor) -> Tensor:
        st = _states(u, current)[:, steps]
        _, _, _, seg = _project(st[..., :2], xy, valid)
        # theta_ref: the problem's heading of the chosen segment (stored at its start point)
        return _wrap(st[..., 2] - torch.gather(ref_heading, 1, seg))

    return err


def _acc(u: Tensor, current: Tensor, cfg: ResidualConfig) -> Tensor:
    v = _states(u, current)[..., 3]
    return (v[:, 1:] - v[:, :-1]) / cfg.dt


def _acceleration(cfg: ResidualConfig) -> Callable[..., Tensor]:
    def err(u: Tensor, current: Tensor) -> Tensor:
        a = _acc(u, current, cfg)
        return 0.01 * a.abs() + torch.relu(a - 2.40) + torch.relu(-4.05 - a)

    return err


def _jerk(cfg: ResidualConfig) -> Callable[..., Tensor]:
    def err(u: Tensor, current: Tensor) -> Tensor:
        a = _acc(u, current, cfg)
        j = (a[:, 1:] - a[:, :-1]) / cfg.dt
        return 0.01 * j.abs() + torch.relu(j.abs() - 4.13)

    return err


def _safety(steps: list[int], cfg: ResidualConfig, ego: tuple[float, float]) -> Callable[..., Tensor]:
    length, width = ego

    def err(u: Tensor, current: Tensor, xy: Tensor, valid: Tensor, axy: Tensor, amask: Tensor, asd: Tensor,
            asize: Tensor) -> Tensor:
        p = _states(u, current)[:, steps, :2]  # (B, K, 2)
        _, s_e, d_e, _ = _project(p, xy, valid)
        la, wa = asize[..., 0:1], asize[..., 1:2]  # (B, N, 1)
        safe = (length + la) / 2 + 5.0
        ds = asd[..., 0] - s_e[:, None]
        inside = (amask > 0.5) & (ds > -(length + la) / 2) & (ds < safe + 5.0) & (
            (asd[..., 1] - d_e[:, None]).abs() < (width + wa) / 2 + 1.0)
        dist = ((p[:, None] - axy) ** 2).sum(-1).sqrt()  # (B, N, K)
        pick = torch.where(inside, dist.detach(), torch.full_like(dist, math.inf)).argmin(1, keepdim=True)
        d_pick = torch.gather(dist, 1, pick)[:, 0]
        s_pick = torch.gather(safe.expand_as(dist), 1, pick)[:, 0]
        return torch.where(inside.any(1), torch.relu(s_pick - d_pick), torch.zeros_like(d_pick))

    return err


def _kinematics(cfg: ResidualConfig) -> Callable[..., Tensor]:
    def err(u: Tensor, current: Tensor) -> Tensor:
        st = _states(u, current)
        x, y, h, v = st[..., 0], st[..., 1], st[..., 2], st[..., 3]
        ex = (x[:, 1:] - x[:, :-1]) - v[:, :-1] * torch.cos(h[:, :-1]) * cfg.dt
        ey = (y[:, 1:] - y[:, :-1]) - v[:, :-1] * torch.sin(h[:, :-1]) * cfg.dt
        return torch.stack([ex, ey], -1).flatten(1)

    return err


def _delta(u: Tensor, current: Tensor, cfg: ResidualConfig, wheelbase: float) -> Tensor:
    st = _states(u, current)
    kappa = _wrap(st[:, 1:, 2] - st[:, :-1, 2]) / cfg.dt / st[:, :-1, 3].clamp(min=1.0)
    return torch.atan(wheelbase * kappa)


def _steering(cfg: ResidualConfig, wheelbase: float) -> Callable[..., Tensor]:
    def err(u: Tensor, current: Tensor) -> Tensor:
        return _delta(u, current, cfg, wheelbase).clamp(-math.pi / 3, math.pi / 3)

    return err


def _steering_rate(cfg: ResidualConfig, wheelbase: float) -> Callable[..., Tensor]:
    def err(u: Tensor, current: Tensor) -> Tensor:
        delta = _delta(u, current, cfg, wheelbase)
        return (delta[:, 1:] - delta[:, :-1]) / cfg.dt

    return err


# ---------------------------------------------------------------------------------------------
# the Theseus problem
# ---------------------------------------------------------------------------------------------

def reference_inputs(problem: RefinementProblem, cfg: ResidualConfig) -> dict[str, Tensor]:
    """Aux tensors of the Theseus objective (agents' Frenet coordinates from numpy geometry)."""
    steps = list(cfg.steps_within(cfg.safety_steps, problem.horizon))
    idx = [s - 1 for s in steps]
    axy = problem.agent_xyh[:, :, idx, :2]
    amask = problem.agent_mask[:, :, idx]
    asd = torch.zeros_like(axy)
    for b in range(problem.batch_size):
        line = problem.ref_xy[b, problem.ref_mask[b]].numpy()
        pts = axy[b].reshape(-1, 2).numpy()
        s, d, _ = project_to_polyline(pts, line)
        asd[b] = torch.as_tensor(np.stack([s, d], -1)).reshape(asd[b].shape)
    dt = problem.init.dtype
    return {
        "current": problem.current, "ref_xy": problem.ref_xy, "ref_valid": problem.ref_mask.to(dt),
        "ref_limit": problem.ref_speed_limit, "ref_heading": problem.ref_heading,
        "agent_xy": torch.where(amask[..., None], axy, 0.0), "agent_mask": amask.to(dt), "agent_sd": asd,
        "agent_size": problem.agent_size,
    }


def build_theseus_layer(problem: RefinementProblem, lm: LMConfig, cfg: ResidualConfig | None = None,
                        ) -> tuple[Any, dict[str, Tensor]]:
    """(TheseusLayer, aux input tensors) for ``problem``; the weights enter as ``w_<group>``."""
    cfg = cfg or ResidualConfig()
    b, horizon, dtype = problem.batch_size, problem.horizon, problem.init.dtype
    aux = reference_inputs(problem, cfg)
    var = {k: th.Variable(v.clone(), name=k) for k, v in aux.items()}
    u = th.Vector(tensor=problem.init.reshape(b, -1).clone(), name="u")
    heading_steps = list(cfg.steps_within(cfg.heading_steps, horizon))
    safety_steps = list(cfg.steps_within(cfg.safety_steps, horizon))
    ref = ["current", "ref_xy", "ref_valid"]
    groups: dict[str, tuple[Callable[..., Tensor], list[str], int]] = {
        "speed": (_speed, [*ref, "ref_limit"], horizon),
        "lane_position": (_lane_position, ref, 2 * horizon),
        "lane_heading": (_lane_heading(heading_steps), [*ref, "ref_heading"], len(heading_steps)),
        "acceleration": (_acceleration(cfg), ["current"], horizon),
        "jerk": (_jerk(cfg), ["current"], horizon - 1),
        "safety": (_safety(safety_steps, cfg, (problem.ego_length, problem.ego_width)),
                   [*ref, "agent_xy", "agent_mask", "agent_sd", "agent_size"], len(safety_steps)),
        "kinematics": (_kinematics(cfg), ["current"], 2 * horizon),
        "steering": (_steering(cfg, problem.wheelbase), ["current"], horizon),
        "steering_rate": (_steering_rate(cfg, problem.wheelbase), ["current"], horizon - 1),
    }
    objective = th.Objective(dtype=dtype)
    for name in GROUP_NAMES:
        fn, names, dim = groups[name]
        weight = th.ScaleCostWeight(th.Variable(torch.ones(b, 1, dtype=dtype), name=f"w_{name}"))

        def err_fn(optim_vars: Any, aux_vars: Any, fn: Callable[..., Tensor] = fn) -> Tensor:
            return fn(optim_vars[0].tensor, *[v.tensor for v in aux_vars])

        objective.add(th.AutoDiffCostFunction([u], err_fn, dim, cost_weight=weight,
                                              aux_vars=[var[n] for n in names], name=name))
    optimizer = th.LevenbergMarquardt(
        objective, th.CholeskyDenseSolver, max_iterations=lm.max_iterations, step_size=lm.step_size,
        abs_err_tolerance=lm.abs_err_tolerance, rel_err_tolerance=lm.rel_err_tolerance,
    )
    return th.TheseusLayer(optimizer, vectorize=False), aux


def theseus_kwargs(lm: LMConfig) -> dict[str, Any]:
    return {
        "damping": lm.damping, "adaptive_damping": lm.adaptive_damping,
        "ellipsoidal_damping": lm.ellipsoidal_damping, "damping_eps": lm.damping_eps,
        "damping_accept": lm.damping_accept, "up_damping_ratio": lm.up_damping_ratio,
        "down_damping_ratio": lm.down_damping_ratio, "backward_mode": "unroll",
    }


def theseus_solve(layer: Any, aux: dict[str, Tensor], init: Tensor, weights: Tensor, lm: LMConfig) -> Tensor:
    """Run the Theseus layer from ``init`` (B, T, 4) with per-group ``weights`` (B, G)."""
    inputs = {"u": init.reshape(init.shape[0], -1), **aux}
    inputs.update({f"w_{name}": weights[:, g : g + 1] for g, name in enumerate(GROUP_NAMES)})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sol, _ = layer.forward(inputs, optimizer_kwargs=theseus_kwargs(lm))
    return sol["u"].reshape(init.shape)


def random_weights(batch: int, seed: int, dtype: torch.dtype = torch.float64) -> Tensor:
    """(B, G) positive weights around the default category factors."""
    gen = torch.Generator().manual_seed(seed)
    base = torch.tensor([1.0, 1.0, 1.0, 1.0, 0.3, 10.0, 3.0, 1.0, 1.0], dtype=dtype)
    return base * (0.5 + torch.rand(batch, len(GROUP_NAMES), generator=gen, dtype=dtype))


def loss_on(solution: Tensor, expert: Tensor) -> Tensor:
    return torch.nn.functional.smooth_l1_loss(solution, expert, reduction="sum")


# ---------------------------------------------------------------------------------------------
# tests
# ---------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def scenes(data_root: Path) -> Any:
    return build_scenes(data_root, current_steps=(10, 17, 24, 29), seeds=(3,))


def _max_rel(a: Tensor, b: Tensor) -> float:
    return float((a - b).abs().max() / b.abs().max())


@pytest.mark.parametrize("lm", [LMConfig(), LMConfig(linear_solver="banded", damping=1.0)], ids=["paper", "banded"])
def test_solution_and_gradients_match_theseus(scenes: Any, lm: LMConfig) -> None:
    problem, expert = scenes.problem, scenes.expert
    weights = random_weights(problem.batch_size, seed=1)

    init_o = problem.init.clone().requires_grad_(True)
    w_o = weights.clone().requires_grad_(True)
    ours = TrajectoryRefiner(lm_config=lm)(problem.with_init(init_o), CostWeights(w_o, (True,) * len(GROUP_NAMES)))
    loss_on(ours.trajectory, expert).backward()

    layer, aux = build_theseus_layer(problem, lm)
    init_t = problem.init.clone().requires_grad_(True)
    w_t = weights.clone().requires_grad_(True)
    sol_t = theseus_solve(layer, aux, init_t, w_t, lm)
    loss_on(sol_t, expert).backward()

    assert not bool(ours.fell_back.any())
    moved = (ours.trajectory - problem.init).detach().abs().amax(dim=(1, 2))
    assert float(moved.max()) > 1e-2  # the solver did move
    if lm.damping == LMConfig().damping:
        # with the paper's damping two of these scenes reject their first step while the others
        # accept: Theseus then counts them as converged and never moves them again
        assert int((moved == 0).sum()) == 2
    assert float((ours.trajectory - sol_t).detach().abs().max()) < SOLUTION_TOL
    assert init_o.grad is not None and init_t.grad is not None and w_o.grad is not None and w_t.grad is not None
    assert _max_rel(init_o.grad, init_t.grad) < GRAD_TOL
    assert _max_rel(w_o.grad, w_t.grad) < GRAD_TOL
    assert float(w_t.grad.abs().max()) > 0


def test_objective_value_matches_theseus(scenes: Any) -> None:
    problem = scenes.problem
    weights = random_weights(problem.batch_size, seed=2)
    layer, aux = build_theseus_layer(problem, LMConfig())
    inputs = {"u": problem.init.reshape(problem.batch_size, -1), **aux}
    inputs.update({f"w_{name}": weights[:, g : g + 1] for g, name in enumerate(GROUP_NAMES)})
    layer.objective.update(inputs)
    expected = layer.objective.error_metric()
    objective = TrajectoryRefiner().build_objective(problem, CostWeights(weights, (True,) * len(GROUP_NAMES)))
    assert torch.allclose(objective.cost(problem.init), expected, rtol=1e-12, atol=1e-9)
