"""The two-stage controller against nuPlan's equations, worked by hand."""

from __future__ import annotations

import numpy as np
import pytest

from diffplan.sim.controller import BicycleState, LQRConfig, fit_reference, lqr_control, propagate, rollout
from diffplan.sim.datatypes import VehicleParameters

VEH = VehicleParameters()


def state(x: float = 0.0, y: float = 0.0, h: float = 0.0, v: float = 10.0, a: float = 0.0, steer: float = 0.0
          ) -> BicycleState:
    one = lambda z: np.array([float(z)])  # noqa: E731
    return BicycleState(x=one(x), y=one(y), heading=one(h), v=one(v), accel=one(a), steering=one(steer),
                        steering_rate=one(0), yaw_rate=one(0), yaw_accel=one(0))


def straight_poses(v: float, k: int = 80, y: float = 0.0) -> np.ndarray:
    t = np.arange(k + 1) * 0.1
    return np.stack([v * t, np.full_like(t, y), np.zeros_like(t)], -1)[None]


def test_bicycle_step_matches_hand_computation() -> None:
    # accel lag: a' = dt/(dt+tau)(a_cmd - a) + a = 0.1/0.3 * 1.0; position integrates the OLD speed
    s = propagate(state(v=10.0), np.array([1.0]), np.array([0.0]), 0.1, VEH)
    assert s.accel[0] == pytest.approx(1.0 / 3.0)
    assert s.x[0] == pytest.approx(1.0)
    assert s.v[0] == pytest.approx(10.0 + 0.1 / 3.0)
    # steering lag: ideal = 0 + dt * rate = 0.01; filtered = 0.1/0.15 * 0.01; heading uses the OLD angle
    s = propagate(state(v=10.0), np.array([0.0]), np.array([0.1]), 0.1, VEH)
    assert s.steering[0] == pytest.approx(0.1 / 0.15 * 0.01)
    assert s.heading[0] == pytest.approx(0.0)
    assert s.yaw_rate[0] == pytest.approx(s.v[0] * np.tan(s.steering[0]) / VEH.wheelbase)


def test_steering_is_clipped() -> None:
    s = propagate(state(steer=1.0), np.array([0.0]), np.array([100.0]), 0.1, VEH)
    assert s.steering[0] == pytest.approx(np.pi / 3)


def test_profile_fit_recovers_speed_and_curvature() -> None:
    ref = fit_reference(straight_poses(7.0))
    np.testing.assert_allclose(ref.velocity, 7.0, atol=1e-6)
    np.testing.assert_allclose(ref.curvature, 0.0, atol=1e-9)
    r, v = 25.0, 8.0
    t = np.arange(81) * 0.1
    ang = v * t / r
    arc = np.stack([r * np.sin(ang), r * (1 - np.cos(ang)), ang], -1)[None]
    ref = fit_reference(arc)
    np.testing.assert_allclose(ref.curvature[0, 5:-5], 1.0 / r, rtol=2e-3)
    np.testing.assert_allclose(ref.velocity[0, 5:-5], v, rtol=2e-3)


def test_longitudinal_lqr_is_the_one_step_solution() -> None:
    # u = q B (v_ref - v0) / (q B^2 + r), B = N dt = 1.0
    accel, steer_rate = lqr_control(state(v=8.0), fit_reference(straight_poses(10.0)), 0, VEH)
    assert accel[0] == pytest.approx(10 * 1.0 * 2.0 / (10 * 1.0 + 1.0), rel=1e-4)
    assert steer_rate[0] == pytest.approx(0.0, abs=1e-9)


def test_stopping_controller_below_stopping_velocity() -> None:
    poses = np.zeros((1, 81, 3))
    accel, steer_rate = lqr_control(state(v=0.1), fit_reference(poses), 0, VEH, LQRConfig())
    assert accel[0] == pytest.approx(-0.5 * 0.1)
    assert steer_rate[0] == 0.0


def test_closed_loop_tracking_removes_lateral_offset() -> None:
    # the reference starts on the line y = 0 while the ego is 0.5 m to its left: LQR steers back
    s = state(v=10.0, y=0.5)
    for _ in range(60):
        poses = straight_poses(10.0)
        poses[0, :, 0] += s.x[0]
        s = rollout(s, poses, 1, VEH)[-1]
    assert abs(s.y[0]) < 0.05
    assert s.v[0] == pytest.approx(10.0, abs=0.05)
