"""Hand-built scenarios for simulator and planner tests: straight roads with known geometry."""

from __future__ import annotations

import numpy as np

from diffplan.planning.interface import Planner, PlannerInitialization, PlannerInput, Trajectory
from diffplan.scenario.datatypes import (
    AgentTracks,
    AgentType,
    Lane,
    LaneMap,
    LightState,
    Metadata,
    Scenario,
    TrafficLights,
)


def straight_lanes(length: float = 400.0, width: float = 3.5, num_lanes: int = 2, speed_limit: float = 15.0,
                   segments: int = 4) -> LaneMap:
    """``num_lanes`` parallel lanes along +x (lane 0 is the rightmost, at y = 0), each split into
    ``segments`` consecutive lanes ``L{lane}_{seg}`` with successors and neighbours."""
    lanes = {}
    seg_len = length / segments
    for k in range(num_lanes):
        y = k * width
        for s in range(segments):
            x = np.linspace(s * seg_len, (s + 1) * seg_len, 21)
            lid = f"L{k}_{s}"
            lanes[lid] = Lane(
                id=lid, centerline=np.stack([x, np.full_like(x, y)], -1),
                left_boundary=np.stack([x, np.full_like(x, y + width / 2)], -1),
                right_boundary=np.stack([x, np.full_like(x, y - width / 2)], -1),
                successors=(f"L{k}_{s + 1}",) if s + 1 < segments else (),
                predecessors=(f"L{k}_{s - 1}",) if s > 0 else (),
                left_neighbors=(f"L{k + 1}_{s}",) if k + 1 < num_lanes else (),
                right_neighbors=(f"L{k - 1}_{s}",) if k > 0 else (),
                speed_limit=speed_limit)
    return LaneMap(lanes=lanes)


def constant_velocity_tracks(starts: list[tuple[float, float, float, float]], steps: int = 171,
                             types: list[AgentType] | None = None) -> AgentTracks:
    """Tracks moving at constant velocity: one (x0, y0, heading, speed) per agent; ids a0, a1, ..."""
    n = len(starts)
    t = np.arange(steps) * 0.1
    x = np.array([x0 + v * np.cos(h) * t for x0, _, h, v in starts])
    y = np.array([y0 + v * np.sin(h) * t for _, y0, h, v in starts])
    heading = np.array([np.full(steps, float(h)) for _, _, h, _ in starts])
    vx = np.array([np.full(steps, v * np.cos(h)) for _, _, h, v in starts])
    vy = np.array([np.full(steps, v * np.sin(h)) for _, _, h, v in starts])
    return AgentTracks(
        ids=np.array([f"a{i}" for i in range(n)]),
        types=np.array([int(tp) for tp in (types or [AgentType.VEHICLE] * n)], np.int8),
        x=x, y=y, heading=heading, vx=vx, vy=vy, length=np.full((n, steps), 4.5), width=np.full((n, steps), 2.0),
        valid=np.ones((n, steps), bool))


def road_scenario(agents: list[tuple[float, float, float, float]], steps: int = 171,
                  lights: dict[str, LightState] | None = None, types: list[AgentType] | None = None,
                  route: tuple[str, ...] = ("L0_0", "L0_1", "L0_2", "L0_3")) -> Scenario:
    """A closed-loop scenario on ``straight_lanes``: agent a0 is the ego."""
    tracks = constant_velocity_tracks(agents, steps, types)
    tl = TrafficLights()
    if lights:
        ids = tuple(lights)
        tl = TrafficLights(ids, np.array([[int(lights[i])] * steps for i in ids], np.int8))
    return Scenario(id="road", timestamps=np.arange(steps) * 0.1, tracks=tracks, map=straight_lanes(),
                    metadata=Metadata(source="synthetic", recording="road"), traffic_lights=tl, ego_id="a0",
                    route=route, current_step=20).validate()


class StandStill(Planner):
    """Plans to stay where the ego is now (the tracker brakes it to a stop there)."""

    name = "stand-still"

    def initialize(self, init: PlannerInitialization) -> None:
        pass

    def compute_trajectory(self, inp: PlannerInput) -> Trajectory:
        e = inp.ego_now
        return Trajectory(poses=np.repeat(np.stack([e.x, e.y, e.heading], -1), 80, axis=0))
