"""The drivable centreline along a route (what nuPlan's IDM and PDM-Closed planners follow).

nuPlan routes are roadblocks (all lanes of a road section); ours are lane ids. A roadblock is
approximated by a route lane together with its left/right neighbours of the same kind: a bicycle
or bus lane beside a car's route is not part of it (nuPlan's roadblocks hold vehicle lanes only;
SUMO, CommonRoad, Argoverse and Waymo maps put bicycle lanes next to them). The centreline is the
successor chain (no lane changes) from the ego's lane through those candidates that gets
furthest along the route, shortest on ties (nuPlan: BFS for IDM, Dijkstra for PDM-Closed).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numpy.typing import NDArray

from diffplan.geometry import arc_length, dedupe_polyline, interpolate_pose, project_to_polyline
from diffplan.scenario.datatypes import LaneMap
from diffplan.scenario.mapmatch import lane_candidates


@dataclass(frozen=True, eq=False)
class Centerline:
    """A path (P, 2) with its lane ids and the arc length at which each lane starts."""

    xy: NDArray[np.float64]
    lanes: tuple[str, ...]
    lane_start_s: NDArray[np.float64]

    @cached_property
    def s(self) -> NDArray[np.float64]:
        return arc_length(self.xy)

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def project(self, xy: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(s, d) of points (N, 2)."""
        s, d, _ = project_to_polyline(xy, self.xy)
        return s, d

    def pose_at(self, s: NDArray[np.float64]) -> NDArray[np.float64]:
        return interpolate_pose(self.xy, s)

    def lane_at(self, s: float) -> str:
        return self.lanes[int(np.clip(np.searchsorted(self.lane_start_s, s, side="right") - 1, 0, len(self.lanes) - 1))]


def route_candidates(lane_map: LaneMap, route: tuple[str, ...]) -> dict[str, int]:
    """Lane id -> route index for route lanes and their neighbours of the same kind (the roadblock
    approximation)."""
    lanes = lane_map.lanes
    out: dict[str, int] = {}
    for i, lid in enumerate(route):
        if lid not in lanes:
            continue
        lane = lanes[lid]
        out.setdefault(lid, i)
        for cand in (*lane.left_neighbors, *lane.right_neighbors):
            if cand in lanes and lanes[cand].kind == lane.kind:
                out.setdefault(cand, i)
    return out


def start_lane(lane_map: LaneMap, candidates: dict[str, int], xy: NDArray[np.float64], heading: float) -> str | None:
    """The candidate lane the pose is on (cheapest match), else the closest route lane."""
    matches = lane_candidates(lane_map, xy[None], np.array([heading]))[0]
    for lid, _ in matches:
        if lid in candidates:
            return lid
    best, best_d = None, np.inf
    for lid in candidates:
        s, d, _ = project_to_polyline(xy[None], lane_map.lanes[lid].centerline)
        over = max(0.0, -float(s[0]), float(s[0]) - lane_map.lanes[lid].length)
        dist = abs(float(d[0])) + over
        if dist < best_d:
            best, best_d = lid, dist
    return best


def lane_chain(lane_map: LaneMap, candidates: dict[str, int], start: str, max_lanes: int = 30) -> list[str]:
    """Successor chain from ``start`` within the candidates reaching the highest route index."""
    best_path = [start]
    best_key = (candidates.get(start, -1), 0.0)
    queue: deque[tuple[list[str], float]] = deque([([start], 0.0)])
    seen = {start: 0.0}
    while queue:
        path, length = queue.popleft()
        if len(path) >= max_lanes:
            continue
        for nxt in lane_map.lanes[path[-1]].successors:
            if nxt not in candidates or nxt in path:
                continue
            new_len = length + lane_map.lanes[nxt].length
            if nxt in seen and seen[nxt] <= new_len:
                continue
            seen[nxt] = new_len
            new_path = [*path, nxt]
            key = (candidates[nxt], -new_len)
            if key > best_key:
                best_key, best_path = key, new_path
            queue.append((new_path, new_len))
    return best_path


def build_centerline(lane_map: LaneMap, lanes: list[str]) -> Centerline:
    pieces: list[NDArray[np.float64]] = []
    starts: list[float] = []
    total = 0.0
    for lid in lanes:
        cl = lane_map.lanes[lid].centerline
        starts.append(total)
        pieces.append(cl if not pieces else cl[1:] if np.allclose(cl[0], pieces[-1][-1]) else cl)
        total += float(arc_length(cl)[-1])
    xy = dedupe_polyline(np.concatenate(pieces))
    return Centerline(xy=xy, lanes=tuple(lanes), lane_start_s=np.asarray(starts))


def route_centerline(lane_map: LaneMap, route: tuple[str, ...], xy: NDArray[np.float64],
                     heading: float) -> Centerline | None:
    """The centreline a route-following planner drives from the pose (x, y, heading), or None."""
    candidates = route_candidates(lane_map, route)
    if not candidates:
        return None
    start = start_lane(lane_map, candidates, xy, heading)
    if start is None:
        return None
    return build_centerline(lane_map, lane_chain(lane_map, candidates, start))
