"""The complexity-aware asynchronous scheduler (Eqs. 7-9): when the frozen LLM runs again.

C_t = Σ α_i f_i over six factors, each normalised to [0, 1] (α_i = 1/6 by default, so C_t ∈ [0, 1]).
From the planner's features (subject frame, the builder's N_A nearest agents) unless noted:

1. neighbours  N̄ = min(1, n / 10), n = agents observed now within 30 m of the subject.
2. conflicts   N̄_conf = min(1, n_c / 3), n_c = agents whose box, grown by 0.5 m on every side,
               overlaps the subject's grown box within 6 s when the subject drives along its first
               reference line at its current speed and the agent keeps its velocity (0.1 s steps).
               (The 1 m total margin keeps a car alongside in the next lane, 1.5 m away, out.)
3. TTC         f = min(1, 1 / (TTC / 1.5 s + ε)), ε = 0.1, TTC = the first time within 5 s any
               agent's box overlaps the subject's under the same projection (no margin); 0 when
               none does. So TTC ≤ 1.35 s gives 1, 3 s gives 0.48, 5 s gives 0.29.
4. area        I_int ∈ {0, 1}: the lane the subject is matched to now, 5 m or 10 m ahead along its
               reference line is an intersection lane, a merge (≥ 2 predecessors), a diverge before
               a junction (≥ 2 successors) or a turning lane (its centreline turns > 0.5 rad). Map.
5. navigation  I_nav ∈ {0, 1}: the instruction from the reference path (first 30 m) holds a turn or
               a stop, its maneuvers differ from those at the previous LLM update, or the route
               needs a lane change (the subject's lane is not a route lane, only a neighbour of one).
6. variation   Δ̄ = max(agent term, light term) over the last 0.5 s: agent term = mean over the
               agents within 30 m of min(1, |v_now − v_0.5s ago| / 2 m/s), an agent not observed
               0.5 s ago counting 1; light term = 1 if any lit lane within 50 m changed state (the
               scheduler records the lights every step).

Eq. 8: reuse K = 3 if C_t ≥ τ_h (0.65), 9 if τ_l (0.35) ≤ C_t < τ_h, else 29 frames. Eq. 9: the
feature computed at update step t_k serves every step t_k ≤ t < t_k + K_k, and the LLM is NOT
called in between (``ScheduledSemantics`` only calls it when the clock says so). The factors are
computed only at update steps, by the adaptive schedules only.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Literal, Protocol
from weakref import WeakKeyDictionary

import numpy as np
from numpy.typing import NDArray
from torch import Tensor

from diffplan.errors import DataError
from diffplan.features.batch import PlanningBatch, PlanningFeatures
from diffplan.geometry import interpolate_pose, polyline_headings, to_global, wrap_angle
from diffplan.model.semantics import prompt as nav
from diffplan.planning.route_path import route_candidates
from diffplan.scenario.datatypes import LaneMap, LightState
from diffplan.scenario.mapmatch import lane_candidates

FACTORS = ("neighbours", "conflicts", "ttc", "area", "navigation", "variation")
EQUAL = (1.0 / 6,) * 6


@dataclass(frozen=True)
class ComplexityConfig:
    """The normalisations of the module docstring."""

    neighbour_radius_m: float = 30.0
    neighbour_norm: float = 10.0
    conflict_horizon_s: float = 6.0
    conflict_margin_m: float = 0.5
    conflict_norm: float = 3.0
    ttc_horizon_s: float = 5.0
    ttc_scale_s: float = 1.5
    ttc_eps: float = 0.1
    step_s: float = 0.1
    variation_steps: int = 5
    variation_speed_mps: float = 2.0
    light_radius_m: float = 50.0
    area_lookahead_m: tuple[float, ...] = (0.0, 5.0, 10.0)
    turn_lane_rad: float = 0.5


@dataclass(frozen=True)
class Factors:
    neighbours: float
    conflicts: float
    ttc: float
    area: float
    navigation: float
    variation: float

    def array(self) -> NDArray[np.float64]:
        return np.array([getattr(self, f) for f in FACTORS])


# ----------------------------------------------------------------------------- projections
def _boxes_overlap(ca: NDArray[np.float64], ha: NDArray[np.float64], la: NDArray[np.float64],
                   wa: NDArray[np.float64], cb: NDArray[np.float64], hb: NDArray[np.float64],
                   lb: NDArray[np.float64], wb: NDArray[np.float64]) -> NDArray[np.bool_]:
    """Separating-axis test of oriented boxes, broadcast over leading dims: centres (..., 2),
    headings, lengths, widths (...)."""
    d = cb - ca
    ua = np.stack([np.cos(ha), np.sin(ha)], -1)
    va = np.stack([-np.sin(ha), np.cos(ha)], -1)
    ub = np.stack([np.cos(hb), np.sin(hb)], -1)
    vb = np.stack([-np.sin(hb), np.cos(hb)], -1)
    shape = np.broadcast_shapes(d.shape[:-1], ha.shape, hb.shape)
    separated = np.zeros(shape, bool)
    for axis in (ua, va, ub, vb):
        ra = la / 2 * np.abs((axis * ua).sum(-1)) + wa / 2 * np.abs((axis * va).sum(-1))
        rb = lb / 2 * np.abs((axis * ub).sum(-1)) + wb / 2 * np.abs((axis * vb).sum(-1))
        separated |= np.abs((d * axis).sum(-1)) > ra + rb
    return ~separated


def path_poses(feats: PlanningFeatures, s: NDArray[np.float64]) -> NDArray[np.float64]:
    """(T, 3) x, y, θ at arc lengths ``s`` along the subject's first reference line (straight
    ahead without one), subject frame; clamped to the line's end."""
    lines = np.flatnonzero(feats.ref_valid & feats.ref_point_valid.any(-1))
    if len(lines):
        r = int(lines[0])
        pts = feats.ref_points[r][feats.ref_point_valid[r]].astype(np.float64)
        if len(pts) >= 2 and np.linalg.norm(pts[-1] - pts[0]) > 1e-6:
            return interpolate_pose(pts, s)
    return np.stack([s, np.zeros_like(s), np.zeros_like(s)], -1)


