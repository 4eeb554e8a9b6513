"""ScenarioNet scenario pickles (format ``scenarionet``, alias ``nuscenes``), read through the restricted unpickler.

ScenarioNet converts several datasets to one schema. One ``sd_*.pkl`` is one scenario: a dict with
``id``, ``length``, ``metadata`` (``dataset``, ``sdc_id``, ``ts``, ...), ``tracks`` (id -> {type,
state, metadata}), ``map_features`` (id -> {type, polyline / polygon, ...}) and
``dynamic_map_states`` (traffic signals). ``metadata.dataset`` picks the dataset's profile in
``DATASETS`` (its ``Metadata.source``, licence and quirks); any other value is a DataError. Profiles
checked on shared files: ``nuscenes`` (nuscenes-mini, 8 scenes) and ``waymo`` (womd, 7 scenarios,
both the MetaDrive 0.3 and the ScenarioNet v1.2 conversions). ``nuplan``, ``av2`` (ScenarioNet's
name for Argoverse 2; ``argoverse2`` is accepted) and ``metadrive`` (MetaDrive/PG episodes) are read
by the same schema rules, without dataset-specific fixes.

Time: ``metadata.ts`` steps must be within ``TS_TOLERANCE`` of 0.1 s (Waymo's logged timestamps
jitter by up to 11 ms a step and drift by up to 48 ms over 20 s); the Scenario's timestamps are
the nominal grid ``ts[0] + k * DT`` the states are sampled on.

Tracks: VEHICLE, PEDESTRIAN, CYCLIST keep their type; TRAFFIC_CONE, TRAFFIC_BARRIER, TRAFFIC_OBJECT
-> STATIC; any other type is a DataError. Sizes come from ``length``/``width`` or, in the MetaDrive
0.3 conversions, from ``size`` (length, width, height). The ego is ``metadata.sdc_id``. Positions are
box centres, except nuScenes' ego, which is the nuScenes ego pose (rear axle) as ScenarioNet stores
it; ScenarioNet's nuScenes converter also writes the ego's size (Renault Zoe, 4.08 x 1.73 m) with
length and width swapped, so for ``nuscenes`` only the ego's are swapped back when its width exceeds
its length (Waymo's ego, 5.29 x 2.33 m, is stored right).

Lanes: every ``LANE_*`` feature; its ``polyline`` is the centreline. Kinds: LANE_BIKE_LANE -> BIKE,
LANE_UNDEFINED -> OTHER, every other (LANE_SURFACE_STREET, LANE_FREEWAY, LANE_SURFACE_UNSTRUCTURE,
...) -> VEHICLE.

- Topology: where any lane carries ``entry_lanes``/``exit_lanes``/``left_neighbor``/
  ``right_neighbor`` (Waymo: 90 % of lanes have entry/exit lanes), those are read as predecessors,
  successors and neighbours (a neighbour entry is a dict with ``feature_id`` and index ranges, or a
  plain id); references to features that are not lanes of the file are dropped. A lane stored
  as one point (Waymo has a few such stubs at junctions) is not a lane: an entry or exit through
  it leads on to its own entries or exits. Otherwise
  (nuScenes stores none) topology is derived geometrically: A -> B when A's last point is within
  ``SUCCESSOR_MAX_GAP`` of B's first point and their end/start headings differ by at most
  ``SUCCESSOR_MAX_HEADING``. Left/right neighbours: lanes whose headings agree within
  ``NEIGHBOR_MAX_HEADING`` along at least ``NEIGHBOR_MIN_OVERLAP`` of the shorter lane, at a median
  lateral offset between ``NEIGHBOR_OFFSET_RANGE`` times their mean width; the side is the sign of
  that offset relative to the direction of travel (so left-hand traffic needs no special case).
- Width, lanes with a ``polygon`` (nuScenes): twice the median distance from the centreline points to
  the polygon's outline, clipped to ``LANE_WIDTH_RANGE`` (nuScenes lane polygons often flare at
  merges); nuScenes lanes without one get ``DEFAULT_LANE_WIDTH``. Boundaries are the centreline
  offset by half the width each side.
- Width, lanes without a polygon that name their ``left_boundaries``/``right_boundaries`` (Waymo:
  the road lines and road edges beside each index range of the lane): per centreline point and
  side, the distance to that side's road line; where a road edge bounds the side instead, the
  distance to the edge, capped by the other side's line distance (or the lane's median line
  distance, else ``WAYMO_LANE_WIDTH`` / 2): a curb is often a parking strip or shoulder beyond the
  lane (measured on womd: lines 1.6-1.8 m from the centreline, edges 2.4-3.5 m). Points outside
  every range take the median of their side, a side without boundaries the other side's values, a
  lane without any (junction connectors, most bike lanes) ``WAYMO_LANE_WIDTH`` / 2; every half
  width is clipped to ``HALF_WIDTH_RANGE``. Boundaries are the centreline offset by the per-point
  half widths.
- ``is_intersection``: nuScenes: ``LANE_SURFACE_UNSTRUCTURE`` lanes and lanes without a polygon (the
  converter writes nuScenes lane connectors, the lanes through junctions, without one). Stored
  topology (Waymo): the lane's ``interpolating`` flag (Waymo's mark of lanes interpolated through a
  junction); the MetaDrive 0.3 conversions write it False for every lane, so there a lane counts as
  in an intersection when its centreline crosses, away from both lanes' ends, the centreline of a
  lane it shares no topology with.
- Speed limit (m/s): ``speed_limit_kmh`` / 3.6, else ``speed_limit_mph`` x 0.44704, where the
  profile says the dataset's limits are map data (Waymo); 0 (bike lanes) is unknown (NaN). nuScenes
  maps have none: the ``speed_limit_kmh`` = 100 ScenarioNet puts on its lane connectors is a
  converter constant, so nuScenes lanes get NaN.

Other map features: ``CROSSWALK`` polygons and ``CROSS_WALK`` (the MetaDrive 0.3 spelling, stored as a
``polyline`` ring) -> crosswalks. Drivable areas: every lane polygon, ``DRIVEWAY`` polygons, and the
nuScenes drivable area rebuilt from the converter's closed ``boundary_*`` outline rings (outer rings
and holes, filled even-odd); ``LaneMap.drivable_area`` adds every lane surface, which is how the
Waymo drivable area is built (lane surfaces and driveways; the space between lanes and road edges,
e.g. parking strips, is left out: Waymo's road edges are open polylines that bound no area on their
own). Road lines and edges are not lanes. ``STOP_SIGN`` and ``SPEED_BUMP`` features have no place in
the Scenario model and are not read.

Traffic lights (``dynamic_map_states``, Waymo): each ``TRAFFIC_LIGHT`` entry controls one lane (its
``lane``; in the MetaDrive 0.3 conversions the per-step ``state.lane``, 0 where the step has no
state, and the entry's key); per-step states map as: LANE_STATE_STOP, LANE_STATE_ARROW_STOP and
LANE_STATE_FLASHING_STOP -> RED (a flashing red is a stop sign: stop, then go), LANE_STATE_CAUTION,
LANE_STATE_ARROW_CAUTION and LANE_STATE_FLASHING_CAUTION -> YELLOW (a flashing yellow: proceed with
caution), LANE_STATE_GO, LANE_STATE_ARROW_GO -> GREEN, LANE_STATE_UNKNOWN and missing steps (None)
-> UNKNOWN; MetaDrive's TRAFFIC_LIGHT_RED/YELLOW/GREEN/UNKNOWN map to their names, and the MetaDrive
0.3 conversions' integer codes are Waymo's enum (0 unknown, 1-3 arrow stop/caution/go, 4-6
stop/caution/go, 7-8 flashing stop/caution). A lane two signals control takes, per step, the most
restrictive known state; a signal on a lane the map lacks is dropped. Any other state is a DataError.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import shapely
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from diffplan.errors import DataError
from diffplan.geometry import (
    PolylineSizeError,
    dedupe_polyline,
    polyline_headings,
    project_to_polyline,
    resample_by_spacing,
    wrap_angle,
)
from diffplan.scenario.datatypes import (
    DT,
    MAX_COORDINATE,
    AgentTracks,
    AgentType,
    DataValidationError,
    Lane,
    LaneKind,
    LaneMap,
    LightState,
    Metadata,
    Scenario,
    TrafficLights,
)
from diffplan.scenario.loaders.safe_pickle import safe_load


@dataclass(frozen=True)
class DatasetProfile:
    """What differs between the datasets ScenarioNet converts."""

    source: str  #: Metadata.source (benchmark tables count per source)
    licence: str
    speed_limits: bool = False  #: lane ``speed_limit_*`` values are map data, not converter constants
    swapped_ego_size: bool = False  #: the converter writes the ego's length and width swapped


_NC = "CC BY-NC-SA 4.0"
DATASETS: dict[str, DatasetProfile] = {
    "nuscenes": DatasetProfile("nuscenes", _NC, swapped_ego_size=True),
    "waymo": DatasetProfile("waymo", "Waymo Open Dataset License (non-commercial)", speed_limits=True),
    "nuplan": DatasetProfile("nuplan", "nuPlan Dataset License (non-commercial)"),
    "av2": DatasetProfile("av2", _NC),
    "argoverse2": DatasetProfile("av2", _NC),
    "metadrive": DatasetProfile("metadrive", "Apache-2.0 (MetaDrive-generated)"),
}
TYPES = {"VEHICLE": AgentType.VEHICLE, "PEDESTRIAN": AgentType.PEDESTRIAN, "CYCLIST": AgentType.CYCLIST,
         "TRAFFIC_CONE": AgentType.STATIC, "TRAFFIC_BARRIER": AgentType.STATIC, "TRAFFIC_OBJECT": AgentType.STATIC}

TS_TOLERANCE = 0.025  # s, |step - DT| accepted in metadata.ts
DEFAULT_LANE_WIDTH = 3.5  # m, nuScenes lanes without a polygon
LANE_WIDTH_RANGE = (2.0, 6.0)  # m
WAYMO_LANE_WIDTH = 3.7  # m, lanes that name no boundaries (a 12 ft US lane)
HALF_WIDTH_RANGE = (1.0, 2.5)  # m, centreline to one side's boundary
MPH = 0.44704  # m/s
LANE_KINDS = {"LANE_BIKE_LANE": LaneKind.BIKE, "LANE_UNDEFINED": LaneKind.OTHER}
TOPOLOGY_KEYS = ("entry_lanes", "exit_lanes", "left_neighbor", "right_neighbor")
_R, _Y, _G, _U = LightState.RED, LightState.YELLOW, LightState.GREEN, LightState.UNKNOWN
LIGHT_STATES = {
    "LANE_STATE_STOP": _R, "LANE_STATE_ARROW_STOP": _R, "LANE_STATE_FLASHING_STOP": _R,
    "LANE_STATE_CAUTION": _Y, "LANE_STATE_ARROW_CAUTION": _Y, "LANE_STATE_FLASHING_CAUTION": _Y,
    "LANE_STATE_GO": _G, "LANE_STATE_ARROW_GO": _G, "LANE_STATE_UNKNOWN": _U,
    "TRAFFIC_LIGHT_RED": _R, "TRAFFIC_LIGHT_YELLOW": _Y, "TRAFFIC_LIGHT_GREEN": _G, "TRAFFIC_LIGHT_UNKNOWN": _U,
}
WAYMO_LIGHT_CODES = (_U, _R, _Y, _G, _R, _Y, _G, _R, _Y)  # Waymo's TrafficSignalLaneState enum, 0-8
_RESTRICTIVE = (_R, _Y, _G)  # the first known state wins when two signals control one lane
SUCCESSOR_MAX_GAP = 1.5  # m between A's last and B's first point
SUCCESSOR_MAX_HEADING = np.deg2rad(45.0)
NEIGHBOR_MAX_HEADING = np.deg2rad(15.0)
NEIGHBOR_MIN_OVERLAP = 0.6  # fraction of the shorter lane's 1 m samples running beside the other lane
NEIGHBOR_OFFSET_RANGE = (0.5, 1.5)  # median lateral offset / mean lane width
NEIGHBOR_SEARCH = 1.5 * LANE_WIDTH_RANGE[1]  # m, candidate pairs closer than this
_CHORD_PREFILTER = np.deg2rad(60.0)  # side-by-side lanes have near-equal start->end directions


# ---------------------------------------------------------------- raw-dict access with clear errors

def _get(path: Path, d: object, key: str, field: str) -> Any:
    if not isinstance(d, Mapping):
        raise DataError(path, field.rsplit(".", 1)[0], type(d).__name__, "expected a dict")
    if key not in d:
        raise DataError(path, field, None, "missing")
    return d[key]


def _array(path: Path, value: object, field: str, shape: tuple[int | None, ...]) -> NDArray[np.float64]:
    """``value`` as float64 with the given shape (None = any size)."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise DataError(path, field, type(value).__name__, "not a numeric array") from None
    if arr.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, arr.shape)):
        raise DataError(path, field, arr.shape, f"expected shape {tuple('*' if s is None else s for s in shape)}")
    return arr


