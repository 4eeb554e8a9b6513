"""Banded linear solve, the LM loop, unrolled gradients, fallback and the module around it."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import pytest
import torch
from torch import Tensor

from diffplan.model.optimizer import (
    GROUP_NAMES,
    CategorySwitches,
    CostWeightNet,
    CostWeights,
    LMConfig,
    RefinementProblem,
    TrajectoryRefiner,
    optimizer_cost,
    solve_banded,
    solve_dense,
)
from diffplan.model.optimizer.residuals import dense_jacobian, flat_rows
from diffplan.model.optimizer.solver import band_to_dense

from .optimizer_scenes import build_scenes
from .test_residuals import synthetic_problem

F64 = torch.float64
ALL_ON = (True,) * len(GROUP_NAMES)


def random_band(batch: int, horizon: int, seed: int, dtype: torch.dtype = F64) -> Tensor:
    """SPD block-banded (B, T, 3, 4, 4) band: J^T J of random three-state windows plus a ridge."""
    gen = torch.Generator().manual_seed(seed)
    window = torch.randn(batch, horizon, 5, 12, generator=gen, dtype=dtype)
    full = window.mT @ window
    band = torch.zeros(batch, horizon + 2, 3, 4, 4, dtype=dtype)
    for j in range(3):
        for l in range(j, 3):
            band[:, j : j + horizon, l - j] += full[..., 4 * j : 4 * j + 4, 4 * l : 4 * l + 4]
    band = band[:, :horizon].clone()
    band[:, :, 0] += 0.1 * torch.eye(4, dtype=dtype)
    for d in (1, 2):
        band[:, horizon - d :, d] = 0.0
    return band


def dense_from_band_by_hand(band: Tensor) -> Tensor:
    """The symmetric matrix written out entry by entry (independent of the solver's scatter plan)."""
    b, t = band.shape[:2]
    out = torch.zeros(b, 4 * t, 4 * t, dtype=band.dtype)
    for i in range(t):
        for d in range(3):
            if i + d < t:
                out[:, 4 * i : 4 * i + 4, 4 * (i + d) : 4 * (i + d) + 4] = band[:, i, d]
                if d:
                    out[:, 4 * (i + d) : 4 * (i + d) + 4, 4 * i : 4 * i + 4] = band[:, i, d].mT
    return out


@pytest.mark.parametrize(("horizon", "steps"), [(80, 2), (80, 8), (10, 3), (7, 2), (5, 4)])
def test_banded_solve_equals_dense_linalg_solve(horizon: int, steps: int) -> None:
    band = random_band(3, horizon, seed=horizon + steps)
    rhs = torch.randn(3, horizon, 4, generator=torch.Generator().manual_seed(1), dtype=F64)
    dense = dense_from_band_by_hand(band)
    assert torch.equal(band_to_dense(band), dense)
    expected = torch.linalg.solve(dense, rhs.reshape(3, -1, 1)).reshape(3, horizon, 4)
    assert torch.allclose(solve_banded(band, rhs, steps), expected, rtol=1e-9, atol=1e-10)
    assert torch.allclose(solve_dense(band, rhs), expected, rtol=1e-9, atol=1e-10)


def test_banded_solve_gradient_matches_dense_autograd() -> None:
    horizon = 6
    band = random_band(2, horizon, seed=3)
    rhs = torch.randn(2, horizon, 4, generator=torch.Generator().manual_seed(2), dtype=F64)
    probe = torch.randn(2, horizon, 4, generator=torch.Generator().manual_seed(4), dtype=F64)
    grads = []
    for solve in (lambda b, r: solve_banded(b, r, 2), solve_dense, None):
        b_ = band.clone().requires_grad_(True)
        r_ = rhs.clone().requires_grad_(True)
        if solve is None:  # reference: autograd through torch.linalg.solve of the hand-built matrix
            x = torch.linalg.solve(dense_from_band_by_hand(b_), r_.reshape(2, -1, 1)).reshape(2, horizon, 4)
        else:
            x = solve(b_, r_)
        (x * probe).sum().backward()
        assert b_.grad is not None and r_.grad is not None
        # diagonal blocks enter symmetrically: compare their symmetric parts
        g = b_.grad.clone()
        g[:, :, 0] = 0.5 * (g[:, :, 0] + g[:, :, 0].mT)
        grads.append((g, r_.grad))
    for g, r in grads[:2]:
        assert torch.allclose(g, grads[2][0], atol=1e-10)
        assert torch.allclose(r, grads[2][1], atol=1e-10)


def test_banded_solve_gradcheck() -> None:
    horizon = 4
    band0 = random_band(1, horizon, seed=5)

    def f(diag_half: Tensor, off: Tensor, rhs: Tensor) -> Tensor:
        diag = diag_half + diag_half.mT  # a symmetric parametrisation of the diagonal blocks
        band = torch.cat([diag[:, :, None], off], dim=2)
        return solve_banded(band, rhs, 2)

    diag_half = (0.5 * band0[:, :, 0]).requires_grad_(True)
    off = band0[:, :, 1:].clone().requires_grad_(True)
    rhs = torch.randn(1, horizon, 4, dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(f, (diag_half, off, rhs))


@pytest.fixture(scope="module")
def real(data_root: Path) -> Any:
    return build_scenes(data_root, current_steps=(10, 20, 29), seeds=(5,))


def test_dense_and_sparse_products_give_the_same_normal_equations(real: Any) -> None:
    objective = TrajectoryRefiner().build_objective(real.problem, CostWeights.constant([1.0] * len(GROUP_NAMES)))
    dense, sparse = (objective.linearize(real.problem.init, mode) for mode in ("dense", "sparse"))
    assert torch.allclose(dense.hessian, sparse.hessian, rtol=1e-12, atol=1e-9)
    assert torch.allclose(dense.atb, sparse.atb, rtol=1e-12, atol=1e-9)
    assert torch.equal(dense.cost, sparse.cost)
    assert torch.allclose(dense.cost, objective.cost(real.problem.init), rtol=1e-13)
    # A^T A and A^T b against the dense Jacobian of all rows, formed independently
    ctx = objective.context(real.problem.init)
    rows, errs = [], []
    for res, w in zip(objective.residuals, objective.slot_weight):
        valid = res.valid_slots(objective.scene)
        jac = dense_jacobian(res.jacobian(ctx), valid).flatten(2)
        weight = flat_rows(w[..., None].expand(-1, -1, res.rows), valid)
        rows.append(jac * weight[..., None])
        errs.append(flat_rows(res.error(ctx), valid) * weight)
    a, b = torch.cat(rows, 1), -torch.cat(errs, 1)
    assert torch.allclose(band_to_dense(dense.hessian), a.mT @ a, rtol=1e-10, atol=1e-8)
    assert torch.allclose(dense.atb.flatten(1), (a.mT @ b[..., None])[..., 0], rtol=1e-10, atol=1e-8)


def test_lm_reduces_the_cost_on_real_noisy_trajectories(real: Any) -> None:
    refiner = TrajectoryRefiner(lm_config=LMConfig(damping=1.0))
    result = refiner(real.problem, CostWeights.constant([1.0] * len(GROUP_NAMES)))
    assert not bool(result.fell_back.any())
    assert bool((result.cost_final < 0.9 * result.cost_init).all())
    assert result.iterations == 5
    # and it leaves the fixed current state alone: the first step still follows from it kinematically
    moved = (result.trajectory - real.problem.init).abs().amax(dim=(1, 2))
    assert bool((moved > 1e-3).all())


def test_dense_and_banded_solvers_give_the_same_refinement(real: Any) -> None:
    weights = CostWeights.constant([1.0] * len(GROUP_NAMES))
    configs = (LMConfig(damping=1.0, linear_solver="dense"), LMConfig(damping=1.0, linear_solver="banded"),
               LMConfig(damping=1.0, linear_solver="banded", steps_per_block=8))
    out = [TrajectoryRefiner(lm_config=lm)(real.problem, weights).trajectory for lm in configs]
    assert float((out[0] - out[1]).abs().max()) < 1e-9
    assert float((out[0] - out[2]).abs().max()) < 1e-9


def test_unrolled_gradcheck_wrt_init_and_weights() -> None:
    problem = synthetic_problem(seed=3, batch=1, horizon=6, kind="curve")
    lm = LMConfig(max_iterations=3, damping=1.0, step_size=0.5)
    refiner = TrajectoryRefiner(lm_config=lm, validate_inputs=False)
    gen = torch.Generator().manual_seed(0)
    base = torch.tensor([1.0, 1.0, 1.0, 1.0, 0.3, 10.0, 3.0, 1.0, 1.0], dtype=F64)

    # three fixed random projections of the solution keep the number of backward passes small
    # while every input column of the Jacobian is still checked
    probe = torch.randn(problem.init.numel(), 3, generator=gen, dtype=F64)

    def solve(init: Tensor, weights: Tensor) -> Tensor:
        return refiner(problem.with_init(init), CostWeights(weights, ALL_ON)).trajectory.flatten() @ probe

    init = problem.init.clone().requires_grad_(True)
    weights = (base * (0.5 + torch.rand(1, len(GROUP_NAMES), generator=gen, dtype=F64))).requires_grad_(True)
    with torch.no_grad():
        res = refiner(problem, CostWeights(weights, ALL_ON))
    assert res.iterations == 3 and not bool(res.fell_back.any())
    assert torch.autograd.gradcheck(solve, (init, weights), eps=1e-6, atol=1e-5, rtol=1e-4)


def test_fallback_on_non_finite_input_and_counters() -> None:
    problem = synthetic_problem(seed=1, batch=3, horizon=20)
    init = problem.init.clone()
    init[1, 4, 0] = math.nan
    init.requires_grad_(True)
    refiner = TrajectoryRefiner()
    result = refiner(problem.with_init(init), CostWeights.constant([1.0] * len(GROUP_NAMES)))
    assert result.fell_back.tolist() == [False, True, False]
    assert bool(torch.isnan(result.trajectory[1, 4, 0]))
    assert torch.equal(result.trajectory[1].detach().nan_to_num(), init[1].detach().nan_to_num())
    assert bool(torch.isfinite(result.trajectory[[0, 2]]).all())
    assert (refiner.num_calls, refiner.num_scenes, refiner.num_fallbacks) == (1, 3, 1)
    # gradients of the healthy scenes stay finite; the fallen-back scene passes its gradient through
    result.trajectory[[0, 2]].sum().backward(retain_graph=True)
    assert init.grad is not None and bool(torch.isfinite(init.grad).all())
    assert float(init.grad[1].abs().max()) == 0.0
    refiner(problem, CostWeights.constant([1.0] * len(GROUP_NAMES)))
    assert (refiner.num_calls, refiner.num_scenes, refiner.num_fallbacks) == (2, 6, 1)


def test_fallback_when_the_cost_increases() -> None:
    problem = synthetic_problem(seed=2, batch=2, horizon=20)
    # no adaptive damping and an overshooting step: the cost goes up
    lm = LMConfig(adaptive_damping=False, damping=1e-9, step_size=40.0)
    refiner = TrajectoryRefiner(lm_config=lm)
    result = refiner(problem, CostWeights.constant([1.0] * len(GROUP_NAMES)))
    assert bool(result.fell_back.all())
    assert torch.equal(result.trajectory, problem.init)
    assert torch.equal(result.cost_final, result.cost_init)
    assert refiner.num_fallbacks == 2


def test_every_step_rejected_stops_after_three_attempts() -> None:
    problem = synthetic_problem(seed=2, batch=2, horizon=20)
    refiner = TrajectoryRefiner(lm_config=LMConfig(damping_accept=1e12))
    result = refiner(problem, CostWeights.constant([1.0] * len(GROUP_NAMES)))
    assert result.iterations == 3  # Theseus: _MAX_ALL_REJECT_ATTEMPTS retries, then convergence
    assert torch.equal(result.trajectory, problem.init)


def test_residual_dim_switches_and_optimizer_cost(real: Any) -> None:
    problem = real.problem
    full = TrajectoryRefiner()(problem, CostWeights.constant([1.0] * len(GROUP_NAMES)))
    # 80 speed + 160 lane + 8 heading + 80 acc + 79 jerk + 16 safety + 160 kinematics + 80 + 79 steering
    assert full.residual_dim == 742
    no_comfort = TrajectoryRefiner()(problem, CostWeights.constant([1.0] * len(GROUP_NAMES),
                                                                   CategorySwitches(comfort=False)))
    assert no_comfort.residual_dim == 742 - 80 - 79
    assert float((no_comfort.trajectory - full.trajectory).abs().max()) > 1e-3
    loss = optimizer_cost(full)
    assert math.isclose(float(loss), float(full.cost_final.mean() / 742), rel_tol=1e-12)


def test_weight_network_trains_through_the_refiner(real: Any) -> None:
    net = CostWeightNet(switches=CategorySwitches(safety=False)).double()
    weights = net()
    assert weights.values.shape == (1, len(GROUP_NAMES))
    expected = [0.0 if n == "safety" else 1.0 for n in GROUP_NAMES]
    assert torch.allclose(weights.values[0], torch.tensor(expected, dtype=F64))
    result = TrajectoryRefiner()(real.problem, weights)
    loss = torch.nn.functional.smooth_l1_loss(result.trajectory, real.expert) + 1e-2 * optimizer_cost(result)
    loss.backward()
    grads = [p.grad for p in net.parameters()]
    assert all(g is not None and bool(torch.isfinite(g).all()) for g in grads)
    assert any(float(g.abs().max()) > 0 for g in grads if g is not None)
    context_net = CostWeightNet(context_dim=3).double()
    assert context_net(torch.zeros(5, 3, dtype=F64)).values.shape == (5, len(GROUP_NAMES))
    with pytest.raises(ValueError, match="context"):
        context_net()


def test_no_agents_and_no_reference_line() -> None:
    problem = synthetic_problem(seed=4, batch=2, horizon=20, agents=False)
    mask = problem.ref_mask.clone()
    mask[0] = False
    problem = dataclasses.replace(problem, ref_mask=mask)
    result = TrajectoryRefiner()(problem, CostWeights.constant([1.0] * len(GROUP_NAMES)))
    assert not bool(result.fell_back.any())
    assert bool(torch.isfinite(result.trajectory).all())
    assert bool((result.cost_final <= result.cost_init).all())


def test_float32_problem(real: Any) -> None:
    problem: RefinementProblem = real.problem.to(torch.float32)
    result = TrajectoryRefiner()(problem, CostWeights.constant([1.0] * len(GROUP_NAMES)))
    ref64 = TrajectoryRefiner()(real.problem, CostWeights.constant([1.0] * len(GROUP_NAMES)))
    assert result.trajectory.dtype == torch.float32 and not bool(result.fell_back.any())
    # late in the solve the damped system has a condition number ~1e9, so float32 runs take a
    # slightly different path along nearly flat directions of the cost; the cost agrees to ~1 %
    assert torch.allclose(result.cost_final.double(), ref64.cost_final, rtol=1e-2)