def subject_path(feats: PlanningFeatures, times: NDArray[np.float64]) -> NDArray[np.float64]:
    """(T, 3) the subject at ``times`` driving its first reference line at its current speed."""
    return path_poses(feats, max(float(feats.ego_state[3]), 0.0) * times)


def first_overlap_s(feats: PlanningFeatures, horizon_s: float, margin_m: float, step_s: float) -> NDArray[np.float64]:
    """(A,) first time (s) each agent observed now overlaps the subject within the horizon under
    the constant-speed projection (boxes grown by ``margin_m``); inf if never or not observed."""
    times = np.arange(0.0, horizon_s + 1e-9, step_s)
    ego = subject_path(feats, times)  # (T, 3)
    now = feats.agent_history[:, -1]  # (A, 7)
    valid = feats.agent_valid[:, -1]
    out = np.full(len(now), np.inf)
    if not valid.any():
        return out
    a = now[valid].astype(np.float64)
    pos = a[:, None, 0:2] + a[:, None, 3:5] * times[None, :, None]  # (A', T, 2)
    el, ew = float(feats.ego_size[0]) + 2 * margin_m, float(feats.ego_size[1]) + 2 * margin_m
    hit = _boxes_overlap(ego[None, :, 0:2], ego[None, :, 2], np.array(el), np.array(ew),
                         pos, np.repeat(a[:, 2:3], len(times), 1), a[:, 5:6] + 2 * margin_m,
                         a[:, 6:7] + 2 * margin_m)  # (A', T)
    first = np.where(hit.any(1), times[np.argmax(hit, axis=1)], np.inf)
    out[valid] = first
    return out


# ----------------------------------------------------------------------------- the six factors
def neighbour_factor(feats: PlanningFeatures, cfg: ComplexityConfig = ComplexityConfig()) -> float:
    now = feats.agent_history[:, -1]
    near = feats.agent_valid[:, -1] & (np.hypot(now[:, 0], now[:, 1]) <= cfg.neighbour_radius_m)
    return min(1.0, float(near.sum()) / cfg.neighbour_norm)


