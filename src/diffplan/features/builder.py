"""The feature builder: one ``SceneSnapshot`` in, one ``PlanningFeatures`` out (PLUTO-style).

Everything is expressed in the planning subject's frame at t = 0 (Eq. 1: p~ = R(-theta_c)(p - p_c),
box centre, x along the heading). The same function serves training (``features_from_scenario``)
and the closed loop (``features_from_sim``). Per-map work (resampled lane and crosswalk polylines,
the crosswalk index) is cached per ``LaneMap`` object, so a sample costs only the queries.
"""

from __future__ import annotations

from dataclasses import dataclass
from weakref import WeakKeyDictionary

import numpy as np
import shapely
from numpy.typing import NDArray

from diffplan.features.batch import FeatureConfig, PlanningFeatures
from diffplan.features.snapshot import SceneSnapshot, snapshot_from_scenario, snapshot_from_sim
from diffplan.geometry import interpolate_pose, project_to_polyline, resample_polyline, rotation, to_local, wrap_angle
from diffplan.planning.interface import PlannerInitialization, PlannerInput
from diffplan.planning.route_path import build_centerline, route_candidates, start_lane
from diffplan.scenario.augmentation import changes_lane
from diffplan.scenario.datatypes import LaneMap, LightState, Scenario
from diffplan.scenario.mapmatch import lane_candidates, match_path

MAX_DFS_DEPTH = 15  #: PLUTO's depth limit on the reference-line search
START_RADIUS_M = 3.0  #: PLUTO: starting lanes are the route lanes within 3 m of the subject
MIN_START_LANE_M = 2.0  #: PLUTO: shorter lanes do not start a reference line
MAX_PATHS_PER_START = 32  #: a guard against combinatorial lane graphs
SHORT_LINE_RATIO = 0.8  #: PLUTO: drop lines shorter than this fraction of the horizon if a long one exists
DUPLICATE_M = 0.5  #: reference lines closer than this everywhere are one line
LIGHT_LOOKAHEAD_M = 50.0  #: light_ahead: the first lit lane starting within this distance ahead
LANE_CHANGE_SOON_STEPS = 50  #: lane_change_soon: within the next 5 s
LANE_CHANGE_SAMPLE_STEPS = 5  #: lane_change_soon: lanes matched every 0.5 s (a lane change lasts seconds)


# ------------------------------------------------------------------ per-map cache

class _MapArrays:
    """Per-map arrays; lane polylines are resampled on first use (rows follow ``LaneMap.lane_ids``),
    so a big map sampled a few times costs only the lanes actually near its samples."""

    def __init__(self, lane_map: LaneMap, cfg: FeatureConfig) -> None:
        self.lane_map, self.num_points = lane_map, cfg.lane_points
        lanes = [lane_map.lanes[i] for i in lane_map.lane_ids]
        self.lane_kind = np.array([int(ln.kind) for ln in lanes], np.int64)
        self.lane_speed = np.array([ln.speed_limit for ln in lanes], np.float64)  # NaN when unknown
        self.lane_geoms = np.asarray(lane_map.lane_tree.geometries, dtype=object)  # the order of lane_tree
        self._points = np.zeros((len(lanes), 3, cfg.lane_points, 2))  # centre, left, right
        self._done = np.zeros(len(lanes), bool)
        rings = [np.concatenate([cw, cw[:1]]) for cw in lane_map.crosswalks]
        self.crosswalk_points = np.array([resample_polyline(r, cfg.crosswalk_points) for r in rings]).reshape(
            len(rings), cfg.crosswalk_points, 2)
        self.crosswalk_geoms = np.array([shapely.Polygon(cw) for cw in lane_map.crosswalks], dtype=object)
        self.crosswalk_tree = shapely.STRtree(self.crosswalk_geoms)

    def lane_points(self, rows: NDArray[np.intp]) -> NDArray[np.float64]:
        """(len(rows), 3, P, 2) centre, left and right polylines resampled to P points."""
        for k in rows[~self._done[rows]]:
            ln = self.lane_map.lanes[self.lane_map.lane_ids[int(k)]]
            for j, line in enumerate((ln.centerline, _aligned(ln.left_boundary, ln.centerline),
                                      _aligned(ln.right_boundary, ln.centerline))):
                self._points[k, j] = resample_polyline(line, self.num_points)
            self._done[k] = True
        return self._points[rows]


