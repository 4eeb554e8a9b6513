"""Batch-1 inference refinement in numpy float64, without autograd: the torch path's numbers, faster.

At inference the planner refines one scene per step. The torch path then spends nearly all its
time in the fixed cost of thousands of tiny tensor operations; here the same residuals, Jacobians,
normal equations and Theseus LM rules run on (T,)-sized numpy arrays with as few operations as
possible (x and y kept apart, constant Jacobian entries written once, one product for all slot
blocks, one ``bincount`` into LAPACK's band storage), and the damped system is solved by LAPACK's
banded Cholesky. Every formula, the segment and safety-target choices and the acceptance rules
mirror :mod:`residuals`, :mod:`objective` and :func:`solver.levenberg_marquardt` one to one, so in
float64 the result equals the torch path's up to rounding (tests/model/test_fast_refine.py). A
float32 problem is solved in float64 and the result cast back.

Window columns: residual rows of slot t have Jacobian blocks on states t, t + 1, t + 2; column
4 * block + variable (x, y, heading, speed) of the (T, rows, 12) window, as in :mod:`objective`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache
from typing import Any, Generic, TypeVar

import numpy as np
from numpy.typing import NDArray
from scipy.linalg.lapack import dpbtrf, dpbtrs
from torch import Tensor

from diffplan.model.optimizer.problem import RefinementProblem
from diffplan.model.optimizer.residuals import GROUP_NAMES, SEARCH_WINDOW, ResidualConfig
from diffplan.model.optimizer.solver import _MAX_DAMPING, _MIN_DAMPING, BAND_ROWS, LMConfig

F = NDArray[np.float64]
B = NDArray[np.bool_]
I = NDArray[np.intp]

# the tie tolerance of ``residuals.tie_tolerance`` in float64
_TIE = 1e3 * float(np.finfo(np.float64).eps)

_NEEDS_REFERENCE = frozenset({"speed", "lane_position", "lane_heading", "safety"})
_ROWS = {"lane_position": 2, "kinematics": 2}


def _wrap(angle: F) -> F:
    return np.remainder(angle + math.pi, 2.0 * math.pi) - math.pi


def _scalar(value: float | Tensor) -> float:
    """A size given per scene as a (1,) tensor, or for the batch as a float."""
    return float(value[0]) if isinstance(value, Tensor) else float(value)


def residual_dim(names: tuple[str, ...], config: ResidualConfig, horizon: int) -> int:
    """Number of residual rows of the groups ``names`` (``Objective.dim``)."""
    counts = {"lane_heading": len(config.steps_within(config.heading_steps, horizon)),
              "safety": len(config.steps_within(config.safety_steps, horizon)),
              "jerk": horizon - 1, "steering_rate": horizon - 1}
    return sum(counts.get(name, horizon) * _ROWS.get(name, 1) for name in names)


_T = TypeVar("_T")


class _lazy(Generic[_T]):  # lower case: used like ``functools.cached_property``
    """``cached_property`` without its per-instance lock (Python 3.11 takes one on every first
    access, a noticeable share of a 5 ms refinement with a dozen lazy values per point)."""

    def __init__(self, compute: Callable[[Any], _T]) -> None:
        self.compute = compute
        self.name = compute.__name__

    def __get__(self, instance: Any, owner: type | None = None) -> _T:
        value = self.compute(instance)
        instance.__dict__[self.name] = value  # later reads find it there, before this descriptor
        return value


# ------------------------------------------------------------------ the reference line
@dataclass(frozen=True)
class _Projection:
    fx: F  # (M,) foot
    fy: F
    free: B  # the foot slides with the point
    tx: F  # unit tangent of the chosen segment
    ty: F
    heading: F
    arc: F
    lateral: F


class _Line:
    """One reference polyline as segments (``residuals.ReferenceLine`` for a single scene)."""

    # columns of ``table``
    AX, AY, ABX, ABY, INV, PEN, LO, HI, TX, TY, S0, LEN, HEADING = range(13)

    def __init__(self, xy: F, mask: B, heading: F, limit: F) -> None:
        if len(mask) < 2:  # pad with invalid points so that the dummy segment exists
            pad = 2 - len(mask)
            xy = np.concatenate([xy, np.zeros((pad, 2))])
            mask, heading = np.concatenate([mask, np.zeros(pad, bool)]), np.concatenate([heading, np.zeros(pad)])
            limit = np.concatenate([limit, np.zeros(pad)])
        xy = np.where(mask[:, None], xy, 0.0)
        ab = xy[1:] - xy[:-1]
        valid = mask[1:] & mask[:-1] & ((ab * ab).sum(-1) > 1e-12)
        self.present = bool(valid.any())
        points, seg_heading, point_valid = xy, heading[:-1], mask.copy()
        if not self.present:  # one unit segment along +x from the origin
            valid = np.zeros_like(valid)
            valid[0] = True
            ab = ab.copy()
            ab[0] = (1.0, 0.0)
            points, seg_heading = np.zeros_like(xy), np.zeros_like(seg_heading)
            point_valid = np.zeros_like(mask)
            point_valid[0] = True
        len2 = np.where(valid, (ab * ab).sum(-1), 1.0)
        length = np.where(valid, np.sqrt(len2), 0.0)
        order = np.arange(len(valid))
        first, last = int(np.argmax(valid)), len(valid) - 1 - int(np.argmax(valid[::-1]))
        seg_len = np.sqrt(len2)
        self.table = np.stack([
            points[:-1, 0], points[:-1, 1], ab[:, 0], ab[:, 1], 1.0 / len2, np.where(valid, 0.0, np.inf),
            np.where(order == first, -np.inf, 0.0), np.where(order == last, np.inf, 1.0),
            ab[:, 0] / seg_len, ab[:, 1] / seg_len, np.cumsum(length) - length, seg_len, seg_heading,
        ], axis=1)  # (S, 13)
        # operands of ``select``: segment starts and directions as complex numbers, then
        # 1/|ab|^2 and the invalid-segment penalty; the points as rows of one product
        self.search_start = self.table[:, self.AX] + 1j * self.table[:, self.AY]
        self.search_dir = self.table[:, self.ABX] + 1j * self.table[:, self.ABY]
        self.search_dir_conj = np.conj(self.search_dir)
        self.search_inv = np.ascontiguousarray(self.table[:, self.INV])
        self.search_pen = np.ascontiguousarray(self.table[:, self.PEN])
        self.speed_limit = np.where(point_valid & mask, limit, 0.0)
        # [p, 1] @ points_aug = -2 p.r + |r|^2 (+inf at invalid points), which orders points like |p - r|^2
        self.points_aug = np.concatenate([-2.0 * points.T, np.where(point_valid, (points * points).sum(-1),
                                                                    np.inf)[None]])
        before = SEARCH_WINDOW // 2
        self.offsets = np.arange(-before, SEARCH_WINDOW - before)

    def select(self, p: F) -> tuple[I, I]:
        """Nearest valid segment and point of points p (M, 2) (``ReferenceLine.select``).

        The window search runs on complex numbers (x + iy): fewer array operations, the same
        products and sums as the real formulas."""
        augmented = np.ones((len(p), 3))
        augmented[:, :2] = p
        point = np.argmin(augmented @ self.points_aug, axis=1)
        window = np.minimum(np.maximum(point[:, None] + self.offsets, 0), len(self.table) - 1)
        rel = (p[:, 0] + 1j * p[:, 1])[:, None] - self.search_start[window]  # (M, W)
        ab = self.search_dir[window]
        t = np.minimum(np.maximum((rel * self.search_dir_conj[window]).real * self.search_inv[window], 0.0), 1.0)
        off = rel - t * ab
        d2 = off.real * off.real + off.imag * off.imag + self.search_pen[window]
        tie = d2 <= d2.min(axis=1, keepdims=True) * (1.0 + _TIE) + _TIE
        return window[np.arange(len(p)), np.argmax(tie, axis=1)], point

    def project(self, px: F, py: F, seg: I) -> _Projection:
        g = self.table[seg].T  # (13, M)
        t_raw = ((px - g[self.AX]) * g[self.ABX] + (py - g[self.AY]) * g[self.ABY]) * g[self.INV]
        lo, hi = g[self.LO], g[self.HI]
        t = np.minimum(np.maximum(t_raw, lo), hi)
        fx, fy = g[self.AX] + t * g[self.ABX], g[self.AY] + t * g[self.ABY]
        tx, ty = g[self.TX], g[self.TY]
        return _Projection(fx=fx, fy=fy, free=(t_raw >= lo) & (t_raw <= hi), tx=tx, ty=ty, heading=g[self.HEADING],
                           arc=g[self.S0] + t * g[self.LEN], lateral=tx * (py - fy) - ty * (px - fx))


# ------------------------------------------------------------------ the prepared scene
@dataclass(frozen=True)
class _Agents:
    """Predicted agents at the K safety steps with their fixed Frenet coordinates."""

    x: F  # (N, K)
    y: F
    valid: B
    s: F
    d: F
    d_safe: F  # (N, 1)
    behind: F  # (N, 1) -(L_ego + L_a)/2, the corridor's rear limit
    ahead: F  # (N, 1) d_safe + the look-ahead margin, its front limit
    lateral: F  # (N, 1) the corridor's half width
    columns: I  # (K,) 0..K-1


class _Scene:
    """``residuals.Scene`` + ``Objective`` weights for one scene: row weights and the constant
    Jacobian entries (a template window)."""

    def __init__(self, problem: RefinementProblem, config: ResidualConfig, names: tuple[str, ...],
                 weights: F) -> None:
        self.config, self.names = config, names
        self.horizon = horizon = problem.horizon
        self.current = _np(problem.current)
        self.line = _Line(_np(problem.ref_xy), problem.ref_mask[0].cpu().numpy(), _np(problem.ref_heading),
                          _np(problem.ref_speed_limit))
        layout = _layout(names, config, horizon)
        self.safety_index, self.heading_mask, self.last_invalid = (layout.safety_index, layout.heading_mask,
                                                                   layout.last_invalid)
        self.offsets, self.template = layout.offsets, layout.template
        self.wheelbase = float(problem.wheelbase)
        self.agents = self._agents(problem, _scalar(problem.ego_length), _scalar(problem.ego_width))
        present = np.where(layout.needs_reference, float(self.line.present), 1.0)
        self.row_weight = layout.row_valid * (np.asarray(weights) * present)[layout.row_group]

    def _agents(self, problem: RefinementProblem, ego_length: float, ego_width: float) -> _Agents:
        idx = self.safety_index
        xyh = _np(problem.agent_xyh)
        valid = problem.agent_mask[0].cpu().numpy()[:, idx]
        x, y = np.where(valid, xyh[:, idx, 0], 0.0), np.where(valid, xyh[:, idx, 1], 0.0)
        s, d = np.zeros(valid.shape), np.zeros(valid.shape)
        if valid.any():  # only valid poses can be in the corridor
            points = np.stack([x[valid], y[valid]], axis=1)
            proj = self.line.project(points[:, 0], points[:, 1], self.line.select(points)[0])
            s[valid], d[valid] = proj.arc, proj.lateral
        size = _np(problem.agent_size)
        length, width = size[:, :1], size[:, 1:]
        cfg = self.config
        d_safe = (ego_length + length) / 2.0 + cfg.safety_buffer
        return _Agents(x=x, y=y, valid=valid, s=s, d=d, d_safe=d_safe, behind=-(ego_length + length) / 2.0,
                       ahead=d_safe + cfg.corridor_lookahead_margin,
                       lateral=(ego_width + width) / 2.0 + cfg.corridor_lateral_margin, columns=np.arange(len(idx)))

@dataclass(frozen=True)
class _Layout:
    """What a scene's rows look like for a set of groups and a horizon (shared by all scenes)."""

    offsets: dict[str, int]  # first row of each group
    row_group: I  # (rows,) the group (index into ``names``) of each row
    row_valid: F  # (T, rows) 1.0 on the slots that hold a residual
    needs_reference: B  # (G,) the group is undefined without a reference line
    template: F  # (T, rows, 12) the Jacobian entries that do not depend on u
    safety_index: I  # (K,) the safety slots
    heading_mask: F  # (T,) 1.0 on the heading slots
    last_invalid: F  # (T,) 1.0 except on the last slot (jerk, steering rate)