def conflict_factor(feats: PlanningFeatures, cfg: ComplexityConfig = ComplexityConfig()) -> float:
    first = first_overlap_s(feats, cfg.conflict_horizon_s, cfg.conflict_margin_m, cfg.step_s)
    return min(1.0, float(np.isfinite(first).sum()) / cfg.conflict_norm)


def min_ttc_s(feats: PlanningFeatures, cfg: ComplexityConfig = ComplexityConfig()) -> float:
    first = first_overlap_s(feats, cfg.ttc_horizon_s, 0.0, cfg.step_s)
    return float(first.min()) if len(first) else math.inf


def ttc_factor(feats: PlanningFeatures, cfg: ComplexityConfig = ComplexityConfig()) -> float:
    ttc = min_ttc_s(feats, cfg)
    return 0.0 if not math.isfinite(ttc) else min(1.0, 1.0 / (ttc / cfg.ttc_scale_s + cfg.ttc_eps))


_COMPLEX_LANES: WeakKeyDictionary[LaneMap, dict[float, set[str]]] = WeakKeyDictionary()


def complex_lanes(lane_map: LaneMap, turn_rad: float = 0.5) -> set[str]:
    """Intersection lanes, merges, diverges and turning lanes of a map (cached per map)."""
    per_map = _COMPLEX_LANES.setdefault(lane_map, {})
    if turn_rad not in per_map:
        out = set()
        for lid, lane in lane_map.lanes.items():
            h = polyline_headings(lane.centerline)
            turn = abs(float(wrap_angle(h[-2] - h[0]))) if len(h) >= 2 else 0.0
            if lane.is_intersection or len(lane.predecessors) >= 2 or len(lane.successors) >= 2 or turn > turn_rad:
                out.add(lid)
        per_map[turn_rad] = out
    return per_map[turn_rad]


def _ahead_poses(feats: PlanningFeatures, origin: NDArray[np.float64], distances: tuple[float, ...]) -> tuple[
        NDArray[np.float64], NDArray[np.float64]]:
    """World (x, y) and headings of the subject now and of the points ``distances`` ahead on its path."""
    local = path_poses(feats, np.asarray(distances, dtype=np.float64))
    local[np.asarray(distances) <= 0.0] = 0.0  # now: the subject itself, not its projection on the lane
    xy = to_global(local[:, :2], origin[:2], float(origin[2]))
    return xy, wrap_angle(local[:, 2] + origin[2])


def area_factor(feats: PlanningFeatures, lane_map: LaneMap, origin: NDArray[np.float64],
                cfg: ComplexityConfig = ComplexityConfig()) -> float:
    if not lane_map.lanes:
        return 0.0
    xy, heading = _ahead_poses(feats, origin, cfg.area_lookahead_m)
    complex_ids = complex_lanes(lane_map, cfg.turn_lane_rad)
    best = [c[0][0] for c in lane_candidates(lane_map, xy, heading) if c]
    return 1.0 if any(lid in complex_ids for lid in best) else 0.0


def needs_lane_change(lane_map: LaneMap, route: tuple[str, ...], origin: NDArray[np.float64]) -> bool:
    """The subject's matched lane is not on the route but next to a route lane."""
    if not route or not lane_map.lanes:
        return False
    cands = lane_candidates(lane_map, origin[None, :2], origin[2:3])[0]
    if not cands:
        return False
    lane = cands[0][0]
    return lane not in route and lane in route_candidates(lane_map, route)


def navigation_factor(maneuvers: list[nav.Maneuver], previous: tuple[str, ...] | None,
                      lane_change: bool = False) -> float:
    commands = nav.commands_of(maneuvers)
    changed = previous is not None and commands != previous
    return 1.0 if lane_change or changed or any(c != "go straight" for c in commands) else 0.0


