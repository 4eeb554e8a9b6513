"""ScenarioNet scenario pickles of nuScenes (format ``nuscenes``), read through the restricted unpickler.

One ``sd_*.pkl`` is one nuScenes scene: a dict with ``id``, ``length``, ``metadata`` (``sdc_id``,
``ts``, ``dataset``, ``map``, ``date``, ...), ``tracks`` (id -> {type, state, metadata}),
``map_features`` (id -> {type, polyline / polygon}) and ``dynamic_map_states`` (empty: nuScenes
has no traffic-light states). Coordinates are metres in a frame centred on the ego's first pose.

Tracks: VEHICLE, PEDESTRIAN, CYCLIST keep their type; TRAFFIC_CONE, TRAFFIC_BARRIER, TRAFFIC_OBJECT
-> STATIC; any other type is a DataError. ScenarioNet's nuScenes converter writes the ego's size
(Renault Zoe, 4.08 x 1.73 m) with length and width swapped, so the ego's are swapped back when its
width exceeds its length. The ego position is the nuScenes ego pose (rear axle), as ScenarioNet
stores it.

Map:

- Every ``LANE_*`` feature is a lane; its ``polyline`` is the centreline. Width: twice the median
  distance from the centreline points to the lane polygon's outline, clipped to ``LANE_WIDTH_RANGE``
  (nuScenes lane polygons often flare at merges); lanes without a polygon get
  ``DEFAULT_LANE_WIDTH``. Boundaries are the centreline offset by half the width each side.
- Topology is not stored, so it is derived geometrically: A -> B when A's last point is within
  ``SUCCESSOR_MAX_GAP`` of B's first point and their end/start headings differ by at most
  ``SUCCESSOR_MAX_HEADING``. Left/right neighbours: lanes whose headings agree within
  ``NEIGHBOR_MAX_HEADING`` along at least ``NEIGHBOR_MIN_OVERLAP`` of the shorter lane, at a median
  lateral offset between ``NEIGHBOR_OFFSET_RANGE`` times their mean width; the side is the sign of
  that offset relative to the direction of travel (so left-hand traffic needs no special case).
- ``is_intersection``: ``LANE_SURFACE_UNSTRUCTURE`` lanes, and lanes without a polygon: the
  converter writes nuScenes lane connectors (the lanes through junctions) without one and ordinary
  lanes with their lane polygon.
- Speed limit: NaN. nuScenes maps have none; the ``speed_limit_kmh`` = 100 ScenarioNet puts on
  lane connectors is a converter constant, not map data.
- ``CROSSWALK`` polygons -> crosswalks. Drivable areas: every lane polygon, ``DRIVEWAY`` polygons, and
  the nuScenes drivable area rebuilt from the converter's closed ``boundary_*`` outline rings (outer
  rings and holes, filled even-odd). Road lines and edges are not lanes.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import shapely
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from diffplan.errors import DataError
from diffplan.geometry import dedupe_polyline, polyline_headings, project_to_polyline, resample_by_spacing, wrap_angle
from diffplan.scenario.datatypes import (
    DT,
    AgentTracks,
    AgentType,
    DataValidationError,
    Lane,
    LaneKind,
    LaneMap,
    Metadata,
    Scenario,
)
from diffplan.scenario.loaders.safe_pickle import safe_load

SOURCE = "nuscenes"
LICENCE = "CC BY-NC-SA 4.0"
TYPES = {"VEHICLE": AgentType.VEHICLE, "PEDESTRIAN": AgentType.PEDESTRIAN, "CYCLIST": AgentType.CYCLIST,
         "TRAFFIC_CONE": AgentType.STATIC, "TRAFFIC_BARRIER": AgentType.STATIC, "TRAFFIC_OBJECT": AgentType.STATIC}

DEFAULT_LANE_WIDTH = 3.5  # m, lanes without a polygon
LANE_WIDTH_RANGE = (2.0, 6.0)  # m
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
    row = {"x": pos[:, 0], "y": pos[:, 1], "heading": _per_step(path, state, "heading", f, t, None),
           "vx": vel[:, 0], "vy": vel[:, 1], "length": _per_step(path, state, "length", f, t, None),
           "width": _per_step(path, state, "width", f, t, None)}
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


def _tracks(path: Path, raw_tracks: object, t: int, sdc_id: str) -> AgentTracks:
    if not isinstance(raw_tracks, Mapping) or not raw_tracks:
        raise DataError(path, "tracks", type(raw_tracks).__name__, "expected a non-empty dict")
    ids = [str(k) for k in raw_tracks]
    rows = [_track(path, tid, raw, t) for tid, raw in zip(ids, raw_tracks.values())]
    if sdc_id not in ids:
        raise DataError(path, "metadata.sdc_id", sdc_id, "is not a track id")
    ego = rows[ids.index(sdc_id)]
    v = ego["valid"]
    if v.any() and np.median(ego["width"][v]) > np.median(ego["length"][v]):
        ego["length"], ego["width"] = ego["width"], ego["length"]  # ScenarioNet's swapped ego size
    stack = {k: np.stack([r[k] for r in rows]) for k in ("x", "y", "heading", "vx", "vy", "length", "width", "valid")}
    return AgentTracks(ids=np.array(ids, dtype=str), types=np.array([int(r["type"]) for r in rows], np.int8), **stack)


def _timestamps(path: Path, data: object, metadata: object) -> NDArray[np.float64]:
    length = _get(path, data, "length", "length")
    ts = _array(path, _get(path, metadata, "ts", "metadata.ts"), "metadata.ts", (None,))
    if not isinstance(length, int | np.integer) or int(length) != len(ts) or len(ts) < 1:
        raise DataError(path, "length", length, f"does not match len(metadata.ts) = {len(ts)}")
    if len(ts) > 1 and not np.allclose(np.diff(ts), DT, atol=1e-3):
        raise DataError(path, "metadata.ts", float(np.diff(ts).max()), f"steps are not {DT} s")
    return ts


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


def _offset(centre: NDArray[np.float64], half_width: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Left and right boundaries: the centreline shifted along its (vertex-averaged) normals."""
    tangent = np.gradient(centre, axis=0)
    seg = np.diff(centre, axis=0)
    flat = np.linalg.norm(tangent, axis=1) < 1e-9  # a hairpin vertex: use its outgoing (or last) segment
    tangent[flat] = np.concatenate([seg, seg[-1:]])[flat]
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)  # left of the direction of travel
    return centre + half_width * normal, centre - half_width * normal