@lru_cache(maxsize=32)
def _layout(names: tuple[str, ...], config: ResidualConfig, horizon: int) -> _Layout:
    safety_index = np.array([s - 1 for s in config.steps_within(config.safety_steps, horizon)], dtype=np.intp)
    heading_mask = np.zeros(horizon)
    heading_mask[[s - 1 for s in config.steps_within(config.heading_steps, horizon)]] = 1.0
    last_invalid = np.ones(horizon)
    last_invalid[-1] = 0.0
    safety_valid = np.zeros(horizon)
    safety_valid[safety_index] = 1.0
    valid = {"jerk": last_invalid, "steering_rate": last_invalid, "lane_heading": heading_mask,
             "safety": safety_valid}
    constants: dict[str, list[tuple[int, int, F | float]]] = {
        "speed": [(0, 7, 1.0)],
        "lane_heading": [(0, 6, heading_mask)],
        "kinematics": [(0, 0, -1.0), (0, 4, 1.0), (1, 1, -1.0), (1, 5, 1.0)],
    }
    counts = [_ROWS.get(n, 1) for n in names]
    offsets = {n: int(o) for n, o in zip(names, np.cumsum([0, *counts]))}
    rows = sum(counts)
    row_valid = np.zeros((horizon, rows))
    template = np.zeros((horizon, rows, 12))
    for name in names:
        o = offsets[name]
        row_valid[:, o : o + _ROWS.get(name, 1)] = valid.get(name, np.ones(horizon))[:, None]
        for row, col, value in constants.get(name, []):
            template[:, o + row, col] = value
    layout = _Layout(offsets=offsets, row_group=np.repeat(np.arange(len(names)), counts), row_valid=row_valid,
                     needs_reference=np.array([n in _NEEDS_REFERENCE for n in names]), template=template,
                     safety_index=safety_index, heading_mask=heading_mask, last_invalid=last_invalid)
    for array in (layout.row_group, row_valid, layout.needs_reference, template, safety_index, heading_mask,
                  last_invalid):
        array.flags.writeable = False  # shared by every scene of this layout
    return layout