_MAP_CACHE: WeakKeyDictionary[LaneMap, dict[tuple[int, int], _MapArrays]] = WeakKeyDictionary()


def _aligned(boundary: NDArray[np.float64], centre: NDArray[np.float64]) -> NDArray[np.float64]:
    """A boundary running against its centreline is reversed (polylines all point along travel)."""
    return boundary[::-1] if np.dot(boundary[-1] - boundary[0], centre[-1] - centre[0]) < 0 else boundary


def _map_arrays(lane_map: LaneMap, cfg: FeatureConfig) -> _MapArrays:
    per_map = _MAP_CACHE.setdefault(lane_map, {})
    key = (cfg.lane_points, cfg.crosswalk_points)
    if key not in per_map:
        per_map[key] = _MapArrays(lane_map, cfg)
    return per_map[key]


def _nearest(tree: shapely.STRtree, geoms: NDArray[np.object_], xy: NDArray[np.float64], radius: float,
             limit: int) -> NDArray[np.intp]:
    """Indices of the ``limit`` geometries nearest to the point within ``radius`` (ties by index)."""
    pt = shapely.Point(float(xy[0]), float(xy[1]))
    hits = np.asarray(tree.query(pt, predicate="dwithin", distance=radius), dtype=np.intp)
    if len(hits) == 0:
        return hits
    dist = shapely.distance(geoms[hits], pt)
    return hits[np.lexsort((hits, dist))][:limit]


# ------------------------------------------------------------------ frame (Eq. 1)

@dataclass(frozen=True)
class Frame:
    """The subject's frame: p~ = R(-theta)(p - origin); headings relative; vectors rotated."""

    x: float
    y: float
    theta: float

    @property
    def origin(self) -> NDArray[np.float64]:
        return np.array([self.x, self.y])

    def points(self, xy: NDArray[np.floating]) -> NDArray[np.float64]:
        return to_local(xy, self.origin, self.theta)

    def headings(self, h: NDArray[np.floating]) -> NDArray[np.float64]:
        return wrap_angle(np.asarray(h) - self.theta)

    def vectors(self, v: NDArray[np.floating]) -> NDArray[np.float64]:
        return np.asarray(v, dtype=np.float64) @ rotation(self.theta)


def _states_local(frame: Frame, states: NDArray[np.float64]) -> NDArray[np.float64]:
    """AGENT_STATE rows (..., 7) into the frame."""
    out = states.copy()
    out[..., :2] = frame.points(states[..., :2])
    out[..., 2] = frame.headings(states[..., 2])
    out[..., 3:5] = frame.vectors(states[..., 3:5])
    return out


def _fit(arr: NDArray[np.generic], valid: NDArray[np.bool_], n: int, keep_last: bool) -> tuple[
        NDArray[np.generic], NDArray[np.bool_]]:
    """Trim or pad the time axis (axis -2 of arr, -1 of valid) to n steps; padding is invalid zeros."""
    t = valid.shape[-1]
    if t >= n:
        sl = slice(t - n, t) if keep_last else slice(0, n)
        return arr[..., sl, :], valid[..., sl]
    pad = [(0, 0)] * arr.ndim
    pad[-2] = (n - t, 0) if keep_last else (0, n - t)
    vpad = [(0, 0)] * valid.ndim
    vpad[-1] = pad[-2]
    return np.pad(arr, pad), np.pad(valid, vpad)


# ------------------------------------------------------------------ reference lines

