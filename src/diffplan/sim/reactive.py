"""Reactive agents: logged vehicles that drive their logged paths under IDM control.

Each vehicle that moves in the log becomes an IDM agent when it first appears (at or after the
current step): it follows the polyline of its logged positions (extended straight beyond the
last one), and its speed along that path comes from IDM with nuPlan's parameters, the leader being
the nearest object whose footprint overlaps the agent's path ahead (the ego, other IDM agents,
logged pedestrians, cyclists and static objects) or the entry of a lane that shows red. Agents
farther than 100 m from the ego are removed, as in nuPlan. Differences from nuPlan, on purpose:
agents follow their logged paths rather than lane baselines (robust to imperfect maps), vehicles
appearing later in the log are spawned then (nuPlan drops them), and cyclists replay the log
(nuPlan drops them from reactive observations).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numpy.typing import NDArray

from diffplan.geometry import arc_length, project_to_polyline, wrap_angle
from diffplan.scenario.datatypes import AgentType, LightState, Scenario
from diffplan.scenario.mapmatch import match_path
from diffplan.sim.idm import IDMParams, idm_step

FloatArray = NDArray[np.float64]

NOT_SPAWNED, ACTIVE, REMOVED = 0, 1, 2
PATH_EXTENSION_M = 60.0
LOOK_AHEAD_M = 80.0  # obstacles farther than this cannot lead
MIN_TRAVEL_M = 1.0  # vehicles that move less replay the log (parked, or waiting the whole window)
# logged positions closer than this to the last kept path point are dropped: a standing vehicle's
# tracking jitter (decimetres, back and forth) is not a path, and segments that short give noise
# for a direction
MIN_SPACING_M = 0.5


@dataclass(frozen=True)
class ReactiveConfig:
    idm: IDMParams = IDMParams()
    radius: float = 100.0


@dataclass(frozen=True, eq=False)
class AgentPath:
    row: int  # agent row in the scenario tracks
    spawn_step: int  # absolute scenario step of the first pose
    xy: FloatArray  # (P, 2)
    s: FloatArray  # (P,) arc length
    heading: FloatArray  # (P,) logged heading at each point (unwrapped), the box orientation
    lane: tuple[str | None, ...]  # matched lane per point
    speed_limit: FloatArray  # (P,) m/s, NaN unknown
    length: float
    width: float
    v0: float

    @cached_property
    def lane_entries(self) -> tuple[tuple[float, str], ...]:
        """(arc length, lane id) where the path enters each matched lane after its first."""
        out = []
        for k in range(1, len(self.lane)):
            lane = self.lane[k]
            if lane is not None and lane != self.lane[k - 1]:
                out.append((float(self.s[k]), lane))
        return tuple(out)

    def index(self, s: float) -> int:
        """The segment holding arc length ``s`` (clamped to the path)."""
        return int(np.clip(np.searchsorted(self.s, s, side="right") - 1, 0, len(self.s) - 2))

    def pose(self, s: float) -> FloatArray:
        """(x, y, heading) at arc length ``s``: the heading is the logged box heading interpolated
        between the path points (the path's own direction would turn the box with the track's
        noise, e.g. sideways into the next lane while the vehicle waits at a light)."""
        s = min(max(s, 0.0), float(self.s[-1]))
        k = self.index(s)
        f = (s - self.s[k]) / max(self.s[k + 1] - self.s[k], 1e-9)
        xy = self.xy[k] + f * (self.xy[k + 1] - self.xy[k])
        h = self.heading[k] + f * (self.heading[k + 1] - self.heading[k])
        return np.array([xy[0], xy[1], wrap_angle(h)])


@dataclass(frozen=True, eq=False)
class ReactiveState:
    """progress (M,) along each path, speed (M,), status (M,) NOT_SPAWNED / ACTIVE / REMOVED, and
    poses (M, 3) x, y, heading at the progress (meaningful where ACTIVE)."""

    progress: FloatArray
    speed: FloatArray
    status: NDArray[np.int8]
    poses: FloatArray


class ReactiveWorld:
    """The static part: one logged path per reactive vehicle (built once per scenario)."""

    def __init__(self, scenario: Scenario, cfg: ReactiveConfig = ReactiveConfig()) -> None:
        self.scenario = scenario
        self.cfg = cfg
        tr = scenario.tracks
        ego = scenario.ego_index
        paths = []
        for row in range(tr.num_agents):
            if row == ego or tr.types[row] != AgentType.VEHICLE:
                continue
            path = _build_path(scenario, row)
            if path is not None:
                paths.append(path)
        self.paths = paths
        self.rows = np.array([p.row for p in paths], dtype=np.intp)

    def initial_state(self) -> ReactiveState:
        """Agents logged at the current step are active from the start."""
        m = len(self.paths)
        status = np.array([ACTIVE if p.spawn_step == self.scenario.current_step else NOT_SPAWNED
                           for p in self.paths], dtype=np.int8)
        progress = np.zeros(m)
        return ReactiveState(progress=progress, speed=np.array([p.v0 for p in self.paths]), status=status,
                             poses=self._poses(progress))

    def poses(self, state: ReactiveState) -> FloatArray:
        """(M, 3) x, y, heading of every path at its progress (valid only where ACTIVE)."""
        return state.poses

    def _poses(self, progress: FloatArray) -> FloatArray:
        out = np.zeros((len(self.paths), 3))
        for i, p in enumerate(self.paths):
            out[i] = p.pose(float(progress[i]))
        return out

    def step(self, state: ReactiveState, step: int, ego_box: tuple[FloatArray, float, float, float, float],
             dt: float) -> ReactiveState:
        """Advance every active agent by ``dt``; ``step`` is the absolute scenario step now and
        ``ego_box`` = ((x, y) centre, heading, length, width, speed)."""
        status = state.status.copy()
        progress, speed = state.progress.copy(), state.speed.copy()
        ego_xy, ego_l = ego_box[0], ego_box[2]
        poses = state.poses
        far = np.hypot(poses[:, 0] - ego_xy[0], poses[:, 1] - ego_xy[1]) > self.cfg.radius
        status[(status == ACTIVE) & far] = REMOVED
        active = np.flatnonzero(status == ACTIVE)
        if len(active):
            self._advance(active, progress, speed, poses, status, step, ego_box, dt)
        # vehicles appearing in the log at the next step join, unless the ego is on their spot
        for i, p in enumerate(self.paths):
            if status[i] == NOT_SPAWNED and p.spawn_step == step + 1:
                status[i] = REMOVED if np.hypot(*(p.xy[0] - ego_xy)) < (p.length + ego_l) / 2 + 0.5 else ACTIVE
        return ReactiveState(progress, speed, status, self._poses(progress))

    def _advance(self, active: NDArray[np.intp], progress: FloatArray, speed: FloatArray, poses: FloatArray,
                 status: NDArray[np.int8], step: int, ego_box: tuple[FloatArray, float, float, float, float],
                 dt: float) -> None:
        """IDM update of the active agents, in place."""
        ego_xy, ego_h, ego_l, ego_w, ego_v = ego_box
        obstacles = self._obstacles(step, poses, speed, status, ego_xy, ego_h, ego_l, ego_w, ego_v)
        gaps, v_leads, targets = np.empty(len(active)), np.empty(len(active)), np.empty(len(active))
        for k, i in enumerate(active):
            gaps[k], v_leads[k], targets[k] = self._leader(i, progress[i], poses[i], obstacles, step)
        new_p, new_v = idm_step(progress[active], speed[active], gaps, v_leads, targets, self.cfg.idm, dt)
        ends = np.array([self.paths[i].s[-1] for i in active])
        progress[active] = np.minimum(new_p, ends)
        speed[active] = new_v

    # ------------------------------------------------------------------ internals
    def _obstacles(self, step: int, poses: FloatArray, speed: FloatArray, status: NDArray[np.int8],
                   ego_xy: FloatArray, ego_h: float, ego_l: float, ego_w: float, ego_v: float
                   ) -> tuple[FloatArray, NDArray[np.intp]]:
        """Rows (x, y, heading, length, width, speed) of everything an agent may follow, and for
        each row the index of the IDM agent it is (-1 for the ego and logged objects)."""
        rows = [np.array([ego_xy[0], ego_xy[1], ego_h, ego_l, ego_w, ego_v])]
        owner = [-1]
        for i in np.flatnonzero(status == ACTIVE):
            p = self.paths[i]
            rows.append(np.array([poses[i, 0], poses[i, 1], poses[i, 2], p.length, p.width, speed[i]]))
            owner.append(int(i))
        tr = self.scenario.tracks
        reactive_rows = set(self.rows.tolist())
        for r in np.flatnonzero(tr.valid[:, step]):
            if r == self.scenario.ego_index or r in reactive_rows:
                continue
            rows.append(np.array([tr.x[r, step], tr.y[r, step], tr.heading[r, step], tr.length[r, step],
                                  tr.width[r, step], float(np.hypot(tr.vx[r, step], tr.vy[r, step]))]))
            owner.append(-1)
        return np.stack(rows), np.array(owner, dtype=np.intp)

    def _leader(self, i: int, s_i: float, pose_i: FloatArray, obstacles: tuple[FloatArray, NDArray[np.intp]],
                step: int) -> tuple[float, float, float]:
        """(gap, leader speed along the path, target speed) for agent i."""
        p = self.paths[i]
        obs, owner = obstacles
        idx = p.index(s_i)
        limit = p.speed_limit[idx]
        target = float(limit) if np.isfinite(limit) and limit > 0 else self.cfg.idm.target_velocity
        best_gap, best_v = p.s[-1] - s_i, 0.0  # free road: the rest of the path
        near = (owner != i) & (np.hypot(obs[:, 0] - pose_i[0], obs[:, 1] - pose_i[1]) < LOOK_AHEAD_M)
        if near.any():
            o = obs[near]
            # only the stretch of path an obstacle ahead can be on
            lo = max(idx - 1, 0)
            hi = min(int(np.searchsorted(p.s, s_i + LOOK_AHEAD_M)) + 1, len(p.s) - 1)
            s, d, h = project_to_polyline(o[:, :2], p.xy[lo:hi + 1])
            s = s + p.s[lo]
            dh = o[:, 2] - h
            along = (np.abs(o[:, 3] * np.cos(dh)) + np.abs(o[:, 4] * np.sin(dh))) / 2
            across = (np.abs(o[:, 3] * np.sin(dh)) + np.abs(o[:, 4] * np.cos(dh))) / 2
            ahead = (s > s_i) & (np.abs(d) < p.width / 2 + across) & (s - along <= p.s[-1])
            if ahead.any():
                gaps = s[ahead] - along[ahead] - s_i - p.length / 2
                k = int(np.argmin(gaps))
                if gaps[k] < best_gap:
                    best_gap = float(gaps[k])
                    best_v = float(o[ahead][k, 5] * np.cos(dh[ahead][k]))
        stop = self._red_stop(p, s_i, step)
        if stop is not None and stop - s_i - p.length / 2 < best_gap:
            best_gap, best_v = stop - s_i - p.length / 2, 0.0
        return best_gap, best_v, target

    def _red_stop(self, p: AgentPath, s_i: float, step: int) -> float | None:
        """Arc length where the path enters a lane showing red now (ahead of the front bumper)."""
        lights = self.scenario.traffic_lights
        if not lights.lane_ids:
            return None
        front = s_i + p.length / 2
        cur = p.lane[p.index(s_i)]
        for s_entry, lane in p.lane_entries:
            if s_entry <= front or lane == cur:
                continue
            if s_entry - front > 60.0:
                break
            if lights.state_at(lane, step) == LightState.RED:
                return s_entry
        return None


def _spaced(xy: FloatArray, spacing: float) -> NDArray[np.bool_]:
    """Which points (P, 2) to keep: the first, then each one at least ``spacing`` from the last kept."""
    keep = np.zeros(len(xy), dtype=bool)
    last = 0
    keep[0] = True
    for k in range(1, len(xy)):
        if np.hypot(*(xy[k] - xy[last])) >= spacing:
            keep[k] = True
            last = k
    return keep


def _build_path(scenario: Scenario, row: int) -> AgentPath | None:
    tr = scenario.tracks
    c = scenario.current_step
    steps = np.flatnonzero(tr.valid[row, c:]) + c
    if len(steps) == 0:
        return None
    xy = np.stack([tr.x[row, steps], tr.y[row, steps]], axis=-1)
    heading = tr.heading[row, steps]
    if float(np.hypot(*(xy[-1] - xy[0]))) < MIN_TRAVEL_M and float(arc_length(xy)[-1]) < 2 * MIN_TRAVEL_M:
        return None
    keep = _spaced(xy, MIN_SPACING_M)
    xy, heading = xy[keep], np.unwrap(heading[keep])
    if len(xy) < 2:
        return None
    end_dir = xy[-1] - xy[-2]
    end_dir = end_dir / max(np.linalg.norm(end_dir), 1e-9)
    ext = xy[-1] + end_dir * np.linspace(1.0, PATH_EXTENSION_M, 12)[:, None]
    end_h = heading[-1] + wrap_angle(np.arctan2(end_dir[1], end_dir[0]) - heading[-1])
    xy = np.concatenate([xy, ext])
    heading = np.concatenate([heading, np.full(len(ext), end_h)])
    lanes = tuple(match_path(scenario.map, xy, heading))
    limits = np.array([scenario.map.lanes[lid].speed_limit if lid else np.nan for lid in lanes])
    s0 = int(steps[0])
    speed0 = float(np.hypot(tr.vx[row, s0], tr.vy[row, s0]))
    return AgentPath(row=row, spawn_step=s0, xy=xy, s=arc_length(xy), heading=heading, lane=lanes, speed_limit=limits,
                     length=float(tr.length[row, s0]), width=float(tr.width[row, s0]), v0=speed0)
