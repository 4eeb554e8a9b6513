"""Argoverse 2 map archive (``log_map_archive_*.json``) -> LaneMap, shared by both AV2 loaders.

The archive is a local crop of the city map: ``lane_segments`` (id -> segment with left/right lane
boundaries, an optional stored ``centerline``, ``successors``/``predecessors``, ``left_neighbor_id``/
``right_neighbor_id``, ``is_intersection``, ``lane_type``), ``pedestrian_crossings`` (two edges each)
and ``drivable_areas`` (one boundary ring each). Points are ``{"x", "y", "z"}`` dicts in city metres;
z is dropped.

- Centreline: the stored one where present (motion-forecasting archives), else the midline of the
  two boundaries (sensor archives): both resampled by arc length to the same number of points
  (the larger of their two counts) and averaged.
- Speed limit: NaN (AV2 maps have none).
- References to segments outside the crop are dropped and counted in ``AV2Map.dropped_references``
  (the archives are cut at the crop edge, so that is not an error). A reference that is not an
  integer id is malformed and raises DataError.
"""

from __future__ import annotations

import json
import logging
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import shapely
from numpy.typing import NDArray
from shapely.errors import GEOSException

from diffplan.errors import DataError
from diffplan.geometry import PolylineSizeError, resample_polyline
from diffplan.scenario.datatypes import MAX_COORDINATE, Lane, LaneKind, LaneMap

log = logging.getLogger(__name__)

MAP_GLOB = "log_map_archive_*.json"
LANE_KINDS = {"VEHICLE": LaneKind.VEHICLE, "BIKE": LaneKind.BIKE, "BUS": LaneKind.BUS}
#: a lane key that is an integer id: ASCII digits only (str.isdigit also accepts "²", which int() refuses)
_INT_KEY = re.compile(r"-?[0-9]{1,30}")


@dataclass(frozen=True)
class AV2Map:
    """A parsed archive: the lane map and how many out-of-crop references were dropped."""

    lane_map: LaneMap
    dropped_references: int


def find_map_file(folder: Path) -> Path:
    """The one map archive in ``folder`` or ``folder/map`` (the AV2 sensor layout)."""
    found = sorted(folder.glob(MAP_GLOB)) + sorted(folder.glob("map/" + MAP_GLOB))
    if len(found) != 1:
        raise DataError(folder, "map", [p.name for p in found], f"expected exactly one {MAP_GLOB}")
    return found[0]


def _read_json(path: Path) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except OSError as e:
        raise DataError(path, "file", str(path), f"cannot read: {e.strerror or e}") from None
    except UnicodeDecodeError as e:
        raise DataError(path, "json", e.start, "not UTF-8 text") from None
    except json.JSONDecodeError as e:
        raise DataError(path, "json", f"line {e.lineno} column {e.colno}",
                        f"invalid or truncated JSON: {e.msg}") from None
    except RecursionError:
        raise DataError(path, "json", "nesting", "nested too deeply to be a map archive") from None
    except ValueError as e:  # e.g. an integer beyond Python's int max str digits
        raise DataError(path, "json", None, f"unreadable value: {' '.join(str(e).split())[:120]}") from None
    if not isinstance(data, dict):
        raise DataError(path, "json", type(data).__name__, "top level is not an object")
    return data


def _section(path: Path, data: dict[str, Any], name: str) -> dict[str, Any]:
    sec = data.get(name)
    if not isinstance(sec, dict):
        raise DataError(path, name, None if sec is None else type(sec).__name__, "missing or not an object")
    return sec


def _is_int(v: object) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _points(path: Path, field: str, value: object, min_points: int = 2) -> NDArray[np.float64]:
    """(P, 2) array from a list of {"x", "y", ...} dicts."""
    if not isinstance(value, list) or len(value) < min_points:
        raise DataError(path, field, None if value is None else f"{type(value).__name__}",
                        f"expected a list of at least {min_points} points")
    out = np.empty((len(value), 2))
    for i, p in enumerate(value):
        if not isinstance(p, dict):
            raise DataError(path, f"{field}[{i}]", p, "point is not an object with x, y")
        for j, axis in enumerate(("x", "y")):
            c = p.get(axis)
            if not isinstance(c, int | float) or isinstance(c, bool) or not math.isfinite(c):
                raise DataError(path, f"{field}[{i}].{axis}", c, "not a finite number")
            if abs(c) > MAX_COORDINATE:
                raise DataError(path, f"{field}[{i}].{axis}", c, f"beyond the plausible {MAX_COORDINATE:g} m")
            out[i, j] = c
    return out


def midline(left: NDArray[np.float64], right: NDArray[np.float64]) -> NDArray[np.float64]:
    """Average of the two boundaries after resampling both to the same count by arc length."""
    n = max(len(left), len(right), 2)
    return 0.5 * (resample_polyline(left, n) + resample_polyline(right, n))


def _ref_list(path: Path, field: str, value: object) -> list[int]:
    if not isinstance(value, list) or not all(_is_int(v) for v in value):
        raise DataError(path, field, value, "expected a list of integer lane ids")
    return list(value)


