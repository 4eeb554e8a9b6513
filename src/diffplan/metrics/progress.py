"""nuPlan's ``ego_progress_along_expert_route`` and ``ego_is_making_progress``.

Progress is the arc length gained by the box centre along the expert route path: the
concatenated centrelines of ``scenario.route`` (:func:`route_path`). ratio =
min(1, max(ego, 2 m) / max(expert, 2 m)); 0 when the ego went back more than 2 m. As in nuPlan,
a route that cannot be used (empty, or the expert is never on it) gives ratio 1.
``ego_is_making_progress`` = ratio >= 0.2.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from itertools import pairwise

import numpy as np
import shapely
from numpy.typing import NDArray

from diffplan.geometry import arc_length, dedupe_polyline, interpolate_pose, project_to_polyline
from diffplan.metrics.base import MetricResult, per_log, readonly, register
from diffplan.scenario.datatypes import LaneMap
from diffplan.sim.datatypes import SimulationLog

SEARCH_MARGIN = 10.0  #: m beyond the step displacement searched around the previous projection


def route_path(lanes: LaneMap, route: tuple[str, ...]) -> NDArray[np.float64] | None:
    """One polyline (P, 2) along the route, or None when there is none.

    A successor is appended whole. Any other next lane (a lane change in the route) is joined
    from the point of it abreast of the path's end, so the path does not run back along the
    parallel lane.
    """
    if not route or any(r not in lanes.lanes for r in route):
        return None
    parts = [dedupe_polyline(lanes.lanes[route[0]].centerline)]
    for prev_id, cur_id in pairwise(route):
        cl = dedupe_polyline(lanes.lanes[cur_id].centerline)
        if cur_id not in lanes.lanes[prev_id].successors and len(cl) >= 2:
            s, _, _ = project_to_polyline(parts[-1][-1:], cl)
            cum = arc_length(cl)
            s0 = float(np.clip(s[0], 0.0, cum[-1]))
            cl = np.concatenate([interpolate_pose(cl, np.array([s0]))[:, :2], cl[cum > s0]])
        parts.append(cl)
    path = dedupe_polyline(np.concatenate(parts))
    return path if len(path) >= 2 else None


def progress_along(path: NDArray[np.float64], points: NDArray[np.float64]) -> NDArray[np.float64]:
    """(T,) arc-length gain per step of points (T, 2) along the path (first step 0).

    Points are projected onto the whole path at once; if that makes the projection jump further
    than a point moved (a path that comes back close to itself), each point is instead projected
    near the previous projection, within its displacement plus a margin.
    """
    cum = arc_length(path)
    total = float(cum[-1])
    moved = np.linalg.norm(np.diff(points, axis=0), axis=-1) + SEARCH_MARGIN
    s_all = np.clip(project_to_polyline(points, path)[0], 0.0, total)
    if bool((np.abs(np.diff(s_all)) <= moved).all()):
        return np.concatenate([[0.0], np.diff(s_all)])
    s_prev = float(s_all[0])
    out = np.zeros(len(points))
    for t in range(1, len(points)):
        r = float(moved[t - 1])
        seg = np.nonzero((cum[1:] >= s_prev - r) & (cum[:-1] <= s_prev + r))[0]
        i0, i1 = int(seg[0]), int(seg[-1]) + 2
        s_local = project_to_polyline(points[t:t + 1], path[i0:i1])[0][0]
        s = float(np.clip(cum[i0] + s_local, 0.0, total))
        out[t] = s - s_prev
        s_prev = s
    return out


def _expert_centres(log: SimulationLog) -> NDArray[np.float64]:
    sc = log.scenario
    if sc.ego_id is None:
        return np.zeros((0, 2))
    row = sc.ego_index
    s0 = sc.current_step
    tr = sc.tracks.slice_time(s0, s0 + log.num_steps)
    valid = tr.valid[row]
    return np.stack([tr.x[row][valid], tr.y[row][valid]], axis=-1)


def _on_route(lanes: LaneMap, route: tuple[str, ...], points: NDArray[np.float64]) -> bool:
    polys = [lanes.lanes[r].polygon for r in route]
    pts = shapely.points(points)
    return any(bool(shapely.intersects(p, pts).any()) for p in polys)


@per_log
def route_progress(log: SimulationLog) -> tuple[NDArray[np.float64], float] | None:
    """(ego per-step progress (T,), expert total progress) along the route path, or None when
    the route cannot be used (no route, or the expert never on it)."""
    lanes, route = log.scenario.map, log.scenario.route
    expert = _expert_centres(log)
    path = route_path(lanes, route)
    if path is None or len(expert) < 1 or not _on_route(lanes, route, expert):
        return None
    ego_steps = readonly(progress_along(path, log.ego.center(log.vehicle)))
    return ego_steps, float(progress_along(path, expert).sum())


@dataclass(frozen=True)
class EgoProgressAlongExpertRoute:
    score_progress_threshold: float = 2.0

    @property
    def name(self) -> str:
        return "ego_progress_along_expert_route"

    def __call__(self, log: SimulationLog) -> MetricResult:
        progress = route_progress(log)
        if progress is None:
            stats = {"expert_total_progress_along_route": 0.0, "ego_expert_progress_along_route_ratio": 1.0}
            return MetricResult(self.name, 1.0, stats)
        ego_steps, exp = progress
        ego = float(ego_steps.sum())
        thr = self.score_progress_threshold
        ratio = 0.0 if ego < -thr else min(1.0, max(ego, thr) / max(exp, thr))
        stats = {"expert_total_progress_along_route": exp, "ego_total_progress_along_route": ego,
                 "ego_expert_progress_along_route_ratio": ratio}
        failure = f"ego progress {ego:.1f} m vs expert {exp:.1f} m along the route" if ratio < 1.0 else ""
        return MetricResult(self.name, ratio, stats, failure, np.array(ego_steps))


@dataclass(frozen=True)
class EgoIsMakingProgress:
    min_progress_threshold: float = 0.2
    progress: EgoProgressAlongExpertRoute = field(default_factory=EgoProgressAlongExpertRoute)

    @property
    def name(self) -> str:
        return "ego_is_making_progress"

    def __call__(self, log: SimulationLog) -> MetricResult:
        ratio = self.progress(log).statistics["ego_expert_progress_along_route_ratio"]
        ok = ratio >= self.min_progress_threshold
        failure = "" if ok else f"progress ratio {ratio:.2f} < {self.min_progress_threshold:g}"
        return MetricResult(self.name, float(ok), {self.name: float(ok)}, failure)


register(EgoProgressAlongExpertRoute())
register(EgoIsMakingProgress())
