"""Ego current-state perturbation for closed-loop robustness (PlanTF / PLUTO), on ``PlanningFeatures``.

A planner trained on expert states only never sees the small offsets its own closed loop produces.
With probability ``prob`` the subject's current state (``EGO_STATE``) gets uniform noise in
[low, high] (PlanTF's bounds, PLUTO's positive sample); the noise is halved while the subject's
box would overlap an agent's box now, and dropped if it still does after ``max_tries`` draws.
The sample is then re-expressed in the frame of the perturbed pose, and the expert future is
re-targeted: the first ``rejoin_steps`` steps leave the perturbed state and merge back into the
expert trajectory (PlanTF keeps the expert future as it is, a jump at the first step; that is
``rejoin_steps=1``).

The blend adds a correction c(t) to the expert positions: a quintic Hermite in time that starts
at the difference between the perturbed and the expert position, velocity and acceleration at
t = 0 and reaches zero with zero velocity and acceleration at the rejoin step, so the join is C2.
Each blended step's velocity is the expert's (speed along its heading) plus c'(t); its speed
channel is that velocity's norm and its heading the velocity's direction (reversed when it points
backwards). When creeping, the direction of motion means little: below ``SLOW`` m/s the heading is
the expert's plus the heading offset faded out by the same quintic, fully the motion direction
from ``MOVING`` m/s. Zero noise changes nothing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from diffplan.errors import DataError
from diffplan.features.batch import PlanningFeatures
from diffplan.geometry import rotation, to_local, wrap_angle
from diffplan.planning.pdm.scorer import rects_overlap
from diffplan.scenario.datatypes import DT

SLOW, MOVING = 0.5, 2.0  #: m/s: blended headings follow the expert below SLOW, the motion from MOVING

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class PerturbConfig:
    """Noise bounds per ``EGO_STATE`` channel (x, y, heading, v, a, yaw_rate, steering): PlanTF's
    ``state_perturbation.yaml`` (also PLUTO's contrastive positive sample), whose state order is
    x, y, yaw, v, a, steering, yaw_rate."""

    prob: float = 0.5
    low: tuple[float, ...] = (-1.0, -0.75, -0.35, -1.0, -0.5, -0.1, -0.2)
    high: tuple[float, ...] = (1.0, 0.75, 0.35, 1.0, 0.5, 0.1, 0.2)
    rejoin_steps: int = 20  # future steps until the blend meets the expert (2 s)
    max_tries: int = 5  # PLUTO: the noise is scaled by 1, 1/2, ... 1/16 until collision-free

    def __post_init__(self) -> None:
        lo, hi = np.asarray(self.low, float), np.asarray(self.high, float)
        checks = {"prob": 0.0 <= self.prob <= 1.0, "low": lo.shape == (7,) and bool(np.isfinite(lo).all()),
                  "high": hi.shape == (7,) and bool(np.isfinite(hi).all()) and bool((lo <= hi).all()),
                  "rejoin_steps": self.rejoin_steps >= 1, "max_tries": self.max_tries >= 1}
        for name, ok in checks.items():
            if not ok:
                raise DataError("PerturbConfig", name, getattr(self, name),
                                "out of range (prob in [0, 1]; 7 finite bounds with low <= high; counts >= 1)")


def collides(features: PlanningFeatures, pose: FloatArray) -> bool:
    """Whether the subject's box at ``pose`` (x, y, heading in the sample's frame) overlaps the box
    of an agent observed now."""
    now = features.agent_history[features.agent_valid[:, -1], -1].astype(np.float64)  # (n, 7)
    if not len(now):
        return False
    hits = rects_overlap(pose[:2], np.asarray(pose[2], np.float64), features.ego_size.astype(np.float64) / 2,
                         now[:, 0:2], now[:, 2], now[:, 5:7] / 2)
    return bool(np.any(hits))


def draw_noise(features: PlanningFeatures, rng: np.random.Generator, cfg: PerturbConfig) -> FloatArray:
    """(7,) noise in [low, high], halved while the perturbed box collides; zero if it still does."""
    noise = rng.uniform(np.asarray(cfg.low), np.asarray(cfg.high))
    for _ in range(cfg.max_tries):
        if not collides(features, noise[:3]):
            return noise
        noise = noise * 0.5
    return np.zeros(7)


def perturb_sample(features: PlanningFeatures, rng: np.random.Generator, cfg: PerturbConfig) -> PlanningFeatures:
    """With probability ``cfg.prob`` the sample seen from a perturbed current state, else itself."""
    if rng.random() >= cfg.prob:
        return features
    noise = draw_noise(features, rng, cfg)
    return apply_noise(features, noise, cfg.rejoin_steps) if noise.any() else features


# ------------------------------------------------------------------ the perturbed sample

def _masked(arr: FloatArray, valid: NDArray[np.bool_]) -> NDArray[np.float32]:
    """Padding back to zeros (``valid`` broadcast over the trailing axes of ``arr``)."""
    v = valid.reshape(valid.shape + (1,) * (arr.ndim - valid.ndim))
    return np.where(v, arr, 0.0).astype(np.float32)


class _Frame:
    """The perturbed pose's frame, expressed in the sample's frame: p' = R(-h)(p - (x, y))."""

    def __init__(self, pose: FloatArray) -> None:
        self.origin, self.theta = pose[:2], float(pose[2])
        self.rot = rotation(self.theta)

    def points(self, p: NDArray[np.floating]) -> FloatArray:
        return to_local(p, self.origin, self.theta)

    def headings(self, h: NDArray[np.floating]) -> FloatArray:
        return wrap_angle(h - self.theta)

    def vectors(self, v: NDArray[np.floating]) -> FloatArray:
        return np.asarray(v, np.float64) @ self.rot

    def states(self, s: NDArray[np.float32]) -> FloatArray:
        """AGENT_STATE rows (..., 7)."""
        out = s.astype(np.float64)
        out[..., :2], out[..., 2], out[..., 3:5] = self.points(s[..., :2]), self.headings(s[..., 2]), \
            self.vectors(s[..., 3:5])
        return out