def agent_variation(feats: PlanningFeatures, cfg: ComplexityConfig = ComplexityConfig()) -> float:
    k = cfg.variation_steps
    if feats.agent_history.shape[1] <= k:
        return 0.0
    now, before = feats.agent_history[:, -1], feats.agent_history[:, -1 - k]
    near = feats.agent_valid[:, -1] & (np.hypot(now[:, 0], now[:, 1]) <= cfg.neighbour_radius_m)
    if not near.any():
        return 0.0
    seen = feats.agent_valid[:, -1 - k]
    change = np.minimum(1.0, np.linalg.norm(now[:, 3:5] - before[:, 3:5], axis=-1) / cfg.variation_speed_mps)
    per_agent = np.where(seen, change, 1.0)  # an agent that just appeared is a full change
    return float(per_agent[near].mean())


def light_variation(now: Mapping[str, LightState], before: Mapping[str, LightState], lanes: set[str]) -> float:
    return 1.0 if any(now.get(lid, LightState.UNKNOWN) != before.get(lid, LightState.UNKNOWN) for lid in lanes) else 0.0


# ----------------------------------------------------------------------------- schedules (Eqs. 7-8)
@dataclass(frozen=True)
class Schedule:
    """``every`` (K = 1), ``fixed`` (K = interval) or ``adaptive`` (Eq. 8 on C_t of Eq. 7)."""

    name: str
    mode: Literal["every", "fixed", "adaptive"]
    interval: int = 1
    tau_low: float = 0.35
    tau_high: float = 0.65
    reuse: tuple[int, int, int] = (3, 9, 29)  # K_min, K_mid, K_max frames
    weights: tuple[float, ...] = EQUAL  # α in FACTORS order

    def __post_init__(self) -> None:
        ok = (self.interval >= 1 and 0 <= self.tau_low <= self.tau_high and len(self.weights) == len(FACTORS)
              and all(k >= 1 for k in self.reuse) and self.reuse[0] <= self.reuse[1] <= self.reuse[2])
        if not ok:
            raise DataError("Schedule", self.name, (self.interval, self.tau_low, self.tau_high, self.reuse),
                            "needs interval >= 1, 0 <= tau_low <= tau_high, K_min <= K_mid <= K_max, six weights")

    def complexity(self, factors: Factors) -> float:
        """Eq. 7."""
        return float(np.dot(self.weights, factors.array()))

    def reuse_length(self, complexity: float) -> int:
        """Eq. 8."""
        if complexity >= self.tau_high:
            return self.reuse[0]
        if complexity >= self.tau_low:
            return self.reuse[1]
        return self.reuse[2]

    def without(self, factor: str) -> Schedule:
        w = list(self.weights)
        w[FACTORS.index(factor)] = 0.0  # the others keep their α: C_t only loses that term
        return replace(self, name=f"without-{factor}", weights=tuple(w))


_ADAPTIVE = Schedule("adaptive", "adaptive")
SCHEDULES: dict[str, Schedule] = {
    "every-step": Schedule("every-step", "every"),
    "fixed-3": Schedule("fixed-3", "fixed", interval=3),
    "fixed-9": Schedule("fixed-9", "fixed", interval=9),
    "fixed-29": Schedule("fixed-29", "fixed", interval=29),
    "adaptive": _ADAPTIVE,
    "adaptive-low": replace(_ADAPTIVE, name="adaptive-low", tau_low=0.25, tau_high=0.55),
    "adaptive-high": replace(_ADAPTIVE, name="adaptive-high", tau_low=0.45, tau_high=0.75),
    **{f"without-{f}": _ADAPTIVE.without(f) for f in FACTORS},
}


def get_schedule(name: str) -> Schedule:
    if name not in SCHEDULES:
        raise DataError("schedule", "name", name, f"unknown LLM schedule; known: {', '.join(SCHEDULES)}")
    return SCHEDULES[name]


class SemanticClock:
    """Eq. 9: after an update at step t_k with reuse K_k the next update is due at t_k + K_k."""

    def __init__(self) -> None:
        self.next_due: int | None = None

    def due(self, step: int) -> bool:
        return self.next_due is None or step >= self.next_due

    def commit(self, step: int, reuse: int) -> None:
        self.next_due = step + reuse


# ----------------------------------------------------------------------------- the scheduled source
class FeatureFn(Protocol):
    def __call__(self, batch: PlanningBatch, instructions: list[str]) -> Tensor: ...