@dataclass(frozen=True, eq=False)
class ReferenceLine:
    """A lane sequence sampled at fixed spacing from the subject's projection (world frame)."""

    lanes: tuple[str, ...]
    points: NDArray[np.float64]  # (n, 2)
    heading: NDArray[np.float64]  # (n,)
    speed_limit: NDArray[np.float64]  # (n,) NaN when unknown
    lane_start: NDArray[np.float64]  # (len(lanes),) arc length of each lane's start relative to the first point


def _dfs(lane_map: LaneMap, allowed: dict[str, int], start: str, need: float) -> list[list[str]]:
    """Successor paths from ``start`` through allowed lanes until ``need`` metres or a dead end."""
    out: list[list[str]] = []
    stack: list[tuple[list[str], float]] = [([start], lane_map.lanes[start].length)]
    while stack and len(out) < MAX_PATHS_PER_START:
        path, covered = stack.pop()
        nxt = [s for s in lane_map.lanes[path[-1]].successors if s in allowed and s not in path]
        if covered >= need or len(path) >= MAX_DFS_DEPTH or not nxt:
            out.append(path)
            continue
        stack.extend(([*path, s], covered + lane_map.lanes[s].length) for s in reversed(nxt))
    return out


def _sample_path(lane_map: LaneMap, lanes: list[str], s0: float, cfg: FeatureConfig) -> ReferenceLine:
    cl = build_centerline(lane_map, lanes)
    s = s0 + np.arange(cfg.ref_points) * cfg.ref_spacing
    s = s[s <= cl.length + 1e-9]
    pose = interpolate_pose(cl.xy, s)
    which = np.clip(np.searchsorted(cl.lane_start_s, s, side="right") - 1, 0, len(lanes) - 1)
    speeds = np.array([lane_map.lanes[lid].speed_limit for lid in lanes])[which]
    return ReferenceLine(lanes=tuple(lanes), points=pose[:, :2], heading=pose[:, 2], speed_limit=speeds,
                         lane_start=cl.lane_start_s - s0)


def _near_duplicate(a: ReferenceLine, b: ReferenceLine) -> bool:
    n = min(len(a.points), len(b.points))
    return bool(np.linalg.norm(a.points[:n] - b.points[:n], axis=-1).max() < DUPLICATE_M)


def start_lanes(lane_map: LaneMap, allowed: dict[str, int], xy: NDArray[np.float64], heading: float,
                candidates: list[tuple[str, float]]) -> list[str]:
    """PLUTO's candidate starting lanes: allowed lanes whose surface is within START_RADIUS_M of the
    subject, longer than MIN_START_LANE_M, heading within 90 deg; a candidate that is a successor
    of another is dropped. The subject's best-matching lane comes first, then the others by distance."""
    pt = shapely.Point(float(xy[0]), float(xy[1]))
    hits = lane_map.lane_tree.query(pt, predicate="dwithin", distance=START_RADIUS_M)
    order = {lid: k for k, (lid, _) in enumerate(candidates)}
    found: list[tuple[tuple[int, float], str]] = []
    for i in hits:
        lid = lane_map.lane_ids[int(i)]
        lane = lane_map.lanes[lid]
        if lid not in allowed or lane.length <= MIN_START_LANE_M:
            continue
        _, d, h = project_to_polyline(xy[None], lane.centerline)
        if abs(float(wrap_angle(h[0] - heading))) >= np.pi / 2:
            continue
        found.append(((order.get(lid, len(order)), abs(float(d[0]))), lid))
    ids = [lid for _, lid in sorted(found)]
    succ = {s for lid in ids for s in lane_map.lanes[lid].successors}
    starts = [lid for lid in ids if lid not in succ]
    if not starts:
        fallback = start_lane(lane_map, allowed, xy, heading)
        starts = [fallback] if fallback is not None else []
    return starts


