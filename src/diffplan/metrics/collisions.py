"""At-fault collisions (nuPlan's ``no_ego_at_fault_collisions``) and the lane rule they need.

A collision is the first step at which the ego box intersects a track's box; each track collides
at most once. nuPlan's classification, in this order: ego speed <= 0.05 m/s -> STOPPED_EGO; the
track is a static object or moves at <= 0.05 m/s -> STOPPED_TRACK; the track centre lies more
than 150 deg off the ego heading seen from the rear axle -> ACTIVE_REAR; the ego's front edge
touches the track -> ACTIVE_FRONT; else ACTIVE_LATERAL. At fault: ACTIVE_FRONT, STOPPED_TRACK, and
ACTIVE_LATERAL when the ego is not within its own lane(s) (:func:`ego_in_own_lanes`).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import shapely
from numpy.typing import NDArray

from diffplan.geometry import box_corners
from diffplan.metrics.base import MetricResult, per_log, readonly, register
from diffplan.scenario.datatypes import AgentType, LaneMap
from diffplan.sim.datatypes import SimulationLog

STOPPED_SPEED = 0.05  #: m/s, nuPlan's noise floor for "stopped"
REAR_ANGLE = np.deg2rad(150.0)  #: a track further off the ego heading than this is behind
VRU_TYPES = (AgentType.PEDESTRIAN, AgentType.CYCLIST)
TYPE_NAMES = {AgentType.VEHICLE: "vehicle", AgentType.PEDESTRIAN: "pedestrian",
              AgentType.CYCLIST: "cyclist", AgentType.STATIC: "static object"}


class CollisionType(enum.IntEnum):
    STOPPED_EGO = 0
    STOPPED_TRACK = 1
    ACTIVE_FRONT = 2
    ACTIVE_REAR = 3
    ACTIVE_LATERAL = 4


# ---------------------------------------------------------------- oriented-box geometry


def boxes_intersect(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.bool_]:
    """Pairwise intersection (K,) of oriented boxes given as corners a, b (K, 4, 2) (shapely)."""
    if len(a) == 0:
        return np.zeros(0, dtype=bool)
    return np.asarray(shapely.intersects(shapely.polygons(a), shapely.polygons(b)), dtype=bool)


def circles_overlap(ca: NDArray[np.float64], ra: NDArray[np.float64] | float,
                    cb: NDArray[np.float64], rb: NDArray[np.float64] | float) -> NDArray[np.bool_]:
    """nuPlan's cheap pre-check: centres (..., 2) closer than the sum of circumscribed radii."""
    return np.asarray(np.linalg.norm(ca - cb, axis=-1) < np.asarray(ra) + np.asarray(rb), dtype=bool)


