"""The Intelligent Driver Model (nuPlan's ``IDMPolicy``, forward-Euler form), batched."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class IDMParams:
    """Defaults are nuPlan's reactive agents (``idm_agents_observation.yaml``)."""

    target_velocity: float = 10.0
    min_gap: float = 1.0
    headway_time: float = 1.5
    accel_max: float = 1.0
    decel_max: float = 2.0


def idm_accel(v: FloatArray, gap: FloatArray, v_lead: FloatArray, v_target: FloatArray | float,
              p: IDMParams) -> FloatArray:
    """dv/dt for agents at speed ``v`` with a leader ``gap`` metres ahead moving at ``v_lead``.

    ``gap`` is bumper to bumper; it is clamped below at the minimum gap as nuPlan does.
    """
    v_target = np.maximum(np.asarray(v_target, dtype=np.float64), 1e-3)
    s_star = p.min_gap + v * p.headway_time + v * (v - v_lead) / (2.0 * np.sqrt(p.accel_max * p.decel_max))
    s_alpha = np.maximum(gap, p.min_gap)
    return p.accel_max * (1.0 - (v / v_target) ** 4 - (s_star / s_alpha) ** 2)


def idm_step(progress: FloatArray, v: FloatArray, gap: FloatArray, v_lead: FloatArray,
             v_target: FloatArray | float, p: IDMParams, dt: float) -> tuple[FloatArray, FloatArray]:
    """One forward-Euler step: progress advances with the old speed; the acceleration is clipped to
    [-decel_max, accel_max] and the new speed is kept non-negative."""
    acc = np.clip(idm_accel(v, gap, v_lead, v_target, p), -p.decel_max, p.accel_max)
    return progress + dt * v, np.maximum(v + dt * acc, 0.0)