def _np(tensor: Tensor) -> F:
    """Scene 0 of a batch tensor as float64 numpy."""
    return np.asarray(tensor[0].detach().cpu().numpy(), dtype=np.float64)


# ------------------------------------------------------------------ one evaluation point
@dataclass(frozen=True)
class _SafetyTarget:
    dx: F  # (K,) p - p_agent of the nearest agent in the corridor
    dy: F
    dist: F
    d_safe: F
    has: B


class _Context:
    """States u_0..u_T and the quantities the residuals share (``residuals.TrajectoryContext``)."""

    def __init__(self, scene: _Scene, u: F) -> None:
        self.scene = scene
        s = np.concatenate([scene.current[None], u])  # (T + 1, 4)
        self.states = s
        self.x, self.y, self.theta, self.v = s[:, 0], s[:, 1], s[:, 2], s[:, 3]

    @_lazy
    def selection(self) -> tuple[I, I]:
        return self.scene.line.select(self.states[1:, :2])

    @_lazy
    def projection(self) -> _Projection:
        return self.scene.line.project(self.x[1:], self.y[1:], self.selection[0])

    @_lazy
    def acceleration(self) -> F:
        return (self.v[1:] - self.v[:-1]) / self.scene.config.dt

    @_lazy
    def jerk(self) -> F:
        a = self.acceleration
        jerk = np.empty_like(a)
        np.subtract(a[1:], a[:-1], out=jerk[:-1])
        jerk[-1] = -a[-1]
        return jerk * (self.scene.last_invalid / self.scene.config.dt)

    @_lazy
    def trig(self) -> tuple[F, F]:
        return np.cos(self.theta[:-1]), np.sin(self.theta[:-1])

    @_lazy
    def steering(self) -> tuple[F, F, F]:
        """(delta, d delta / d theta_{t+1}, d delta / d v_t), (T,) each."""
        cfg, theta, v = self.scene.config, self.theta, self.v[:-1]
        speed = np.maximum(v, cfg.min_curvature_speed)
        kappa = _wrap(theta[1:] - theta[:-1]) / (cfg.dt * speed)
        lk = self.scene.wheelbase * kappa
        d_kappa = self.scene.wheelbase / (1.0 + lk * lk)
        d_speed = np.where(v >= cfg.min_curvature_speed, -d_kappa * kappa / speed, 0.0)
        return np.arctan(lk), d_kappa / (cfg.dt * speed), d_speed

    @_lazy
    def safety(self) -> _SafetyTarget | None:
        scene = self.scene
        agents, idx = scene.agents, scene.safety_index
        if agents.x.shape[0] == 0 or len(idx) == 0:
            return None
        px, py = self.x[idx + 1], self.y[idx + 1]
        proj = self.projection
        ds = agents.s - proj.arc[idx]
        corridor = ((ds > agents.behind) & (ds < agents.ahead) & agents.valid
                    & (np.abs(agents.d - proj.lateral[idx]) < agents.lateral))
        gx, gy = agents.x - px, agents.y - py
        d2 = gx * gx + gy * gy
        d2[~corridor] = np.inf
        nearest = np.argmin(d2, axis=0)  # (K,)
        cols = agents.columns
        dx, dy = px - agents.x[nearest, cols], py - agents.y[nearest, cols]
        return _SafetyTarget(dx=dx, dy=dy, dist=np.sqrt(np.maximum(dx * dx + dy * dy, 1e-18)),
                             d_safe=agents.d_safe[nearest, 0], has=d2[nearest, cols] < np.inf)


