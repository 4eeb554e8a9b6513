"""Ego derivatives the comfort metrics share, computed the way nuPlan computes them.

nuPlan (``metrics/utils/state_extractors.py``) smooths accelerations with a Savitzky-Golay filter
(window 8, order 2), takes jerk as the filtered first derivative of that (window 15, order 2),
and takes yaw rate / yaw acceleration as filtered derivatives of the unwrapped rear-axle heading
(window 5, order 2 / order 3). Every window shrinks to the log length. Values are rounded to
8 decimals, as nuPlan does.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from numpy.typing import NDArray
from scipy.signal import savgol_filter

from diffplan.errors import DataError
from diffplan.metrics.base import log_name, per_log, readonly
from diffplan.sim.datatypes import SimulationLog

Coordinate = Literal["x", "y", "magnitude"]

ACCEL_WINDOW, ACCEL_ORDER = 8, 2
JERK_WINDOW, JERK_ORDER = 15, 2
YAW_WINDOW = 5
DECIMALS = 8


def phase_unwrap(headings: NDArray[np.float64]) -> NDArray[np.float64]:
    """Headings shifted by multiples of 2 pi so that successive ones differ by at most pi."""
    adjust = np.zeros_like(headings)
    adjust[1:] = np.cumsum(np.round(np.diff(headings) / (2.0 * np.pi)))
    return np.asarray(headings - 2.0 * np.pi * adjust, dtype=np.float64)


def approximate_derivative(y: NDArray[np.float64], t: NDArray[np.float64], window: int = 5,
                           poly_order: int = 2, deriv: int = 1, source: str = "signal") -> NDArray[np.float64]:
    """Savitzky-Golay derivative of y(t) for equally spaced, increasing t (window shrinks to len).

    ``source`` names the data in the error raised when there are too few samples.
    """
    window = min(window, len(t))
    if poly_order >= window:
        raise DataError(source, "timestamps", len(t), f"{len(t)} steps are too few for a degree-{poly_order} filter")
    dt = np.diff(t)
    if not bool((dt > 0).all()):
        raise DataError(source, "timestamps", t[:5].tolist(), "must be strictly increasing")
    out = savgol_filter(y, window_length=window, polyorder=poly_order, deriv=deriv, delta=float(dt.mean()))
    return np.asarray(out, dtype=np.float64)


def _angular_acceleration(log: SimulationLog) -> NDArray[np.float64]:
    # the log carries yaw rate but not its derivative; the simulator's states are 0.1 s apart
    w = log.ego.yaw_rate
    return np.asarray(np.gradient(w, log.timestamps), dtype=np.float64)


@per_log
def center_acceleration(log: SimulationLog) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Body-frame acceleration at the box centre (ax, ay), by nuPlan's rule.

    nuPlan's ``get_acceleration_shifted`` adds ``d * (omega**2 + alpha)`` (d = rear axle to
    centre) to the longitudinal component and leaves the lateral one as at the rear axle. That is
    not the rigid-body transfer (which would be ``-d omega**2`` along and ``d alpha`` across), but
    it is what nuPlan scores, so it is reproduced here.
    """
    d = log.vehicle.rear_axle_to_center
    w = log.ego.yaw_rate
    ax = log.ego.ax + d * (w**2 + _angular_acceleration(log))
    return readonly(np.asarray(ax, dtype=np.float64)), readonly(np.array(log.ego.ay, dtype=np.float64))


def acceleration(log: SimulationLog, coordinate: Coordinate) -> NDArray[np.float64]:
    """Smoothed acceleration (T,): centre 'x' (longitudinal), centre 'y' (lateral) or the
    rear-axle 'magnitude' (nuPlan's ``dynamic_car_state.acceleration``)."""
    return _acceleration(log)[coordinate]


@per_log
def _acceleration(log: SimulationLog) -> dict[str, NDArray[np.float64]]:
    ax, ay = center_acceleration(log)
    raw = {"x": ax, "y": ay, "magnitude": np.hypot(log.ego.ax, log.ego.ay)}
    window = min(ACCEL_WINDOW, log.num_steps)
    if window <= ACCEL_ORDER:
        raise DataError(log_name(log), "timestamps", log.num_steps, "too few steps to filter accelerations")
    return {k: readonly(np.round(savgol_filter(v, window_length=window, polyorder=ACCEL_ORDER), DECIMALS))
            for k, v in raw.items()}


def jerk(log: SimulationLog, coordinate: Coordinate) -> NDArray[np.float64]:
    """Filtered derivative (T,) of :func:`acceleration`."""
    return _jerk(log)[coordinate]


@per_log
def _jerk(log: SimulationLog) -> dict[str, NDArray[np.float64]]:
    out = {}
    for c in ("x", "y", "magnitude"):
        j = approximate_derivative(_acceleration(log)[c], log.timestamps, window=JERK_WINDOW,
                                   poly_order=JERK_ORDER, source=log_name(log))
        out[c] = readonly(np.round(j, DECIMALS))
    return out


@per_log
def yaw_rate(log: SimulationLog) -> NDArray[np.float64]:
    """Yaw rate (T,) rad/s, differentiated from the rear-axle heading (not the log's yaw_rate)."""
    return _heading_derivative(log, deriv=1, poly_order=2)


@per_log
def yaw_acceleration(log: SimulationLog) -> NDArray[np.float64]:
    """Yaw acceleration (T,) rad/s^2: second derivative of the heading, degree-3 filter."""
    return _heading_derivative(log, deriv=2, poly_order=3)


def _heading_derivative(log: SimulationLog, deriv: int, poly_order: int) -> NDArray[np.float64]:
    d = approximate_derivative(phase_unwrap(log.ego.heading), log.timestamps, window=YAW_WINDOW,
                               poly_order=poly_order, deriv=deriv, source=log_name(log))
    return readonly(np.round(d, DECIMALS))
