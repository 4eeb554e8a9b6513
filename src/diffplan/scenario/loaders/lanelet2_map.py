"""Lanelet2 ``.osm`` map (lat/lon nodes) -> :class:`~diffplan.scenario.datatypes.LaneMap`.

The XML is checked by this module before lanelet2 reads it, because lanelet2 reports a dangling
reference only as a message and may keep a lanelet with a missing bound: a way that names a node
that does not exist, a relation member that does not exist, or a lanelet without exactly one left
and one right bound way is a :class:`~diffplan.errors.DataError` naming the file, the element and the
id. DTDs and entity declarations are refused (no entity expansion). After loading, the number of
lanelets must equal the number of ``type=lanelet`` relations, so nothing is dropped silently.

Nodes are projected with lanelet2's ``UtmProjector(Origin(lat, lon))`` (metres east/north of the
origin's UTM coordinates), as INTERACTION and TAF-BW do for their track coordinates.

One :class:`Lane` per lanelet (id = lanelet id as a string), except ``subtype=crosswalk`` lanelets,
which become crosswalk polygons:

- centreline: lanelet2's ``centerline``; left/right boundary: the lanelet's oriented bounds.
- successors / predecessors: lanelet2's routing graph (German traffic rules) for the participant
  that may use the lanelet (vehicle, else bicycle, else pedestrian); predecessors are the exact
  inverse of the successors, so the two are symmetric.
- left / right neighbours: the directly adjacent lanelet of the same direction on that side,
  lane-changeable (``left``/``right``) or not (``adjacentLeft``/``adjacentRight``).
- kind: BIKE for ``subtype=bicycle_lane`` or lanelets tagged ``participant:bicycle=yes`` without
  ``participant:vehicle=yes``; BUS for ``subtype=bus_lane``; OTHER for walkways and stairs; else VEHICLE.
- speed limit: the value passed in (TAF-BW's ``speedLimit_kmh`` from ``meta_data.csv`` for every lane).
- ``is_intersection`` (:func:`intersection_lanelets`): the lanelet conflicts with another lanelet
  (lanelet2 routing graph ``conflicting``: the surfaces overlap and the two are neither successors
  nor neighbours) that does not start at the same point (that would be a diverge within one
  approach), and the two either end at the same point (paths from different approaches merging
  into one exit) or their centrelines cross at a point more than ``CROSSING_END_MARGIN`` metres
  from the ends of both. Approach and exit lanes overlap others only where lanes diverge or where
  a slip lane joins their side, so they stay False; connectors that cross or merge with traffic of
  another approach are True. A free right-turn slip lane that only joins the side of an exit lane
  stays False.

Areas: ``subtype=crosswalk`` areas are crosswalks; ``parking`` and ``freespace`` areas are
drivable areas. The lanelet surfaces are part of ``LaneMap.drivable_area`` already.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from collections.abc import Container
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
import shapely
from numpy.typing import NDArray

from diffplan.errors import DataError
from diffplan.geometry import dedupe_polyline
from diffplan.scenario.datatypes import Lane, LaneKind, LaneMap

CROSSING_END_MARGIN = 2.0  #: metres; centreline crossings this close to a lanelet end are merges/diverges
SHARED_END_TOLERANCE = 1.0  #: metres; centreline ends this close count as a common start or end
_BIKE_SUBTYPES = {"bicycle_lane"}
_OTHER_SUBTYPES = {"walkway", "stairs"}
_DRIVABLE_AREA_SUBTYPES = {"parking", "freespace"}

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class OsmSummary:
    """What the raw XML holds, counted before lanelet2 reads it."""

    num_nodes: int
    num_ways: int
    lanelet_ids: tuple[int, ...]  # every type=lanelet relation, in file order
    crosswalk_ids: tuple[int, ...]  # the lanelets among them with subtype=crosswalk


@dataclass(frozen=True)
class GeoProjection:
    """lanelet2's UTM projection about an origin: lat/lon degrees -> metres in the map frame."""

    origin_lat: float
    origin_lon: float

    @cached_property
    def projector(self) -> Any:
        from lanelet2.io import Origin
        from lanelet2.projection import UtmProjector

        return UtmProjector(Origin(self.origin_lat, self.origin_lon))

    def to_xy(self, lat: NDArray[np.floating] | list[float], lon: NDArray[np.floating] | list[float]) -> FloatArray:
        """Points (P, 2) for P latitudes and longitudes."""
        from lanelet2.core import GPSPoint

        out = [self.projector.forward(GPSPoint(float(a), float(o), 0.0)) for a, o in zip(lat, lon)]
        return np.array([[p.x, p.y] for p in out], dtype=np.float64).reshape(-1, 2)