def _next(values: F) -> F:
    """values of slot t + 1 at slot t, zero at the last slot."""
    out = np.empty_like(values)
    out[:-1] = values[1:]
    out[-1] = 0.0
    return out


# ------------------------------------------------------------------ residual groups
# errors write column o (and o + 1) of the (T, rows) error matrix, Jacobians the variable entries
# of the (T, rows, 12) window; both unweighted.
def _speed_error(ctx: _Context, e: F, o: int) -> None:
    e[:, o] = ctx.v[1:] - ctx.scene.line.speed_limit[ctx.selection[1]]


def _lane_position_error(ctx: _Context, e: F, o: int) -> None:
    proj = ctx.projection
    e[:, o], e[:, o + 1] = ctx.x[1:] - proj.fx, ctx.y[1:] - proj.fy


def _lane_position_jacobian(ctx: _Context, j: F, o: int) -> None:
    proj = ctx.projection
    # d(p - foot)/dp = I - t t^T while the foot slides along the segment, else I
    slide = proj.free.astype(np.float64)
    m01 = -slide * proj.tx * proj.ty
    j[:, o, 4], j[:, o, 5] = 1.0 - slide * proj.tx * proj.tx, m01
    j[:, o + 1, 4], j[:, o + 1, 5] = m01, 1.0 - slide * proj.ty * proj.ty