def apply_noise(features: PlanningFeatures, noise: FloatArray, rejoin_steps: int) -> PlanningFeatures:
    """The sample in the frame of the state ``ego_state + noise`` (speed clipped at 0), its ego
    future re-targeted over ``rejoin_steps`` (see the module docstring)."""
    noise = np.asarray(noise, np.float64)
    if noise.shape != (7,) or not np.isfinite(noise).all():
        raise ValueError(f"noise must be 7 finite numbers, got {noise!r}")
    f, fr = features, _Frame(noise[:3])
    state = f.ego_state.astype(np.float64) + noise
    state[:3], state[3] = 0.0, max(0.0, state[3])
    return replace(
        f, ego_state=state.astype(np.float32), ego_history=_ego_history(f, fr, float(state[3])),
        agent_history=_masked(fr.states(f.agent_history), f.agent_valid),
        agent_future=_masked(np.concatenate([fr.points(f.agent_future[..., :2]),
                                             fr.headings(f.agent_future[..., 2])[..., None]], -1),
                             f.agent_future_valid),
        lane_points=_masked(fr.points(f.lane_points), f.lane_valid),
        crosswalk_points=_masked(fr.points(f.crosswalk_points), f.crosswalk_valid),
        ref_points=_masked(fr.points(f.ref_points), f.ref_point_valid),
        ref_heading=_masked(fr.headings(f.ref_heading), f.ref_point_valid),
        ego_future=_ego_future(f, fr, state, rejoin_steps))