def _per_step(path: Path, state: object, key: str, field: str, t: int, width: int | None) -> NDArray[np.float64]:
    """A (T,) or (T, width) state array; (T, 1) columns are squeezed."""
    raw = _get(path, state, key, f"{field}.{key}")
    if width is None:
        arr = _array(path, raw, f"{field}.{key}", (t, None) if np.ndim(raw) == 2 else (t,))
        if arr.ndim == 2:
            if arr.shape[1] != 1:
                raise DataError(path, f"{field}.{key}", arr.shape, f"expected shape ({t},) or ({t}, 1)")
            arr = arr[:, 0]
        return arr
    arr = _array(path, raw, f"{field}.{key}", (t, None))
    if arr.shape[1] < width:
        raise DataError(path, f"{field}.{key}", arr.shape, f"expected at least {width} columns")
    return arr[:, :width]


# ---------------------------------------------------------------- tracks

def _track(path: Path, tid: str, raw: object, t: int) -> dict[str, Any]:
    field = f"tracks[{tid}]"
    kind = _get(path, raw, "type", f"{field}.type")
    if not isinstance(kind, str) or kind not in TYPES:
        raise DataError(path, f"{field}.type", kind, f"unknown object type; known: {', '.join(TYPES)}")
    state = _get(path, raw, "state", f"{field}.state")
    f = f"{field}.state"
    pos = _per_step(path, state, "position", f, t, 2)
    vel = _per_step(path, state, "velocity", f, t, 2)
    if isinstance(state, Mapping) and "length" not in state and "size" in state:
        size = _per_step(path, state, "size", f, t, 2)  # MetaDrive 0.3: (length, width, height)
        length, width = size[:, 0].copy(), size[:, 1].copy()
    else:
        length, width = _per_step(path, state, "length", f, t, None), _per_step(path, state, "width", f, t, None)
    row = {"x": pos[:, 0], "y": pos[:, 1], "heading": _per_step(path, state, "heading", f, t, None),
           "vx": vel[:, 0], "vy": vel[:, 1], "length": length, "width": width}
    valid = _per_step(path, state, "valid", f, t, None) > 0.5
    for name, arr in row.items():
        bad = np.flatnonzero(valid & ~np.isfinite(arr))
        if bad.size:
            raise DataError(path, f"{f}.{name}", float(arr[bad[0]]), f"non-finite at valid step {int(bad[0])}")
        arr[~valid] = 0.0
    for name in ("length", "width"):
        bad = np.flatnonzero(valid & (row[name] <= 0))
        if bad.size:
            raise DataError(path, f"{f}.{name}", float(row[name][bad[0]]), f"non-positive at valid step {int(bad[0])}")
    return {"type": TYPES[kind], "valid": valid, **row}