def _lane_heading_error(ctx: _Context, e: F, o: int) -> None:
    e[:, o] = _wrap(ctx.theta[1:] - ctx.projection.heading) * ctx.scene.heading_mask


def _acceleration_error(ctx: _Context, e: F, o: int) -> None:
    cfg, a = ctx.scene.config, ctx.acceleration
    e[:, o] = cfg.l1_coeff * np.abs(a) + np.maximum(a - cfg.acc_max, 0.0) + np.maximum(cfg.acc_min - a, 0.0)


def _acceleration_jacobian(ctx: _Context, j: F, o: int) -> None:
    cfg, a = ctx.scene.config, ctx.acceleration
    slope = (cfg.l1_coeff * np.sign(a) + (a > cfg.acc_max) - (a < cfg.acc_min).astype(np.float64)) / cfg.dt
    j[:, o, 3], j[:, o, 7] = -slope, slope


def _jerk_error(ctx: _Context, e: F, o: int) -> None:
    cfg, jerk = ctx.scene.config, ctx.jerk
    e[:, o] = cfg.l1_coeff * np.abs(jerk) + np.maximum(np.abs(jerk) - cfg.jerk_max, 0.0)


def _jerk_jacobian(ctx: _Context, j: F, o: int) -> None:
    cfg, jerk = ctx.scene.config, ctx.jerk
    slope = np.sign(jerk) * (cfg.l1_coeff + (np.abs(jerk) > cfg.jerk_max)) / cfg.dt**2
    j[:, o, 3], j[:, o, 7], j[:, o, 11] = slope, -2.0 * slope, slope


