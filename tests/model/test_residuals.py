"""Residual groups: analytic Jacobians vs central finite differences, hand-computed values, input errors."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any

import pytest
import torch
from torch import Tensor

from diffplan.errors import DataError
from diffplan.model.optimizer import (
    GROUP_NAMES,
    RESIDUAL_GROUPS,
    CategorySwitches,
    CostWeights,
    RefinementProblem,
    Residual,
    ResidualConfig,
    Scene,
    TrajectoryContext,
)
from diffplan.model.optimizer.residuals import dense_jacobian, flat_rows

DT = 0.1
F64 = torch.float64


def _polyline(kind: str, heading0: float) -> Tensor:
    """(P, 2) 1 m spaced reference line starting 10 m behind the origin."""
    s = torch.arange(-10.0, 70.0, 1.0, dtype=F64)
    if kind == "straight":
        local = torch.stack([s, torch.zeros_like(s)], -1)
    elif kind == "curve":  # straight, then a left arc of radius 40 m
        ang = torch.clamp(s - 20.0, min=0.0) / 40.0
        x = torch.where(s < 20.0, s, 20.0 + 40.0 * torch.sin(ang))
        y = torch.where(s < 20.0, torch.zeros_like(s), 40.0 * (1.0 - torch.cos(ang)))
        local = torch.stack([x, y], -1)
    else:  # a 90 degree left corner 1 m ahead: a convex wedge where feet pin to the vertex
        x = torch.where(s < 1.0, s, torch.full_like(s, 1.0))
        y = torch.where(s < 1.0, torch.zeros_like(s), s - 1.0)
        local = torch.stack([x, y], -1)
    c, sn = math.cos(heading0), math.sin(heading0)
    return local @ torch.tensor([[c, sn], [-sn, c]], dtype=F64)


def _headings(line: Tensor) -> Tensor:
    d = line[1:] - line[:-1]
    h = torch.atan2(d[:, 1], d[:, 0])
    return torch.cat([h, h[-1:]])


def synthetic_problem(seed: int = 0, batch: int = 3, horizon: int = 80, kind: str = "curve",
                      heading0: float = 0.0, agents: bool = True, low_speed: bool = False) -> RefinementProblem:
    """Random but physically sensible states around a reference line, with agents nearby."""
    gen = torch.Generator().manual_seed(seed)
    line = _polyline(kind, heading0)
    p = line.shape[0]
    steps = torch.arange(1, horizon + 1, dtype=F64)
    speed0 = 0.3 if low_speed else 6.0
    speed = speed0 + 0.8 * torch.randn(batch, horizon, generator=gen, dtype=F64).cumsum(1) * 0.1
    if low_speed:  # speeds around and below 1 m/s, some negative
        speed = 0.5 + 0.8 * torch.randn(batch, horizon, generator=gen, dtype=F64)
    travel = speed.abs().cumsum(1) * DT
    idx = (travel + 10.0).round().long().clamp(0, p - 1)
    base = line[idx]  # (B, T, 2) near the line
    normal = torch.stack([-_headings(line)[idx].sin(), _headings(line)[idx].cos()], -1)
    lateral = 0.8 * torch.randn(batch, 1, 1, generator=gen, dtype=F64) + 0.3 * torch.sin(steps / 9.0)[None, :, None]
    xy = base + lateral * normal + 0.05 * torch.randn(batch, horizon, 2, generator=gen, dtype=F64)
    heading = _headings(line)[idx] + 0.08 * torch.randn(batch, horizon, generator=gen, dtype=F64)
    init = torch.cat([xy, heading[..., None], speed[..., None]], -1)
    current = torch.tensor([0.0, 0.0, heading0, speed0], dtype=F64).repeat(batch, 1)
    n = 4 if agents else 0
    # agents: one ahead on the ego path, one beside, one behind, one far away
    offsets = torch.tensor([[6.0, 0.3], [3.0, 3.5], [-8.0, 0.0], [40.0, 30.0]], dtype=F64)[:n]
    along = torch.stack([_headings(line)[idx].cos(), _headings(line)[idx].sin()], -1)
    ahead, side = offsets[None, :, None, :1], offsets[None, :, None, 1:]
    agent_xy = base[:, None] + ahead * along[:, None] + side * normal[:, None]
    agent_h = heading[:, None].expand(-1, n, -1)
    agent_xyh = torch.cat([agent_xy, agent_h[..., None]], -1)
    mask = torch.ones(batch, n, horizon, dtype=torch.bool)
    if n:
        mask[:, 1, ::7] = False
    return RefinementProblem(
        init=init, current=current, ref_xy=line.expand(batch, -1, -1).clone(),
        ref_heading=_headings(line).expand(batch, -1).clone(), ref_speed_limit=torch.full((batch, p), 8.0, dtype=F64),
        ref_mask=torch.ones(batch, p, dtype=torch.bool), agent_xyh=agent_xyh,
        agent_size=torch.tensor([4.5, 2.0], dtype=F64).expand(batch, n, 2).clone(), agent_mask=mask,
    )


def _repeat(problem: RefinementProblem, k: int) -> RefinementProblem:
    """Each scene repeated k times (scene-major)."""
    return dataclasses.replace(problem, **{f.name: getattr(problem, f.name).repeat_interleave(k, 0)
                                           for f in dataclasses.fields(problem)
                                           if isinstance(getattr(problem, f.name), Tensor)})


def _check_jacobian(res: Residual, problem: RefinementProblem, cfg: ResidualConfig | None = None) -> None:
    """Central differences for all T x 4 variables at once, as extra scenes of one batch."""
    cfg = cfg or ResidualConfig()
    scene = Scene.prepare(problem, cfg)
    u = problem.init
    b, t = u.shape[:2]
    analytic = dense_jacobian(res.jacobian(TrajectoryContext(scene, u)), res.valid_slots(scene))  # (B, R, T, 4)
    h = 1e-6
    bump = h * torch.eye(t * 4, dtype=u.dtype).reshape(t * 4, t, 4)
    shifted = torch.cat([u[:, None] + bump, u[:, None] - bump], dim=1).reshape(-1, t, 4)  # (B * 2 * 4T, T, 4)
    big = Scene.prepare(_repeat(problem, 2 * t * 4), cfg)
    rows = flat_rows(res.error(TrajectoryContext(big, shifted)), res.valid_slots(big)).reshape(b, 2, t * 4, -1)
    numeric = ((rows[:, 0] - rows[:, 1]) / (2 * h)).permute(0, 2, 1).reshape(analytic.shape)
    err = (analytic - numeric).abs()
    assert float(err.max()) < 1e-5 * max(1.0, float(numeric.abs().max())), (res.name, float(err.max()))
    assert float(analytic.abs().max()) > 0, f"{res.name}: Jacobian identically zero in this test"


@pytest.mark.parametrize("cls", RESIDUAL_GROUPS, ids=GROUP_NAMES)
@pytest.mark.parametrize(
    "case",
    [dict(kind="curve"), dict(kind="straight", heading0=math.pi - 0.02), dict(kind="corner", low_speed=True)],
    ids=["curve", "wrap", "corner-low-speed"],
)
def test_jacobian_matches_finite_differences(cls: type[Residual], case: dict) -> None:
    problem = synthetic_problem(seed=7, batch=2, horizon=40, **case)
    _check_jacobian(cls(), problem)


def test_test_states_cover_the_branches() -> None:
    """The Jacobian cases above exercise clipping, thresholds, wrap, pinned feet and active safety."""
    cfg = ResidualConfig()
    wrap_case = synthetic_problem(seed=7, batch=2, horizon=40, kind="straight", heading0=math.pi - 0.02)
    assert bool((wrap_case.init[..., 2] > math.pi).any()) and bool((wrap_case.init[..., 2] < math.pi).any())
    low = synthetic_problem(seed=7, batch=2, horizon=40, kind="corner", low_speed=True)
    assert bool((low.init[..., 3] < 0).any()) and bool((low.init[..., 3] > 1).any())
    scene = Scene.prepare(low, cfg)
    ctx = TrajectoryContext(scene, low.init)
    assert bool((~ctx.projection.free).any())  # some feet pinned to the corner vertex
    assert bool((ctx.steering.delta.abs() > cfg.max_steer).any())  # steering clip active
    acc = ctx.acceleration
    assert bool((acc > cfg.acc_max).any()) and bool((acc < cfg.acc_min).any())
    curve = synthetic_problem(seed=7, batch=2, horizon=40, kind="curve")
    safety = RESIDUAL_GROUPS[GROUP_NAMES.index("safety")]()
    assert float(safety.error(TrajectoryContext(Scene.prepare(curve, cfg), curve.init)).max()) > 0


def _straight_problem(states: Tensor, current: Tensor, agents: Tensor | None = None) -> RefinementProblem:
    t = states.shape[0]
    line = torch.stack([torch.arange(-10.0, 200.0, dtype=F64), torch.zeros(210, dtype=F64)], -1)
    n = 0 if agents is None else agents.shape[0]
    xyh = torch.zeros(1, n, t, 3, dtype=F64) if agents is None else agents[None]
    return RefinementProblem(
        init=states[None], current=current[None], ref_xy=line[None], ref_heading=torch.zeros(1, 210, dtype=F64),
        ref_speed_limit=torch.full((1, 210), 10.0, dtype=F64), ref_mask=torch.ones(1, 210, dtype=torch.bool),
        agent_xyh=xyh, agent_size=torch.tensor([[4.5, 2.0]], dtype=F64).expand(n, 2)[None],
        agent_mask=torch.ones(1, n, t, dtype=torch.bool),
    )


def _errors(problem: RefinementProblem) -> dict[str, Tensor]:
    scene = Scene.prepare(problem, ResidualConfig())
    ctx = TrajectoryContext(scene, problem.init)
    return {cls.name: flat_rows(cls().error(ctx), cls().valid_slots(scene))[0] for cls in RESIDUAL_GROUPS}


def test_straight_constant_speed_has_zero_dynamics_residuals() -> None:
    v, t = 7.0, 80
    steps = torch.arange(1, t + 1, dtype=F64)
    states = torch.stack([v * DT * steps, torch.zeros(t, dtype=F64), torch.zeros(t, dtype=F64),
                          torch.full((t,), v, dtype=F64)], -1)
    err = _errors(_straight_problem(states, torch.tensor([0.0, 0.0, 0.0, v], dtype=F64)))
    for name in ("kinematics", "acceleration", "jerk", "steering", "steering_rate", "lane_position", "lane_heading"):
        assert float(err[name].abs().max()) < 1e-12, name
    assert torch.allclose(err["speed"], torch.full((t,), v - 10.0, dtype=F64))
    assert err["safety"].shape == (16,) and float(err["safety"].abs().max()) == 0.0


@pytest.mark.parametrize(("accel", "expected"), [(3.0, 0.03 + 0.6), (-5.0, 0.05 + 0.95), (1.0, 0.01)])
def test_known_acceleration(accel: float, expected: float) -> None:
    t, v0 = 80, 20.0
    steps = torch.arange(1, t + 1, dtype=F64)
    v = v0 + accel * DT * steps
    x = torch.cumsum(torch.cat([torch.tensor([v0], dtype=F64), v[:-1]]) * DT, 0)
    states = torch.stack([x, torch.zeros(t, dtype=F64), torch.zeros(t, dtype=F64), v], -1)
    err = _errors(_straight_problem(states, torch.tensor([0.0, 0.0, 0.0, v0], dtype=F64)))
    assert torch.allclose(err["acceleration"], torch.full((t,), expected, dtype=F64), atol=1e-9)
    assert float(err["jerk"].abs().max()) < 1e-9
    assert float(err["kinematics"].abs().max()) < 1e-12


def test_known_jerk_heading_lane_and_safety_values() -> None:
    t = 80
    steps = torch.arange(1, t + 1, dtype=F64)
    v = torch.full((t,), 5.0, dtype=F64)
    v[40:] += 0.1  # one speed step: a = +1 then 0, jerk = +10 then -10
    states = torch.stack([5.0 * DT * steps, torch.full((t,), 2.0, dtype=F64), torch.full((t,), 3.0, dtype=F64), v], -1)
    ahead = torch.stack([states[:, 0] + 6.0, torch.full((t,), 2.3, dtype=F64), torch.zeros(t, dtype=F64)], -1)
    behind = torch.stack([states[:, 0] - 9.0, torch.full((t,), 2.0, dtype=F64), torch.zeros(t, dtype=F64)], -1)
    beside = torch.stack([states[:, 0] + 1.0, torch.full((t,), 6.0, dtype=F64), torch.zeros(t, dtype=F64)], -1)
    err = _errors(_straight_problem(states, torch.tensor([0.0, 2.0, 3.0, 5.0], dtype=F64),
                                    torch.stack([behind, beside, ahead])))
    jerk = err["jerk"]
    # v steps up between states 40 and 41: a_40 = 1, j_39 = +10, j_40 = -10
    assert math.isclose(float(err["acceleration"][40]), 0.01, abs_tol=1e-9)
    assert math.isclose(float(jerk[39]), 0.1 + (10.0 - 4.13), abs_tol=1e-9)
    assert math.isclose(float(jerk[40]), 0.1 + (10.0 - 4.13), abs_tol=1e-9)
    assert float(jerk[:39].abs().max()) < 1e-9 and float(jerk[41:].abs().max()) < 1e-9
    lane = err["lane_position"].reshape(t, 2)
    assert torch.allclose(lane, torch.tensor([0.0, 2.0], dtype=F64).expand(t, 2))
    assert torch.allclose(err["lane_heading"], torch.full((8,), 3.0, dtype=F64))
    d_safe = (5.176 + 4.5) / 2 + 5.0
    assert torch.allclose(err["safety"], torch.full((16,), d_safe - math.hypot(6.0, 0.3), dtype=F64))


def test_heading_residual_wraps() -> None:
    t = 80
    steps = torch.arange(1, t + 1, dtype=F64)
    line_heading = -3.0
    states = torch.stack([5.0 * DT * steps, torch.zeros(t, dtype=F64), torch.full((t,), 3.0, dtype=F64),
                          torch.full((t,), 5.0, dtype=F64)], -1)
    problem = _straight_problem(states, torch.tensor([0.0, 0.0, 3.0, 5.0], dtype=F64))
    problem = _replace(problem, ref_heading=torch.full_like(problem.ref_heading, line_heading))
    err = _errors(problem)
    assert torch.allclose(err["lane_heading"], torch.full((8,), 6.0 - 2 * math.pi, dtype=F64))


def test_constant_turn_steering() -> None:
    t, v, yaw_rate = 80, 4.0, 0.3
    theta = yaw_rate * DT * torch.arange(1, t + 1, dtype=F64)
    states = torch.stack([torch.zeros(t, dtype=F64), torch.zeros(t, dtype=F64), theta, torch.full((t,), v, dtype=F64)],
                         -1)
    err = _errors(_straight_problem(states, torch.tensor([0.0, 0.0, 0.0, v], dtype=F64)))
    expected = math.atan(3.089 * yaw_rate / v)
    assert torch.allclose(err["steering"], torch.full((t,), expected, dtype=F64))
    assert float(err["steering_rate"].abs().max()) < 1e-9


def test_pinned_foot_at_a_convex_corner() -> None:
    line = torch.tensor([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]], dtype=F64)
    p = torch.tensor([12.0, -3.0], dtype=F64)  # beyond the corner, outside both segments
    states = torch.cat([p, torch.tensor([0.0, 1.0], dtype=F64)]).expand(2, 4).clone()
    problem = RefinementProblem(
        init=states[None], current=torch.zeros(1, 4, dtype=F64), ref_xy=line[None],
        ref_heading=torch.tensor([[0.0, math.pi / 2, math.pi / 2]], dtype=F64),
        ref_speed_limit=torch.ones(1, 3, dtype=F64), ref_mask=torch.ones(1, 3, dtype=torch.bool),
        agent_xyh=torch.zeros(1, 0, 2, 3, dtype=F64), agent_size=torch.zeros(1, 0, 2, dtype=F64),
        agent_mask=torch.zeros(1, 0, 2, dtype=torch.bool),
    )
    scene = Scene.prepare(problem, ResidualConfig())
    ctx = TrajectoryContext(scene, problem.init)
    res = RESIDUAL_GROUPS[GROUP_NAMES.index("lane_position")]()
    assert torch.allclose(res.error(ctx)[0, 0], torch.tensor([2.0, -3.0], dtype=F64))
    jac = res.jacobian(ctx)[0, 0, :, 1, :2]
    assert torch.allclose(jac, torch.eye(2, dtype=F64))


def test_points_beyond_the_ends_project_onto_the_extension() -> None:
    line = torch.tensor([[0.0, 0.0], [10.0, 0.0]], dtype=F64)
    states = torch.tensor([[[-4.0, 1.0, 0.0, 1.0], [15.0, -2.0, 0.0, 1.0]]], dtype=F64)
    problem = RefinementProblem(
        init=states, current=torch.zeros(1, 4, dtype=F64), ref_xy=line[None], ref_heading=torch.zeros(1, 2, dtype=F64),
        ref_speed_limit=torch.ones(1, 2, dtype=F64), ref_mask=torch.ones(1, 2, dtype=torch.bool),
        agent_xyh=torch.zeros(1, 0, 2, 3, dtype=F64), agent_size=torch.zeros(1, 0, 2, dtype=F64),
        agent_mask=torch.zeros(1, 0, 2, dtype=torch.bool),
    )
    ctx = TrajectoryContext(Scene.prepare(problem, ResidualConfig()), problem.init)
    proj = ctx.projection
    assert torch.allclose(proj.foot[0], torch.tensor([[-4.0, 0.0], [15.0, 0.0]], dtype=F64))
    assert torch.allclose(proj.arc_length()[0], torch.tensor([-4.0, 15.0], dtype=F64))
    assert torch.allclose(proj.lateral()[0], torch.tensor([1.0, -2.0], dtype=F64))


def test_scene_without_reference_line_gets_zero_weight() -> None:
    problem = synthetic_problem(batch=2)
    mask = problem.ref_mask.clone()
    mask[1] = False
    problem = _replace(problem, ref_mask=mask)
    scene = Scene.prepare(problem, ResidualConfig())
    for cls in RESIDUAL_GROUPS:
        factor = cls().scene_weight(scene)
        if cls.category in ("efficiency", "safety"):
            assert factor is not None and factor.tolist() == [1.0, 0.0]
        else:
            assert factor is None
    ctx = TrajectoryContext(scene, problem.init)
    for cls in RESIDUAL_GROUPS:
        assert bool(torch.isfinite(cls().error(ctx)).all()) and bool(torch.isfinite(cls().jacobian(ctx)).all())


def _replace(problem: RefinementProblem, **changes: Any) -> RefinementProblem:
    return dataclasses.replace(problem, **changes)


@pytest.mark.parametrize(
    ("field", "change"),
    [
        ("current", lambda p: p.current[:, :3]),
        ("ref_mask", lambda p: p.ref_mask.float()),
        ("ref_mask", lambda p: torch.cat([torch.zeros_like(p.ref_mask[:, :1]), p.ref_mask[:, 1:]], 1)),
        ("ref_xy", lambda p: torch.where(torch.arange(p.ref_xy.shape[1])[None, :, None] == 3, math.nan, p.ref_xy)),
        ("agent_size", lambda p: -p.agent_size),
        ("agent_size", lambda p: torch.full_like(p.agent_size, math.nan)),
        ("agent_xyh", lambda p: p.agent_xyh[:, :, :5]),
        ("agent_xyh", lambda p: torch.where(p.agent_mask[..., None], math.inf, p.agent_xyh)),
        ("ref_speed_limit", lambda p: torch.full_like(p.ref_speed_limit, -math.inf)),
    ],
)
def test_validate_names_the_bad_field(field: str, change: Callable[[RefinementProblem], Tensor]) -> None:
    problem = synthetic_problem(batch=2, horizon=10)
    bad = _replace(problem, **{field: change(problem)})
    with pytest.raises(DataError) as info:
        bad.validate()
    assert field.split("_")[0] in info.value.field
    assert info.value.path == "RefinementProblem"


def test_validate_accepts_what_only_looks_suspicious() -> None:
    """Non-finite values where the masks say invalid, and finite values whose sum overflows."""
    problem = synthetic_problem(batch=2, horizon=10)
    assert bool(problem.agent_mask.any()) and not bool(problem.agent_mask.all())
    masked = _replace(problem, agent_xyh=torch.where(problem.agent_mask[..., None], problem.agent_xyh, math.nan))
    masked.validate()
    assert problem.ref_xy.dtype == torch.float64
    huge = _replace(problem, ref_xy=torch.full_like(problem.ref_xy, 1e308))  # the sum overflows, no value does
    huge.validate()


def test_kinematics_cannot_be_switched_off() -> None:
    with pytest.raises(ValueError, match="kinematics"):
        CostWeights(torch.ones(1, len(GROUP_NAMES)), tuple(c != "kinematics" for c in
                                                            [cls.category for cls in RESIDUAL_GROUPS]))
    weights = CostWeights.constant([1.0] * len(GROUP_NAMES), CategorySwitches(comfort=False))
    assert [n for n, on in zip(GROUP_NAMES, weights.enabled) if not on] == ["acceleration", "jerk"]