def _ring_polygon(ring: NDArray[np.float64]) -> list[shapely.Polygon]:
    poly = shapely.Polygon(ring)
    if not poly.is_valid:
        poly = shapely.make_valid(poly)
    return [g for g in shapely.get_parts(poly) if isinstance(g, shapely.Polygon) and not g.is_empty]


def _is_boundary_ring(fid: str, pts: NDArray[np.float64]) -> bool:
    return fid.startswith("boundary_") and len(pts) >= 3 and bool(np.allclose(pts[0], pts[-1]))


class _RawLane:
    """A lane before topology: centreline, width, flags."""

    def __init__(self, fid: str, centre: NDArray[np.float64], polygon: shapely.Polygon | None, ftype: str) -> None:
        self.id = fid
        self.centre = centre
        self.polygon = polygon
        self.width = _lane_width(centre, polygon)
        self.kind = LaneKind.BIKE if ftype == "LANE_BIKE_LANE" else LaneKind.VEHICLE
        self.is_intersection = ftype == "LANE_SURFACE_UNSTRUCTURE" or polygon is None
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


def _build_lanes(raw: list[_RawLane]) -> dict[str, Lane]:
    succ = _successors(raw)
    pred: list[list[int]] = [[] for _ in raw]
    for i, js in enumerate(succ):
        for j in js:
            pred[j].append(i)
    left, right = _neighbors(raw)
    lanes: dict[str, Lane] = {}
    for i, ln in enumerate(raw):
        lb, rb = _offset(ln.centre, 0.5 * ln.width)
        lanes[ln.id] = Lane(
            id=ln.id, centerline=ln.centre, left_boundary=lb, right_boundary=rb,
            successors=tuple(raw[j].id for j in succ[i]), predecessors=tuple(raw[j].id for j in sorted(pred[i])),
            left_neighbors=tuple(raw[j].id for j in left[i]), right_neighbors=tuple(raw[j].id for j in right[i]),
            kind=ln.kind, is_intersection=ln.is_intersection,
        )
    return lanes