def _safety_error(ctx: _Context, e: F, o: int) -> None:
    target = ctx.safety
    if target is not None:
        e[ctx.scene.safety_index, o] = np.where(target.has, np.maximum(target.d_safe - target.dist, 0.0), 0.0)


def _safety_jacobian(ctx: _Context, j: F, o: int) -> None:
    target = ctx.safety
    if target is not None:
        scale = np.where(target.has & (target.d_safe - target.dist > 0), -1.0 / target.dist, 0.0)
        idx = ctx.scene.safety_index
        j[idx, o, 4], j[idx, o, 5] = target.dx * scale, target.dy * scale


def _kinematics_error(ctx: _Context, e: F, o: int) -> None:
    cos, sin = ctx.trig
    vdt = ctx.v[:-1] * ctx.scene.config.dt
    e[:, o] = ctx.x[1:] - ctx.x[:-1] - vdt * cos
    e[:, o + 1] = ctx.y[1:] - ctx.y[:-1] - vdt * sin


def _kinematics_jacobian(ctx: _Context, j: F, o: int) -> None:
    cos, sin = ctx.trig
    dt = ctx.scene.config.dt
    vdt = ctx.v[:-1] * dt
    j[:, o, 2], j[:, o, 3] = vdt * sin, -cos * dt
    j[:, o + 1, 2], j[:, o + 1, 3] = -vdt * cos, -sin * dt


def _steering_error(ctx: _Context, e: F, o: int) -> None:
    limit = ctx.scene.config.max_steer
    e[:, o] = np.minimum(np.maximum(ctx.steering[0], -limit), limit)


def _steering_jacobian(ctx: _Context, j: F, o: int) -> None:
    delta, d_theta1, d_speed = ctx.steering
    inside = np.abs(delta) <= ctx.scene.config.max_steer
    d_theta1 = np.where(inside, d_theta1, 0.0)
    j[:, o, 2], j[:, o, 3], j[:, o, 6] = -d_theta1, np.where(inside, d_speed, 0.0), d_theta1


def _steering_rate_error(ctx: _Context, e: F, o: int) -> None:
    delta = ctx.steering[0]
    e[:, o] = (_next(delta) - delta) * (ctx.scene.last_invalid / ctx.scene.config.dt)


def _steering_rate_jacobian(ctx: _Context, j: F, o: int) -> None:
    _, d_theta1, d_speed = ctx.steering
    scale = ctx.scene.last_invalid / ctx.scene.config.dt
    own_theta, own_speed = d_theta1 * scale, d_speed * scale
    next_theta, next_speed = _next(d_theta1) * scale, _next(d_speed) * scale
    j[:, o, 2], j[:, o, 3], j[:, o, 6] = own_theta, -own_speed, -next_theta - own_theta
    j[:, o, 7], j[:, o, 10] = next_speed, next_theta


def _constant(ctx: _Context, j: F, o: int) -> None:
    """Groups whose Jacobian entries are all constant (in the scene's template)."""