def reference_lines(lane_map: LaneMap, route: tuple[str, ...], xy: NDArray[np.float64], heading: float,
                    cfg: FeatureConfig = FeatureConfig(),
                    candidates: list[tuple[str, float]] | None = None) -> list[ReferenceLine]:
    """PLUTO-style candidate lines: DFS over the route lanes and their neighbours from every lane
    the pose may be on (``candidates``: ``lane_candidates`` of the pose, computed when not given),
    to (ref_points - 1) * ref_spacing metres; short lines dropped when a long one exists;
    near-duplicates (< 0.5 m apart everywhere) merged; the subject's own lane first."""
    allowed = route_candidates(lane_map, route)
    if not allowed:
        return []
    if candidates is None:
        candidates = lane_candidates(lane_map, xy[None], np.array([heading]))[0]
    starts = start_lanes(lane_map, allowed, xy, heading, candidates)
    horizon = (cfg.ref_points - 1) * cfg.ref_spacing
    lines: list[ReferenceLine] = []
    for lid in starts:
        lane = lane_map.lanes[lid]
        s0 = float(np.clip(project_to_polyline(xy[None], lane.centerline)[0][0], 0.0, lane.length))
        paths = [_sample_path(lane_map, p, s0, cfg) for p in _dfs(lane_map, allowed, lid, s0 + horizon)]
        lines += sorted((p for p in paths if len(p.points) >= 2), key=lambda r: -len(r.points))
    if any(len(r.points) - 1 >= SHORT_LINE_RATIO * horizon / cfg.ref_spacing for r in lines):
        lines = [r for r in lines if len(r.points) - 1 >= SHORT_LINE_RATIO * horizon / cfg.ref_spacing]
    kept: list[ReferenceLine] = []
    for line in lines:
        if not any(_near_duplicate(line, k) for k in kept):
            kept.append(line)
    return kept[:cfg.num_ref_lines]


# ------------------------------------------------------------------ the builder

def _agents(snap: SceneSnapshot, frame: Frame, cfg: FeatureConfig) -> dict[str, NDArray[np.generic]]:
    """The A agents nearest to the subject that are observed now and within the query radius."""
    a, h, f = cfg.num_agents, cfg.history_steps, cfg.future_steps
    tr = snap.agents
    now = tr.num_steps - 1
    dist = np.hypot(tr.x[:, now] - frame.x, tr.y[:, now] - frame.y)
    ok = np.flatnonzero(tr.valid[:, now] & (dist <= cfg.query_radius))
    rows = ok[np.lexsort((ok, dist[ok]))][:a]
    n = len(rows)
    states = np.stack([getattr(tr, c)[rows] for c in ("x", "y", "heading", "vx", "vy", "length", "width")], -1)
    hist, valid = _fit(_states_local(frame, states), tr.valid[rows], h, keep_last=True)
    out: dict[str, NDArray[np.generic]] = {
        "agent_history": np.zeros((a, h, 7)), "agent_valid": np.zeros((a, h), bool),
        "agent_type": np.zeros(a, np.int64), "agent_future": np.zeros((a, f, 3)),
        "agent_future_valid": np.zeros((a, f), bool)}
    out["agent_history"][:n] = np.where(valid[..., None], hist, 0.0)
    out["agent_valid"][:n] = valid
    out["agent_type"][:n] = tr.types[rows]
    fut = snap.agent_future
    if fut is not None:
        pos = np.stack([fut.x[rows], fut.y[rows]], -1)
        xyh = np.concatenate([frame.points(pos), frame.headings(fut.heading[rows])[..., None]], -1)
        xyh, fvalid = _fit(xyh, fut.valid[rows], f, keep_last=False)
        out["agent_future"][:n] = np.where(fvalid[..., None], xyh, 0.0)
        out["agent_future_valid"][:n] = fvalid
    return out