def _lane_map(path: Path, features: object) -> LaneMap:
    if not isinstance(features, Mapping):
        raise DataError(path, "map_features", type(features).__name__, "expected a dict")
    raw_lanes: list[_RawLane] = []
    crosswalks: list[NDArray[np.float64]] = []
    areas: list[shapely.Polygon] = []
    outline = shapely.Polygon()
    for key, feat in features.items():
        fid, field = str(key), f"map_features[{key}]"
        ftype = _get(path, feat, "type", f"{field}.type")
        if not isinstance(ftype, str):
            raise DataError(path, f"{field}.type", ftype, "expected a string")
        if ftype.startswith("LANE_"):
            centre = _polyline(path, _get(path, feat, "polyline", f"{field}.polyline"), f"{field}.polyline", 2)
            poly = feat.get("polygon")
            parts = [] if poly is None else _ring_polygon(_polyline(path, poly, f"{field}.polygon", 3))
            polygon = max(parts, key=lambda p: p.area) if parts else None
            raw_lanes.append(_RawLane(fid, centre, polygon, ftype))
            areas += parts
        elif ftype in ("CROSSWALK", "DRIVEWAY"):
            ring = _polyline(path, _get(path, feat, "polygon", f"{field}.polygon"), f"{field}.polygon", 3)
            if ftype == "CROSSWALK":
                crosswalks.append(ring)
            else:
                areas += _ring_polygon(ring)
        elif ftype.startswith("ROAD_LINE_") and "polyline" in feat:
            pts = _polyline(path, feat["polyline"], f"{field}.polyline", 2)
            if _is_boundary_ring(fid, pts):
                for ring in _ring_polygon(pts):
                    outline = shapely.symmetric_difference(outline, ring)  # even-odd: holes cancel
    areas += [g for g in shapely.get_parts(outline) if isinstance(g, shapely.Polygon) and not g.is_empty]
    return LaneMap(lanes=_build_lanes(raw_lanes) if raw_lanes else {}, crosswalks=tuple(crosswalks),
                   drivable_areas=tuple(areas))


# ---------------------------------------------------------------- recordings

def find_recordings(path: Path) -> list[Path]:
    """Every ``sd_*.pkl`` under ``path`` (or ``path`` itself when it is one)."""
    path = Path(path)
    if path.is_file():
        return [path] if path.match("sd_*.pkl") else []
    return sorted(path.rglob("sd_*.pkl"))


def load_recording(path: Path) -> Scenario:
    """One ScenarioNet nuScenes pickle as a validated Scenario (``current_step`` 0, no route)."""
    path = Path(path)
    data = safe_load(path)
    if not isinstance(data, Mapping):
        raise DataError(path, "pickle", type(data).__name__, "top level is not a dict")
    metadata = _get(path, data, "metadata", "metadata")
    dataset = _get(path, metadata, "dataset", "metadata.dataset")
    if dataset != "nuscenes":
        raise DataError(path, "metadata.dataset", dataset, "this loader reads ScenarioNet nuScenes scenarios only")
    ts = _timestamps(path, data, metadata)
    sdc_id = str(_get(path, metadata, "sdc_id", "metadata.sdc_id"))
    tracks = _tracks(path, _get(path, data, "tracks", "tracks"), len(ts), sdc_id)
    scene = str(_get(path, data, "id", "id"))
    scenario = Scenario(
        id=scene,
        timestamps=ts,
        tracks=tracks,
        map=_lane_map(path, _get(path, data, "map_features", "map_features")),
        metadata=Metadata(source=SOURCE, recording=scene, location=str(metadata.get("map", "")),
                          start_time=str(metadata.get("date", "")), licence=LICENCE),
        ego_id=sdc_id,
    )
    try:
        return scenario.validate()
    except DataValidationError as e:
        raise DataError(path, "scenario", scene, str(e)) from None