Writer = Callable[[_Context, F, int], None]
_GROUPS: dict[str, tuple[Writer, Writer]] = {
    "speed": (_speed_error, _constant),
    "lane_position": (_lane_position_error, _lane_position_jacobian),
    "lane_heading": (_lane_heading_error, _constant),
    "acceleration": (_acceleration_error, _acceleration_jacobian),
    "jerk": (_jerk_error, _jerk_jacobian),
    "safety": (_safety_error, _safety_jacobian),
    "kinematics": (_kinematics_error, _kinematics_jacobian),
    "steering": (_steering_error, _steering_jacobian),
    "steering_rate": (_steering_rate_error, _steering_rate_jacobian),
}
assert tuple(_GROUPS) == GROUP_NAMES


# ------------------------------------------------------------------ objective
@dataclass(frozen=True)
class _Linearization:
    cost: float
    band: F  # (4T, 12) LAPACK lower band storage of A^T A
    atb: F  # (4T,)

    @property
    def diagonal(self) -> F:
        return self.band[:, 0]


@dataclass(frozen=True)
class _Point:
    """The objective evaluated at u: its context (for the Jacobians) and weighted errors (T, rows)."""

    ctx: _Context
    wc: F
    cost: float


def _evaluate(scene: _Scene, u: F) -> _Point:
    ctx = _Context(scene, u)
    errors = np.zeros(scene.row_weight.shape)
    for name in scene.names:
        _GROUPS[name][0](ctx, errors, scene.offsets[name])
    wc = errors * scene.row_weight
    return _Point(ctx=ctx, wc=wc, cost=0.5 * float((wc * wc).sum()))


def _linearize(scene: _Scene, point: _Point) -> _Linearization:
    """The normal equations at an evaluated point from the per-slot products of the weighted window."""
    window = scene.template.copy()
    for name in scene.names:
        _GROUPS[name][1](point.ctx, window, scene.offsets[name])
    window *= scene.row_weight[..., None]
    products = window.transpose(0, 2, 1) @ window  # (T, 12, 12)
    grads = (point.wc[:, None, :] @ window)[:, 0]  # (T, 12)
    horizon = scene.horizon
    plan = _assembly_plan(horizon)
    band = _sum_into(plan.band_dst, products.reshape(-1)[plan.band_src], 48 * horizon)
    atb = -_sum_into(plan.grad_dst, grads.reshape(-1)[plan.grad_src], 4 * horizon)
    return _Linearization(cost=point.cost, band=band.reshape(4 * horizon, BAND_ROWS), atb=atb)


def _sum_into(index: I, values: F, size: int) -> F:
    """out[k] = sum of values[index == k] (with weights, ``bincount`` returns float64)."""
    return np.asarray(np.bincount(index, weights=values, minlength=size), dtype=np.float64)


@dataclass(frozen=True)
class _AssemblyPlan:
    """Where each slot's window products land in the LAPACK band storage (4T, 12) and in A^T b."""

    band_src: I
    band_dst: I
    grad_src: I
    grad_dst: I


@lru_cache(maxsize=8)
def _assembly_plan(horizon: int) -> _AssemblyPlan:
    """Slot t's window column 4 j + a is variable 4 (t + j - 1) + a (state 0 is fixed, states past
    T do not exist); a product of columns with variables p >= q is H[p, q], stored at row q,
    column p - q of the band (the lower triangle)."""
    t, c1, c2 = np.meshgrid(np.arange(horizon), np.arange(12), np.arange(12), indexing="ij")
    v1, v2 = 4 * (t - 1) + c1, 4 * (t - 1) + c2
    n = 4 * horizon
    keep = (v2 >= 0) & (v1 < n) & (v1 >= v2)
    tg, cg = np.meshgrid(np.arange(horizon), np.arange(12), indexing="ij")
    vg = 4 * (tg - 1) + cg
    keep_g = (vg >= 0) & (vg < n)
    return _AssemblyPlan(band_src=np.arange(horizon * 144).reshape(horizon, 12, 12)[keep],
                         band_dst=(v2 * BAND_ROWS + v1 - v2)[keep],
                         grad_src=np.arange(horizon * 12).reshape(horizon, 12)[keep_g], grad_dst=vg[keep_g])


