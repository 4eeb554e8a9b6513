"""PDM's forecast occupancy (``pdm_observation.py``): what may be in the ego's way, every 2nd step.

Agents (vehicles, pedestrians, cyclists) move at constant velocity along their heading (reversed
when they drive backwards); static objects and the red-light lanes of the route stay put. Only
the nearest objects within the map radius are kept (50 vehicles, 25 pedestrians, 10 cyclists, 50
static). Objects the ego box already touches now, and red lanes the ego is wholly inside, are
remembered as "collided" and ignored from then on, as PDM does.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import shapely
from numpy.typing import NDArray

from diffplan.geometry import box_corners, wrap_angle
from diffplan.planning.pdm.config import PDMConfig
from diffplan.scenario.datatypes import AgentTracks, AgentType
from diffplan.sim.datatypes import VehicleParameters

FloatArray = NDArray[np.float64]
RED_LIGHT = -1  #: type code of a red-light lane in :class:`PDMObservation`
AGENT_TYPES = (int(AgentType.VEHICLE), int(AgentType.PEDESTRIAN), int(AgentType.CYCLIST))


def ego_box(x: FloatArray, y: FloatArray, heading: FloatArray, vehicle: VehicleParameters) -> FloatArray:
    """Corners (..., 4, 2) of the ego box from rear-axle poses: front-left, rear-left, rear-right, front-right."""
    d = vehicle.rear_axle_to_center
    cx, cy = x + d * np.cos(heading), y + d * np.sin(heading)
    return box_corners(cx, cy, heading, np.full(np.shape(x), vehicle.length), np.full(np.shape(x), vehicle.width))


def _point_segment_distances(p: FloatArray, q: FloatArray) -> FloatArray:
    """(K, 4, 4) distances of the corners p (K, 4, 2) to the edges of the boxes q (K, 4, 2)."""
    a = q
    ab = np.roll(q, -1, axis=1) - q  # (K, 4, 2) edge vectors
    rel = p[:, :, None, :] - a[:, None, :, :]  # (K, 4 points, 4 edges, 2)
    u = np.clip((rel * ab[:, None]).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-12)[:, None], 0.0, 1.0)
    return np.asarray(np.linalg.norm(rel - u[..., None] * ab[:, None], axis=-1))


def box_distance(a: FloatArray, b: FloatArray) -> FloatArray:
    """Distance (K,) between the convex boxes a, b (K, 4, 2), 0 when they overlap or touch: what
    shapely's polygon distance gives, in closed form (separating axes, then the nearest corner-edge
    pair, which is where two disjoint convex polygons come closest)."""
    def normals(c: FloatArray) -> FloatArray:
        e = np.roll(c, -1, axis=1) - c
        return np.stack([-e[..., 1], e[..., 0]], axis=-1)

    axes = np.concatenate([normals(a), normals(b)], axis=1)  # (K, 8, 2)
    pa, pb = np.einsum("knd,kad->kan", a, axes), np.einsum("kmd,kad->kam", b, axes)
    overlap = np.all((pa.max(-1) >= pb.min(-1)) & (pb.max(-1) >= pa.min(-1)), axis=1)
    d = np.minimum(_point_segment_distances(a, b).min(axis=(1, 2)), _point_segment_distances(b, a).min(axis=(1, 2)))
    return np.asarray(np.where(overlap, 0.0, d))


@dataclass(frozen=True, eq=False)
class PDMObservation:
    """O objects (Ob boxes first, then red-light lanes) at S sample times t_k = k · res · dt.

    ids (O,); types (O,) AgentType code or RED_LIGHT; speed (O,) current speed (0 for static
    objects and lanes); heading (O,) box heading; half_size (Ob, 2) half length and width of the
    boxes; corners (S, Ob, 4, 2); red_lanes (O - Ob,) lane polygons; centroids (S, O, 2); radius
    (O,) circumradius about the centroid; ignored (O,) objects every consumer skips; collided: the
    ids to carry into the next step's observation.
    """

    ids: tuple[str, ...]
    types: NDArray[np.int8]
    speed: FloatArray
    heading: FloatArray
    half_size: FloatArray
    corners: FloatArray
    red_lanes: NDArray[np.object_]
    centroids: FloatArray
    radius: FloatArray
    ignored: NDArray[np.bool_]
    collided: frozenset[str]
    sample_res: int

    @property
    def num_objects(self) -> int:
        return len(self.ids)

    @property
    def num_boxes(self) -> int:
        return int(self.corners.shape[1])

    @property
    def is_red_light(self) -> NDArray[np.bool_]:
        return np.asarray(self.types == RED_LIGHT)

    @property
    def is_agent(self) -> NDArray[np.bool_]:
        return np.isin(self.types, AGENT_TYPES)

    @property
    def num_samples(self) -> int:
        return int(self.centroids.shape[0])

    def sample(self, step: NDArray[np.intp] | int) -> NDArray[np.intp]:
        """Occupancy sample used at future step(s) ``step`` (PDM reads sample step // res)."""
        return np.minimum(np.asarray(step) // self.sample_res, self.num_samples - 1)

    def polygons(self, k: NDArray[np.intp], o: NDArray[np.intp]) -> NDArray[np.object_]:
        """Shapely polygons of objects o at samples k (equal-length index arrays), built on demand."""
        out = np.empty(len(o), dtype=object)
        box = o < self.num_boxes
        out[box] = shapely.polygons(self.corners[k[box], o[box]])
        out[~box] = self.red_lanes[o[~box] - self.num_boxes]
        return out


def _select_rows(agents: AgentTracks, center: FloatArray, collided: frozenset[str], cfg: PDMConfig) -> NDArray[np.intp]:
    """Rows valid now, not collided, within the map radius; the nearest few of each kind."""
    x, y = agents.x[:, -1], agents.y[:, -1]
    dist = np.hypot(x - center[0], y - center[1])
    ok = agents.valid[:, -1] & (dist <= cfg.map_radius)
    if collided:
        ok &= ~np.isin(agents.ids.astype(str), list(collided))
    caps = {AgentType.VEHICLE: cfg.max_vehicles, AgentType.PEDESTRIAN: cfg.max_pedestrians,
            AgentType.CYCLIST: cfg.max_cyclists, AgentType.STATIC: cfg.max_static}
    rows: list[NDArray[np.intp]] = []
    for kind in (AgentType.STATIC, AgentType.VEHICLE, AgentType.PEDESTRIAN, AgentType.CYCLIST):
        cand = np.flatnonzero(ok & (agents.types == int(kind)))
        rows.append(cand[np.argsort(dist[cand], kind="stable")][:caps[kind]])
    return np.concatenate(rows).astype(np.intp)


def _forecast_velocity(agents: AgentTracks, rows: NDArray[np.intp]) -> tuple[FloatArray, FloatArray]:
    """(speed (R,), velocity (R, 2)): agents keep their speed along the heading (or against it
    when they move backwards); static objects stand still."""
    vx, vy, h = agents.vx[rows, -1], agents.vy[rows, -1], agents.heading[rows, -1]
    speed = np.hypot(vx, vy)
    backwards = np.abs(wrap_angle(h - np.arctan2(vy, vx))) >= np.pi / 2
    track_heading = np.where(backwards, h + np.pi, h)
    moving = np.isin(agents.types[rows], AGENT_TYPES)
    speed = np.where(moving, speed, 0.0)
    return speed, np.stack([np.cos(track_heading), np.sin(track_heading)], axis=-1) * speed[:, None]


def build_observation(agents: AgentTracks, ego_pose: FloatArray, vehicle: VehicleParameters,
                      red_lanes: Mapping[str, shapely.Geometry], collided: frozenset[str],
                      cfg: PDMConfig) -> PDMObservation:
    """The forecast around the ego rear-axle pose (x, y, heading) now; ``agents`` (N, H) end now."""
    corners_now = ego_box(ego_pose[0], ego_pose[1], ego_pose[2], vehicle)
    center = corners_now.mean(axis=0)
    rows = _select_rows(agents, center, collided, cfg)
    speed, velocity = _forecast_velocity(agents, rows)
    box0 = box_corners(agents.x[rows, -1], agents.y[rows, -1], agents.heading[rows, -1],
                       agents.length[rows, -1], agents.width[rows, -1])  # (Ob, 4, 2)
    steps = cfg.observation_steps // cfg.observation_sample_res + 1
    t = np.arange(steps) * cfg.observation_sample_res * cfg.dt
    corners = box0[None] + t[:, None, None, None] * velocity[None, :, None, :]  # (S, Ob, 4, 2)
    red_ids = [f"red_light_{lid}" for lid in red_lanes]
    red_polys = np.array(list(red_lanes.values()), dtype=object)
    red_centroids = shapely.get_coordinates(shapely.centroid(red_polys)) if len(red_polys) else np.zeros((0, 2))
    red_radius = np.array([np.linalg.norm(shapely.get_coordinates(p) - c, axis=-1).max()
                           for p, c in zip(red_polys, red_centroids)]).reshape(-1)
    centroids = np.concatenate([corners.mean(axis=2), np.broadcast_to(red_centroids, (steps, len(red_ids), 2))], axis=1)
    ids = tuple(str(i) for i in agents.ids[rows]) + tuple(red_ids)
    ego_poly = shapely.Polygon(corners_now)
    touching = np.concatenate([shapely.intersects(ego_poly, shapely.polygons(box0)).reshape(-1),
                               shapely.within(ego_poly, red_polys).reshape(-1)]).astype(bool)
    # a red lane only counts as passed when the ego is wholly inside it
    new_collided = collided | {ids[i] for i in np.flatnonzero(touching)}
    types = np.concatenate([agents.types[rows], np.full(len(red_ids), RED_LIGHT)]).astype(np.int8)
    half_size = np.stack([agents.length[rows, -1], agents.width[rows, -1]], axis=-1) / 2
    return PDMObservation(
        ids=ids, types=types, speed=np.concatenate([speed, np.zeros(len(red_ids))]),
        heading=np.concatenate([agents.heading[rows, -1], np.zeros(len(red_ids))]), half_size=half_size,
        corners=corners, red_lanes=red_polys, centroids=centroids,
        radius=np.concatenate([np.hypot(half_size[:, 0], half_size[:, 1]), red_radius]),
        ignored=np.array([i in new_collided for i in ids], dtype=bool), collided=frozenset(new_collided),
        sample_res=cfg.observation_sample_res)
