"""nuPlan's two-stage ego controller: an LQR tracker feeding a kinematic bicycle model.

Batched over B vehicles (the simulator uses B = 1, PDM-Closed rolls out all proposals at once).
The tracker follows nuPlan's ``LQRTracker``: velocity and curvature profiles are fitted to the
reference poses by regularised least squares (jerk and curvature-rate penalties), a one-step LQR
picks a constant acceleration over the horizon, and a linear time-varying lateral model (lateral
error, heading error, steering angle) picks a constant steering rate. The motion model is nuPlan's
``KinematicBicycleModel`` with first-order lags on acceleration and steering.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray

from diffplan.geometry import wrap_angle
from diffplan.sim.datatypes import VehicleParameters

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class LQRConfig:
    """nuPlan's ``lqr_tracker.yaml``."""

    q_longitudinal: float = 10.0
    r_longitudinal: float = 1.0
    q_lateral: tuple[float, float, float] = (1.0, 10.0, 0.0)
    r_lateral: float = 1.0
    discretization_time: float = 0.1
    tracking_horizon: int = 10
    jerk_penalty: float = 1e-4
    curvature_rate_penalty: float = 1e-2
    stopping_proportional_gain: float = 0.5
    stopping_velocity: float = 0.2


@dataclass(frozen=True)
class BicycleConfig:
    """nuPlan's ``KinematicBicycleModel`` defaults."""

    max_steering_angle: float = np.pi / 3
    accel_time_constant: float = 0.2
    steering_angle_time_constant: float = 0.05


@dataclass(frozen=True, eq=False)
class BicycleState:
    """Rear-axle kinematic state of B vehicles; every field is (B,)."""

    x: FloatArray
    y: FloatArray
    heading: FloatArray
    v: FloatArray  # longitudinal rear-axle speed
    accel: FloatArray
    steering: FloatArray  # tire steering angle
    steering_rate: FloatArray
    yaw_rate: FloatArray
    yaw_accel: FloatArray

    def take(self, idx: int | slice | NDArray[np.intp]) -> BicycleState:
        return BicycleState(**{k: np.atleast_1d(getattr(self, k)[idx]) for k in _FIELDS})


_FIELDS = ("x", "y", "heading", "v", "accel", "steering", "steering_rate", "yaw_rate", "yaw_accel")


@dataclass(frozen=True, eq=False)
class ReferenceProfile:
    """Velocity (B, K) and curvature (B, K) fitted to reference poses (B, K + 1, 3) at t = 0, dt, ..."""

    poses: FloatArray
    velocity: FloatArray
    curvature: FloatArray


@lru_cache(maxsize=16)
def _velocity_fit_matrix(num_disp: int, dt: float, jerk_penalty: float) -> FloatArray:
    """G (K, K) with [v0, a_0..a_{K-2}] = G @ longitudinal displacements.

    nuPlan's design matrix has rows (cos h_k, sin h_k) * a_k with a_k = dt e_0 + dt^2 sum_{j<=k} e_j,
    so A^T A = sum_k a_k a_k^T does not depend on the headings and A^T y = sum_k a_k * (the
    displacement projected on heading h_k); the regularised normal matrix is inverted once per K.
    """
    a = np.zeros((num_disp, num_disp))
    a[:, 0] = dt
    for k in range(1, num_disp):
        a[k, 1:k + 1] = dt * dt
    band = np.zeros((max(num_disp - 2, 0), num_disp - 1))
    for i in range(len(band)):
        band[i, i], band[i, i + 1] = -1.0, 1.0
    r = np.hstack([np.zeros((len(band), 1)), band])
    # positive definite (a is triangular with a non-zero diagonal): a solve equals nuPlan's pinv
    out: FloatArray = np.asarray(np.linalg.solve(a.T @ a + jerk_penalty * r.T @ r, a.T), dtype=np.float64)
    return out