def _tracks(path: Path, raw_tracks: object, t: int, sdc_id: str, swapped_ego_size: bool) -> AgentTracks:
    if not isinstance(raw_tracks, Mapping) or not raw_tracks:
        raise DataError(path, "tracks", type(raw_tracks).__name__, "expected a non-empty dict")
    ids = [str(k) for k in raw_tracks]
    rows = [_track(path, tid, raw, t) for tid, raw in zip(ids, raw_tracks.values())]
    if sdc_id not in ids:
        raise DataError(path, "metadata.sdc_id", sdc_id, "is not a track id")
    ego = rows[ids.index(sdc_id)]
    v = ego["valid"]
    if swapped_ego_size and v.any() and np.median(ego["width"][v]) > np.median(ego["length"][v]):
        ego["length"], ego["width"] = ego["width"], ego["length"]  # ScenarioNet's swapped ego size
    stack = {k: np.stack([r[k] for r in rows]) for k in ("x", "y", "heading", "vx", "vy", "length", "width", "valid")}
    return AgentTracks(ids=np.array(ids, dtype=str), types=np.array([int(r["type"]) for r in rows], np.int8), **stack)


def _timestamps(path: Path, data: object, metadata: object) -> NDArray[np.float64]:
    length = _get(path, data, "length", "length")
    ts = _array(path, _get(path, metadata, "ts", "metadata.ts"), "metadata.ts", (None,))
    if not isinstance(length, int | np.integer) or int(length) != len(ts) or len(ts) < 1:
        raise DataError(path, "length", length, f"does not match len(metadata.ts) = {len(ts)}")
    if not np.isfinite(ts).all():
        raise DataError(path, "metadata.ts", float(ts[~np.isfinite(ts)][0]), "non-finite timestamp")
    if len(ts) > 1:
        dev = np.abs(np.diff(ts) - DT)
        if dev.max() > TS_TOLERANCE:
            k = int(dev.argmax())
            raise DataError(path, "metadata.ts", float(ts[k + 1] - ts[k]),
                            f"step {k} is not {DT} s (+-{TS_TOLERANCE} s)")
    return float(ts[0]) + DT * np.arange(len(ts), dtype=np.float64)  # the nominal 10 Hz grid of the states