def relative_angle(origin: NDArray[np.float64], heading: NDArray[np.float64],
                   target: NDArray[np.float64]) -> NDArray[np.float64]:
    """Unsigned angle (...,) between a heading and the direction from origin (..., 2) to target."""
    v = target - origin
    n = np.linalg.norm(v, axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        cos = (np.cos(heading) * v[..., 0] + np.sin(heading) * v[..., 1]) / n
    return np.asarray(np.arccos(np.clip(cos, -1.0, 1.0)), dtype=np.float64)  # NaN when n == 0


@per_log
def ego_box(log: SimulationLog) -> NDArray[np.float64]:
    """Ego box corners (T, 4, 2): FL, RL, RR, FR."""
    return readonly(log.ego.corners(log.vehicle))


@per_log
def agent_boxes(log: SimulationLog) -> NDArray[np.float64]:
    """Agent box corners (N, T, 4, 2)."""
    a = log.agents
    return readonly(box_corners(a.x, a.y, a.heading, a.length, a.width))


def agent_speed(log: SimulationLog) -> NDArray[np.float64]:
    """Track speeds (N, T); static objects count as 0 (nuPlan's objects carry no velocity)."""
    s = log.agents.speed
    return np.where((log.agents.types == AgentType.STATIC)[:, None], 0.0, s)


# ---------------------------------------------------------------- lane rule


def _successors(lanes: LaneMap, ids: frozenset[str]) -> frozenset[str]:
    return frozenset(s for i in ids for s in lanes.lanes[i].successors)


def _predecessors(lanes: LaneMap, ids: frozenset[str]) -> frozenset[str]:
    return frozenset(p for i in ids for p in lanes.lanes[i].predecessors)


def corners_in_own_lanes(lanes: LaneMap, fl: frozenset[str], rl: frozenset[str], rr: frozenset[str],
                         fr: frozenset[str]) -> bool:
    """nuPlan's "common or connected route objects" of the four corners, as a yes/no.

    Yes when all corners share a lane, or when the rear corners are in the same or consecutive
    lanes and each front corner is in (a successor of) the opposite rear corner's lane. No when
    any corner is outside every lane (the ego straddles non-drivable area).
    """
    if not (fl and rl and rr and fr):
        return False
    if fl & rl & rr & fr:
        return True
    rr_out = rr | _successors(lanes, rr)
    rl_out = rl | _successors(lanes, rl)
    if not ((rl & rr_out) | (rr & rl_out)):
        return False
    fl_in = fl | _predecessors(lanes, fl)
    fr_in = fr | _predecessors(lanes, fr)
    return bool((fl_in & rr_out) & (fr_in & rl_out))


@per_log
def corner_lanes(log: SimulationLog) -> tuple[tuple[frozenset[str], ...], ...]:
    """Per step, the ids of the lanes containing each ego corner (FL, RL, RR, FR)."""
    lanes = log.scenario.map
    boxes = ego_box(log)
    if not lanes.lanes:
        return tuple((frozenset(),) * 4 for _ in range(len(boxes)))
    return tuple(tuple(frozenset(lanes.lanes_containing(float(x), float(y))) for x, y in corners)
                 for corners in boxes)


@per_log
def ego_in_own_lanes(log: SimulationLog) -> NDArray[np.bool_]:
    """(T,) whether the ego is within its lane(s) at each step (nuPlan's lane-change rule)."""
    lanes = log.scenario.map
    return readonly(np.array([corners_in_own_lanes(lanes, *c) for c in corner_lanes(log)], dtype=bool))


# ---------------------------------------------------------------- collisions


@dataclass(frozen=True)
class Collision:
    """The first contact of the ego with one track."""

    step: int
    time: float
    agent_id: str
    agent_type: AgentType
    kind: CollisionType
    energy: float  # nuPlan's ego delta-v, m/s
    at_fault: bool

    def describe(self) -> str:
        return (f"at-fault collision with {TYPE_NAMES[self.agent_type]} '{self.agent_id}' "
                f"at t={self.time:.1f} s ({self.kind.name})")


def _classify(log: SimulationLog, t: int, n: int) -> CollisionType:
    ego = log.ego
    if ego.speed[t] <= STOPPED_SPEED:
        return CollisionType.STOPPED_EGO
    if log.agents.types[n] == AgentType.STATIC or log.agents.speed[n, t] <= STOPPED_SPEED:
        return CollisionType.STOPPED_TRACK
    rear_axle = np.array([ego.x[t], ego.y[t]])
    centre = np.array([log.agents.x[n, t], log.agents.y[n, t]])
    if relative_angle(rear_axle, ego.heading[t], centre) > REAR_ANGLE:
        return CollisionType.ACTIVE_REAR
    e = ego_box(log)[t]
    front_edge = shapely.LineString([e[0], e[3]])
    if front_edge.intersects(shapely.Polygon(agent_boxes(log)[n, t])):
        return CollisionType.ACTIVE_FRONT
    return CollisionType.ACTIVE_LATERAL


def _energy(log: SimulationLog, t: int, n: int) -> float:
    """nuPlan's ego delta-v for equal masses: |v_ego - v_track| / 2 (cosine rule on speeds)."""
    ve = float(log.ego.speed[t])
    va = float(agent_speed(log)[n, t])
    dh = float(log.ego.heading[t] - log.agents.heading[n, t])
    return 0.5 * float(np.sqrt(max(0.0, ve**2 + va**2 - 2.0 * ve * va * np.cos(dh))))


def _contacts(log: SimulationLog) -> list[tuple[int, int]]:
    """(step, agent row) of every ego-track box overlap, in time then agent order."""
    a = log.agents
    if a.num_agents == 0:
        return []
    ego_c = log.ego.center(log.vehicle)  # (T, 2)
    ego_r = float(np.hypot(log.vehicle.length, log.vehicle.width)) / 2.0
    agent_c = np.stack([a.x, a.y], axis=-1)  # (N, T, 2)
    agent_r = np.hypot(a.length, a.width) / 2.0
    cand = a.valid & circles_overlap(agent_c, agent_r, ego_c[None], ego_r)
    rows, steps = np.nonzero(cand)
    hit = boxes_intersect(agent_boxes(log)[rows, steps], ego_box(log)[steps])
    pairs = sorted(zip(steps[hit].tolist(), rows[hit].tolist()))
    return pairs


@per_log
def collisions(log: SimulationLog) -> tuple[Collision, ...]:
    """Every first contact of the ego with a track, classified, in time order."""
    in_lane = ego_in_own_lanes(log)
    seen: set[int] = set()
    out = []
    for t, n in _contacts(log):
        if n in seen:
            continue
        seen.add(n)
        kind = _classify(log, t, n)
        at_fault = kind in (CollisionType.ACTIVE_FRONT, CollisionType.STOPPED_TRACK) or (
            kind == CollisionType.ACTIVE_LATERAL and not bool(in_lane[t]))
        out.append(Collision(t, float(log.timestamps[t]), str(log.agents.ids[n]),
                             AgentType(int(log.agents.types[n])), kind, _energy(log, t, n), at_fault))
    return tuple(out)


@dataclass(frozen=True)
class NoEgoAtFaultCollisions:
    """Score = product over VRU / vehicle / object of max(0, 1 - n / (threshold + 1))."""

    max_violation_threshold_vru: int = 0
    max_violation_threshold_vehicle: int = 0
    max_violation_threshold_object: int = 1
    categories: ClassVar[tuple[tuple[str, tuple[AgentType, ...]], ...]] = (
        ("VRUs", VRU_TYPES), ("vehicles", (AgentType.VEHICLE,)), ("objects", (AgentType.STATIC,)))

    @property
    def name(self) -> str:
        return "no_ego_at_fault_collisions"

    def __call__(self, log: SimulationLog) -> MetricResult:
        at_fault = [c for c in collisions(log) if c.at_fault]
        thresholds = (self.max_violation_threshold_vru, self.max_violation_threshold_vehicle,
                      self.max_violation_threshold_object)
        stats: dict[str, float] = {self.name: float(not at_fault),
                                   "number_of_all_at_fault_collisions": float(len(at_fault))}
        energies: dict[str, list[float]] = {}
        score = 1.0
        for (label, types), thr in zip(self.categories, thresholds):
            energies[label] = [c.energy for c in at_fault if c.agent_type in types]
            stats[f"number_of_at_fault_collisions_with_{label}"] = float(len(energies[label]))
            score *= max(0.0, 1.0 - len(energies[label]) / (thr + 1))
        for label, values in energies.items():
            if values:
                stats[f"max_collision_energy_with_{label}"] = max(values)
                stats[f"min_collision_energy_with_{label}"] = min(values)
                stats[f"mean_collision_energy_with_{label}"] = float(np.mean(values))
        return MetricResult(self.name, score, stats, "; ".join(c.describe() for c in at_fault))


register(NoEgoAtFaultCollisions())
