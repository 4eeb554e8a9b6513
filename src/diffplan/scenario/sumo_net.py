"""SUMO ``.net.xml`` -> :class:`~diffplan.scenario.datatypes.LaneMap`.

Every SUMO lane that a road vehicle or a bicycle may use becomes one Lane with the SUMO lane id;
internal (junction) lanes become intersection lanes that sit between the incoming and outgoing
normal lanes (lane -> via lane -> ... -> next lane). Pedestrian-only lanes, walking areas and rail
lanes are left out; pedestrian crossings become crosswalk polygons and junction shapes become
drivable-area polygons.
"""

from __future__ import annotations

import xml.sax
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import shapely
from numpy.typing import NDArray

from diffplan.errors import DataError
from diffplan.geometry import dedupe_polyline
from diffplan.scenario.datatypes import DataValidationError, Lane, LaneKind, LaneMap

#: vehicle classes that drive on roads with an engine (SUMO's SUMOVehicleClass names)
MOTOR_CLASSES = frozenset({
    "passenger", "hov", "taxi", "bus", "coach", "delivery", "truck", "trailer", "motorcycle", "moped",
    "evehicle", "private", "emergency", "authority", "army", "vip",
})
_BUS_CLASSES = frozenset({"bus", "coach"})
#: a vertex offset is at most this many half-widths long, so hairpin vertices do not spike
_MITER_LIMIT = 3.0


def lane_kind(allowed: Iterable[str]) -> LaneKind | None:
    """The LaneKind of a lane open to ``allowed`` vehicle classes, or None if no road vehicle may use it."""
    allowed = frozenset(allowed)
    motor = allowed & MOTOR_CLASSES
    if not motor:
        return LaneKind.BIKE if "bicycle" in allowed else None
    if "passenger" not in motor and motor & _BUS_CLASSES:
        return LaneKind.BUS
    return LaneKind.VEHICLE


def offset_polyline(polyline: NDArray[np.float64], distance: float) -> NDArray[np.float64]:
    """The polyline (P >= 2 distinct points, 2) shifted sideways, positive = left of the travel direction.

    A miter offset: each vertex moves along the bisector of its two segment normals, far enough that
    both adjacent segments end up exactly ``distance`` away (limited at very sharp vertices), so the
    result keeps one point per centreline point.
    """
    d = np.diff(polyline, axis=0)
    t = d / np.linalg.norm(d, axis=1, keepdims=True)
    normals = np.stack([-t[:, 1], t[:, 0]], axis=1)  # (P-1, 2), +90 deg from travel
    vertex = np.concatenate([normals[:1], normals[:-1] + normals[1:], normals[-1:]])
    norm = np.linalg.norm(vertex, axis=1, keepdims=True)
    # a U-turn vertex has opposite normals that cancel: fall back to the incoming segment's normal
    bisector = np.where(norm > 1e-9, vertex / np.maximum(norm, 1e-12), np.concatenate([normals[:1], normals]))
    seg_normal = np.concatenate([normals[:1], normals])
    cos_half = np.maximum(np.einsum("ij,ij->i", bisector, seg_normal), 1.0 / _MITER_LIMIT)
    return polyline + bisector * (distance / cos_half)[:, None]


def read_net(net_file: Path) -> Any:
    """The sumolib Net of a network file, with internal lanes (DataError if missing or unreadable)."""
    import sumolib

    net_file = Path(net_file)
    if not net_file.is_file():
        raise DataError(net_file, "file", str(net_file), "SUMO network file does not exist")
    try:
        return sumolib.net.readNet(str(net_file), withInternal=True, withPedestrianConnections=False)
    # sumolib parses with lxml when present (its XMLSyntaxError is a SyntaxError), else with xml.sax
    except (SyntaxError, xml.sax.SAXException, OSError, EOFError, KeyError, ValueError, IndexError,
            AttributeError, TypeError) as exc:
        raise DataError(net_file, "net", net_file.name, f"not a readable SUMO network ({exc})") from None


def _shape(lane: Any) -> NDArray[np.float64]:
    return dedupe_polyline(np.asarray([p[:2] for p in lane.getShape()], dtype=np.float64))


def _road_lanes(net: Any) -> dict[str, tuple[Any, LaneKind, NDArray[np.float64]]]:
    """id -> (sumolib lane, kind, centreline) for the normal and internal lanes road vehicles may use."""
    kept = {}
    for edge in net.getEdges(withInternal=True):
        if edge.getFunction() not in ("", "internal"):
            continue
        for lane in edge.getLanes():
            kind = lane_kind(lane.getPermissions())
            if kind is not None:
                kept[lane.getID()] = (lane, kind, _shape(lane))
    return kept