def _lanes(snap: SceneSnapshot, frame: Frame, cfg: FeatureConfig, on_route: set[str]) -> dict[str, NDArray[np.generic]]:
    m = _map_arrays(snap.map, cfg)
    el, p = cfg.num_lanes, cfg.lane_points
    out: dict[str, NDArray[np.generic]] = {
        "lane_points": np.zeros((el, 3, p, 2)), "lane_valid": np.zeros(el, bool), "lane_kind": np.zeros(el, np.int64),
        "lane_on_route": np.zeros(el, bool), "lane_light": np.full(el, int(LightState.UNKNOWN), np.int64),
        "lane_speed_limit": np.zeros(el), "lane_has_speed_limit": np.zeros(el, bool)}
    sel = _nearest(snap.map.lane_tree, m.lane_geoms, frame.origin, cfg.query_radius, el) if len(m.lane_geoms) else \
        np.zeros(0, np.intp)
    n = len(sel)
    ids = [snap.map.lane_ids[i] for i in sel]
    out["lane_points"][:n] = frame.points(m.lane_points(sel))
    out["lane_valid"][:n] = True
    out["lane_kind"][:n] = m.lane_kind[sel]
    out["lane_on_route"][:n] = [lid in on_route for lid in ids]
    out["lane_light"][:n] = [int(snap.lights.get(lid, LightState.UNKNOWN)) for lid in ids]
    speed = m.lane_speed[sel]
    out["lane_has_speed_limit"][:n] = np.isfinite(speed)
    out["lane_speed_limit"][:n] = np.nan_to_num(speed, nan=0.0)
    return out


def _crosswalks(snap: SceneSnapshot, frame: Frame, cfg: FeatureConfig) -> dict[str, NDArray[np.generic]]:
    m = _map_arrays(snap.map, cfg)
    out: dict[str, NDArray[np.generic]] = {"crosswalk_points": np.zeros((cfg.num_crosswalks, cfg.crosswalk_points, 2)),
                                           "crosswalk_valid": np.zeros(cfg.num_crosswalks, bool)}
    if len(m.crosswalk_geoms):
        sel = _nearest(m.crosswalk_tree, m.crosswalk_geoms, frame.origin, cfg.query_radius, cfg.num_crosswalks)
        out["crosswalk_points"][:len(sel)] = frame.points(m.crosswalk_points[sel])
        out["crosswalk_valid"][:len(sel)] = True
    return out


def _ref_arrays(lines: list[ReferenceLine], frame: Frame, cfg: FeatureConfig) -> dict[str, NDArray[np.generic]]:
    r, s = cfg.num_ref_lines, cfg.ref_points
    out: dict[str, NDArray[np.generic]] = {
        "ref_points": np.zeros((r, s, 2)), "ref_heading": np.zeros((r, s)), "ref_speed_limit": np.zeros((r, s)),
        "ref_point_valid": np.zeros((r, s), bool), "ref_valid": np.zeros(r, bool)}
    for i, line in enumerate(lines):
        n = len(line.points)
        out["ref_points"][i, :n] = frame.points(line.points)
        out["ref_heading"][i, :n] = frame.headings(line.heading)
        out["ref_speed_limit"][i, :n] = np.nan_to_num(line.speed_limit, nan=0.0)
        out["ref_point_valid"][i, :n] = True
        out["ref_valid"][i] = True
    return out


def _light_ahead(snap: SceneSnapshot, lines: list[ReferenceLine], current: str | None) -> int:
    """State of the first lit lane on the subject's own line (its current lane included) that starts
    within LIGHT_LOOKAHEAD_M ahead; UNKNOWN when there is none."""
    if lines:
        lanes = [lid for lid, s in zip(lines[0].lanes, lines[0].lane_start) if s <= LIGHT_LOOKAHEAD_M]
    else:
        lanes = [current] if current is not None else []
    for lid in lanes:
        state = snap.lights.get(lid, LightState.UNKNOWN)
        if state != LightState.UNKNOWN:
            return int(state)
    return int(LightState.UNKNOWN)


def _lane_change_soon(snap: SceneSnapshot) -> bool:
    if snap.subject_future is None or snap.subject_future_valid is None:
        return False
    k = LANE_CHANGE_SAMPLE_STEPS
    fut = snap.subject_future[k - 1:LANE_CHANGE_SOON_STEPS:k][snap.subject_future_valid[k - 1:LANE_CHANGE_SOON_STEPS:k]]
    xy = np.concatenate([snap.origin[None, :2], fut[:, :2]])
    heading = np.concatenate([snap.origin[2:3], fut[:, 2]])
    return changes_lane(snap.map, match_path(snap.map, xy, heading))


