"""The one Scenario model every stage of diffplan reads.

Frozen dataclasses of numpy arrays. Shapes use N = agents, T = time steps, P = polyline points.
All coordinates are metres in one planar frame per scenario (x east-ish, y north-ish, headings in
radians counter-clockwise from +x). Agent positions are box centres.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from functools import cached_property

import numpy as np
import shapely
from numpy.typing import NDArray

DT = 0.1  #: time step of every Scenario, seconds
HISTORY_STEPS = 20  #: T_H: past steps before the current one (2 s)
FUTURE_STEPS = 80  #: T_F: planning horizon (8 s)
SIM_STEPS = 150  #: closed-loop simulation length after the current step (15 s)


class AgentType(enum.IntEnum):
    VEHICLE = 0
    PEDESTRIAN = 1
    CYCLIST = 2
    STATIC = 3  # cones, barriers, generic static objects


class LaneKind(enum.IntEnum):
    VEHICLE = 0  # ordinary lane or lane connector
    BIKE = 1
    BUS = 2
    OTHER = 3


class LightState(enum.IntEnum):
    """Traffic-light state of a lane (nuPlan's four classes)."""

    GREEN = 0
    YELLOW = 1
    RED = 2
    UNKNOWN = 3


class DataValidationError(ValueError):
    """A Scenario whose arrays disagree in shape or content (raised by ``validate``)."""


# Plausibility bounds of ``validate``: far beyond any real recording (AV2 and nuScenes city frames
# reach ~1e4 m, Waymo's ~1e5 m; motorway traffic ~50 m/s), yet they refuse the absurd finite
# values a corrupted or hostile file carries (1e30 m positions, 1e300 m boxes, 1e308 km/h limits),
# which would otherwise overflow later arithmetic or blow up allocations sized from them.
MAX_COORDINATE = 1e7  #: m, |x| and |y| of track states and map points
MAX_BOX_SIZE = 50.0  #: m, box length and width are in (0, MAX_BOX_SIZE]
MAX_SPEED = 500.0  #: m/s, |vx| and |vy| of track states
MAX_HEADING = 1e3  #: rad, |heading| (headings need not be wrapped, but must keep their precision)
#: m/s, a lane speed limit is NaN (unknown) or in [MIN_SPEED_LIMIT, MAX_SPEED_LIMIT] (3.6 to 360 km/h)
MIN_SPEED_LIMIT, MAX_SPEED_LIMIT = 1.0, 100.0


def _check(cond: bool, what: str) -> None:
    if not cond:
        raise DataValidationError(what)


def _check_real(arr: NDArray[np.generic], name: str) -> None:
    """A real floating-point array (complex, integer-coded or object arrays are refused)."""
    _check(isinstance(arr, np.ndarray) and arr.dtype.kind == "f", f"{name} must be a real float array, "
           f"not {getattr(arr, 'dtype', type(arr).__name__)}")


def _check_points(arr: NDArray[np.generic], name: str) -> None:
    """Finite (P, 2) points within MAX_COORDINATE."""
    _check_real(arr, name)
    _check(bool(np.isfinite(arr).all()), f"non-finite {name}")
    _check(bool((np.abs(arr) <= MAX_COORDINATE).all()), f"{name} has a coordinate beyond {MAX_COORDINATE:g} m")


@dataclass(frozen=True, eq=False)
class AgentTracks:
    """Per-step states of N agents over T steps.

    ids (N,) str; types (N,) int8 AgentType; x, y, heading, vx, vy, length, width (N, T) float64;
    valid (N, T) bool. Values at invalid steps are unspecified (usually 0).
    """

    ids: NDArray[np.str_]
    types: NDArray[np.int8]
    x: NDArray[np.float64]
    y: NDArray[np.float64]
    heading: NDArray[np.float64]
    vx: NDArray[np.float64]
    vy: NDArray[np.float64]
    length: NDArray[np.float64]
    width: NDArray[np.float64]
    valid: NDArray[np.bool_]

    @property
    def num_agents(self) -> int:
        return int(self.x.shape[0])

    @property
    def num_steps(self) -> int:
        return int(self.x.shape[1])

    @cached_property
    def speed(self) -> NDArray[np.float64]:
        """(N, T) |v|, computed once (window extraction reads it per track and window)."""
        speed = np.hypot(self.vx, self.vy)
        speed.flags.writeable = False
        return speed

    @cached_property
    def index(self) -> dict[str, int]:
        return {str(a): i for i, a in enumerate(self.ids)}

    def validate(self) -> None:
        n, t = self.x.shape
        _check(self.ids.shape == (n,), f"ids shape {self.ids.shape} != ({n},)")
        _check(self.types.shape == (n,), f"types shape {self.types.shape} != ({n},)")
        _check(len(set(self.ids.tolist())) == n, "agent ids are not unique")
        for name in ("y", "heading", "vx", "vy", "length", "width", "valid"):
            _check(getattr(self, name).shape == (n, t), f"{name} shape {getattr(self, name).shape} != ({n}, {t})")
        _check(self.valid.dtype == np.bool_, "valid must be bool")
        _check(self.types.dtype.kind in "iu", f"types must be integer codes, not {self.types.dtype}")
        if n:
            _check(bool(np.isin(self.types, [int(a) for a in AgentType]).all()), "unknown agent type code")
        bounds = {"x": MAX_COORDINATE, "y": MAX_COORDINATE, "heading": MAX_HEADING, "vx": MAX_SPEED,
                  "vy": MAX_SPEED, "length": MAX_BOX_SIZE, "width": MAX_BOX_SIZE}
        for name, bound in bounds.items():
            arr = getattr(self, name)
            _check_real(arr, name)
            at_valid = arr[self.valid]
            _check(bool(np.isfinite(at_valid).all()), f"non-finite {name} at a valid step")
            _check(bool((np.abs(at_valid) <= bound).all()),
                   f"{name} {float(np.abs(at_valid).max()):.6g} beyond the plausible {bound:g} at a valid step")
        _check(bool((self.length[self.valid] > 0).all() and (self.width[self.valid] > 0).all()),
               "non-positive box size at a valid step")

    def select(self, rows: NDArray[np.intp] | list[int]) -> AgentTracks:
        """The tracks of the given agent rows."""
        r = np.asarray(rows, dtype=np.intp)
        return AgentTracks(**{f: getattr(self, f)[r] for f in _TRACK_FIELDS})

    def slice_time(self, start: int, stop: int) -> AgentTracks:
        """Steps [start, stop) of every track."""
        kw = {f: getattr(self, f)[:, start:stop] for f in _TRACK_FIELDS if f not in ("ids", "types")}
        return AgentTracks(ids=self.ids, types=self.types, **kw)


_TRACK_FIELDS = ("ids", "types", "x", "y", "heading", "vx", "vy", "length", "width", "valid")


@dataclass(frozen=True, eq=False)
class Lane:
    """One lane (or lane connector): centreline (P, 2), left/right boundary (Pl, 2), (Pr, 2).

    ``speed_limit`` is in m/s (NaN when unknown). Topology lists hold lane ids.
    """

    id: str
    centerline: NDArray[np.float64]
    left_boundary: NDArray[np.float64]
    right_boundary: NDArray[np.float64]
    successors: tuple[str, ...] = ()
    predecessors: tuple[str, ...] = ()
    left_neighbors: tuple[str, ...] = ()
    right_neighbors: tuple[str, ...] = ()
    speed_limit: float = float("nan")
    kind: LaneKind = LaneKind.VEHICLE
    is_intersection: bool = False

    @cached_property
    def polygon(self) -> shapely.Polygon:
        """The lane surface between its two boundaries."""
        ring = np.concatenate([self.left_boundary, self.right_boundary[::-1]])
        poly = shapely.Polygon(ring)
        return poly if poly.is_valid else shapely.make_valid(poly).buffer(0)

    @cached_property
    def length(self) -> float:
        return float(np.linalg.norm(np.diff(self.centerline, axis=0), axis=-1).sum())


@dataclass(frozen=True, eq=False)
class LaneMap:
    """Lanes with topology, crosswalks (polygons as (P, 2) arrays) and drivable-area polygons."""

    lanes: Mapping[str, Lane]
    crosswalks: tuple[NDArray[np.float64], ...] = ()
    drivable_areas: tuple[shapely.Polygon, ...] = ()

    def validate(self) -> None:
        for lid, lane in self.lanes.items():
            _check(lid == lane.id, f"lane key {lid!r} != lane.id {lane.id!r}")
            for name in ("centerline", "left_boundary", "right_boundary"):
                arr = getattr(lane, name)
                _check(arr.ndim == 2 and arr.shape[1] == 2 and arr.shape[0] >= 2,
                       f"lane {lid}: {name} shape {arr.shape} is not (P>=2, 2)")
                _check_points(arr, f"lane {lid}: {name}")
            limit = lane.speed_limit
            _check(isinstance(limit, float | int | np.floating) and not isinstance(limit, bool)
                   and (math.isnan(limit) or MIN_SPEED_LIMIT <= limit <= MAX_SPEED_LIMIT),
                   f"lane {lid}: speed_limit {limit!r} m/s is neither NaN (unknown) nor in "
                   f"[{MIN_SPEED_LIMIT:g}, {MAX_SPEED_LIMIT:g}]")
            for rel in ("successors", "predecessors", "left_neighbors", "right_neighbors"):
                for other in getattr(lane, rel):
                    _check(other in self.lanes, f"lane {lid}: {rel} refers to unknown lane {other!r}")
        for i, cw in enumerate(self.crosswalks):
            _check(cw.ndim == 2 and cw.shape[1] == 2 and cw.shape[0] >= 3, f"crosswalk {i} shape {cw.shape}")
            _check_points(cw, f"crosswalk {i}")
        for i, area in enumerate(self.drivable_areas):
            _check(isinstance(area, shapely.Geometry), f"drivable area {i} is a {type(area).__name__}")
            if not area.is_empty:
                _check_points(np.asarray(area.bounds, dtype=np.float64).reshape(2, 2), f"drivable area {i}")

    @cached_property
    def lane_ids(self) -> tuple[str, ...]:
        return tuple(self.lanes)

    @cached_property
    def drivable_area(self) -> shapely.MultiPolygon | shapely.Polygon:
        """Union of the drivable-area polygons and every lane surface."""
        polys = list(self.drivable_areas) + [lane.polygon for lane in self.lanes.values()]
        if not polys:
            return shapely.Polygon()
        return shapely.union_all([p for p in polys if not p.is_empty]).buffer(0)

    @cached_property
    def lane_tree(self) -> shapely.STRtree:
        return shapely.STRtree([self.lanes[i].polygon for i in self.lane_ids])

    def lanes_containing(self, x: float, y: float) -> list[str]:
        """Ids of the lanes whose surface contains the point."""
        hits = self.lane_tree.query(shapely.Point(x, y), predicate="intersects")
        return [self.lane_ids[i] for i in hits]

    def lanes_near(self, x: float, y: float, radius: float) -> list[str]:
        """Ids of the lanes whose surface is within ``radius`` of the point."""
        hits = self.lane_tree.query(shapely.Point(x, y).buffer(radius))
        return [self.lane_ids[i] for i in hits]

    def nearest_lane(self, x: float, y: float, heading: float | None = None,
                     max_distance: float = 10.0) -> str | None:
        """The lane best matching a pose: distance to the centreline plus a heading penalty."""
        from diffplan.geometry import project_to_polyline, wrap_angle

        best, best_cost = None, np.inf
        for lid in self.lanes_near(x, y, max_distance):
            cl = self.lanes[lid].centerline
            s, d, h = project_to_polyline(np.array([[x, y]]), cl)
            length = self.lanes[lid].length
            overshoot = max(0.0, -s[0], s[0] - length)
            cost = abs(d[0]) + overshoot
            if heading is not None:
                dh = abs(float(wrap_angle(heading - h[0])))
                if dh > np.pi / 2:
                    continue
                cost += 2.0 * dh
            if cost < best_cost:
                best, best_cost = lid, cost
        return best


@dataclass(frozen=True, eq=False)
class TrafficLights:
    """Light state per lane per step: lane_ids (L,), states (L, T) int8 LightState."""

    lane_ids: tuple[str, ...] = ()
    states: NDArray[np.int8] = field(default_factory=lambda: np.zeros((0, 0), np.int8))

    def state_at(self, lane_id: str, step: int) -> LightState:
        try:
            row = self.lane_ids.index(lane_id)
        except ValueError:
            return LightState.UNKNOWN
        return LightState(int(self.states[row, step]))

    def slice_time(self, start: int, stop: int) -> TrafficLights:
        return TrafficLights(self.lane_ids, self.states[:, start:stop])


@dataclass(frozen=True)
class Metadata:
    """Where a scenario comes from. ``recording`` names the log (train/val splits are by it)."""

    source: str  # loader name: tafbw, nuscenes, av2-forecasting, av2-sensor, sumo
    recording: str
    location: str = ""
    start_time: str = ""  # ISO 8601 where known
    licence: str = ""
    scenario_type: str = ""  # set by extraction


@dataclass(frozen=True, eq=False)
class Scenario:
    """A log or a closed-loop scenario cut from one.

    ``timestamps`` (T,) seconds from the log start, spaced by DT. ``ego_id`` names the planning
    subject's track (None for an ego-less log such as TAF-BW before extraction). ``current_step``
    is the index of t = 0 (HISTORY_STEPS for extracted scenarios). ``route`` is the ego route as
    ordered lane ids.
    """

    id: str
    timestamps: NDArray[np.float64]
    tracks: AgentTracks
    map: LaneMap
    metadata: Metadata
    traffic_lights: TrafficLights = field(default_factory=TrafficLights)
    ego_id: str | None = None
    route: tuple[str, ...] = ()
    current_step: int = 0

    @property
    def num_steps(self) -> int:
        return int(self.timestamps.shape[0])

    @property
    def ego_index(self) -> int:
        if self.ego_id is None:
            raise DataValidationError(f"scenario {self.id} has no ego")
        return self.tracks.index[self.ego_id]

    def validate(self) -> Scenario:
        """Check shapes and cross-references; returns self so loaders can chain it."""
        t = self.num_steps
        _check(self.timestamps.ndim == 1, "timestamps must be 1-D")
        _check_real(self.timestamps, "timestamps")
        _check(bool(np.isfinite(self.timestamps).all()), "non-finite timestamps")
        if t > 1:
            _check(bool(np.allclose(np.diff(self.timestamps), DT, atol=1e-3)), "timestamps are not spaced by 0.1 s")
        self.tracks.validate()
        _check(self.tracks.num_steps == t, f"tracks have {self.tracks.num_steps} steps, timestamps {t}")
        self.map.validate()
        tl = self.traffic_lights
        _check(tl.states.shape == (len(tl.lane_ids), t) or len(tl.lane_ids) == 0,
               f"traffic light states shape {tl.states.shape} != ({len(tl.lane_ids)}, {t})")
        for lid in tl.lane_ids:
            _check(lid in self.map.lanes, f"traffic light on unknown lane {lid!r}")
        if len(tl.lane_ids):
            _check(bool(np.isin(tl.states, [int(s) for s in LightState]).all()), "unknown light state code")
        if self.ego_id is not None:
            _check(self.ego_id in self.tracks.index, f"ego id {self.ego_id!r} is not a track")
            _check(bool(self.tracks.valid[self.ego_index, self.current_step]), "ego invalid at the current step")
        for lid in self.route:
            _check(lid in self.map.lanes, f"route lane {lid!r} is not in the map")
        _check(0 <= self.current_step < max(t, 1), f"current_step {self.current_step} outside [0, {t})")
        return self

    def with_ego(self, ego_id: str, route: tuple[str, ...] = ()) -> Scenario:
        return replace(self, ego_id=ego_id, route=route)

    def slice_time(self, start: int, stop: int, scenario_id: str | None = None,
                   current_step: int = 0) -> Scenario:
        """Steps [start, stop) as a new Scenario (timestamps keep their log time)."""
        return replace(
            self,
            id=scenario_id or self.id,
            timestamps=self.timestamps[start:stop],
            tracks=self.tracks.slice_time(start, stop),
            traffic_lights=self.traffic_lights.slice_time(start, stop),
            current_step=current_step,
        )