def _direct_successors(lane: Any) -> list[str]:
    """Where the lane's connections lead: the via (internal) lane if there is one, else the target lane."""
    out = []
    for conn in lane.getOutgoing():
        nxt = conn.getViaLaneID() or conn.getToLane().getID()
        if nxt not in out:
            out.append(nxt)
    return out


def _topology(kept: Mapping[str, tuple[Any, LaneKind, NDArray[np.float64]]],
              degenerate: set[str]) -> dict[str, list[str]]:
    """Successors of every lane in the map.

    Lanes whose shape has fewer than two distinct points cannot be a Lane; the graph is bridged across
    them (their predecessors lead straight to their successors) so that connectivity survives.
    """
    direct = {lid: [s for s in _direct_successors(lane) if s in kept] for lid, (lane, _, _) in kept.items()}

    def resolve(lid: str, seen: frozenset[str]) -> list[str]:
        out: list[str] = []
        for s in direct[lid]:
            if s not in degenerate:
                nxt = [s]
            elif s in seen:  # a loop of degenerate lanes leads nowhere
                nxt = []
            else:
                nxt = resolve(s, seen | {s})
            out += [n for n in nxt if n not in out]
        return out

    return {lid: resolve(lid, frozenset({lid})) for lid in kept if lid not in degenerate}


def _neighbours(lane: Any, usable: Mapping[str, Any]) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """(left, right): the lanes of the same edge with index +1 / -1 (SUMO index 0 is the rightmost)."""
    by_index: dict[int, str] = {other.getIndex(): other.getID() for other in lane.getEdge().getLanes()}
    i = lane.getIndex()

    def usable_at(j: int) -> tuple[str, ...]:
        return (by_index[j],) if j in by_index and by_index[j] in usable else ()

    return usable_at(i + 1), usable_at(i - 1)


def _polygon_parts(geom: shapely.Geometry) -> list[shapely.Polygon]:
    if isinstance(geom, shapely.Polygon):
        return [geom] if not geom.is_empty and geom.area > 0 else []
    if isinstance(geom, shapely.MultiPolygon | shapely.GeometryCollection):
        return [p for g in geom.geoms for p in _polygon_parts(g)]
    return []


def _junction_areas(net: Any) -> tuple[shapely.Polygon, ...]:
    areas: list[shapely.Polygon] = []
    for node in net.getNodes():
        pts = [p[:2] for p in node.getShape()]
        if len(pts) >= 3:
            areas += _polygon_parts(shapely.make_valid(shapely.Polygon(pts)))
    return tuple(areas)


def _crosswalks(net: Any) -> tuple[NDArray[np.float64], ...]:
    rings = []
    for edge in net.getEdges(withInternal=True):
        if edge.getFunction() != "crossing":
            continue
        for lane in edge.getLanes():
            shape = _shape(lane)
            if len(shape) < 2:
                continue
            poly = shapely.LineString(shape).buffer(lane.getWidth() / 2.0, cap_style="flat")
            for part in _polygon_parts(poly):
                rings.append(np.asarray(part.exterior.coords, dtype=np.float64))
    return tuple(rings)


def convert_network(net_file: Path) -> LaneMap:
    """Read a SUMO network (``.net.xml`` or ``.net.xml.gz``) into a validated LaneMap.

    Lane ids are SUMO lane ids. Boundaries are the centreline offset by half the lane width; the
    speed limit is the lane speed (m/s); internal lanes have ``is_intersection=True``.
    """
    net_file = Path(net_file)
    try:
        return lane_map_from_net(read_net(net_file))
    except DataValidationError as exc:
        raise DataError(net_file, "lanes", net_file.name, f"inconsistent SUMO network ({exc})") from None


def lane_map_from_net(net: Any) -> LaneMap:
    """The LaneMap of a sumolib Net read with ``withInternal=True`` (see :func:`convert_network`)."""
    kept = _road_lanes(net)
    degenerate = {lid for lid, (_, _, shape) in kept.items() if len(shape) < 2}
    successors = _topology(kept, degenerate)
    predecessors: dict[str, list[str]] = {lid: [] for lid in successors}
    for lid, succ in successors.items():
        for s in succ:
            predecessors[s].append(lid)
    lanes = {}
    for lid, succ in successors.items():
        lane, kind, centre = kept[lid]
        half = lane.getWidth() / 2.0
        left, right = _neighbours(lane, successors)
        lanes[lid] = Lane(
            id=lid, centerline=centre, left_boundary=offset_polyline(centre, half),
            right_boundary=offset_polyline(centre, -half), successors=tuple(succ),
            predecessors=tuple(predecessors[lid]), left_neighbors=left, right_neighbors=right,
            speed_limit=float(lane.getSpeed()), kind=kind,
            is_intersection=lane.getEdge().getFunction() == "internal")
    lane_map = LaneMap(lanes=lanes, crosswalks=_crosswalks(net), drivable_areas=_junction_areas(net))
    lane_map.validate()
    return lane_map