@dataclass(frozen=True, eq=False)
class Lanelet2Map:
    lane_map: LaneMap
    projection: GeoProjection
    summary: OsmSummary


# ---------------------------------------------------------------- raw XML checks

def parse_xml(path: Path) -> ET.Element:
    """The root element of an XML file; DTDs/entities, malformed or truncated XML are DataErrors."""
    try:
        data = path.read_bytes()
    except OSError as e:
        raise DataError(path, "file", str(path), f"cannot read: {e.strerror}") from None
    for marker in (b"<!DOCTYPE", b"<!ENTITY"):
        if marker in data:
            raise DataError(path, "xml", marker.decode(), "DTDs and entity declarations are refused")
    try:
        return ET.fromstring(data)
    except ET.ParseError as e:
        line, col = e.position
        raise DataError(path, "xml", f"line {line} column {col}", f"not well-formed XML (truncated?): {e}") from None


def _int_attr(path: Path, el: ET.Element, name: str, what: str) -> int:
    raw = el.get(name)
    try:
        return int(raw)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise DataError(path, f"{what} {name}", raw, "must be an integer") from None


def _coordinate(path: Path, el: ET.Element, node_id: int, name: str, bound: float) -> None:
    raw = el.get(name)
    try:
        value = float(raw)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise DataError(path, f"node {node_id} {name}", raw, "must be a number") from None
    if not (math.isfinite(value) and abs(value) <= bound):
        raise DataError(path, f"node {node_id} {name}", raw, f"outside [-{bound:g}, {bound:g}]")


def check_osm(path: Path) -> OsmSummary:
    """Validate the references of a Lanelet2 OSM file; see the module docstring."""
    path = Path(path)
    root = parse_xml(path)
    if root.tag != "osm":
        raise DataError(path, "root element", root.tag, "not an OSM file (expected <osm>)")
    nodes: set[int] = set()
    ways: dict[int, list[int]] = {}
    relations: dict[int, ET.Element] = {}
    for el in root:
        if el.tag == "node":
            nid = _int_attr(path, el, "id", "node")
            _coordinate(path, el, nid, "lat", 90.0)
            _coordinate(path, el, nid, "lon", 180.0)
            nodes.add(nid)
        elif el.tag == "way":
            wid = _int_attr(path, el, "id", "way")
            ways[wid] = [_int_attr(path, nd, "ref", f"way {wid} nd") for nd in el.iter("nd")]
        elif el.tag == "relation":
            relations[_int_attr(path, el, "id", "relation")] = el
    for wid, refs in ways.items():
        for ref in refs:
            if ref not in nodes:
                raise DataError(path, f"way {wid} node", ref, "refers to a node that does not exist")
    lanelets: list[int] = []
    crosswalks: list[int] = []
    for rid, rel in relations.items():
        _check_members(path, rid, rel, nodes, ways, relations)
        tags = {t.get("k"): t.get("v") for t in rel.iter("tag")}
        if tags.get("type") == "lanelet":
            _check_lanelet_bounds(path, rid, rel, ways)
            lanelets.append(rid)
            if tags.get("subtype") == "crosswalk":
                crosswalks.append(rid)
    return OsmSummary(len(nodes), len(ways), tuple(lanelets), tuple(crosswalks))


def _check_members(path: Path, rid: int, rel: ET.Element, nodes: set[int], ways: dict[int, list[int]],
                   relations: dict[int, ET.Element]) -> None:
    known: dict[str, Container[int]] = {"node": nodes, "way": ways, "relation": relations}
    for m in rel.iter("member"):
        kind = m.get("type", "")
        ref = _int_attr(path, m, "ref", f"relation {rid} member")
        if kind not in known:
            raise DataError(path, f"relation {rid} member type", kind, "must be node, way or relation")
        if ref not in known[kind]:
            raise DataError(path, f"relation {rid} member {kind}", ref, f"refers to a {kind} that does not exist")