def _ego_history(f: PlanningFeatures, fr: _Frame, speed: float) -> NDArray[np.float32]:
    """The history in the new frame; its last row (now) is the perturbed state (PlanTF replaces the
    current pose only), its velocity scaled to the new speed with the slip angle kept."""
    hist = fr.states(f.ego_history)
    if f.ego_history_valid[-1]:
        vel = f.ego_history[-1, 3:5].astype(np.float64)
        norm = float(np.hypot(*vel))
        hist[-1, :3] = 0.0
        hist[-1, 3:5] = vel * (speed / norm) if norm > 1e-6 else (speed, 0.0)
    return _masked(hist, f.ego_history_valid)


def _quintic(tau: FloatArray) -> tuple[FloatArray, FloatArray]:
    """(3, T) Hermite bases for value, slope and curvature at 0 (all zero with zero slopes at 1),
    and (3, T) their derivatives in tau."""
    t2, t3, t4, t5 = tau**2, tau**3, tau**4, tau**5
    h = np.stack([1 - 10 * t3 + 15 * t4 - 6 * t5, tau - 6 * t3 + 8 * t4 - 3 * t5,
                  0.5 * t2 - 1.5 * t3 + 1.5 * t4 - 0.5 * t5])
    dh = np.stack([-30 * t2 + 60 * t3 - 30 * t4, 1 - 18 * t2 + 32 * t3 - 15 * t4, tau - 4.5 * t2 + 6 * t3 - 2.5 * t4])
    return h, dh


def _ego_future(f: PlanningFeatures, fr: _Frame, state: FloatArray, rejoin_steps: int) -> NDArray[np.float32]:
    """Expert future in the new frame, its first steps blended from the perturbed state (x, y,
    heading, v; invalid steps stay zero)."""
    valid = f.ego_future_valid
    fut = np.concatenate([fr.points(f.ego_future[:, :2]), fr.headings(f.ego_future[:, 2])[:, None],
                          f.ego_future[:, 3:4].astype(np.float64)], -1)
    k = min(rejoin_steps, int(np.flatnonzero(valid)[-1]) + 1 if valid.any() else 0)
    if k >= 2:
        fut[:k - 1] = _blend(fut[:k - 1], f.ego_state.astype(np.float64), state, fr, k * DT)
    return _masked(fut, valid)


def _blend(expert: FloatArray, old: FloatArray, new: FloatArray, fr: _Frame, horizon: float) -> FloatArray:
    """expert (n, 4) x, y, heading, v at t = dt .. n dt in the new frame (n dt < horizon) -> blended."""
    # start mismatch between the perturbed state (at the new origin, heading 0) and the expert at t = 0
    c0 = -fr.points(np.zeros(2))
    d0 = np.array([new[3], 0.0]) - fr.vectors(np.array([old[3], 0.0]))
    a0 = np.array([new[4], new[3] * new[5]]) - fr.vectors(np.array([old[4], old[3] * old[5]]))
    tau = np.arange(1, len(expert) + 1, dtype=np.float64) * (DT / horizon)
    h, dh = _quintic(tau)
    coef = np.stack([c0, d0 * horizon, a0 * horizon**2])  # (3, 2)
    out = expert.copy()
    out[:, :2] += h.T @ coef
    vel = expert[:, 3:4] * np.stack([np.cos(expert[:, 2]), np.sin(expert[:, 2])], -1) + dh.T @ coef / horizon
    speed = np.hypot(vel[:, 0], vel[:, 1])
    h_ref = expert[:, 2] + fr.theta * h[0]  # expert heading with the offset faded out: 0 at t = 0
    motion = np.arctan2(vel[:, 1], vel[:, 0])
    motion = np.where(np.cos(motion - h_ref) < 0, motion + math.pi, motion)  # moving backwards: reversing
    w = np.clip((speed - SLOW) / (MOVING - SLOW), 0.0, 1.0)
    w = w * w * (3 - 2 * w)
    out[:, 2] = wrap_angle(h_ref + w * wrap_angle(motion - h_ref))
    out[:, 3] = speed
    return out


__all__ = ["PerturbConfig", "apply_noise", "collides", "draw_noise", "perturb_sample"]
