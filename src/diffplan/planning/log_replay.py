"""Log replay: the expert. Returns the logged ego future; with the LQR controller this is
nuPlan's ``LogFuturePlanner``, with the perfect controller it is log playback.

As in nuPlan, the plan starts at the logged state of now, not at the simulated one: the tracker
measures its lateral and heading error against the log and steers back to it, instead of
following the log's curvature from wherever its own tracking error has taken the car."""

from __future__ import annotations

import numpy as np

from diffplan.planning.interface import MIN_TRAJECTORY_STEPS, Planner, PlannerInitialization, PlannerInput, Trajectory
from diffplan.scenario.datatypes import FUTURE_STEPS, Scenario
from diffplan.sim.datatypes import EgoStates, VehicleParameters


class LogReplayPlanner(Planner):
    name = "log-replay"

    def __init__(self, scenario: Scenario, vehicle: VehicleParameters = VehicleParameters()) -> None:
        self._scenario = scenario
        self._expert = EgoStates.from_track(scenario.tracks, scenario.ego_index, vehicle)
        self._c = scenario.current_step

    def initialize(self, init: PlannerInitialization) -> None:
        # the logged box centres as rear-axle poses of the vehicle the simulator drives
        self._expert = EgoStates.from_track(self._scenario.tracks, self._scenario.ego_index, init.vehicle)

    def compute_trajectory(self, inp: PlannerInput) -> Trajectory:
        e = self._expert
        lo = self._c + inp.iteration + 1
        hi = min(len(e), lo + FUTURE_STEPS)
        poses = np.stack([e.x[lo:hi], e.y[lo:hi], e.heading[lo:hi]], axis=-1)
        speeds = e.vx[lo:hi]
        if len(poses) < MIN_TRAJECTORY_STEPS:  # near the log's end: continue at the last velocity
            last = poses[-1] if len(poses) else np.array([e.x[-1], e.y[-1], e.heading[-1]])
            v = float(e.vx[-1])
            k = np.arange(1, MIN_TRAJECTORY_STEPS - len(poses) + 1)[:, None] * 0.1 * v
            ext = np.concatenate([last[:2] + k * np.array([np.cos(last[2]), np.sin(last[2])]),
                                  np.full((len(k), 1), last[2])], axis=1)
            poses = np.concatenate([poses, ext]) if len(poses) else ext
            speeds = np.concatenate([speeds, np.full(len(ext), v)])
        now = min(self._c + inp.iteration, len(e) - 1)
        start = np.array([e.x[now], e.y[now], e.heading[now]])
        return Trajectory(poses=poses, speeds=speeds, start_pose=start if np.isfinite(start).all() else None)