def fit_reference(poses: FloatArray, cfg: LQRConfig = LQRConfig()) -> ReferenceProfile:
    """Velocity and curvature profiles of reference poses (B, K + 1, 3), as nuPlan's tracker_utils."""
    dt = cfg.discretization_time
    d = np.diff(poses, axis=1)
    k = d.shape[1]
    heading = poses[:, :-1, 2]
    lon = d[:, :, 0] * np.cos(heading) + d[:, :, 1] * np.sin(heading)
    sol = lon @ _velocity_fit_matrix(k, dt, cfg.jerk_penalty).T
    velocity = sol[:, :1] + np.concatenate([np.zeros((len(sol), 1)), np.cumsum(sol[:, 1:] * dt, axis=1)], axis=1)
    # curvature: heading displacements = A(v) @ [kappa_0, kappa_rate_0..]
    dh = wrap_angle(d[:, :, 2])
    a = np.broadcast_to(np.tri(k), (len(poses), k, k)).copy()
    a[:, :, 0] = velocity * dt
    a[:, 1:, 1:] *= (velocity[:, 1:, None] * dt * dt)
    q = cfg.curvature_rate_penalty * np.eye(k)
    q[0, 0] = 1e-10
    at = np.swapaxes(a, 1, 2)
    x = np.linalg.solve(at @ a + q, (at @ dh[..., None]))[..., 0]
    curvature = x[:, :1] + np.concatenate([np.zeros((len(x), 1)), np.cumsum(x[:, 1:] * dt, axis=1)], axis=1)
    return ReferenceProfile(poses=poses, velocity=velocity, curvature=curvature)


def lqr_control(state: BicycleState, ref: ReferenceProfile, index: int, vehicle: VehicleParameters,
                cfg: LQRConfig = LQRConfig()) -> tuple[FloatArray, FloatArray]:
    """(acceleration, steering rate) commands (B,) tracking ``ref`` from its step ``index``."""
    dt, n = cfg.discretization_time, cfg.tracking_horizon
    t0 = index * dt
    ref_pose = ref.poses[:, min(index, ref.poses.shape[1] - 1)]
    ex, ey = state.x - ref_pose[:, 0], state.y - ref_pose[:, 1]
    lateral = -ex * np.sin(ref_pose[:, 2]) + ey * np.cos(ref_pose[:, 2])
    heading_err = wrap_angle(state.heading - ref_pose[:, 2])
    v_ref = _interp_rows(np.array([t0 + n * dt]), dt, ref.velocity)[:, 0]
    kappa = _interp_rows(np.asarray(t0 + np.arange(n) * dt, dtype=np.float64), dt, ref.curvature)
    stop = (v_ref <= cfg.stopping_velocity) & (state.v <= cfg.stopping_velocity)
    # longitudinal one-step LQR: v_N = v_0 + (N dt) a
    b_lon = n * dt
    accel = cfg.q_longitudinal * b_lon * (v_ref - state.v) / (cfg.q_longitudinal * b_lon**2 + cfg.r_longitudinal)
    vel = state.v[:, None] + np.arange(n)[None] * dt * accel[:, None]
    steer_rate = _lateral_lqr(np.stack([lateral, heading_err, state.steering], axis=-1), vel, kappa,
                              vehicle.wheelbase, cfg)
    accel = np.where(stop, -cfg.stopping_proportional_gain * (state.v - v_ref), accel)
    steer_rate = np.where(stop, 0.0, steer_rate)
    return accel, steer_rate


def _lateral_lqr(x0: FloatArray, vel: FloatArray, kappa: FloatArray, wheelbase: float, cfg: LQRConfig) -> FloatArray:
    """Constant steering rate over the horizon minimising the final lateral state (batched).

    nuPlan composes x_N = A x_0 + B u + g from the per-step matrices M_k = [[1, c, 0], [0, 1, d],
    [0, 0, 1]] (c = v_k dt, d = c / L). M_k and the running A stay upper unitriangular, so the
    products reduce to a few scalar updates per step (same numbers, no 3x3 matrix products)."""
    dt = cfg.discretization_time
    zeros = np.zeros(len(x0))
    a01, a02, a12 = zeros.copy(), zeros.copy(), zeros.copy()
    b0, b1, b2 = zeros.copy(), zeros.copy(), zeros.copy()
    g0, g1 = zeros.copy(), zeros.copy()
    for k in range(vel.shape[1]):
        c = vel[:, k] * dt
        d = c / wheelbase
        a02 = a02 + c * a12
        a01 = a01 + c
        a12 = a12 + d
        b0 = b0 + c * b1
        b1 = b1 + d * b2
        b2 = b2 + dt
        g0 = g0 + c * g1
        g1 = g1 - vel[:, k] * kappa[:, k] * dt
    e0 = x0[:, 0] + a01 * x0[:, 1] + a02 * x0[:, 2] + g0
    e1 = wrap_angle(x0[:, 1] + a12 * x0[:, 2] + g1)
    e2 = wrap_angle(x0[:, 2])
    q0, q1, q2 = cfg.q_lateral
    btqe = q0 * b0 * e0 + q1 * b1 * e1 + q2 * b2 * e2
    btqb = q0 * b0 * b0 + q1 * b1 * b1 + q2 * b2 * b2
    return np.asarray(-btqe / (btqb + cfg.r_lateral), dtype=np.float64)


