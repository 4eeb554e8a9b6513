"""PDM's proposals (``pdm_generator.py``, ``batch_idm_policy.py``): 3 paths × 5 IDM target speeds.

The paths are the route centreline and copies offset 1 m to either side, built once per scenario.
Every step each proposal unrolls PDM's IDM (acceleration exponent 10, forward Euler) along its
path for 4 s at 0.1 s. The leader is the forecast obstacle nearest to the ego box among those whose
centroid lies ahead on the path inside the driving corridor (the path ahead buffered by half the
ego width), refreshed every 2nd step; with none, the end of the path, where the front bumper
stops. The chosen proposal is later continued the same way to 8 s.

One deliberate difference: PDM refreshes leaders at even steps only, so its first step reads an
all-zero leader (a leader at progress 0, i.e. behind the ego) and brakes hard for 0.1 s; here the
leaders are also searched at step 1, which is what PDM's comment says it intends.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely
from numpy.typing import NDArray

from diffplan.geometry import arc_length, dedupe_polyline, wrap_angle
from diffplan.planning.pdm.config import PDMConfig
from diffplan.planning.pdm.observation import PDMObservation, box_distance, ego_box
from diffplan.planning.route_path import Centerline
from diffplan.sim.datatypes import VehicleParameters
from diffplan.sim.idm import IDMParams

FloatArray = NDArray[np.float64]


def _vertex_headings(xy: FloatArray) -> FloatArray:
    """Unwrapped heading (P,) at each vertex: the bisector of the segments meeting there."""
    d = np.diff(xy, axis=0)
    u = d / np.linalg.norm(d, axis=-1, keepdims=True)
    dirs = np.concatenate([u[:1], u[:-1] + u[1:], u[-1:]])
    return np.unwrap(np.arctan2(dirs[:, 1], dirs[:, 0]))


@dataclass(frozen=True, eq=False)
class ProposalPath:
    """A path to follow: poses (P, 3) = (x, y, unwrapped heading) with arc length s (P,)."""

    poses: FloatArray
    s: FloatArray

    @staticmethod
    def from_poses(poses: FloatArray) -> ProposalPath:
        return ProposalPath(poses=poses, s=arc_length(poses[:, :2]))

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def offset(self, lateral: float) -> ProposalPath:
        """The parallel path ``lateral`` metres to the left (PDM's ``parallel_discrete_path``)."""
        h = self.poses[:, 2]
        xy = self.poses[:, :2] + lateral * np.stack([-np.sin(h), np.cos(h)], axis=-1)
        return ProposalPath.from_poses(np.column_stack([xy, h]))

    def interpolate(self, progress: FloatArray) -> FloatArray:
        """Poses (..., 3) at arc lengths clipped to the path, heading wrapped to [-pi, pi)."""
        p = np.clip(progress, 1e-5, self.length)
        out = np.stack([np.interp(p, self.s, self.poses[:, k]) for k in range(3)], axis=-1)
        out[..., 2] = wrap_angle(out[..., 2])
        return out

    def project(self, xy: FloatArray, lo: float = 0.0, hi: float = np.inf) -> FloatArray:
        """Arc length (N,) of the nearest path point to each point (N, 2), clamped to the path;
        only the stretch of path between arc lengths lo and hi is searched."""
        i0 = max(int(np.searchsorted(self.s, lo, side="right")) - 1, 0)
        i1 = max(min(int(np.searchsorted(self.s, hi, side="left")), len(self.s) - 1), i0 + 1)
        a, ab = self.poses[i0:i1, :2], np.diff(self.poses[i0:i1 + 1, :2], axis=0)
        seg2 = np.maximum((ab * ab).sum(-1), 1e-12)
        rel = xy[:, None, :] - a[None]
        u = np.clip((rel * ab[None]).sum(-1) / seg2, 0.0, 1.0)  # (N, W)
        d2 = ((rel - u[..., None] * ab[None]) ** 2).sum(-1)
        j = np.argmin(d2, axis=1)
        return np.asarray(self.s[i0 + j] + u[np.arange(len(xy)), j] * np.sqrt(seg2[j]))

    def substring(self, lo: float, hi: float) -> shapely.LineString:
        lo, hi = float(np.clip(lo, 0.0, self.length)), float(np.clip(hi, 0.0, self.length))
        inner = self.poses[(self.s > lo) & (self.s < hi), :2]
        ends = self.interpolate(np.array([lo, hi]))[:, :2]
        return shapely.LineString(np.concatenate([ends[:1], inner, ends[1:]]))


def proposal_paths(centerline: Centerline, offsets: tuple[float, ...]) -> tuple[ProposalPath, ...]:
    """The centreline path first, then one per lateral offset."""
    xy = dedupe_polyline(centerline.xy)
    base = ProposalPath.from_poses(np.column_stack([xy, _vertex_headings(xy)]))
    return (base, *(base.offset(o) for o in offsets))


def idm_propagate(progress: FloatArray, v: FloatArray, leader: FloatArray, target: FloatArray, p: IDMParams,
                  exponent: float, dt: float) -> tuple[FloatArray, FloatArray]:
    """PDM's batched IDM step; ``leader`` (B, 3) = (progress, velocity, rear length).

    The gap is clamped below at the minimum gap, the acceleration to [-decel_max, accel_max];
    the speed is not clamped at zero (PDM's Euler step may undershoot it slightly).
    """
    s_star = p.min_gap + v * p.headway_time + v * (v - leader[:, 1]) / (2.0 * np.sqrt(p.accel_max * p.decel_max))
    s_alpha = np.maximum(leader[:, 0] - progress - leader[:, 2], p.min_gap)
    accel = p.accel_max * (1.0 - (v / target) ** exponent - (s_star / s_alpha) ** 2)
    accel = np.clip(accel, -p.decel_max, p.accel_max)
    return progress + dt * v, v + dt * accel


@dataclass(frozen=True, eq=False)
class Proposals:
    """B proposals over K + 1 steps (index 0 is now): poses (B, K+1, 3) on their paths, IDM
    progress and velocity (B, K+1), leader (B, K+1, 3) = (progress, velocity, rear length) of
    the obstacle each step followed, lateral (B,) path index, target_velocity (B,)."""

    poses: FloatArray
    progress: FloatArray
    velocity: FloatArray
    leader: FloatArray
    lateral: NDArray[np.intp]
    target_velocity: FloatArray

    def __len__(self) -> int:
        return int(self.poses.shape[0])

    def take(self, rows: NDArray[np.intp], steps: int) -> Proposals:
        """Rows ``rows`` with room for ``steps`` steps (new steps zero)."""
        def grow(a: FloatArray) -> FloatArray:
            out = np.zeros((len(rows), steps + 1, *a.shape[2:]))
            k = min(a.shape[1], steps + 1)
            out[:, :k] = a[rows, :k]
            return out
        return Proposals(grow(self.poses), grow(self.progress), grow(self.velocity), grow(self.leader),
                         self.lateral[rows], self.target_velocity[rows])


def target_velocities(speed_limit: float, cfg: PDMConfig) -> FloatArray:
    """One target per speed fraction; an unknown (NaN) or non-positive limit uses the fallback."""
    limit = speed_limit if np.isfinite(speed_limit) and speed_limit > 0 else cfg.idm.target_velocity
    return np.asarray(cfg.speed_limit_fractions, dtype=np.float64) * limit


class ProposalGenerator:
    """One planning step's unrolling (PDM's ``PDMGenerator``): the obstacles inside each path's
    driving corridor are found once, then every proposal steps IDM behind its nearest one."""

    def __init__(self, paths: tuple[ProposalPath, ...], obs: PDMObservation, vehicle: VehicleParameters,
                 cfg: PDMConfig) -> None:
        self.paths, self.obs, self.vehicle, self.cfg = paths, obs, vehicle, cfg
        self._lengths = np.array([p.length for p in paths])
        # all paths in one interpolation table, path p's arc length shifted by _base[p] (1 m gaps)
        self._base = np.concatenate([[0.0], np.cumsum(self._lengths + 1.0)[:-1]])
        self._table_s = np.concatenate([p.s + b for p, b in zip(paths, self._base)])
        self._table = np.concatenate([p.poses for p in paths])
        # the path end as a standing leader: PDM gives it "rear length" half the ego length, but its
        # progress is the rear axle's, so the ego would stop with its front bumper
        # front_length - length / 2 - min_gap past the end (0.46 m for the Pacifica). On nuPlan the
        # route runs past the horizon; here it can end where the map ends, so the front bumper is
        # stopped min_gap before the end instead
        self._free = np.stack([self._lengths, np.zeros(len(paths)), np.full(len(paths), vehicle.front_length)],
                              axis=-1)
        self._hits: NDArray[np.bool_] | None = None  # (P, S, O): object in path p's corridor at sample k
        self._obj_s = np.zeros(0)  # (P, S, O): its centroid's arc length on path p (where hit)
        self._polygons = np.empty((0, 0), dtype=object)  # (S, O): shapely polygons, built where near

    def generate(self, ego_pose: FloatArray, ego_speed: float, speed_limit: float) -> Proposals:
        """Proposals (paths × speed fractions, path-major) over ``cfg.proposal_steps`` from the
        ego rear-axle pose (x, y, heading) and longitudinal speed."""
        cfg = self.cfg
        targets = target_velocities(speed_limit, cfg)
        lateral = np.repeat(np.arange(len(self.paths)), len(targets)).astype(np.intp)
        start = np.array([path.project(ego_pose[None, :2])[0] for path in self.paths])
        self._find_corridor_objects(start, float(np.max(np.abs(targets))))
        b, k = len(lateral), cfg.proposal_steps
        props = Proposals(poses=np.zeros((b, k + 1, 3)), progress=np.zeros((b, k + 1)),
                          velocity=np.zeros((b, k + 1)), leader=np.zeros((b, k + 1, 3)), lateral=lateral,
                          target_velocity=np.tile(targets, len(self.paths)))
        props.progress[:, 0] = start[lateral]
        props.velocity[:, 0] = ego_speed
        props.poses[:, 0] = self._poses(lateral, props.progress[:, 0])
        self._unroll(props, 1, k)
        return props

    def extend(self, proposals: Proposals, index: int) -> Proposals:
        """Proposal ``index`` continued to ``cfg.trajectory_steps`` (one row)."""
        out = proposals.take(np.array([index], dtype=np.intp), self.cfg.trajectory_steps)
        self._unroll(out, proposals.poses.shape[1], self.cfg.trajectory_steps)
        return out

    def _unroll(self, st: Proposals, first: int, last: int) -> None:
        """Steps first..last in place; poses are interpolated once at the end (the leader search
        places the few ego boxes it needs itself)."""
        cfg = self.cfg
        for t in range(first, last + 1):
            if t == 1 or t % cfg.leading_agent_update_rate == 0:
                st.leader[:, t] = self._leaders(st, t)
            else:
                st.leader[:, t] = st.leader[:, t - 1]
            st.progress[:, t], st.velocity[:, t] = idm_propagate(
                st.progress[:, t - 1], st.velocity[:, t - 1], st.leader[:, t], st.target_velocity, cfg.idm,
                cfg.acceleration_exponent, cfg.dt)
        st.poses[:, first:last + 1] = self._poses(st.lateral, st.progress[:, first:last + 1])

    def _poses(self, lateral: NDArray[np.intp], progress: FloatArray) -> FloatArray:
        """Poses (B, ..., 3) of rows on paths ``lateral`` (B,) at ``progress`` (B, ...)."""
        shape = (len(lateral),) + (1,) * (progress.ndim - 1)
        q = np.clip(progress, 1e-5, self._lengths[lateral].reshape(shape)) + self._base[lateral].reshape(shape)
        out = np.stack([np.interp(q, self._table_s, self._table[:, i]) for i in range(3)], axis=-1)
        out[..., 2] = wrap_angle(out[..., 2])
        return out

    def _find_corridor_objects(self, start: FloatArray, max_target: float) -> None:
        """PDM's corridor reaches as far as the fastest proposal could drive over the trajectory.
        Objects whose circumcircle misses a corridor's bounding box are culled before the exact
        shapely test; the polygons the three corridors need are built once."""
        obs, cfg = self.obs, self.cfg
        reach = max_target * cfg.trajectory_steps * cfg.dt
        shape = (len(self.paths), obs.num_samples, obs.num_objects)
        self._hits = np.zeros(shape, dtype=bool)
        self._obj_s = np.full(shape, np.nan)
        c, r = obs.centroids, obs.radius
        corridors = [path.substring(start[p], start[p] + reach).buffer(self.vehicle.width / 2, cap_style="square")
                     for p, path in enumerate(self.paths)]
        near = np.zeros(shape, dtype=bool)
        for p, corridor in enumerate(corridors):
            x0, y0, x1, y1 = shapely.bounds(corridor)
            near[p] = (c[..., 0] + r >= x0) & (c[..., 0] - r <= x1) & (c[..., 1] + r >= y0) & (c[..., 1] - r <= y1)
        near &= ~obs.ignored
        k, o = np.nonzero(near.any(axis=0))
        polygons = np.empty(shape[1:], dtype=object)
        polygons[k, o] = obs.polygons(k, o)
        self._polygons = polygons  # the leader search reuses them every step
        for p, (path, corridor) in enumerate(zip(self.paths, corridors)):
            k, o = np.nonzero(near[p])
            if len(k) == 0:
                continue
            shapely.prepare(corridor)
            inside = np.asarray(shapely.intersects(corridor, polygons[k, o]), dtype=bool)
            k, o = k[inside], o[inside]
            self._hits[p, k, o] = True
            # corridor objects lie within half a width of this stretch of path
            self._obj_s[p, k, o] = path.project(c[k, o], start[p] - self.vehicle.length,
                                                start[p] + reach + self.vehicle.length)

    def _leaders(self, st: Proposals, t: int) -> FloatArray:
        """Leader (B, 3) for step t: the nearest (box distance from the ego at t - 1) corridor
        obstacle whose centroid is ahead of the ego's progress; else the path end."""
        assert self._hits is not None, "generate() first"
        k = min(t // self.obs.sample_res, self._hits.shape[1] - 1)
        prev = st.progress[:, t - 1]
        out = self._free[st.lateral]
        ahead = self._hits[st.lateral, k] & (self._obj_s[st.lateral, k] > prev[:, None])
        rows, objs = np.nonzero(ahead)
        if len(rows) == 0:
            return out
        pose = self._poses(st.lateral[rows], prev[rows])
        corners = ego_box(pose[:, 0], pose[:, 1], pose[:, 2], self.vehicle)
        dist = np.empty(len(rows))
        box = objs < self.obs.num_boxes  # boxes in closed form, red lanes (any polygon) with shapely
        dist[box] = box_distance(corners[box], self.obs.corners[k, objs[box]])
        if not box.all():
            lanes = ~box
            dist[lanes] = shapely.distance(shapely.polygons(corners[lanes]), self._polygons[k, objs[lanes]])
        order = np.lexsort((dist, rows))
        first = order[np.concatenate([[True], rows[order][1:] != rows[order][:-1]])]
        r, o = rows[first], objs[first]
        out[r, 0] = prev[r] + dist[first]
        out[r, 1] = self.obs.speed[o] * np.cos(self.obs.heading[o] - pose[first, 2])
        out[r, 2] = 0.0
        return out