def _solve(lin: _Linearization, damping: float, lm: LMConfig) -> F:
    """The damped step (A^T A + D) delta = A^T b; zero if the matrix is not positive definite."""
    ab = lin.band.copy()
    ab[:, 0] += damping * lin.diagonal + lm.damping_eps if lm.ellipsoidal_damping else damping
    factor, info = dpbtrf(ab.T, lower=1, overwrite_ab=1)
    if info != 0:
        return np.zeros_like(lin.atb)
    x, _ = dpbtrs(factor, lin.atb[:, None], lower=1)
    return np.asarray(x[:, 0])


# ------------------------------------------------------------------ the LM loop
@dataclass(frozen=True)
class FastResult:
    solution: F  # (T, 4)
    cost: float
    cost_init: float
    iterations: int


def _rejects(lin: _Linearization, step: F, err: float, prev: float, damping: float,
             lm: LMConfig) -> tuple[bool, float]:
    """Theseus's ``_check_accept`` (``solver._reject``)."""
    scale = damping * lin.diagonal if lm.ellipsoidal_damping else damping
    predicted = float((step * (scale * step + lin.atb)).sum()) / 2
    with np.errstate(divide="ignore", invalid="ignore"):
        rho = np.float64(prev - err) / predicted
    reject = bool(rho <= lm.damping_accept)  # a NaN rho accepts
    damping = damping * lm.up_damping_ratio if reject else damping / lm.down_damping_ratio
    return reject, min(max(damping, _MIN_DAMPING), _MAX_DAMPING)


def _converged(err: float, prev: float, lm: LMConfig) -> bool:
    if abs(err) < lm.abs_err_tolerance:
        return True
    change = prev - err
    with np.errstate(divide="ignore", invalid="ignore"):
        relative = abs(np.float64(change) / prev)
    return bool(abs(change) < lm.abs_err_tolerance or relative < lm.rel_err_tolerance)


def levenberg_marquardt_one(scene: _Scene, init: F, lm: LMConfig) -> FastResult:
    """:func:`solver.levenberg_marquardt` for one scene (see there for the rules).

    The torch path linearises every trial eagerly (one graph for the batch); here a trial's
    Jacobians are formed only once it is accepted and another step follows: the same numbers.
    """
    lin = _linearize(scene, _evaluate(scene, init))
    cost = prev = cost_init = lin.cost
    damping = lm.damping
    u = init
    solves = it = attempts = 0
    while it < lm.max_iterations:
        step = _solve(lin, damping if lm.adaptive_damping else lm.damping, lm).reshape(-1, 4) * lm.step_size
        trial = u + step
        point = _evaluate(scene, trial)
        solves += 1
        err = point.cost
        accepted: _Point | None = point
        if lm.adaptive_damping:
            reject, damping = _rejects(lin, step.reshape(-1), err, prev, damping, lm)
            if reject:
                attempts += 1
                if attempts < lm.max_all_reject_attempts:
                    continue
                err, accepted = prev, None
        if accepted is not None:
            u, cost = trial, accepted.cost
        attempts = 0
        converged = _converged(err, prev, lm)
        prev = err
        if converged:
            break
        it += 1
        if accepted is not None and it < lm.max_iterations:  # the last trial needs no linearisation
            lin = _linearize(scene, accepted)
    return FastResult(solution=u, cost=cost, cost_init=cost_init, iterations=solves)


def refine_one(problem: RefinementProblem, names: tuple[str, ...], weights: F, config: ResidualConfig,
               lm: LMConfig) -> FastResult:
    """Solve a validated batch-1 ``problem`` with finite inputs; ``names`` are the active groups
    (``GROUP_NAMES`` order) and ``weights`` (G_active,) their weights."""
    scene = _Scene(problem, config, names, np.asarray(weights, dtype=np.float64))
    return levenberg_marquardt_one(scene, _np(problem.init), lm)