def _neighbor(path: Path, field: str, value: object) -> list[int]:
    if value is None:
        return []
    if not _is_int(value):
        raise DataError(path, field, value, "expected an integer lane id or null")
    return [int(value)]  # type: ignore[call-overload]


def _parse_lane(path: Path, key: str, seg: object, known: set[int]) -> tuple[Lane, int]:
    """One lane segment and the number of its references that leave the crop."""
    f = f"lane_segments[{key}]"
    if not isinstance(seg, dict):
        raise DataError(path, f, type(seg).__name__, "segment is not an object")
    lid = seg.get("id")
    if not _is_int(lid) or str(lid) != key:
        raise DataError(path, f"{f}.id", lid, f"id must be the integer matching its key {key!r}")
    left = _points(path, f"{f}.left_lane_boundary", seg.get("left_lane_boundary"))
    right = _points(path, f"{f}.right_lane_boundary", seg.get("right_lane_boundary"))
    stored = seg.get("centerline")
    try:
        centre = midline(left, right) if stored is None else _points(path, f"{f}.centerline", stored)
    except PolylineSizeError as e:
        raise DataError(path, f"{f}.left_lane_boundary", e.value, e.reason) from None
    kind = LANE_KINDS.get(seg.get("lane_type"))  # type: ignore[arg-type]
    if kind is None:
        raise DataError(path, f"{f}.lane_type", seg.get("lane_type"), f"expected one of {sorted(LANE_KINDS)}")
    inter = seg.get("is_intersection")
    if not isinstance(inter, bool):
        raise DataError(path, f"{f}.is_intersection", inter, "expected true or false")
    refs = {
        "successors": _ref_list(path, f"{f}.successors", seg.get("successors", [])),
        "predecessors": _ref_list(path, f"{f}.predecessors", seg.get("predecessors", [])),
        "left_neighbors": _neighbor(path, f"{f}.left_neighbor_id", seg.get("left_neighbor_id")),
        "right_neighbors": _neighbor(path, f"{f}.right_neighbor_id", seg.get("right_neighbor_id")),
    }
    kept = {rel: tuple(str(i) for i in ids if i in known) for rel, ids in refs.items()}
    dropped = sum(len(ids) for ids in refs.values()) - sum(len(ids) for ids in kept.values())
    lane = Lane(id=key, centerline=centre, left_boundary=left, right_boundary=right,
                successors=kept["successors"], predecessors=kept["predecessors"],
                left_neighbors=kept["left_neighbors"], right_neighbors=kept["right_neighbors"],
                kind=kind, is_intersection=inter)
    return lane, dropped


def _crosswalk(path: Path, key: str, item: object) -> NDArray[np.float64]:
    """Polygon ring from the two edges; the second is reversed when both run the same way."""
    f = f"pedestrian_crossings[{key}]"
    if not isinstance(item, dict):
        raise DataError(path, f, type(item).__name__, "crossing is not an object")
    e1 = _points(path, f"{f}.edge1", item.get("edge1"))
    e2 = _points(path, f"{f}.edge2", item.get("edge2"))
    same_way = float(np.dot(e1[-1] - e1[0], e2[-1] - e2[0])) >= 0.0
    return np.concatenate([e1, e2[::-1] if same_way else e2])


def _drivable(path: Path, key: str, item: object) -> list[shapely.Polygon]:
    f = f"drivable_areas[{key}]"
    if not isinstance(item, dict):
        raise DataError(path, f, type(item).__name__, "area is not an object")
    ring = _points(path, f"{f}.area_boundary", item.get("area_boundary"), min_points=3)
    try:
        poly = shapely.Polygon(ring)
        if poly.is_valid:
            return [poly]
        fixed = shapely.make_valid(poly)
    except (GEOSException, ValueError) as e:
        raise DataError(path, f"{f}.area_boundary", len(ring), f"not a polygon ring: {e}") from None
    return [g for g in shapely.get_parts(fixed) if isinstance(g, shapely.Polygon) and not g.is_empty]


def load_map(path: Path) -> AV2Map:
    """Parse one map archive; DataError names the file, field and value of anything malformed."""
    path = Path(path)
    data = _read_json(path)
    segments = _section(path, data, "lane_segments")
    known = {int(k) for k in segments if _INT_KEY.fullmatch(k)}
    lanes: dict[str, Lane] = {}
    dropped = 0
    for key, seg in segments.items():
        lane, n = _parse_lane(path, key, seg, known)
        lanes[key] = lane
        dropped += n
    crossings = data.get("pedestrian_crossings", {})
    areas = data.get("drivable_areas", {})
    for name, sec in (("pedestrian_crossings", crossings), ("drivable_areas", areas)):
        if not isinstance(sec, dict):
            raise DataError(path, name, type(sec).__name__, "not an object")
    lane_map = LaneMap(
        lanes=lanes,
        crosswalks=tuple(_crosswalk(path, k, v) for k, v in crossings.items()),
        drivable_areas=tuple(p for k, v in areas.items() for p in _drivable(path, k, v)),
    )
    if dropped:
        log.debug("%s: dropped %d lane references outside the map crop", path.name, dropped)
    return AV2Map(lane_map=lane_map, dropped_references=dropped)
