"""Ego vehicle parameters, ego state sequences and the log a closed-loop run produces."""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from diffplan.geometry import box_corners
from diffplan.scenario.datatypes import AgentTracks, Scenario

#: half-width (steps) of the window over which a logged track's path curvature is measured
STEERING_WINDOW = 5
#: m of travel the window must span for a curvature; below it the steering angle is taken as 0
STEERING_MIN_ARC = 1.0

Mode = Literal["nonreactive", "reactive"]


@dataclass(frozen=True)
class VehicleParameters:
    """Ego box and axle geometry (nuPlan's Chrysler Pacifica by default).

    Lengths are measured from the rear axle: the box spans [-rear_length, front_length] along
    the heading and +-width/2 across it.
    """

    width: float = 2.297
    front_length: float = 4.049  # rear axle to front bumper
    rear_length: float = 1.127  # rear axle to rear bumper
    wheelbase: float = 3.089
    max_steering_angle: float = np.pi / 3

    @property
    def length(self) -> float:
        return self.front_length + self.rear_length

    @staticmethod
    def scaled_to(length: float, width: float) -> VehicleParameters:
        """A vehicle of the given box with the Pacifica's proportions (overhangs and wheelbase as
        fractions of the length): how an ego that is not nuPlan's car is simulated."""
        base = VehicleParameters()
        k = length / base.length
        return VehicleParameters(width=width, front_length=base.front_length * k, rear_length=base.rear_length * k,
                                 wheelbase=base.wheelbase * k, max_steering_angle=base.max_steering_angle)

    @property
    def rear_axle_to_center(self) -> float:
        """Distance from the rear axle forward to the box centre."""
        return self.length / 2.0 - self.rear_length


@dataclass(frozen=True, eq=False)
class EgoStates:
    """A sequence of T ego states, all at the rear axle.

    x, y, heading: rear-axle pose (T,); vx, vy: rear-axle velocity in the body frame (T,);
    ax, ay: rear-axle acceleration in the body frame (T,); yaw_rate (T,) rad/s;
    steering_angle (T,) rad (front wheel). Time stamps live in the owning SimulationLog.
    """

    x: NDArray[np.float64]
    y: NDArray[np.float64]
    heading: NDArray[np.float64]
    vx: NDArray[np.float64]
    vy: NDArray[np.float64]
    ax: NDArray[np.float64]
    ay: NDArray[np.float64]
    yaw_rate: NDArray[np.float64]
    steering_angle: NDArray[np.float64]

    def __len__(self) -> int:
        return int(self.x.shape[0])

    @property
    def speed(self) -> NDArray[np.float64]:
        return np.hypot(self.vx, self.vy)

    def center(self, vehicle: VehicleParameters) -> NDArray[np.float64]:
        """Box-centre positions (T, 2)."""
        d = vehicle.rear_axle_to_center
        return np.stack([self.x + d * np.cos(self.heading), self.y + d * np.sin(self.heading)], axis=-1)

    def corners(self, vehicle: VehicleParameters) -> NDArray[np.float64]:
        """Box corners (T, 4, 2): front-left, rear-left, rear-right, front-right."""
        c = self.center(vehicle)
        n = len(self)
        return box_corners(c[:, 0], c[:, 1], self.heading, np.full(n, vehicle.length), np.full(n, vehicle.width))

    def select(self, idx: slice | NDArray[np.intp]) -> EgoStates:
        return EgoStates(**{f.name: getattr(self, f.name)[idx] for f in fields(self)})

    @staticmethod
    def stack(states: list[EgoStates]) -> EgoStates:
        return EgoStates(**{f.name: np.concatenate([getattr(s, f.name) for s in states])
                            for f in fields(EgoStates)})

    @staticmethod
    def from_track(tracks: AgentTracks, row: int, vehicle: VehicleParameters, dt: float = 0.1) -> EgoStates:
        """Ego states of a logged (box-centre) track: rear axle behind the centre, derivatives
        by central differences where the log lacks them."""
        h = tracks.heading[row]
        d = vehicle.rear_axle_to_center
        x = tracks.x[row] - d * np.cos(h)
        y = tracks.y[row] - d * np.sin(h)
        c, s = np.cos(h), np.sin(h)
        vx_w, vy_w = tracks.vx[row], tracks.vy[row]
        yaw_rate = np.gradient(np.unwrap(h), dt) if len(h) > 1 else np.zeros_like(h)
        # rear-axle velocity = centre velocity - omega x r (r = d along heading)
        vx_w = vx_w + yaw_rate * d * s
        vy_w = vy_w - yaw_rate * d * c
        vx = c * vx_w + s * vy_w
        vy = -s * vx_w + c * vy_w
        axw = np.gradient(vx_w, dt) if len(h) > 1 else np.zeros_like(h)
        ayw = np.gradient(vy_w, dt) if len(h) > 1 else np.zeros_like(h)
        ax = c * axw + s * ayw
        ay = -s * axw + c * ayw
        steering = logged_steering(x, y, h, vx, tracks.valid[row], vehicle)
        return EgoStates(x=x, y=y, heading=h.astype(np.float64), vx=vx, vy=vy, ax=ax, ay=ay,
                         yaw_rate=yaw_rate, steering_angle=steering)