def _check_lanelet_bounds(path: Path, rid: int, rel: ET.Element, ways: dict[int, list[int]]) -> None:
    for role in ("left", "right"):
        refs = [int(m.get("ref", "0")) for m in rel.iter("member") if m.get("role") == role and m.get("type") == "way"]
        if len(refs) != 1:
            raise DataError(path, f"relation {rid} member role", role,
                            f"a lanelet needs exactly one {role} bound way, found {len(refs)}")
        if len(ways[refs[0]]) < 2:
            raise DataError(path, f"way {refs[0]} node", len(ways[refs[0]]), "a lanelet bound needs at least two nodes")


# ---------------------------------------------------------------- lanelet2 -> LaneMap

def load_lanelet2_map(path: Path, origin_lat: float, origin_lon: float,
                      speed_limit: float = float("nan")) -> Lanelet2Map:
    """Check, load and convert a Lanelet2 map; ``speed_limit`` (m/s) is given to every lane."""
    import lanelet2

    path = Path(path)
    summary = check_osm(path)
    projection = GeoProjection(origin_lat, origin_lon)
    try:
        lmap = lanelet2.io.load(str(path), projection.projector)
    except RuntimeError as e:
        raise DataError(path, "osm", str(e).strip().splitlines()[-1][:200], "lanelet2 could not load the map") from None
    if len(lmap.laneletLayer) != len(summary.lanelet_ids):
        raise DataError(path, "lanelets", len(lmap.laneletLayer),
                        f"lanelet2 loaded a different number of lanelets than the {len(summary.lanelet_ids)} relations")
    by_id = {ll.id: ll for ll in lmap.laneletLayer}
    graphs = _RoutingGraphs(lmap)
    crosswalk_set = set(summary.crosswalk_ids)
    road = [by_id[i] for i in summary.lanelet_ids if i not in crosswalk_set]
    geometry = {str(ll.id): _lanelet_geometry(path, ll) for ll in road}
    successors = {str(ll.id): tuple(str(s.id) for s in graphs.graph_for(ll).following(ll) if str(s.id) in geometry)
                  for ll in road}
    predecessors: dict[str, list[str]] = {lid: [] for lid in successors}
    for lid, succ in successors.items():
        for s in succ:
            if s in predecessors:
                predecessors[s].append(lid)
    crossing = intersection_lanelets(road, graphs, {lid: g[0] for lid, g in geometry.items()})
    lanes: dict[str, Lane] = {}
    for ll in road:
        lid = str(ll.id)
        graph = graphs.graph_for(ll)
        centre, left, right = geometry[lid]
        lanes[lid] = Lane(
            id=lid, centerline=centre, left_boundary=left, right_boundary=right,
            successors=successors[lid],
            predecessors=tuple(predecessors[lid]),
            left_neighbors=_neighbour(graph.left(ll), graph.adjacentLeft(ll), geometry),
            right_neighbors=_neighbour(graph.right(ll), graph.adjacentRight(ll), geometry),
            speed_limit=float(speed_limit), kind=lane_kind(dict(ll.attributes)), is_intersection=lid in crossing,
        )
    crosswalks = [_lanelet_ring(by_id[i]) for i in summary.crosswalk_ids]
    drivable: list[shapely.Polygon] = []
    for area in lmap.areaLayer:
        subtype = dict(area.attributes).get("subtype", "")
        ring = np.array([[p.x, p.y] for p in area.outerBoundPolygon()], dtype=np.float64)
        if subtype == "crosswalk" and len(ring) >= 3:
            crosswalks.append(ring)
        elif subtype in _DRIVABLE_AREA_SUBTYPES and len(ring) >= 3:
            drivable.append(shapely.Polygon(ring).buffer(0))
    lane_map = LaneMap(lanes=lanes, crosswalks=tuple(crosswalks), drivable_areas=tuple(drivable))
    return Lanelet2Map(lane_map=lane_map, projection=projection, summary=summary)