@dataclass(frozen=True, eq=False)
class StepContext:
    """One closed-loop step as the scheduler sees it. origin (3,) the subject's box centre x, y, θ
    in the world; lights: the state now of each lit lane."""

    step: int
    features: PlanningFeatures
    batch: PlanningBatch
    lane_map: LaneMap
    route: tuple[str, ...]
    origin: NDArray[np.float64]
    lights: Mapping[str, LightState] = field(default_factory=dict)


@dataclass(frozen=True)
class StepRecord:
    """What happened at one step: the LLM ran (``called``) or the last feature was reused."""

    step: int
    called: bool
    reuse: int = 0
    complexity: float = math.nan
    factors: Factors | None = None
    llm_ms: float = 0.0
    instruction: str = ""


@dataclass(frozen=True, eq=False)
class SemanticStep:
    """One step's F_sem (1, D) (the last update's very tensor when it was reused) and its record."""

    feature: Tensor
    record: StepRecord


class ScheduledSemantics:
    """F_sem for every planner step, the frozen LLM called only when the schedule says so.

    ``features``: (batch, instructions) -> F_sem (B, D), e.g. ``SemanticEncoder.features``. The
    instruction comes from the reference path (inference rule). ``calls`` counts LLM calls since
    the last ``reset``; ``records`` holds one ``StepRecord`` per step."""

    def __init__(self, features: FeatureFn, schedule: Schedule, cfg: ComplexityConfig = ComplexityConfig()) -> None:
        self.features, self.schedule, self.cfg = features, schedule, cfg
        self.reset()

    def reset(self) -> None:
        self.clock = SemanticClock()
        self.calls = 0
        self.records: list[StepRecord] = []
        self._last: Tensor | None = None
        self._previous: tuple[str, ...] | None = None
        self._lights: deque[dict[str, LightState]] = deque(maxlen=self.cfg.variation_steps + 1)

    def factors(self, ctx: StepContext, maneuvers: list[nav.Maneuver]) -> Factors:
        feats, cfg = ctx.features, self.cfg
        near = set(ctx.lane_map.lanes_near(float(ctx.origin[0]), float(ctx.origin[1]), cfg.light_radius_m)) \
            if ctx.lane_map.lanes else set()
        light = light_variation(self._lights[-1], self._lights[0], near) if self._lights else 0.0
        return Factors(neighbours=neighbour_factor(feats, cfg), conflicts=conflict_factor(feats, cfg),
                       ttc=ttc_factor(feats, cfg), area=area_factor(feats, ctx.lane_map, ctx.origin, cfg),
                       navigation=navigation_factor(maneuvers, self._previous,
                                                    needs_lane_change(ctx.lane_map, ctx.route, ctx.origin)),
                       variation=max(agent_variation(feats, cfg), light))

    def step(self, ctx: StepContext) -> SemanticStep:
        """F_sem (1, D) for this step: a fresh one when due, else the last one (the LLM is not run)."""
        self._lights.append(dict(ctx.lights))
        if not self.clock.due(ctx.step) and self._last is not None:
            return self._record(self._last, StepRecord(ctx.step, called=False))
        f = ctx.features
        maneuvers = nav.from_reference_lines(f.ref_points, f.ref_heading, f.ref_point_valid, f.ref_valid)
        text = nav.instruction_text(maneuvers)
        factors, complexity = None, math.nan
        if self.schedule.mode == "adaptive":
            factors = self.factors(ctx, maneuvers)
            complexity = self.schedule.complexity(factors)
            reuse = self.schedule.reuse_length(complexity)
        else:
            reuse = self.schedule.interval
        t0 = time.perf_counter()
        feature = self.features(ctx.batch, [text])
        ms = (time.perf_counter() - t0) * 1e3
        self.calls += 1
        self.clock.commit(ctx.step, reuse)
        self._last, self._previous = feature, nav.commands_of(maneuvers)
        return self._record(feature, StepRecord(ctx.step, True, reuse, complexity, factors, ms, text))

    def _record(self, feature: Tensor, record: StepRecord) -> SemanticStep:
        self.records.append(record)
        return SemanticStep(feature, record)