@dataclass(frozen=True, eq=False)
class SimulationLog:
    """What one closed-loop run leaves behind; every metric reads only this.

    ``timestamps`` (T,) seconds since the scenario's current step (0.0, 0.1, ..., 15.0).
    ``ego`` (T,) the simulated ego. ``agents`` (N, T) the other agents as they were during the
    run (log replay, or IDM in reactive mode); the ego track is not among them. Traffic lights
    at simulated step k are ``scenario.traffic_lights`` at ``scenario.current_step + k``; the
    expert is ``scenario``'s ego track over the same steps.
    """

    scenario: Scenario
    timestamps: NDArray[np.float64]
    ego: EgoStates
    agents: AgentTracks
    vehicle: VehicleParameters
    mode: Mode = "nonreactive"
    planner: str = ""

    @property
    def num_steps(self) -> int:
        return int(self.timestamps.shape[0])

    def expert(self) -> EgoStates:
        """The logged ego over the simulated steps, as rear-axle states."""
        s0 = self.scenario.current_step
        tracks = self.scenario.tracks.slice_time(s0, s0 + self.num_steps)
        return EgoStates.from_track(tracks, self.scenario.ego_index, self.vehicle)


def logged_steering(x: NDArray[np.float64], y: NDArray[np.float64], heading: NDArray[np.float64],
                     vx: NDArray[np.float64], valid: NDArray[np.bool_],
                     vehicle: VehicleParameters) -> NDArray[np.float64]:
    """Tire steering angles (T,) of a logged rear-axle path: arctan(wheelbase * curvature), the
    curvature being the heading change over the arc length within +-STEERING_WINDOW steps.

    A log holds no steering angle. Dividing the yaw rate by the speed step by step amplifies the
    heading noise of a creeping vehicle into a full-lock angle, and a tracker started at full lock
    at walking speed cannot unwind it before the car pulls away (it turned round). Measured over a
    window and at least STEERING_MIN_ARC of travel, the curvature is the path's own; a window that
    spans less travel (a stopped or creeping car) or an unobserved step gives 0.
    """
    n = len(x)
    if n < 2:
        return np.zeros(n)
    ok = valid & np.isfinite(x) & np.isfinite(y) & np.isfinite(heading)
    step = np.where(ok[1:] & ok[:-1], np.hypot(np.diff(x), np.diff(y)), 0.0)
    arc = np.concatenate([[0.0], np.cumsum(step)])
    lo = np.maximum(np.arange(n) - STEERING_WINDOW, 0)
    hi = np.minimum(np.arange(n) + STEERING_WINDOW, n - 1)
    ds = arc[hi] - arc[lo]
    # the window must be observed throughout: count the unobserved steps inside it
    gaps = np.concatenate([[0], np.cumsum(~ok)])
    whole = gaps[hi + 1] - gaps[lo] == 0
    unwrapped = np.unwrap(np.where(ok, heading, 0.0))
    dh = unwrapped[hi] - unwrapped[lo]
    moving = whole & (ds >= STEERING_MIN_ARC)
    curvature = np.where(moving, dh / np.where(moving, ds, 1.0), 0.0) * np.where(vx < 0, -1.0, 1.0)
    steering = np.arctan(vehicle.wheelbase * curvature)
    return np.clip(steering, -vehicle.max_steering_angle, vehicle.max_steering_angle)