class _RoutingGraphs:
    """One German-rules routing graph per participant, built when a lanelet first needs it."""

    def __init__(self, lmap: Any) -> None:
        self._map = lmap
        self._graphs: dict[str, tuple[Any, Any]] = {}

    def _get(self, participant: str) -> tuple[Any, Any]:
        import lanelet2

        if participant not in self._graphs:
            rules = lanelet2.traffic_rules.create(lanelet2.traffic_rules.Locations.Germany, participant)
            self._graphs[participant] = (rules, lanelet2.routing.RoutingGraph(self._map, rules))
        return self._graphs[participant]

    def graph_for(self, ll: Any) -> Any:
        from lanelet2.traffic_rules import Participants

        for participant in (Participants.Vehicle, Participants.Bicycle, Participants.Pedestrian):
            rules, graph = self._get(participant)
            if rules.canPass(ll):
                return graph
        return self._get(Participants.Vehicle)[1]


def _xy(path: Path, line: Any, what: str) -> FloatArray:
    pts = dedupe_polyline(np.array([[p.x, p.y] for p in line], dtype=np.float64).reshape(-1, 2))
    if len(pts) < 2:
        raise DataError(path, what, len(pts), "needs at least two distinct points")
    return pts


def _lanelet_geometry(path: Path, ll: Any) -> tuple[FloatArray, FloatArray, FloatArray]:
    return (_xy(path, ll.centerline, f"lanelet {ll.id} centerline"),
            _xy(path, ll.leftBound, f"lanelet {ll.id} left bound"),
            _xy(path, ll.rightBound, f"lanelet {ll.id} right bound"))


def _lanelet_ring(ll: Any) -> FloatArray:
    left = np.array([[p.x, p.y] for p in ll.leftBound], dtype=np.float64)
    right = np.array([[p.x, p.y] for p in ll.rightBound], dtype=np.float64)
    return np.concatenate([left, right[::-1]])


def _neighbour(changeable: Any, adjacent: Any, known: dict[str, Any]) -> tuple[str, ...]:
    for ll in (changeable, adjacent):
        if ll is not None and str(ll.id) in known:
            return (str(ll.id),)
    return ()


def lane_kind(tags: dict[str, str]) -> LaneKind:
    """LaneKind of a lanelet from its tags (see the module docstring)."""
    subtype = tags.get("subtype", "road")
    if subtype in _BIKE_SUBTYPES or (
        tags.get("participant:bicycle") == "yes" and tags.get("participant:vehicle") != "yes"
    ):
        return LaneKind.BIKE
    if subtype == "bus_lane":
        return LaneKind.BUS
    if subtype in _OTHER_SUBTYPES:
        return LaneKind.OTHER
    return LaneKind.VEHICLE


def intersection_lanelets(lanelets: list[Any], graphs: _RoutingGraphs, centres: dict[str, FloatArray]) -> set[str]:
    """Ids of the lanelets that cross or merge with another approach's lanelet (module docstring rule)."""
    lines = {lid: shapely.LineString(c) for lid, c in centres.items()}
    out: set[str] = set()
    for ll in lanelets:
        a = str(ll.id)
        for other in graphs.graph_for(ll).conflicting(ll):
            b = str(other.id)
            if b not in lines or _close(centres[a][0], centres[b][0]):
                continue
            if _close(centres[a][-1], centres[b][-1]) or _crosses(lines[a], lines[b]):
                out.add(a)
                break
    return out


def _close(p: FloatArray, q: FloatArray) -> bool:
    return bool(np.linalg.norm(p - q) < SHARED_END_TOLERANCE)


def _crosses(a: shapely.LineString, b: shapely.LineString) -> bool:
    hit = a.intersection(b)
    points = [g for g in getattr(hit, "geoms", [hit]) if not g.is_empty]
    for p in points:
        if p.geom_type != "Point":
            continue  # a shared stretch is a merge or diverge, not a crossing
        sa, sb = a.project(p), b.project(p)
        if min(sa, a.length - sa) > CROSSING_END_MARGIN and min(sb, b.length - sb) > CROSSING_END_MARGIN:
            return True
    return False


__all__ = ["CROSSING_END_MARGIN", "GeoProjection", "Lanelet2Map", "OsmSummary", "check_osm",
           "intersection_lanelets", "lane_kind", "load_lanelet2_map", "parse_xml"]
