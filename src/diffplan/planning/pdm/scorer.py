"""PDM's proposal scorer (``pdm_scorer.py``): nuPlan's closed-loop metrics on simulated proposals.

score = no_at_fault_collision × drivable_area × driving_direction
        × (5 · progress + 5 · TTC + 2 · comfort) / 12            (no speed-limit term)

Everything is vectorised over proposals × time: ego boxes against the forecast boxes with box and
circle pre-filters and a closed-form separating-axis test, ego corners against the nearby lanes
with prepared point-in-polygon tests. Only an object's first contact with a proposal can decide anything (PDM ignores an
object after a contact that was not the ego's fault), so each (proposal, object) pair is
classified once, at that contact.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import shapely
from numpy.typing import NDArray
from scipy.signal import savgol_filter

from diffplan.planning.pdm.config import PDMConfig, PDMScorerConfig
from diffplan.planning.pdm.observation import PDMObservation, ego_box
from diffplan.planning.pdm.proposals import ProposalPath
from diffplan.scenario.datatypes import LaneMap
from diffplan.sim.datatypes import VehicleParameters

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
AHEAD_ANGLE = np.deg2rad(30.0)  # nuPlan's is_agent_ahead tolerance
BEHIND_ANGLE = np.deg2rad(150.0)  # nuPlan's is_agent_behind tolerance


@dataclass(frozen=True, eq=False)
class EgoRollouts:
    """Simulated rear-axle states of B proposals over T steps (index 0 is now), each (B, T):
    pose, longitudinal speed v and body-frame acceleration (ax, ay)."""

    x: FloatArray
    y: FloatArray
    heading: FloatArray
    v: FloatArray
    ax: FloatArray
    ay: FloatArray


@dataclass(frozen=True, eq=False)
class ScoringMap:
    """What the scorer needs from the map, built once per scenario: (prepared) lane polygons,
    their bounds (L, 4) and flags (L,) aligned with ``lane_map.lane_ids``, the (prepared)
    drivable surface and the route centreline."""

    lane_map: LaneMap
    polygons: NDArray[np.object_]
    bounds: FloatArray
    on_route: BoolArray
    intersection: BoolArray
    drivable: shapely.Geometry
    centerline: ProposalPath

    def lanes_at(self, xy: FloatArray) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
        """(point index, lane index) of every lane surface containing (or touching) a point (N, 2):
        the lanes near the points' bounding box, each culled by its own box, then one prepared
        point-in-polygon test per lane."""
        if len(xy) == 0:
            return np.zeros(0, np.intp), np.zeros(0, np.intp)
        lo, hi = xy.min(axis=0), xy.max(axis=0)
        pts, lanes = [np.zeros(0, np.intp)], [np.zeros(0, np.intp)]
        for lane in self.lane_map.lane_tree.query(shapely.box(lo[0], lo[1], hi[0], hi[1])):
            x0, y0, x1, y1 = self.bounds[lane]
            idx = np.flatnonzero((xy[:, 0] >= x0) & (xy[:, 0] <= x1) & (xy[:, 1] >= y0) & (xy[:, 1] <= y1))
            if len(idx):
                idx = idx[shapely.intersects_xy(self.polygons[lane], xy[idx, 0], xy[idx, 1])]
                pts.append(idx)
                lanes.append(np.full(len(idx), lane, np.intp))
        return np.concatenate(pts), np.concatenate(lanes)

    def in_intersection(self, xy: FloatArray) -> BoolArray:
        """Whether each point (N, 2) lies on an intersection lane."""
        pt, lane = self.lanes_at(xy)
        out = np.zeros(len(xy), dtype=bool)
        out[pt[self.intersection[lane]]] = True
        return out

    @staticmethod
    def build(lane_map: LaneMap, route_lanes: Iterable[str], centerline_xy: FloatArray,
              tolerance: float = 0.0) -> ScoringMap:
        route = set(route_lanes)
        ids = lane_map.lane_ids
        drivable = lane_map.drivable_area.buffer(tolerance) if tolerance > 0 else lane_map.drivable_area
        shapely.prepare(drivable)
        polygons = np.array([lane_map.lanes[i].polygon for i in ids], dtype=object)
        shapely.prepare(polygons)
        line = ProposalPath.from_poses(np.column_stack([centerline_xy, np.zeros(len(centerline_xy))]))
        return ScoringMap(lane_map=lane_map, polygons=polygons, bounds=shapely.bounds(polygons).reshape(-1, 4),
                          on_route=np.array([i in route for i in ids], dtype=bool),
                          intersection=np.array([lane_map.lanes[i].is_intersection for i in ids], dtype=bool),
                          drivable=drivable, centerline=line)


@dataclass(frozen=True, eq=False)
class EgoAreas:
    """Per proposal and step (B, T): straddling lanes, a corner off the drivable surface, centre
    off every on-route lane (PDM's "oncoming traffic")."""

    multiple_lanes: BoolArray
    non_drivable: BoolArray
    oncoming: BoolArray


@dataclass(frozen=True, eq=False)
class PDMScores:
    """The score table, every field (B,). ``collision_step`` and ``ttc_step`` are the first step
    of an at-fault collision / TTC violation (inf when none)."""

    no_collision: FloatArray
    drivable_area: FloatArray
    driving_direction: FloatArray
    progress_raw: FloatArray
    progress: FloatArray
    ttc: FloatArray
    comfort: FloatArray
    multiplier: FloatArray
    weighted: FloatArray
    total: FloatArray
    collision_step: FloatArray
    ttc_step: FloatArray

    @property
    def best(self) -> int:
        return int(np.argmax(self.total))


# ---------------------------------------------------------------- geometry


def convex_overlap(a: FloatArray, b: FloatArray) -> BoolArray:
    """Pairwise overlap (K,) of convex polygons a (K, n, 2) and b (K, m, 2), touching included
    (separating-axis test; a 2-point "polygon" is a segment)."""
    def normals(p: FloatArray) -> FloatArray:
        e = np.roll(p, -1, axis=1) - p
        return np.stack([-e[..., 1], e[..., 0]], axis=-1)

    axes = np.concatenate([normals(a), normals(b)], axis=1)  # (K, A, 2)
    pa = np.einsum("knd,kad->kan", a, axes)
    pb = np.einsum("kmd,kad->kam", b, axes)
    return np.asarray(np.all((pa.max(-1) >= pb.min(-1)) & (pb.max(-1) >= pa.min(-1)), axis=1))


def _relative_angle(x: FloatArray, y: FloatArray, heading: FloatArray, target: FloatArray) -> FloatArray:
    """Unsigned angle between the heading and the direction from (x, y) to target (..., 2)."""
    dx, dy = target[..., 0] - x, target[..., 1] - y
    norm = np.maximum(np.hypot(dx, dy), 1e-12)
    return np.asarray(np.arccos(np.clip((np.cos(heading) * dx + np.sin(heading) * dy) / norm, -1.0, 1.0)))


def _first_contacts(hits: BoolArray) -> tuple[NDArray[np.intp], NDArray[np.intp], NDArray[np.intp]]:
    """(b, first index along axis 1, o) of every (b, o) pair of hits (B, N, O) that has one."""
    any_hit = hits.any(axis=1)
    b, o = np.nonzero(any_hit)
    return b, np.argmax(hits, axis=1)[b, o], o


def past_route_end(xy: FloatArray, centerline: ProposalPath, width: float) -> BoolArray:
    """Whether each point (N, 2) lies beyond the normal through the centreline's last point, at
    most ``width`` from the tangent line there (the stretch a cut map says nothing about)."""
    end = centerline.poses[-1, :2]
    d = centerline.poses[-1, :2] - centerline.poses[-2, :2]
    tangent = d / max(float(np.hypot(d[0], d[1])), 1e-12)
    rel = xy - end
    along = rel @ tangent
    across = np.abs(rel[:, 0] * tangent[1] - rel[:, 1] * tangent[0])
    return np.asarray((along > 0.0) & (across <= width))


def ego_areas(corners: FloatArray, smap: ScoringMap, open_end_width: float | None = None) -> EgoAreas:
    """Where each ego box (B, T, 4, 2) is, from one lane lookup of its corners and centre. With
    ``open_end_width``, points past the route centreline's end (``past_route_end``) count as on
    the drivable surface and on the route."""
    bsz, t = corners.shape[:2]
    pts = np.concatenate([corners, corners.mean(axis=2)[:, :, None]], axis=2).reshape(-1, 2)  # 5 per pose
    pt, lane = smap.lanes_at(pts)
    pose, slot = pt // 5, pt % 5
    n, nl = bsz * t, max(len(smap.on_route), 1)
    c = slot < 4
    keys, counts = np.unique(pose[c] * nl + lane[c], return_counts=True)
    lanes_touched = np.bincount(keys // nl, minlength=n)
    one_lane_holds_all = np.bincount(keys[counts == 4] // nl, minlength=n) > 0
    center_hit = slot == 4
    on_route = np.zeros(n, bool)
    on_route[pose[center_hit][smap.on_route[lane[center_hit]]]] = True
    flat = corners.reshape(-1, 2)
    inside = np.asarray(shapely.intersects_xy(smap.drivable, flat[:, 0], flat[:, 1]), dtype=bool)
    if open_end_width is not None and len(smap.centerline.s) > 1:
        past = past_route_end(pts, smap.centerline, open_end_width).reshape(n, 5)  # corners, centre
        inside |= past[:, :4].reshape(-1)
        on_route |= past[:, 4]
    return EgoAreas(multiple_lanes=((lanes_touched > 1) & ~one_lane_holds_all).reshape(bsz, t),
                    non_drivable=~np.all(inside.reshape(bsz, t, 4), axis=-1), oncoming=~on_route.reshape(bsz, t))


def rects_overlap(ca: FloatArray, ha: FloatArray, sa: FloatArray, cb: FloatArray, hb: FloatArray,
                  sb: FloatArray) -> BoolArray:
    """Overlap of oriented rectangles, touching included: centres (..., 2), headings (...), half
    (length, width) (..., 2); the separating-axis test on the four box axes in closed form."""
    d = cb - ca
    cos_a, sin_a, cos_b, sin_b = np.cos(ha), np.sin(ha), np.cos(hb), np.sin(hb)
    c, s = np.abs(cos_a * cos_b + sin_a * sin_b), np.abs(sin_b * cos_a - cos_b * sin_a)
    la, wa, lb, wb = sa[..., 0], sa[..., 1], sb[..., 0], sb[..., 1]
    sep = np.abs(d[..., 0] * cos_a + d[..., 1] * sin_a) > la + lb * c + wb * s
    sep |= np.abs(d[..., 1] * cos_a - d[..., 0] * sin_a) > wa + lb * s + wb * c
    sep |= np.abs(d[..., 0] * cos_b + d[..., 1] * sin_b) > lb + la * c + wa * s
    sep |= np.abs(d[..., 1] * cos_b - d[..., 0] * sin_b) > wb + la * s + wa * c
    return np.asarray(~sep)


def _half_size(corners: FloatArray) -> FloatArray:
    """(half length, half width) of the ego boxes (..., 4, 2) (all the same size)."""
    c = corners.reshape(-1, 4, 2)[0]
    return np.array([np.linalg.norm(c[0] - c[1]), np.linalg.norm(c[1] - c[2])]) / 2


def _box_hits(center: FloatArray, heading: FloatArray, half: FloatArray, obs: PDMObservation,
              obj_center: FloatArray, active: BoolArray) -> BoolArray:
    """Overlap (..., Ob) of ego boxes (centres (..., 2), headings (...), half size (2,)) with the
    observation's boxes at centres obj_center (..., Ob, 2) where active. Objects that never come
    near the ego boxes' bounding box are dropped first, then pairs by circles, then the exact test."""
    nb = obs.num_boxes
    hits = np.zeros((*center.shape[:-1], nb), dtype=bool)
    if nb == 0:
        return hits
    reach = np.hypot(half[0], half[1]) + obs.radius[:nb]
    lo, hi = center.reshape(-1, 2).min(axis=0), center.reshape(-1, 2).max(axis=0)
    oc = obj_center.reshape(-1, nb, 2)
    keep = np.flatnonzero(((oc >= lo - reach[:, None]) & (oc <= hi + reach[:, None])).all(axis=-1).any(axis=0))
    if len(keep) == 0:
        return hits
    sub = obj_center[..., keep, :]
    gap2 = (center[..., None, 0] - sub[..., 0]) ** 2 + (center[..., None, 1] - sub[..., 1]) ** 2
    near = active[..., keep] & (gap2 <= reach[keep] ** 2)
    idx = np.nonzero(near)
    if len(idx[0]):
        ego_i, o = idx[:-1], keep[idx[-1]]
        other = np.broadcast_to(sub, (*near.shape, 2))[idx]
        hits[(*ego_i, o)] = rects_overlap(center[ego_i], heading[ego_i], half, other, obs.heading[o], obs.half_size[o])
    return hits


def at_fault_collisions(roll: EgoRollouts, corners: FloatArray, areas: EgoAreas, obs: PDMObservation,
                        cfg: PDMScorerConfig) -> tuple[FloatArray, FloatArray]:
    """(score (B,), first at-fault step (B,)) by nuPlan's collision classification: ego stopped ->
    not at fault; track stopped or static -> at fault; track behind -> not; ego front edge touches
    -> at fault; else lateral, at fault only when the ego straddles lanes or is off-road."""
    bsz, t = roll.x.shape
    nb = obs.num_boxes
    k = obs.sample(np.arange(t))
    hits = _box_hits(corners.mean(axis=2), roll.heading, _half_size(corners), obs, obs.centroids[k, :nb],
                     np.broadcast_to(~obs.ignored[:nb], (bsz, t, nb)))
    b, step, o = _first_contacts(hits)
    ego_stopped = np.abs(roll.v[b, step]) <= cfg.collision_stopped_speed
    track_stopped = ~obs.is_agent[o] | (obs.speed[o] <= cfg.collision_stopped_speed)
    rear = _relative_angle(roll.x[b, step], roll.y[b, step], roll.heading[b, step],
                           obs.centroids[k[step], o]) > BEHIND_ANGLE
    front = convex_overlap(corners[b, step][:, [0, 3]], obs.corners[k[step], o])
    off_lane = areas.multiple_lanes[b, step] | areas.non_drivable[b, step]
    fault = ~ego_stopped & (track_stopped | (~rear & (front | off_lane)))
    value = np.where(obs.is_agent[o], 0.0, cfg.static_collision_score)
    b, step, value = b[fault], step[fault], value[fault]
    if cfg.red_light_is_collision and obs.num_objects > nb:
        rb, rstep, rvalue = _red_light_entries(roll, corners, obs, cfg)
        b, step, value = np.concatenate([b, rb]), np.concatenate([step, rstep]), np.concatenate([value, rvalue])
    score, first = np.ones(bsz), np.full(bsz, np.inf)
    np.minimum.at(score, b, value)
    np.minimum.at(first, b, step.astype(np.float64))
    return score, first


def _red_light_entries(roll: EgoRollouts, corners: FloatArray, obs: PDMObservation,
                       cfg: PDMScorerConfig) -> tuple[NDArray[np.intp], NDArray[np.intp], FloatArray]:
    """Entering a red lane while moving, scored like an at-fault contact with a static object."""
    nb = obs.num_boxes
    lanes = obs.red_lanes
    ego = shapely.polygons(corners)  # (B, T)
    hits = np.asarray(shapely.intersects(ego[..., None], lanes[None, None]), dtype=bool) & ~obs.ignored[None, None, nb:]
    b, step, _ = _first_contacts(hits)
    moving = np.abs(roll.v[b, step]) > cfg.collision_stopped_speed
    return b[moving], step[moving], np.full(int(moving.sum()), cfg.static_collision_score)


def time_to_collision(roll: EgoRollouts, corners: FloatArray, areas: EgoAreas, obs: PDMObservation,
                      smap: ScoringMap, cfg: PDMScorerConfig, dt: float) -> tuple[FloatArray, FloatArray]:
    """(score (B,), first violating step (B,)): the ego box at each step, pushed ahead at constant
    velocity by 0/3/6/9 steps, must not meet an object ahead of it (or, when the ego straddles
    lanes, is off-road or in an intersection, one not behind it)."""
    bsz, t = roll.x.shape
    nb = obs.num_boxes
    f = np.asarray(cfg.ttc_future_steps)
    shift = (np.stack([np.cos(roll.heading), np.sin(roll.heading)], axis=-1) * roll.v[..., None])[:, :, None] \
        * (f * dt)[None, None, :, None]  # (B, T, F, 2)
    center = corners.mean(axis=2)[:, :, None] + shift  # (B, T, F, 2)
    k = obs.sample(np.arange(t)[:, None] + f[None])  # (T, F)
    moving = np.abs(roll.v) >= cfg.ttc_stopped_speed
    active = moving[:, :, None, None] & ~obs.ignored[None, None, None, :nb]
    hits = _box_hits(center, np.broadcast_to(roll.heading[:, :, None], (bsz, t, len(f))), _half_size(corners), obs,
                     obs.centroids[k, :nb], np.broadcast_to(active, (bsz, t, len(f), nb)))
    b, flat, o = _first_contacts(hits.reshape(bsz, t * len(f), nb))
    step, fi = flat // len(f), flat % len(f)
    target = obs.centroids[k[step, fi], o]
    angle = _relative_angle(roll.x[b, step], roll.y[b, step], roll.heading[b, step], target)
    rear = np.stack([roll.x[b, step], roll.y[b, step]], axis=-1)
    exposed = areas.multiple_lanes[b, step] | areas.non_drivable[b, step] | smap.in_intersection(rear)
    bad = (angle < AHEAD_ANGLE) | (exposed & (angle <= BEHIND_ANGLE))
    score, first = np.ones(bsz), np.full(bsz, np.inf)
    score[b[bad]] = 0.0
    np.minimum.at(first, b[bad], step[bad].astype(np.float64))
    return score, first


def progress_along(centers: FloatArray, centerline: ProposalPath) -> FloatArray:
    """Progress (B,) of the box centre along the route centreline from the first to the last step."""
    s = centerline.project(centers[:, [0, -1]].reshape(-1, 2)).reshape(-1, 2)
    return np.asarray(s[:, 1] - s[:, 0])


def driving_direction(centers: FloatArray, oncoming: BoolArray, cfg: PDMScorerConfig) -> FloatArray:
    """1 / 0.5 / 0 by the longest distance driven in one uninterrupted stretch off the route lanes."""
    bsz, t = oncoming.shape
    step = np.zeros((bsz, t))
    step[:, 1:] = np.linalg.norm(np.diff(centers, axis=1), axis=-1)
    step[~oncoming] = 0.0
    run = np.concatenate([np.zeros((bsz, 1), np.intp), np.cumsum(np.diff(oncoming.astype(np.intp), axis=1) != 0,
                                                                 axis=1)], axis=1)
    ids = (np.arange(bsz)[:, None] * t + run).ravel()
    worst = np.bincount(ids, weights=step.ravel(), minlength=bsz * t).reshape(bsz, t).max(axis=1)
    return np.where(worst < cfg.direction_compliance_m, 1.0, np.where(worst < cfg.direction_violation_m, 0.5, 0.0))


def _within(values: FloatArray, bound_lo: float, bound_hi: float) -> BoolArray:
    v = np.round(values, 8)
    return np.asarray(np.all((v > bound_lo) & (v < bound_hi), axis=-1))


@lru_cache(maxsize=32)
def _savgol_matrix(t: int, window: int, order: int, deriv: int, delta: float) -> FloatArray:
    """The (T, T) linear map of ``savgol_filter`` (mode "interp") along a length-T axis: applying
    it to the identity once makes every later call one matrix product."""
    m = savgol_filter(np.eye(t), window_length=min(window, t), polyorder=order, deriv=deriv, delta=delta, axis=0)
    return np.ascontiguousarray(np.asarray(m, dtype=np.float64).T)


def _savgol(x: FloatArray, window: int, order: int, deriv: int = 0, delta: float = 1.0) -> FloatArray:
    return np.asarray(x @ _savgol_matrix(x.shape[-1], window, order, deriv, delta))


def comfort(roll: EgoRollouts, dt: float) -> FloatArray:
    """nuPlan's six comfort bounds as PDM evaluates them (Savitzky–Golay filters with its windows:
    the whole horizon for accelerations and jerks, 8 to pre-smooth jerks, 5 for yaw)."""
    t = roll.x.shape[1]
    lon = _savgol(roll.ax, t, 2)
    lat = _savgol(roll.ay, t, 2)
    jerk = _savgol(np.round(_savgol(np.hypot(roll.ax, roll.ay), 8, 2), 8), t, 2, 1, dt)
    lon_jerk = _savgol(np.round(_savgol(roll.ax, 8, 2), 8), t, 2, 1, dt)
    heading = np.unwrap(roll.heading, axis=-1)
    yaw_rate = _savgol(heading, 5, 2, 1, dt)
    yaw_accel = _savgol(heading, 5, 3, 2, dt)
    ok = (_within(lon, -4.05, 2.40) & _within(lat, -4.89, 4.89) & _within(jerk, -8.37, 8.37)
          & _within(lon_jerk, -4.13, 4.13) & _within(yaw_accel, -1.93, 1.93) & _within(yaw_rate, -0.95, 0.95))
    return ok.astype(np.float64)


def aggregate(no_collision: FloatArray, drivable: FloatArray, direction: FloatArray, progress_raw: FloatArray,
              ttc: FloatArray, comfortable: FloatArray, cfg: PDMScorerConfig) -> tuple[FloatArray, ...]:
    """(multiplier, normalised progress, weighted, total): progress is divided by the best progress
    among proposals the multipliers keep; below the threshold every survivor gets 1."""
    multiplier = no_collision * drivable * direction
    raw = progress_raw * multiplier
    best = float(np.max(raw))
    progress = raw / best if best > cfg.progress_threshold_m else np.where(multiplier == 0.0, 0.0, 1.0)
    weights = np.array([cfg.weight_progress, cfg.weight_ttc, cfg.weight_comfort])
    weighted = (weights[:, None] * np.stack([progress, ttc, comfortable])).sum(axis=0) / weights.sum()
    return multiplier, progress, weighted, multiplier * weighted


def open_route_end(corners: FloatArray, smap: ScoringMap, sc: PDMScorerConfig) -> float | None:
    """The width past the route end left unjudged this step (``ego_areas``): the configured one,
    or None once the ego's box centre now (step 0) is within ``open_route_end_until_m`` of the
    centreline's end."""
    if sc.open_route_end_width_m is None or sc.open_route_end_until_m == 0.0:
        return sc.open_route_end_width_m
    now = smap.centerline.project(corners[:1, 0].mean(axis=1))[0]
    return sc.open_route_end_width_m if smap.centerline.s[-1] - now > sc.open_route_end_until_m else None


def score_proposals(roll: EgoRollouts, obs: PDMObservation, smap: ScoringMap, vehicle: VehicleParameters,
                    cfg: PDMConfig) -> PDMScores:
    """Score B simulated proposals against the forecast."""
    sc = cfg.scorer
    corners = ego_box(roll.x, roll.y, roll.heading, vehicle)  # (B, T, 4, 2)
    areas = ego_areas(corners, smap, open_route_end(corners, smap, sc))
    no_collision, collision_step = at_fault_collisions(roll, corners, areas, obs, sc)
    drivable = np.where(areas.non_drivable.any(axis=1), 0.0, 1.0)
    centers = corners.mean(axis=2)
    direction = driving_direction(centers, areas.oncoming, sc)
    progress_raw = progress_along(centers, smap.centerline)
    ttc, ttc_step = time_to_collision(roll, corners, areas, obs, smap, sc, cfg.dt)
    comfortable = comfort(roll, cfg.dt)
    multiplier, progress, weighted, total = aggregate(no_collision, drivable, direction, progress_raw, ttc,
                                                      comfortable, sc)
    return PDMScores(no_collision=no_collision, drivable_area=drivable, driving_direction=direction,
                     progress_raw=progress_raw, progress=progress, ttc=ttc, comfort=comfortable,
                     multiplier=multiplier, weighted=weighted, total=total, collision_step=collision_step,
                     ttc_step=ttc_step)