def _subject(snap: SceneSnapshot, frame: Frame, cfg: FeatureConfig) -> dict[str, NDArray[np.generic]]:
    hist, valid = _fit(_states_local(frame, snap.subject_history), snap.subject_history_valid,
                       cfg.history_steps, keep_last=True)
    f = cfg.future_steps
    out: dict[str, NDArray[np.generic]] = {
        "ego_state": np.concatenate([[0.0, 0.0, 0.0], snap.dynamics]), "ego_size": snap.size.copy(),
        "ego_history": np.where(valid[:, None], hist, 0.0), "ego_history_valid": valid,
        "ego_future": np.zeros((f, 4)), "ego_future_valid": np.zeros(f, bool)}
    if snap.subject_future is not None and snap.subject_future_valid is not None:
        fut = snap.subject_future
        local = np.concatenate([frame.points(fut[:, :2]), frame.headings(fut[:, 2])[:, None], fut[:, 3:4]], -1)
        local, fvalid = _fit(local, snap.subject_future_valid, f, keep_last=False)
        out["ego_future"] = np.where(fvalid[:, None], local, 0.0)
        out["ego_future_valid"] = fvalid
    return out


def _as_contract(arrays: dict[str, NDArray[np.generic]]) -> PlanningFeatures:
    cast = {"f": np.float32, "b": np.bool_, "i": np.int64, "u": np.int64}
    return PlanningFeatures(**{k: np.array(v, dtype=cast[np.asarray(v).dtype.kind], order="C")
                               for k, v in arrays.items()})


def build_features(snapshot: SceneSnapshot, cfg: FeatureConfig = FeatureConfig()) -> PlanningFeatures:
    """PlanningFeatures of one snapshot in the subject's frame (see ``features.batch`` for fields)."""
    x, y, theta = (float(v) for v in snapshot.origin)
    frame = Frame(x, y, theta)
    lane_map = snapshot.map
    cands = lane_candidates(lane_map, frame.origin[None], np.array([theta]))[0] if lane_map.lanes else []
    lines = reference_lines(lane_map, snapshot.route, frame.origin, theta, cfg, cands)
    current = cands[0][0] if cands else None
    lane = lane_map.lanes[current] if current is not None else None
    arrays: dict[str, NDArray[np.generic]] = {
        **_subject(snapshot, frame, cfg), **_agents(snapshot, frame, cfg),
        **_lanes(snapshot, frame, cfg, set(route_candidates(lane_map, snapshot.route))),
        **_crosswalks(snapshot, frame, cfg), **_ref_arrays(lines, frame, cfg),
        "light_ahead": np.array(_light_ahead(snapshot, lines, current), np.int64),
        "adjacent_lanes": np.array([bool(lane and lane.left_neighbors), bool(lane and lane.right_neighbors)]),
        "lane_change_soon": np.array(_lane_change_soon(snapshot)),
    }
    return _as_contract(arrays).validate(cfg)


def features_from_scenario(scenario: Scenario, subject_id: str, step: int, route: tuple[str, ...] | None = None,
                           cfg: FeatureConfig = FeatureConfig()) -> PlanningFeatures:
    """Training entry point: ``build_features(snapshot_from_scenario(...))``."""
    snap = snapshot_from_scenario(scenario, subject_id, step, route, history_steps=cfg.history_steps - 1,
                                  future_steps=cfg.future_steps)
    return build_features(snap, cfg)


def features_from_sim(init: PlannerInitialization, inp: PlannerInput,
                      cfg: FeatureConfig = FeatureConfig()) -> PlanningFeatures:
    """Closed-loop entry point: ``build_features(snapshot_from_sim(init, inp))`` (targets empty)."""
    return build_features(snapshot_from_sim(init, inp), cfg)