def _interp_rows(tq: FloatArray, dt: float, values: FloatArray) -> FloatArray:
    """np.interp of each row of ``values`` (B, K), sampled at 0, dt, ..., at times ``tq`` (Q,)."""
    k = values.shape[1]
    if k == 1:
        return np.repeat(values, len(tq), axis=1)
    pos = np.clip(tq / dt, 0.0, k - 1)
    i = np.minimum(pos.astype(np.intp), k - 2)
    w = pos - i
    return np.asarray(values[:, i] * (1.0 - w) + values[:, i + 1] * w, dtype=np.float64)


def propagate(state: BicycleState, accel_cmd: FloatArray, steer_rate_cmd: FloatArray, dt: float,
              vehicle: VehicleParameters, cfg: BicycleConfig = BicycleConfig()) -> BicycleState:
    """One step of nuPlan's kinematic bicycle with first-order actuator lags (forward Euler)."""
    accel = dt / (dt + cfg.accel_time_constant) * (accel_cmd - state.accel) + state.accel
    ideal_steer = dt * steer_rate_cmd + state.steering
    steer_filtered = dt / (dt + cfg.steering_angle_time_constant) * (ideal_steer - state.steering) + state.steering
    steer_rate = (steer_filtered - state.steering) / dt
    x = state.x + dt * state.v * np.cos(state.heading)
    y = state.y + dt * state.v * np.sin(state.heading)
    heading = wrap_angle(state.heading + dt * state.v * np.tan(state.steering) / vehicle.wheelbase)
    v = state.v + dt * accel
    steering = np.clip(state.steering + dt * steer_rate, -cfg.max_steering_angle, cfg.max_steering_angle)
    yaw_rate = v * np.tan(steering) / vehicle.wheelbase
    return BicycleState(x=x, y=y, heading=heading, v=v, accel=accel, steering=steering, steering_rate=steer_rate,
                        yaw_rate=yaw_rate, yaw_accel=(yaw_rate - state.yaw_rate) / dt)


def track_step(state: BicycleState, poses: FloatArray, vehicle: VehicleParameters, dt: float = 0.1,
               lqr: LQRConfig = LQRConfig(), bicycle: BicycleConfig = BicycleConfig()) -> BicycleState:
    """Track reference poses (B, K + 1, 3) starting at the current state for one step of ``dt``."""
    ref = fit_reference(poses, lqr)
    accel, steer_rate = lqr_control(state, ref, 0, vehicle, lqr)
    return propagate(state, accel, steer_rate, dt, vehicle, bicycle)


def rollout(state: BicycleState, poses: FloatArray, steps: int, vehicle: VehicleParameters, dt: float = 0.1,
            lqr: LQRConfig = LQRConfig(), bicycle: BicycleConfig = BicycleConfig()) -> list[BicycleState]:
    """Simulate tracking fixed reference poses for ``steps`` steps (PDM-Closed's forward simulation):
    the profiles are fitted once and the tracker reads them at the advancing index."""
    ref = fit_reference(poses, lqr)
    out = [state]
    for k in range(steps):
        accel, steer_rate = lqr_control(out[-1], ref, k, vehicle, lqr)
        out.append(propagate(out[-1], accel, steer_rate, dt, vehicle, bicycle))
    return out
