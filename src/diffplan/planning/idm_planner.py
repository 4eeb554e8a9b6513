"""nuPlan's IDM planner: follow the route centreline, speed from IDM behind the nearest obstacle.

As in nuplan-devkit's ``IDMPlanner``: the path is fixed at the first step; every step an
occupancy map of the objects within 40 m and of the red lanes on the route is built; 16 samples at
0.5 s are propagated with IDM, where the leader is the object nearest to the (propagated) ego
footprint among those that intersect the path ahead (buffered by half the ego width), or the end of
the path.
One deliberate difference: a red lane the ego is already inside is not an obstacle (nuPlan would
brake to a stop inside the intersection).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely
from numpy.typing import NDArray
from shapely.ops import substring

from diffplan.geometry import box_corners, wrap_angle
from diffplan.planning.interface import Planner, PlannerInitialization, PlannerInput, Trajectory
from diffplan.planning.route_path import Centerline, route_centerline
from diffplan.scenario.datatypes import DT, LightState
from diffplan.sim.idm import IDMParams, idm_step


@dataclass(frozen=True)
class IDMPlannerConfig:
    """nuPlan's ``idm_planner.yaml``."""

    idm: IDMParams = IDMParams(target_velocity=10.0, min_gap=1.0, headway_time=1.5, accel_max=1.0, decel_max=3.0)
    samples: int = 16
    sample_interval: float = 0.5
    occupancy_radius: float = 40.0


class IDMPlanner(Planner):
    name = "idm"

    def __init__(self, cfg: IDMPlannerConfig = IDMPlannerConfig()) -> None:
        self.cfg = cfg
        self._init: PlannerInitialization | None = None
        self._path: Centerline | None = None
        self._line: shapely.LineString | None = None
        self._target = cfg.idm.target_velocity

    def initialize(self, init: PlannerInitialization) -> None:
        self._init = init
        self._path = None

    def _setup(self, inp: PlannerInput) -> Centerline:
        assert self._init is not None, "initialize() first"
        e = inp.ego_now
        center = e.center(self._init.vehicle)[0]
        path = route_centerline(self._init.map, self._init.route, center, float(e.heading[0]))
        if path is None or path.length < 1.0:
            raise RuntimeError("no route centreline near the ego")
        self._path, self._line = path, shapely.LineString(path.xy)
        limit = self._init.map.lanes[path.lanes[0]].speed_limit
        limit = limit if np.isfinite(limit) and limit > 0 else self.cfg.idm.target_velocity
        self._target = max(limit, float(e.speed[0]))
        return path

    def compute_trajectory(self, inp: PlannerInput) -> Trajectory:
        assert self._init is not None, "initialize() first"
        path = self._path or self._setup(inp)
        vehicle = self._init.vehicle
        e = inp.ego_now
        center = e.center(vehicle)[0]
        heading = float(e.heading[0])
        ego_poly = shapely.Polygon(box_corners(center[0], center[1], np.array(heading), np.array(vehicle.length),
                                                np.array(vehicle.width)))
        objects, speeds, headings, is_red = self._occupancy(inp, center, path)
        progress = np.array([float(self._line.project(shapely.Point(center)))])  # type: ignore[union-attr]
        v = np.array([float(e.vx[0])])
        samples = [progress[0]]
        for _ in range(self.cfg.samples):
            gap, v_lead, rear = self._leader(progress[0], ego_poly, heading, objects, speeds, headings, is_red)
            step_p, v = idm_step(np.zeros(1), v, np.array([gap - rear]), np.array([v_lead]), self._target,
                                 self.cfg.idm, self.cfg.sample_interval)
            progress = progress + step_p
            samples.append(float(progress[0]))
            # nuPlan moves the ego state (and so its footprint) to the propagated pose on the path
            x, y, heading = path.pose_at(np.clip(progress, 0.0, path.length))[0]
            ego_poly = shapely.Polygon(box_corners(np.array(x), np.array(y), np.array(heading),
                                                   np.array(vehicle.length), np.array(vehicle.width)))
        # sample the 0.5 s IDM states at 0.1 s (linear interpolation, as nuPlan's InterpolatedTrajectory)
        t_coarse = np.arange(len(samples)) * self.cfg.sample_interval
        t_fine = np.arange(1, round(t_coarse[-1] / DT) + 1) * DT
        s_fine = np.clip(np.interp(t_fine, t_coarse, samples), 0.0, path.length)
        poses = path.pose_at(s_fine)
        d = vehicle.rear_axle_to_center
        poses[:, 0] -= d * np.cos(poses[:, 2])
        poses[:, 1] -= d * np.sin(poses[:, 2])
        speeds_out = np.gradient(s_fine, DT)
        # like nuPlan's, the plan starts at the ego projected onto the path (rear axle)
        start = path.pose_at(np.clip(np.array([samples[0]]), 0.0, path.length))[0]
        start[:2] -= d * np.array([np.cos(start[2]), np.sin(start[2])])
        return Trajectory(poses=poses, speeds=speeds_out, start_pose=start)

    def _occupancy(self, inp: PlannerInput, center: NDArray[np.float64], path: Centerline
                   ) -> tuple[NDArray[np.object_], NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_]]:
        assert self._init is not None
        a = inp.agents
        now = a.valid[:, -1]
        near = now & (np.hypot(a.x[:, -1] - center[0], a.y[:, -1] - center[1]) < self.cfg.occupancy_radius)
        rows = np.flatnonzero(near)
        corners = box_corners(a.x[rows, -1], a.y[rows, -1], a.heading[rows, -1], a.length[rows, -1], a.width[rows, -1])
        polys = [shapely.Polygon(c) for c in corners]
        speeds = list(np.hypot(a.vx[rows, -1], a.vy[rows, -1]))
        headings = list(a.heading[rows, -1])
        red = [False] * len(polys)
        inside = set(self._init.map.lanes_containing(float(center[0]), float(center[1])))
        for lid in path.lanes:
            if inp.traffic_lights.get(lid) == LightState.RED and lid not in inside:
                polys.append(self._init.map.lanes[lid].polygon)
                speeds.append(0.0)
                headings.append(0.0)
                red.append(True)
        return np.array(polys, dtype=object), np.asarray(speeds), np.asarray(headings), np.asarray(red, bool)

    def _leader(self, progress: float, ego_poly: shapely.Polygon, heading: float, objects: NDArray[np.object_],
                speeds: NDArray[np.float64], headings: NDArray[np.float64], is_red: NDArray[np.bool_]
                ) -> tuple[float, float, float]:
        """(relative distance, leader speed along the ego heading, rear length) like nuPlan's."""
        assert self._path is not None and self._line is not None and self._init is not None
        end = self._path.length
        lo = min(max(progress, 0.0), end)
        hi = min(max(progress + self._target * self.cfg.samples * self.cfg.sample_interval, 0.0), end)
        if hi - lo > 1e-3 and len(objects):
            corridor = substring(self._line, lo, hi).buffer(self._init.vehicle.width / 2, cap_style="square")
            # intersecting (corridor U ego footprint) == intersecting either; vectorised over objects
            hit = shapely.intersects(corridor, objects) | shapely.intersects(ego_poly, objects)
            if hit.any():
                idx = np.flatnonzero(hit)
                dists = shapely.distance(ego_poly, objects[idx])
                k = int(idx[int(np.argmin(dists))])
                v_lead = 0.0 if is_red[k] else float(speeds[k] * np.cos(wrap_angle(headings[k] - heading)))
                return float(dists.min()), v_lead, 0.0
        return end - progress, 0.0, self._init.vehicle.length / 2
