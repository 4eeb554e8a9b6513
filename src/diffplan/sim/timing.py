"""When a plan is made and when it drives: the replanning rate and the plan latency of a closed loop.

nuPlan's protocol (``ReplanTiming()``) calls the planner at every 0.1 s step and executes its plan
at once. A deployment does neither: the SIL's planner node plans at 5 Hz while the world steps at
10 Hz, and a plan reaches the world about 0.2 s after the state it was planned from. The world node
tracks the newest plan it holds, however old, from the current step on (``shift_trajectory``).

``ReplanTiming(period_steps, latency_steps)`` gives the in-process loop that same rule, so the loop
can be run at the deployment's timing without the processes: the planner is called at every
``period_steps``-th step, and the plan made at step i drives from step i + ``latency_steps`` on,
shifted to the step it drives at, until a newer plan takes over. The first plan drives at once (the
world node waits for it before its clock starts). ``ReplanTiming.of_deployment`` derives the
timing of a ``DeployConfig`` and a measured latency.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from diffplan.planning.interface import MIN_TRAJECTORY_STEPS, Trajectory
from diffplan.scenario.datatypes import DT


@dataclass(frozen=True)
class ReplanTiming:
    """Replan every ``period_steps`` simulation steps; a plan drives ``latency_steps`` steps after
    the step it was planned from. The default is nuPlan's: every step, no latency."""

    period_steps: int = 1
    latency_steps: int = 0

    def __post_init__(self) -> None:
        for name in ("period_steps", "latency_steps"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool):
                raise ValueError(f"ReplanTiming.{name} must be an integer, got {v!r}")
        if self.period_steps < 1:
            raise ValueError(f"ReplanTiming.period_steps must be >= 1, got {self.period_steps}")
        if self.latency_steps < 0:
            raise ValueError(f"ReplanTiming.latency_steps must be >= 0, got {self.latency_steps}")

    @property
    def is_default(self) -> bool:
        return self.period_steps == 1 and self.latency_steps == 0

    def replans_at(self, step: int) -> bool:
        return step % self.period_steps == 0

    def describe(self) -> str:
        return (f"replanning every {self.period_steps * DT:.1f} s, plans driving {self.latency_steps * DT:.1f} s "
                "after their input")

    @classmethod
    def of_deployment(cls, world_hz: float, planner_hz: float, latency_s: float) -> ReplanTiming:
        """The timing of a world at ``world_hz`` (one simulation step per tick) and a planner at
        ``planner_hz``, from a plan latency as the world node measures it: from the publication of
        the input state to the tick that first drives the plan. The world publishes the state of
        step i right after the tick that computed it, so a plan that arrives before the next tick
        drives from step i itself (latency just under one tick: M = 0); one that misses it drives
        from step i + 1 (just under two ticks: M = 1), and so on."""
        if not (world_hz > 0 and planner_hz > 0 and math.isfinite(latency_s) and latency_s >= 0):
            raise ValueError(f"world_hz {world_hz}, planner_hz {planner_hz} and latency_s {latency_s}: "
                             "rates must be > 0 and the latency finite and >= 0")
        tick = 1.0 / world_hz
        return cls(period_steps=max(1, round(world_hz / planner_hz)),
                   latency_steps=max(0, math.ceil(latency_s / tick - 1e-9) - 1))


def shift_trajectory(traj: Trajectory, planned_at: int, now: int) -> Trajectory | None:
    """The part of a plan made at step ``planned_at`` that lies after step ``now`` (the plan itself
    when they are equal), or None when fewer than MIN_TRAJECTORY_STEPS poses are left or the plan
    is from a later step. A shifted plan starts at the ego's pose (no ``start_pose``); it keeps the
    candidate paths it was chosen from, not what was timed to its planning step (the agents'
    predicted futures, the LLM feature update made for it)."""
    k = now - planned_at
    if k == 0:
        return traj
    if k < 0 or len(traj.poses) - k < MIN_TRAJECTORY_STEPS:
        return None
    return replace(traj, poses=traj.poses[k:], speeds=None if traj.speeds is None else traj.speeds[k:],
                   start_pose=None, predictions=None, semantic=None)


__all__ = ["ReplanTiming", "shift_trajectory"]
