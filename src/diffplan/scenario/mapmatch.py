"""Map matching: which lane a pose is on, and the lane sequence (route) a logged path follows."""

from __future__ import annotations

from collections import deque

import numpy as np
import shapely
from numpy.typing import NDArray

from diffplan.geometry import project_to_polyline, wrap_angle
from diffplan.scenario.datatypes import LaneMap

MAX_HEADING_DIFF = np.pi / 3  # a lane whose direction differs more than this is not "the ego's lane"
MAX_OFF_LANE = 3.0  # metres: fall back to the nearest lane when the pose is just off every surface


def lane_candidates(lane_map: LaneMap, xy: NDArray[np.float64], heading: NDArray[np.float64],
                    max_heading_diff: float = MAX_HEADING_DIFF) -> list[list[tuple[str, float]]]:
    """Per pose, the lanes it may be on with a matching cost, cheapest first.

    A candidate's surface contains the point (or is within MAX_OFF_LANE when none does) and its
    direction at the foot point agrees with the heading; cost = |lateral offset| + 2·|heading error|.
    """
    pts = shapely.points(np.asarray(xy, dtype=np.float64))
    tree = lane_map.lane_tree
    hit_pt, hit_lane = tree.query(pts, predicate="intersects")
    near_pt, near_lane = tree.query_nearest(pts, max_distance=MAX_OFF_LANE, all_matches=True)
    inside = np.zeros(len(xy), bool)
    inside[hit_pt] = True
    keep = ~inside[near_pt]
    pairs_pt = np.concatenate([hit_pt, near_pt[keep]])
    pairs_lane = np.concatenate([hit_lane, near_lane[keep]])
    out: list[list[tuple[str, float]]] = [[] for _ in range(len(xy))]
    for li in np.unique(pairs_lane):
        rows = pairs_pt[pairs_lane == li]
        lane = lane_map.lanes[lane_map.lane_ids[li]]
        s, d, h = project_to_polyline(xy[rows], lane.centerline)
        dh = np.abs(wrap_angle(heading[rows] - h))
        over = np.maximum(0.0, np.maximum(-s, s - lane.length))
        cost = np.abs(d) + over + 2.0 * dh
        for r, c, ok in zip(rows, cost, dh <= max_heading_diff):
            if ok:
                out[r].append((lane.id, float(c)))
    for cands in out:
        cands.sort(key=lambda kv: kv[1])
    return out


def _connected(lane_map: LaneMap, a: str, b: str) -> bool:
    la = lane_map.lanes[a]
    return b in la.successors or b in la.left_neighbors or b in la.right_neighbors


def _bridge(lane_map: LaneMap, a: str, b: str, max_depth: int = 6) -> list[str] | None:
    """Shortest lane path a -> b over successors and neighbours (excluding a, including b)."""
    parent: dict[str, str] = {a: a}
    queue: deque[tuple[str, int]] = deque([(a, 0)])
    while queue:
        cur, depth = queue.popleft()
        if depth >= max_depth:
            continue
        lane = lane_map.lanes[cur]
        for nxt in (*lane.successors, *lane.left_neighbors, *lane.right_neighbors):
            if nxt in parent:
                continue
            parent[nxt] = cur
            if nxt == b:
                path = [b]
                while parent[path[-1]] != a:
                    path.append(parent[path[-1]])
                return path[::-1]
            queue.append((nxt, depth + 1))
    return None


def match_path(lane_map: LaneMap, xy: NDArray[np.float64], heading: NDArray[np.float64]) -> list[str | None]:
    """Lane per pose, preferring to stay on the current lane or move to a connected one."""
    cands = lane_candidates(lane_map, xy, heading)
    chosen: list[str | None] = []
    prev: str | None = None
    for c in cands:
        if not c:
            chosen.append(None)
            continue
        ids = [lid for lid, _ in c]
        if prev in ids:
            pick = prev
        else:
            linked = [lid for lid in ids if prev is not None and _connected(lane_map, prev, lid)]
            pick = linked[0] if linked else ids[0]
        chosen.append(pick)
        prev = pick
    return chosen


def route_from_path(lane_map: LaneMap, xy: NDArray[np.float64], heading: NDArray[np.float64],
                    extend_m: float = 60.0) -> tuple[str, ...]:
    """Ordered lane ids along a logged path, gaps bridged through the topology, then extended
    beyond the path's end along the straightest successors for ``extend_m`` metres."""
    seq: list[str] = []
    for lid in match_path(lane_map, xy, heading):
        if lid is None or (seq and seq[-1] == lid):
            continue
        if seq and not _connected(lane_map, seq[-1], lid):
            bridge = _bridge(lane_map, seq[-1], lid)
            if bridge is None:
                # disconnected jump (map gap): restart the route from here only if nothing useful yet
                if lid in seq:
                    continue
                seq.append(lid)
                continue
            seq.extend(bridge[:-1])
        if lid in seq:  # matched back onto an earlier lane (noise): drop the loop
            seq = seq[: seq.index(lid) + 1]
            continue
        seq.append(lid)
    return tuple(seq + _extend(lane_map, seq, extend_m)) if seq else ()


def _extend(lane_map: LaneMap, seq: list[str], extend_m: float) -> list[str]:
    out: list[str] = []
    cur = seq[-1]
    travelled = 0.0
    while travelled < extend_m:
        succ = [s for s in lane_map.lanes[cur].successors if s not in seq and s not in out]
        if not succ:
            break
        cl = lane_map.lanes[cur].centerline
        h_end = np.arctan2(*(cl[-1] - cl[-2])[::-1])

        def turn(lid: str, h_end: float = h_end) -> float:
            c = lane_map.lanes[lid].centerline
            return abs(float(wrap_angle(np.arctan2(*(c[-1] - c[-2])[::-1]) - h_end)))

        cur = min(succ, key=turn)
        out.append(cur)
        travelled += lane_map.lanes[cur].length
    return out