# ---------------------------------------------------------------- map

def _polyline(path: Path, value: object, field: str, min_points: int) -> NDArray[np.float64]:
    arr = _array(path, value, field, (None, None))
    if arr.shape[1] < 2:
        raise DataError(path, field, arr.shape, "expected (P, 2) or (P, 3) points")
    pts = dedupe_polyline(arr[:, :2])
    if len(pts) < min_points or not np.isfinite(pts).all():
        raise DataError(path, field, arr.shape, f"needs at least {min_points} distinct finite points")
    return pts


def _lane_width(centre: NDArray[np.float64], polygon: shapely.Polygon | None) -> float:
    if polygon is None or polygon.is_empty:
        return DEFAULT_LANE_WIDTH
    dist = shapely.distance(shapely.points(centre), polygon.exterior)
    return float(np.clip(2.0 * np.median(dist), *LANE_WIDTH_RANGE))


def _offset(centre: NDArray[np.float64], left: float | NDArray[np.float64],
            right: float | NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Left and right boundaries: the centreline shifted along its (vertex-averaged) normals by the
    left and right half widths (scalars or one per point)."""
    tangent = np.gradient(centre, axis=0)
    seg = np.diff(centre, axis=0)
    flat = np.linalg.norm(tangent, axis=1) < 1e-9  # a hairpin vertex: use its outgoing (or last) segment
    tangent[flat] = np.concatenate([seg, seg[-1:]])[flat]
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)  # left of the direction of travel
    lw, rw = np.broadcast_to(left, len(centre))[:, None], np.broadcast_to(right, len(centre))[:, None]
    return centre + lw * normal, centre - rw * normal


def _ring_polygon(ring: NDArray[np.float64]) -> list[shapely.Polygon]:
    poly = shapely.Polygon(ring)
    if not poly.is_valid:
        poly = shapely.make_valid(poly)
    return [g for g in shapely.get_parts(poly) if isinstance(g, shapely.Polygon) and not g.is_empty]


def _is_boundary_ring(fid: str, pts: NDArray[np.float64]) -> bool:
    return fid.startswith("boundary_") and len(pts) >= 3 and bool(np.allclose(pts[0], pts[-1]))


class _RawLane:
    """A lane before topology: centreline, per-side half widths, flags, stored references."""

    def __init__(self, fid: str, centre: NDArray[np.float64], left: float | NDArray[np.float64],
                 right: float | NDArray[np.float64], kind: LaneKind, is_intersection: bool,
                 speed_limit: float = float("nan"), refs: dict[str, list[str]] | None = None) -> None:
        self.id = fid
        self.centre = centre
        self.left, self.right = left, right
        self.width = float(np.mean(left) + np.mean(right))
        self.kind = kind
        self.is_intersection = is_intersection
        self.speed_limit = speed_limit
        self.refs = refs or {}
        self.length = float(np.linalg.norm(np.diff(centre, axis=0), axis=1).sum())
        self.samples = resample_by_spacing(centre, 1.0)
        self.sample_headings = polyline_headings(self.samples)
        chord = centre[-1] - centre[0]
        self.chord_heading = float(np.arctan2(chord[1], chord[0]))


def _successors(lanes: list[_RawLane]) -> list[list[int]]:
    starts = np.array([ln.centre[0] for ln in lanes])
    h_start = np.array([polyline_headings(ln.centre)[0] for ln in lanes])
    h_end = np.array([polyline_headings(ln.centre[-2:])[0] for ln in lanes])
    tree = cKDTree(starts)
    out: list[list[int]] = []
    for i, ln in enumerate(lanes):
        near = tree.query_ball_point(ln.centre[-1], SUCCESSOR_MAX_GAP)
        turn = np.abs(wrap_angle(h_end[i] - h_start[near])) if near else np.zeros(0)
        out.append(sorted(j for j, dh in zip(near, turn) if j != i and dh <= SUCCESSOR_MAX_HEADING))
    return out


def _side_offset(short: _RawLane, long: _RawLane) -> float | None:
    """Median signed offset of ``short`` from ``long`` (+ = left) if they run side by side, else None."""
    if abs(float(wrap_angle(short.chord_heading - long.chord_heading))) > _CHORD_PREFILTER:
        return None  # cheap reject of crossing or opposite lanes before projecting
    s, d, h = project_to_polyline(short.samples, long.centre)
    aligned = (s >= 0.0) & (s <= long.length) & (np.abs(wrap_angle(short.sample_headings - h)) <= NEIGHBOR_MAX_HEADING)
    if aligned.mean() < NEIGHBOR_MIN_OVERLAP:
        return None
    off = float(np.median(d[aligned]))
    mean_width = 0.5 * (short.width + long.width)
    lo, hi = NEIGHBOR_OFFSET_RANGE
    return off if lo * mean_width <= abs(off) <= hi * mean_width else None


def _neighbors(lanes: list[_RawLane]) -> tuple[list[list[int]], list[list[int]]]:
    left: list[list[int]] = [[] for _ in lanes]
    right: list[list[int]] = [[] for _ in lanes]
    lines = [shapely.LineString(ln.centre) for ln in lanes]
    pairs = shapely.STRtree(lines).query(lines, predicate="dwithin", distance=NEIGHBOR_SEARCH)
    for i, j in pairs.T:
        if i >= j:
            continue
        a, b = (int(i), int(j)) if lanes[i].length <= lanes[j].length else (int(j), int(i))
        off = _side_offset(lanes[a], lanes[b])
        if off is None:
            continue
        if off > 0:  # a lies left of b
            left[b].append(a)
            right[a].append(b)
        else:
            right[b].append(a)
            left[a].append(b)
    return [sorted(x) for x in left], [sorted(x) for x in right]


def _stored_topology(raw: list[_RawLane], stubs: Mapping[str, dict[str, list[str]]]) -> tuple[list[list[int]], ...]:
    """Successors, predecessors, left and right neighbours as the file stores them (lanes only); an
    entry or exit reference to a one-point stub continues to the stub's own entries or exits."""
    index = {ln.id: i for i, ln in enumerate(raw)}

    def resolve(refs: list[str], key: str, seen: frozenset[str]) -> list[int]:
        out: list[int] = []
        for r in refs:
            if r in index:
                out.append(index[r])
            elif r in stubs and r not in seen and key in ("exit_lanes", "entry_lanes"):
                out += resolve(stubs[r].get(key, []), key, seen | {r})
        return out

    keys = ("exit_lanes", "entry_lanes", "left_neighbor", "right_neighbor")
    return tuple([list(dict.fromkeys(j for j in resolve(ln.refs.get(key, []), key, frozenset()) if j != i))
                  for i, ln in enumerate(raw)] for key in keys)


def _geometric_topology(raw: list[_RawLane]) -> tuple[list[list[int]], ...]:
    succ = _successors(raw)
    pred: list[list[int]] = [[] for _ in raw]
    for i, js in enumerate(succ):
        for j in js:
            pred[j].append(i)
    left, right = _neighbors(raw)
    return succ, [sorted(p) for p in pred], left, right


CROSS_END_MARGIN = 2.0  # m, a crossing this close to a lane's end is a fork or merge, not a junction


def _crossing_lanes(raw: list[_RawLane], topo: tuple[list[list[int]], ...]) -> set[int]:
    """Lanes whose centreline crosses that of a lane it shares no topology with, away from the ends."""
    succ, pred, left, right = topo
    related = [set(succ[i]) | set(pred[i]) | set(left[i]) | set(right[i]) for i in range(len(raw))]
    lines = [shapely.LineString(ln.centre) for ln in raw]
    ends = [shapely.MultiPoint([ln.centre[0], ln.centre[-1]]) for ln in raw]
    out: set[int] = set()
    for i, j in shapely.STRtree(lines).query(lines, predicate="crosses").T:
        i, j = int(i), int(j)
        if i >= j or j in related[i] or i in related[j] or set(succ[i]) & set(succ[j]) or set(pred[i]) & set(pred[j]):
            continue
        at = lines[i].intersection(lines[j])
        if min(at.distance(ends[i]), at.distance(ends[j])) > CROSS_END_MARGIN:
            out |= {i, j}
    return out


def _build_lanes(raw: list[_RawLane], stored: bool, flagged: bool,
                 stubs: Mapping[str, dict[str, list[str]]]) -> dict[str, Lane]:
    """Lanes with stored (``stored``) or derived topology; ``flagged``: the file marks junction lanes."""
    topo = _stored_topology(raw, stubs) if stored else _geometric_topology(raw)
    succ, pred, left, right = topo
    junction = _crossing_lanes(raw, topo) if stored and not flagged else set()
    lanes: dict[str, Lane] = {}
    for i, ln in enumerate(raw):
        lb, rb = _offset(ln.centre, ln.left, ln.right)
        lanes[ln.id] = Lane(
            id=ln.id, centerline=ln.centre, left_boundary=lb, right_boundary=rb,
            successors=tuple(raw[j].id for j in succ[i]), predecessors=tuple(raw[j].id for j in pred[i]),
            left_neighbors=tuple(raw[j].id for j in left[i]), right_neighbors=tuple(raw[j].id for j in right[i]),
            speed_limit=ln.speed_limit, kind=ln.kind, is_intersection=ln.is_intersection or i in junction,
        )
    return lanes


def _dedupe_mask(pts: NDArray[np.float64]) -> NDArray[np.bool_]:
    """The points ``dedupe_polyline`` keeps (stored index ranges refer to the raw points)."""
    return np.concatenate([[True], np.linalg.norm(np.diff(pts, axis=0), axis=-1) > 1e-6])


def _index(path: Path, value: object, field: str) -> int:
    try:
        return int(value)  # type: ignore[call-overload]
    except (TypeError, ValueError):
        raise DataError(path, field, value, "expected an integer index") from None


def _ref_ids(path: Path, value: object, field: str) -> list[str]:
    """Feature ids of a stored topology list: plain ids, or dicts with a ``feature_id`` (Waymo neighbours)."""
    if value is None:
        return []
    if not isinstance(value, list | tuple | np.ndarray):
        raise DataError(path, field, type(value).__name__, "expected a list of lane ids")
    out = []
    for k, item in enumerate(value):
        ref = _get(path, item, "feature_id", f"{field}[{k}].feature_id") if isinstance(item, Mapping) else item
        if not isinstance(ref, str | int | np.integer):
            raise DataError(path, f"{field}[{k}]", type(ref).__name__, "expected a lane id")
        out.append(str(ref))
    return out


class _Features:
    """The map features of one file, with the boundary polylines its lanes refer to."""

    def __init__(self, path: Path, features: Mapping[Any, Any]) -> None:
        self.path, self.features = path, features
        self._lines: dict[str, tuple[shapely.LineString | None, bool]] = {}

    def line(self, fid: str) -> tuple[shapely.LineString | None, bool]:
        """The boundary feature's polyline (None if it has fewer than 2 points) and whether it is a road edge."""
        if fid not in self._lines:
            feat = self.features.get(fid, self.features.get(int(fid)) if fid.isdigit() else None)
            pts = feat.get("polyline") if isinstance(feat, Mapping) else None
            line = None
            if pts is not None:
                xy = _polyline(self.path, pts, f"map_features[{fid}].polyline", 1)
                line = shapely.LineString(xy) if len(xy) >= 2 else None
            is_edge = isinstance(feat, Mapping) and str(feat.get("type", "")).startswith("ROAD_EDGE")
            self._lines[fid] = (line, is_edge)
        return self._lines[fid]

    def half_widths(self, fid: str, feat: Mapping[str, Any],
                    xy: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Per raw point, the left and right half widths from the named boundaries (see the module doc)."""
        lines, edges = [], []
        for key in ("left_boundaries", "right_boundaries"):
            line, edge = np.full(len(xy), np.nan), np.full(len(xy), np.nan)
            field = f"map_features[{fid}].{key}"
            refs = feat.get(key) or []
            if not isinstance(refs, list | tuple):
                raise DataError(self.path, field, type(refs).__name__, "expected a list of boundaries")
            for k, b in enumerate(refs):
                bid = str(_get(self.path, b, "boundary_feature_id", f"{field}[{k}].boundary_feature_id"))
                a = _index(self.path, _get(self.path, b, "lane_start_index", f"{field}[{k}].lane_start_index"),
                           f"{field}[{k}].lane_start_index")
                e = _index(self.path, _get(self.path, b, "lane_end_index", f"{field}[{k}].lane_end_index"),
                           f"{field}[{k}].lane_end_index")
                geom, is_edge = self.line(bid)
                a, e = max(a, 0), min(e, len(xy) - 1)
                if geom is not None and e >= a:
                    (edge if is_edge else line)[a:e + 1] = shapely.distance(shapely.points(xy[a:e + 1]), geom)
            lines.append(line)
            edges.append(edge)
        both = np.concatenate(lines)
        ref = float(np.nanmedian(both)) if np.isfinite(both).any() else WAYMO_LANE_WIDTH / 2
        sides = []
        for line, edge, other in ((lines[0], edges[0], lines[1]), (lines[1], edges[1], lines[0])):
            cap = np.where(np.isfinite(other), other, ref)  # a curb bounds a lane no wider than its lines do
            sides.append(np.where(np.isfinite(line), line, np.where(np.isfinite(edge), np.minimum(edge, cap), np.nan)))
        out = []
        for side, other in (sides, sides[::-1]):
            if np.isfinite(side).any():
                side = np.where(np.isfinite(side), side, np.nanmedian(side))
            elif np.isfinite(other).any():
                side = np.where(np.isfinite(other), other, np.nanmedian(other))
            else:
                side = np.full(len(xy), WAYMO_LANE_WIDTH / 2)
            out.append(np.clip(side, *HALF_WIDTH_RANGE))
        return out[0], out[1]


def _speed_limit(path: Path, feat: Mapping[str, Any], field: str) -> float:
    for key, scale in (("speed_limit_kmh", 1 / 3.6), ("speed_limit_mph", MPH)):
        if key in feat and feat[key] is not None:
            value = feat[key]
            if not isinstance(value, int | float | np.number) or isinstance(value, bool) or not np.isfinite(value):
                raise DataError(path, f"{field}.{key}", value, "expected a finite number")
            if value < 0:
                raise DataError(path, f"{field}.{key}", value, "negative speed limit")
            return float(value) * scale if value > 0 else float("nan")  # 0: no limit mapped (bike lanes)
    return float("nan")


def _lane_map(path: Path, features: object, profile: DatasetProfile) -> LaneMap:
    if not isinstance(features, Mapping):
        raise DataError(path, "map_features", type(features).__name__, "expected a dict")
    lookup = _Features(path, features)
    stored = any(isinstance(f, Mapping) and str(f.get("type", "")).startswith("LANE_")
                 and any(k in f for k in TOPOLOGY_KEYS) for f in features.values())
    flagged = stored and any(isinstance(f, Mapping) and bool(f.get("interpolating")) for f in features.values())
    raw_lanes: list[_RawLane] = []
    stubs: dict[str, dict[str, list[str]]] = {}  # one-point lanes (Waymo junction stubs): refs only
    crosswalks: list[NDArray[np.float64]] = []
    areas: list[shapely.Polygon] = []
    outline = shapely.Polygon()
    for key, feat in features.items():
        fid, field = str(key), f"map_features[{key}]"
        ftype = _get(path, feat, "type", f"{field}.type")
        if not isinstance(ftype, str):
            raise DataError(path, f"{field}.type", ftype, "expected a string")
        if ftype.startswith("LANE_"):
            if stored and np.ndim(feat.get("polyline")) == 2 and len(feat["polyline"]) == 1:
                stubs[fid] = {k: _ref_ids(path, feat.get(k), f"{field}.{k}") for k in TOPOLOGY_KEYS}
                continue
            raw_lanes.append(_lane(path, lookup, fid, feat, ftype, profile, stored))
            poly = feat.get("polygon")
            areas += [] if poly is None else _ring_polygon(_polyline(path, poly, f"{field}.polygon", 3))
        elif ftype in ("CROSSWALK", "CROSS_WALK", "DRIVEWAY"):
            shape = "polygon" if "polygon" in feat or "polyline" not in feat else "polyline"  # MetaDrive 0.3
            ring = _polyline(path, _get(path, feat, shape, f"{field}.{shape}"), f"{field}.{shape}", 3)
            if ftype == "DRIVEWAY":
                areas += _ring_polygon(ring)
            else:
                crosswalks.append(ring)
        elif ftype.startswith("ROAD_LINE_") and "polyline" in feat:
            pts = _polyline(path, feat["polyline"], f"{field}.polyline", 2)
            if _is_boundary_ring(fid, pts):
                for ring in _ring_polygon(pts):
                    outline = shapely.symmetric_difference(outline, ring)  # even-odd: holes cancel
    areas += [g for g in shapely.get_parts(outline) if isinstance(g, shapely.Polygon) and not g.is_empty]
    return LaneMap(lanes=_build_lanes(raw_lanes, stored, flagged, stubs) if raw_lanes else {},
                   crosswalks=tuple(crosswalks), drivable_areas=tuple(areas))


def _lane(path: Path, lookup: _Features, fid: str, feat: Mapping[str, Any], ftype: str,
          profile: DatasetProfile, stored: bool) -> _RawLane:
    field = f"map_features[{fid}]"
    arr = _array(path, _get(path, feat, "polyline", f"{field}.polyline"), f"{field}.polyline", (None, None))
    if arr.shape[1] < 2:
        raise DataError(path, f"{field}.polyline", arr.shape, "expected (P, 2) or (P, 3) points")
    xy = arr[:, :2]
    keep = _dedupe_mask(xy) if len(xy) else np.zeros(0, bool)
    centre = xy[keep]
    if len(centre) < 2 or not np.isfinite(centre).all():
        raise DataError(path, f"{field}.polyline", arr.shape, "needs at least 2 distinct finite points")
    if float(np.abs(centre).max()) > MAX_COORDINATE:
        raise DataError(path, f"{field}.polyline", float(np.abs(centre).max()),
                        f"a coordinate beyond {MAX_COORDINATE:g} m")
    kind = LANE_KINDS.get(ftype, LaneKind.VEHICLE)
    speed = _speed_limit(path, feat, field) if profile.speed_limits else float("nan")
    poly = feat.get("polygon")
    if poly is not None or not ("left_boundaries" in feat or "right_boundaries" in feat):
        parts = [] if poly is None else _ring_polygon(_polyline(path, poly, f"{field}.polygon", 3))
        polygon = max(parts, key=lambda p: p.area) if parts else None
        half = 0.5 * _lane_width(centre, polygon)
        left: float | NDArray[np.float64] = half
        right: float | NDArray[np.float64] = half
        junction = ftype == "LANE_SURFACE_UNSTRUCTURE" or polygon is None
    else:
        lw, rw = lookup.half_widths(fid, feat, xy)
        left, right = lw[keep], rw[keep]
        junction = False
    if stored:
        junction = bool(feat.get("interpolating", False))
    refs = {k: _ref_ids(path, feat.get(k), f"{field}.{k}") for k in TOPOLOGY_KEYS} if stored else None
    try:
        return _RawLane(fid, centre, left, right, kind, junction, speed, refs)
    except PolylineSizeError as exc:  # e.g. a 2-point lane 1e9 m long: too many 1 m samples
        raise DataError(path, f"{field}.polyline", exc.value, exc.reason) from None


# ---------------------------------------------------------------- traffic lights

def _light_codes(path: Path, raw: object, field: str, t: int) -> NDArray[np.int8]:
    """Per-step LightState codes from state strings (or None) or Waymo's integer enum."""
    if isinstance(raw, np.ndarray) and raw.dtype.kind in "iu":
        codes = raw.astype(np.int64)
        if codes.shape != (t,):
            raise DataError(path, field, codes.shape, f"expected shape ({t},)")
        bad = np.flatnonzero((codes < 0) | (codes >= len(WAYMO_LIGHT_CODES)))
        if bad.size:
            raise DataError(path, field, int(codes[bad[0]]), "unknown Waymo lane state code")
        return np.array(WAYMO_LIGHT_CODES, np.int8)[codes]
    if not isinstance(raw, list | tuple | np.ndarray) or len(raw) != t:
        raise DataError(path, field, type(raw).__name__, f"expected {t} per-step states")
    out = np.full(t, int(_U), np.int8)
    for k, state in enumerate(raw):
        if state is None:
            continue
        if str(state) not in LIGHT_STATES:
            raise DataError(path, f"{field}[{k}]", state, f"unknown light state; known: {', '.join(LIGHT_STATES)}")
        out[k] = LIGHT_STATES[str(state)]
    return out


def _signal_lane(path: Path, key: str, signal: Mapping[str, Any], state: object, field: str) -> str:
    if signal.get("lane") is not None:
        return str(signal["lane"])
    per_step = state.get("lane") if isinstance(state, Mapping) else None
    if per_step is not None:  # MetaDrive 0.3: the lane per step, 0 where the step has no state
        lanes = {str(int(v)) for v in np.asarray(per_step).ravel() if int(v) != 0}
        if lanes - {key}:
            raise DataError(path, f"{field}.state.lane", sorted(lanes), f"expected the signal's own lane {key}")
    return key


def _traffic_lights(path: Path, raw: object, lanes: Mapping[str, Lane], t: int) -> TrafficLights:
    if raw is None or (isinstance(raw, Mapping) and not raw):
        return TrafficLights()
    if not isinstance(raw, Mapping):
        raise DataError(path, "dynamic_map_states", type(raw).__name__, "expected a dict")
    rows: dict[str, NDArray[np.int8]] = {}
    for key, signal in raw.items():
        field = f"dynamic_map_states[{key}]"
        state = _get(path, signal, "state", f"{field}.state")
        codes = _light_codes(path, _get(path, state, "object_state", f"{field}.state.object_state"),
                             f"{field}.state.object_state", t)
        lane = _signal_lane(path, str(key), signal, state, field)
        if lane not in lanes:
            continue  # a signal on a lane outside the map
        if lane in rows:
            prev = rows[lane]
            rank = {int(s): r for r, s in enumerate(_RESTRICTIVE)}
            take = np.array([rank.get(int(c), 9) < rank.get(int(p), 9) for c, p in zip(codes, prev)])
            codes = np.where(take, codes, prev).astype(np.int8)
        rows[lane] = codes
    if not rows:
        return TrafficLights()
    ids = tuple(rows)
    return TrafficLights(lane_ids=ids, states=np.stack([rows[i] for i in ids]))


# ---------------------------------------------------------------- recordings

def find_recordings(path: Path) -> list[Path]:
    """Every ``sd_*.pkl`` under ``path`` (or ``path`` itself when it is one)."""
    path = Path(path)
    if path.is_file():
        return [path] if path.match("sd_*.pkl") else []
    return sorted(path.rglob("sd_*.pkl"))


def load_recording(path: Path) -> Scenario:
    """One ScenarioNet pickle as a validated Scenario (``current_step`` 0, no route)."""
    path = Path(path)
    data = safe_load(path)
    if not isinstance(data, Mapping):
        raise DataError(path, "pickle", type(data).__name__, "top level is not a dict")
    metadata = _get(path, data, "metadata", "metadata")
    dataset = _get(path, metadata, "dataset", "metadata.dataset")
    if not isinstance(dataset, str) or dataset not in DATASETS:
        raise DataError(path, "metadata.dataset", dataset, f"unknown ScenarioNet dataset; known: {', '.join(DATASETS)}")
    profile = DATASETS[dataset]
    ts = _timestamps(path, data, metadata)
    sdc_id = str(_get(path, metadata, "sdc_id", "metadata.sdc_id"))
    tracks = _tracks(path, _get(path, data, "tracks", "tracks"), len(ts), sdc_id, profile.swapped_ego_size)
    scene = str(_get(path, data, "id", "id"))
    lane_map = _lane_map(path, _get(path, data, "map_features", "map_features"), profile)
    scenario = Scenario(
        id=scene,
        timestamps=ts,
        tracks=tracks,
        map=lane_map,
        metadata=Metadata(source=profile.source, recording=scene, location=str(metadata.get("map", "")),
                          start_time=str(metadata.get("date", "")), licence=profile.licence),
        traffic_lights=_traffic_lights(path, data.get("dynamic_map_states"), lane_map.lanes, len(ts)),
        ego_id=sdc_id,
    )
    try:
        return scenario.validate()
    except DataValidationError as e:
        raise DataError(path, "scenario", scene, str(e)) from None
