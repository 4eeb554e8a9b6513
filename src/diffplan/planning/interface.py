"""The planner interface (nuPlan's, trimmed to four methods) and its frozen inputs and output.

A planner is initialised once per scenario with the map, the route, the goal and the ego vehicle,
then asked every 0.1 s for a trajectory given a 2 s history buffer. The same interface serves
rule-based planners, learned planners and a planner running in another process.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from diffplan.scenario.datatypes import DT, AgentTracks, LaneMap, LightState
from diffplan.sim.datatypes import EgoStates, VehicleParameters

MIN_TRAJECTORY_STEPS = 10  #: the tracker looks 1 s ahead


class PlannerError(RuntimeError):
    """A planner returned an unusable trajectory (non-finite, too short)."""


@dataclass(frozen=True, eq=False)
class PlannerInitialization:
    """Once per scenario. ``goal`` is the (x, y, heading) the route leads to."""

    scenario_id: str
    map: LaneMap
    route: tuple[str, ...]
    goal: NDArray[np.float64]
    vehicle: VehicleParameters


@dataclass(frozen=True, eq=False)
class PlannerInput:
    """Once per step: the history buffer ending now.

    ``ego_history`` (H,) rear-axle states, oldest first, the last is now; ``agents`` (N, H) the
    tracked objects over the same steps (box centres; world frame); ``traffic_lights`` the light
    state of each lit lane now; ``time_s`` seconds since the simulation start.
    """

    iteration: int
    time_s: float
    ego_history: EgoStates
    agents: AgentTracks
    traffic_lights: dict[str, LightState]

    @property
    def ego_now(self) -> EgoStates:
        return self.ego_history.select(slice(-1, None))


@dataclass(frozen=True, eq=False)
class AgentPredictions:
    """What a planner expects the other agents to do: ``xy`` (A, T, 2) world box-centre positions
    at dt, 2 dt, ... after now, ``types`` (A,) their ``AgentType`` values. Recorded and drawn only."""

    xy: NDArray[np.float64]
    types: NDArray[np.int64]
    dt: float = DT


@dataclass(frozen=True)
class SemanticUpdate:
    """The LLM feature update a planner made for this step (M3: the LLM ran; a step that reuses the
    last feature has none): the scheduler's complexity C_t (0 for a fixed schedule, as the LLM node
    publishes it), the reuse interval K it chose (frames), the LLM's time (ms) and the L2 norm of
    the new feature. Recorded and plotted only."""

    complexity: float
    reuse_frames: int
    llm_ms: float
    norm: float


@dataclass(frozen=True, eq=False)
class Trajectory:
    """Planned rear-axle poses (K, 3) = (x, y, heading) in the world frame at t = dt, 2 dt, ... K dt
    after now, with optional speeds (K,). ``start_pose`` (3,) is the plan's pose at t = 0; without
    it the tracker takes the ego's current pose. A planner whose plan starts elsewhere (nuPlan's IDM
    planner starts on the route centreline) gives it, so the tracker sees the lateral offset.
    ``candidates`` (C, K', 3): world rear-axle poses of the alternatives the planner weighed this
    step, best first (the learned planner's top queries, PDM-Closed's proposals); ``predictions``
    the agents' futures the planner predicted; ``semantic`` the LLM feature update made for this
    step. These are only recorded and drawn, never driven."""

    poses: NDArray[np.float64]
    speeds: NDArray[np.float64] | None = None
    dt: float = DT
    start_pose: NDArray[np.float64] | None = None
    candidates: NDArray[np.float64] | None = None
    predictions: AgentPredictions | None = None
    semantic: SemanticUpdate | None = None

    def validate(self) -> Trajectory:
        p = np.asarray(self.poses)
        if p.ndim != 2 or p.shape[1] != 3:
            raise PlannerError(f"trajectory poses shape {p.shape} is not (K, 3)")
        if len(p) < MIN_TRAJECTORY_STEPS:
            raise PlannerError(f"trajectory has {len(p)} poses, needs >= {MIN_TRAJECTORY_STEPS}")
        if not np.isfinite(p).all():
            raise PlannerError("trajectory has non-finite poses")
        sp = self.start_pose
        if sp is not None and (np.shape(sp) != (3,) or not np.isfinite(sp).all()):
            raise PlannerError("trajectory start_pose must be 3 finite numbers")
        return self


class Planner(abc.ABC):
    """Four methods: a name, initialise, plan, close."""

    name: str = "planner"

    @abc.abstractmethod
    def initialize(self, init: PlannerInitialization) -> None:
        """Called once before the first step of a scenario."""

    @abc.abstractmethod
    def compute_trajectory(self, inp: PlannerInput) -> Trajectory:
        """Called every step; must return within the step budget."""

    def close(self) -> None:  # noqa: B027 - optional hook with a no-op default
        """Release resources (processes, sockets); the default has none."""
