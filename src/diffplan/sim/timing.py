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

A deployed episode's timing is not that regular: the planner reads whatever state is newest when
its own clock ticks, and its plans arrive before one world tick or after another. The world node
records, per plan, the step it was planned from and the step it first drove
(``EpisodeStats.plan_steps``); ``PlanSchedule`` replays that record in the in-process loop, plan
by plan, and goes on at a ``ReplanTiming`` after the recorded plans run out.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from functools import cached_property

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

    def drives_from(self, planned_at: int) -> int:
        """The first step the plan made at ``planned_at`` may drive."""
        return planned_at + self.latency_steps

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


@dataclass(frozen=True)
class PlanSchedule:
    """The recorded timing of one deployed episode: ``plans`` holds (the step a plan was made from,
    the step it first drove, or None when a newer plan replaced it before it drove), oldest first;
    after the last recorded plan the loop replans at ``then``. The first plan is made from step 0
    and drives at once, as the world node waits for it."""

    plans: tuple[tuple[int, int | None], ...]
    then: ReplanTiming = ReplanTiming()

    def __post_init__(self) -> None:
        if not self.plans or self.plans[0] != (0, 0):
            raise ValueError(f"PlanSchedule.plans must start with the plan of step 0 driving at once, (0, 0); "
                             f"got {self.plans[:1]!r}")
        last_made, last_drove = -1, -1
        for made, drove in self.plans:
            if not isinstance(made, int) or isinstance(made, bool) or made <= last_made:
                raise ValueError(f"PlanSchedule.plans: the steps plans were made from must be integers, strictly "
                                 f"increasing; got {made!r} after {last_made}")
            if drove is not None:
                if not isinstance(drove, int) or isinstance(drove, bool) or drove < made or drove <= last_drove:
                    raise ValueError(f"PlanSchedule.plans: the plan made at step {made} first drove at {drove!r}; "
                                     f"it must be an integer >= {made} and after the previous plan's {last_drove}")
                last_drove = drove
            last_made = made

    @cached_property
    def _drives(self) -> dict[int, int | None]:
        return dict(self.plans)

    @classmethod
    def from_record(cls, record: Sequence[Sequence[int]], then: ReplanTiming = ReplanTiming()) -> PlanSchedule:
        """From the world node's record: [input step, first step driven or -1] per accepted plan, in
        the order they came. Plans made from the same step (the world republishes step 0 until the
        first plan comes) count once, as the one that drove if any did."""
        plans: dict[int, int | None] = {}
        for entry in record:
            if len(entry) != 2:
                raise ValueError(f"PlanSchedule record entry {list(entry)!r}: expected [input step, first step driven]")
            made, drove = int(entry[0]), int(entry[1])
            if plans.get(made) is None:
                plans[made] = None if drove < 0 else drove
        return cls(tuple(plans.items()), then)

    @property
    def last_planned(self) -> int:
        return self.plans[-1][0]

    def replans_at(self, step: int) -> bool:
        last = self.last_planned
        return step in self._drives if step <= last else (step - last) % self.then.period_steps == 0

    def drives_from(self, planned_at: int) -> int | None:
        """The first step the plan made at ``planned_at`` drove (None: a newer plan replaced it first)."""
        if planned_at <= self.last_planned:
            return self._drives.get(planned_at)
        return self.then.drives_from(planned_at)

    def delays(self) -> list[int]:
        """Steps from each recorded plan's input to the step it first drove (the plans that drove)."""
        return [drove - made for made, drove in self.plans if drove is not None]

    def describe(self) -> str:
        d = self.delays()
        return (f"a deployed episode's recorded timing ({len(self.plans)} plans to t={self.last_planned * DT:.1f} s, "
                f"driving {min(d) * DT:.1f}-{max(d) * DT:.1f} s after their input), then {self.then.describe()}")


#: how a closed loop is timed: regularly, or as a deployed episode was
Timing = ReplanTiming | PlanSchedule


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


__all__ = ["PlanSchedule", "ReplanTiming", "Timing", "shift_trajectory"]
