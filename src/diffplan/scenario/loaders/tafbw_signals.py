"""TAF-BW signal phases (``signal_phases_NNN.csv``) + intersection KML -> per-lane light states.

The KML (e.g. ``k733_map.kml``) holds one placemark ``Lane N`` per MAP lane: a lat/lon polyline
whose first node lies at the intersection (the stop line for an ingress lane), and ExtendedData
``Source`` (N), ``Sink`` (lane numbers) and ``SignalGroup`` (one group per sink): the movement
``Source -> Sink[i]`` is controlled by ``SignalGroup[i]``. Lanes named as sinks are egress lanes.

Association rule (:func:`associate`):

1. A KML lane is matched to the lanelet it runs on where it meets the intersection. Its first
   ``MATCH_LENGTH`` m (from the stop line of an ingress lane, from the intersection exit of an
   egress lane) are resampled every ``SAMPLE_SPACING`` m, in travel direction (towards the stop
   line for an ingress lane, away from the intersection for an egress lane), and projected onto
   the lane centrelines. A sample is *on* a lanelet when it projects inside the centreline's
   extent, less than ``MAX_OFFSET`` (half a lane width) to the side and with a heading within
   ``MAX_HEADING_DIFF``. Candidates are the lanelets with at least ``MIN_OVERLAP`` m of samples on
   them whose surface also holds the KML lane's intersection end (less than ``MAX_OFFSET`` to the
   side, at most ``END_TOLERANCE`` m beyond either end of the centreline): lanes that diverge from
   or run beside the right one are thereby excluded. The candidate with the smallest mean offset
   of its samples wins. KML lanes that run on no mapped
   lanelet (bike paths, pedestrian crossings, lanes the map lacks) stay unmatched.
2. A connection Source -> Sink is mapped to the lanelets strictly between the ingress lanelet A and
   the egress lanelet B on successor paths of at most ``MAX_CONNECTOR_DEPTH`` lanelets; if B is A or
   a direct successor of A, to A itself (the stop line is at A's end).
3. Those connecting lanelets get the connection's signal group. The ingress lanelet also gets the
   group when every connection of every KML lane matched to it has that one group.
4. A lanelet that receives two different groups shows their state where the groups agree and
   UNKNOWN where they differ.

States (SAE J2735 MovementPhaseState): STOP_AND_REMAIN, STOP_THEN_PROCEED and PRE_MOVEMENT (red +
amber in Germany; traffic must still stop) -> RED; PERMISSIVE/PROTECTED_MOVEMENT_ALLOWED -> GREEN;
PERMISSIVE/PROTECTED_CLEARANCE and CAUTION_CONFLICTING_TRAFFIC -> YELLOW; DARK and UNAVAILABLE ->
UNKNOWN. Any other string is a DataError. States are indexed by ``timestamp_ms`` onto the tracks'
0.1 s grid; steps without a row are UNKNOWN, rows outside the grid are ignored.
"""

from __future__ import annotations

import csv
import math
import re
import xml.etree.ElementTree as ET
from collections.abc import Collection, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import shapely
from numpy.typing import NDArray

from diffplan.errors import DataError
from diffplan.geometry import project_to_polyline, resample_by_spacing, wrap_angle
from diffplan.scenario.datatypes import LaneMap, LightState, TrafficLights
from diffplan.scenario.loaders.lanelet2_map import GeoProjection, parse_xml

SAMPLE_SPACING = 0.5  #: m between resampled KML points
MATCH_LENGTH = 15.0  #: m of a KML lane, from its intersection end, used to match it to a lanelet
MIN_OVERLAP = 3.0  #: m of those that must run on a lanelet
END_TOLERANCE = 3.0  #: m the KML lane's intersection end may lie beyond the lanelet's ends
MAX_OFFSET = 1.5  #: m mean lateral offset (half a lane width)
MAX_HEADING_DIFF = np.deg2rad(30.0)
MAX_CONNECTOR_DEPTH = 3  #: lanelets between ingress and egress lanelet
STEP_MS = 100
GRID_TOLERANCE_MS = 10

MOVEMENT_STATES: Mapping[str, LightState] = {
    "STOP_AND_REMAIN": LightState.RED,
    "STOP_THEN_PROCEED": LightState.RED,
    "PRE_MOVEMENT": LightState.RED,
    "PERMISSIVE_MOVEMENT_ALLOWED": LightState.GREEN,
    "PROTECTED_MOVEMENT_ALLOWED": LightState.GREEN,
    "PERMISSIVE_CLEARANCE": LightState.YELLOW,
    "PROTECTED_CLEARANCE": LightState.YELLOW,
    "CAUTION_CONFLICTING_TRAFFIC": LightState.YELLOW,
    "DARK": LightState.UNKNOWN,
    "UNAVAILABLE": LightState.UNKNOWN,
}
SIGNAL_COLUMNS = ("signal_group_id", "timestamp_ms", "movement_state")
_KML_NS = "{http://www.opengis.net/kml/2.2}"
_LANE_NAME = re.compile(r"^Lane\s+(\d+)$")


@dataclass(frozen=True, eq=False)
class KmlLane:
    """One MAP lane: ``points`` (P, 2) in the map frame, first point at the intersection."""

    number: int
    points: NDArray[np.float64]
    sinks: tuple[int, ...] = ()
    groups: tuple[int, ...] = ()


@dataclass(frozen=True)
class Connection:
    """One KML movement and the lanelets it was mapped to (``lanes`` empty: not mapped, see ``reason``)."""

    source: int
    sink: int
    group: int
    ingress_lane: str | None
    egress_lane: str | None
    lanes: tuple[str, ...]
    reason: str = ""


@dataclass(frozen=True)
class SignalAssociation:
    connections: tuple[Connection, ...]
    lane_groups: Mapping[str, tuple[int, ...]]  # lanelet id -> signal groups controlling it

    @property
    def num_mapped(self) -> int:
        return sum(1 for c in self.connections if c.lanes)


# ---------------------------------------------------------------- KML

def _text(el: ET.Element | None) -> str:
    return (el.text or "").strip() if el is not None else ""


def _int_list(path: Path, raw: str, field: str) -> tuple[int, ...]:
    try:
        return tuple(int(v) for v in raw.replace(";", ",").split(",") if v.strip())
    except ValueError:
        raise DataError(path, field, raw, "must be a comma-separated list of integers") from None


def _coordinates(path: Path, raw: str, field: str) -> tuple[list[float], list[float]]:
    lats: list[float] = []
    lons: list[float] = []
    for tup in raw.split():
        parts = tup.split(",")
        try:
            lon, lat = float(parts[0]), float(parts[1])
        except (IndexError, ValueError):
            raise DataError(path, field, tup, "expected lon,lat[,alt]") from None
        if not (abs(lat) <= 90.0 and abs(lon) <= 180.0):
            raise DataError(path, field, tup, "latitude/longitude out of range")
        lats.append(lat)
        lons.append(lon)
    if len(lats) < 2:
        raise DataError(path, field, raw[:60], "a lane needs at least two coordinates")
    return lats, lons


def read_kml(path: Path, projection: GeoProjection) -> dict[int, KmlLane]:
    """The ``Lane N`` placemarks of a MAP KML, projected into the map frame."""
    path = Path(path)
    root = parse_xml(path)
    lanes: dict[int, KmlLane] = {}
    for pm in root.iter(f"{_KML_NS}Placemark"):
        m = _LANE_NAME.match(_text(pm.find(f"{_KML_NS}name")))
        if m is None:
            continue  # RefPoint and other annotations
        number = int(m.group(1))
        field = f"Lane {number}"
        if number in lanes:
            raise DataError(path, "Placemark name", field, "duplicate lane")
        coords = pm.find(f".//{_KML_NS}LineString/{_KML_NS}coordinates")
        if coords is None:
            raise DataError(path, f"{field} LineString", None, "lane placemark without a LineString")
        lats, lons = _coordinates(path, _text(coords), f"{field} coordinates")
        data = {d.get("name"): _text(d.find(f"{_KML_NS}value")) for d in pm.iter(f"{_KML_NS}Data")}
        sinks = _int_list(path, data.get("Sink", ""), f"{field} Sink")
        groups = _int_list(path, data.get("SignalGroup", ""), f"{field} SignalGroup")
        if len(sinks) != len(groups):
            raise DataError(path, f"{field} SignalGroup", data.get("SignalGroup", ""),
                            f"needs one signal group per sink ({len(sinks)} sinks)")
        lanes[number] = KmlLane(number, projection.to_xy(lats, lons), sinks, groups)
    for lane in lanes.values():
        for sink in lane.sinks:
            if sink not in lanes:
                raise DataError(path, f"Lane {lane.number} Sink", sink, "refers to a lane that does not exist")
    return lanes


# ---------------------------------------------------------------- association

class LaneIndex:
    """Lane surfaces of a LaneMap in an STR-tree, to find the lanes near a polyline quickly."""

    def __init__(self, lane_map: LaneMap) -> None:
        self.lane_map = lane_map
        self._ids = list(lane_map.lanes)
        self._tree = shapely.STRtree([lane_map.lanes[i].polygon for i in self._ids])

    def near(self, points: NDArray[np.float64], distance: float) -> list[str]:
        hits = self._tree.query(shapely.LineString(points), predicate="dwithin", distance=distance)
        return [self._ids[i] for i in sorted(hits)]


def match_lane(points: NDArray[np.float64], index: LaneIndex, ingress: bool) -> str | None:
    """The lanelet a KML lane (points in KML order) runs on at the intersection (rule 1 of the module docstring)."""
    samples = resample_by_spacing(points, SAMPLE_SPACING)[: int(MATCH_LENGTH / SAMPLE_SPACING) + 1]
    if ingress:
        samples = samples[::-1]
    if len(samples) < 2:
        return None
    seg = np.diff(samples, axis=0)
    heading = np.arctan2(seg[:, 1], seg[:, 0])
    mid = samples[:-1] + seg / 2.0
    best, best_offset = None, np.inf
    end = points[:1]  # the stop line of an ingress lane, the intersection exit of an egress lane
    for lid in index.near(mid, MAX_OFFSET):
        lane = index.lane_map.lanes[lid]
        s_end, d_end, _ = project_to_polyline(end, lane.centerline)
        if abs(d_end[0]) >= MAX_OFFSET or not -END_TOLERANCE <= s_end[0] <= lane.length + END_TOLERANCE:
            continue
        s, d, h = project_to_polyline(mid, lane.centerline)
        on = (s >= 0.0) & (s <= lane.length) & (np.abs(d) < MAX_OFFSET)
        on &= np.abs(wrap_angle(h - heading)) < MAX_HEADING_DIFF
        if on.sum() * SAMPLE_SPACING < MIN_OVERLAP:
            continue
        offset = float(np.abs(d[on]).mean())
        if offset < best_offset:
            best, best_offset = lid, offset
    return best


def _connecting(lane_map: LaneMap, a: str, b: str) -> tuple[str, ...]:
    if a == b or b in lane_map.lanes[a].successors:
        return (a,)
    found: list[str] = []
    stack: list[tuple[str, tuple[str, ...]]] = [(s, (s,)) for s in lane_map.lanes[a].successors]
    while stack:
        lid, path = stack.pop()
        for nxt in lane_map.lanes[lid].successors:
            if nxt == b:
                found += [p for p in path if p not in found]
            elif len(path) < MAX_CONNECTOR_DEPTH and nxt not in path and nxt != a:
                stack.append((nxt, (*path, nxt)))
    return tuple(sorted(found))


def associate(kml: Mapping[int, KmlLane], lane_map: LaneMap) -> SignalAssociation:
    """Map every KML connection to lanelets and collect each lanelet's signal groups (module docstring)."""
    sinks = {s for lane in kml.values() for s in lane.sinks}
    index = LaneIndex(lane_map)
    ingress = {n: match_lane(lane.points, index, ingress=True) for n, lane in kml.items() if lane.sinks}
    egress = {n: match_lane(kml[n].points, index, ingress=False) for n in sinks}
    connections: list[Connection] = []
    groups: dict[str, set[int]] = {}
    for n, lane in kml.items():
        for sink, group in zip(lane.sinks, lane.groups):
            a, b = ingress[n], egress[sink]
            if a is None or b is None:
                which = f"Lane {n}" if a is None else f"Lane {sink}"
                connections.append(Connection(n, sink, group, a, b, (), f"{which} runs on no mapped lanelet"))
                continue
            lanes = _connecting(lane_map, a, b)
            reason = "" if lanes else f"no successor path from lanelet {a} to lanelet {b}"
            connections.append(Connection(n, sink, group, a, b, lanes, reason))
            for lid in lanes:
                groups.setdefault(lid, set()).add(group)
    by_ingress: dict[str, set[int]] = {}
    for n, a in ingress.items():
        if a is not None:
            by_ingress.setdefault(a, set()).update(kml[n].groups)
    for a, gs in by_ingress.items():
        if len(gs) == 1:
            groups.setdefault(a, set()).update(gs)
    return SignalAssociation(tuple(connections), {lid: tuple(sorted(g)) for lid, g in sorted(groups.items())})


# ---------------------------------------------------------------- strict CSV reading

def read_csv_table(path: Path, kinds: Mapping[str, str], optional: Collection[str] = ()) -> dict[str, NDArray[Any]]:
    """Named columns of a CSV file as numpy arrays, strictly.

    ``kinds`` maps a column to ``"str"``, ``"int"``, ``"float"`` (finite) or ``"float?"`` (empty or
    ``nan`` allowed, read as NaN). Columns in ``optional`` may be absent. A missing column, a row with
    the wrong number of fields (a truncated file), an empty or non-numeric value is a DataError that
    names the file, the column (or line) and the value.
    """
    import pyarrow as pa
    import pyarrow.csv as pacsv

    path = Path(path)
    try:
        with path.open("rb") as f:  # one line only: a text reader would decode (and fail on) a whole block
            first = f.readline()
        header = next(csv.reader([first.decode("utf-8")]), [])
    except OSError as e:
        raise DataError(path, "file", str(path), f"cannot read: {e.strerror or e}") from None
    except UnicodeDecodeError as e:
        raise DataError(path, "line 1", first[:80], f"not valid UTF-8 at byte {e.start}") from None
    names = [h.strip() for h in header]
    for name in kinds:
        if name not in names and name not in optional:
            raise DataError(path, name, None, f"missing column (have {', '.join(names) or 'no header'})")
    try:
        table = pacsv.read_csv(path, read_options=pacsv.ReadOptions(column_names=names, skip_rows=1),
                               convert_options=pacsv.ConvertOptions(
                                   column_types={n: pa.string() for n in names}, strings_can_be_null=False))
    except pa.ArrowInvalid as e:
        raise _row_error(path, len(names)) or DataError(path, "csv", str(e)[:120], "cannot parse") from None
    out: dict[str, NDArray[Any]] = {}
    for name, kind in kinds.items():
        if name in names:
            out[name] = _convert(path, name, table.column(name), kind)
    return out


def _row_error(path: Path, num_fields: int) -> DataError | None:
    """The first line that is not UTF-8 or whose field count differs from the header's (the error path only)."""
    with path.open("rb") as f:
        for line, raw in enumerate(f, start=1):
            try:
                text = raw.decode("utf-8")
            except UnicodeDecodeError as e:
                return DataError(path, f"line {line}", raw[max(0, e.start - 20):e.end + 20],
                                 f"not valid UTF-8 at byte {e.start} of the line")
            row = next(csv.reader([text]), [])
            if row and len(row) != num_fields:
                hint = " (truncated file?)" if len(row) < num_fields else ""
                return DataError(path, f"line {line}", ",".join(row),
                                 f"expected {num_fields} fields, got {len(row)}{hint}")
    return None


def _convert(path: Path, name: str, column: Any, kind: str) -> NDArray[Any]:
    """One string column converted by pyarrow; the slow per-value search runs only to report an error."""
    import pyarrow as pa
    import pyarrow.compute as pc

    text = pc.utf8_trim_whitespace(column)
    if kind == "str":
        empty = pc.equal(pc.utf8_length(text), 0).to_numpy(zero_copy_only=False)
        if empty.any():
            raise DataError(path, name, "", f"line {int(np.argmax(empty)) + 2}: empty value")
        return np.asarray(text.to_numpy(zero_copy_only=False), dtype=object)
    if kind == "float?":
        text = pc.if_else(pc.equal(text, ""), "nan", text)
    target = pa.int64() if kind == "int" else pa.float64()
    try:
        values = np.asarray(pc.cast(text, target).to_numpy(zero_copy_only=False))
    except (pa.ArrowInvalid, pa.ArrowNotImplementedError):
        values = None
    bad = _bad_values(text, kind) if values is None else ~np.isfinite(values.astype(np.float64))
    if kind == "float?" and values is not None:
        bad &= np.char.lower(np.asarray(text.to_numpy(zero_copy_only=False), dtype=str)) != "nan"
    what = "an integer" if kind == "int" else "a finite number"
    if bad.any():
        i = int(np.argmax(bad))
        raise DataError(path, name, column[i].as_py(), f"line {i + 2}: must be {what}")
    if values is None:  # Python accepted what pyarrow did not (e.g. "1_0"): still not a plain number
        raise DataError(path, name, None, f"some values are not plain numbers; each must be {what}")
    return values


def _bad_values(text: Any, kind: str) -> NDArray[np.bool_]:
    out = np.zeros(len(text), dtype=bool)
    for i, raw in enumerate(text.to_pylist()):
        try:
            value = int(raw) if kind == "int" else float(raw)
        except ValueError:
            out[i] = True
            continue
        out[i] = not math.isfinite(value) and not (kind == "float?" and raw.lower() == "nan")
    return out


# ---------------------------------------------------------------- signal phases

def read_signal_phases(path: Path, t0_ms: int, num_steps: int) -> dict[int, NDArray[np.int8]]:
    """LightState (T,) per signal group on the grid ``t0_ms + 100 * step``; UNKNOWN where no row."""
    path = Path(path)
    cols = read_csv_table(path, {"signal_group_id": "int", "timestamp_ms": "int", "movement_state": "str"})
    gid, ts = cols["signal_group_id"], cols["timestamp_ms"]
    inverse, names = pd.factorize(cols["movement_state"])
    for k, name in enumerate(names):
        if str(name).upper() not in MOVEMENT_STATES:
            i = int(np.argmax(inverse == k))
            raise DataError(path, "movement_state", str(name),
                            f"line {i + 2}: not an SAE J2735 movement state ({', '.join(MOVEMENT_STATES)})")
    codes = np.array([int(MOVEMENT_STATES[str(n).upper()]) for n in names], np.int8)[inverse]
    steps = np.round((ts - t0_ms) / STEP_MS).astype(np.int64)
    off = np.abs(ts - t0_ms - steps * STEP_MS) > GRID_TOLERANCE_MS
    if off.any():
        i = int(np.argmax(off))
        raise DataError(path, "timestamp_ms", int(ts[i]), f"line {i + 2}: not on the 0.1 s grid of the tracks")
    frame = pd.DataFrame({"g": gid, "s": steps, "c": codes}).drop_duplicates()
    clash = frame.duplicated(["g", "s"]).to_numpy()
    if clash.any():
        i = int(frame.index[clash][0])
        raise DataError(path, "timestamp_ms", int(ts[i]), f"line {i + 2}: signal group {int(gid[i])} has two states")
    out: dict[int, NDArray[np.int8]] = {}
    inside = (steps >= 0) & (steps < num_steps)
    for g in np.unique(gid):
        states = np.full(num_steps, int(LightState.UNKNOWN), np.int8)
        rows = (gid == g) & inside
        states[steps[rows]] = codes[rows]
        out[int(g)] = states
    return out


def traffic_lights(association: SignalAssociation, phases: Mapping[int, NDArray[np.int8]], num_steps: int,
                   kml_path: Path) -> TrafficLights:
    """Per-lane states from the lane -> groups association (rule 4 for lanes with several groups)."""
    for c in association.connections:
        if c.group not in phases:
            raise DataError(kml_path, f"Lane {c.source} SignalGroup", c.group, "no such group in the signal phases")
    lane_ids = tuple(association.lane_groups)
    states = np.full((len(lane_ids), num_steps), int(LightState.UNKNOWN), np.int8)
    for row, lid in enumerate(lane_ids):
        stacked = np.stack([phases[g] for g in association.lane_groups[lid]])
        agree = (stacked == stacked[0]).all(axis=0)
        states[row] = np.where(agree, stacked[0], int(LightState.UNKNOWN))
    return TrafficLights(lane_ids=lane_ids, states=states)


def load_traffic_lights(signal_csv: Path, kml_path: Path, lane_map: LaneMap, projection: GeoProjection,
                        t0_ms: int, num_steps: int) -> tuple[TrafficLights, SignalAssociation]:
    """Light states per lane per step for one recording, and the association they came from."""
    association = associate(read_kml(kml_path, projection), lane_map)
    phases = read_signal_phases(signal_csv, t0_ms, num_steps)
    return traffic_lights(association, phases, num_steps, kml_path), association


__all__ = ["MOVEMENT_STATES", "Connection", "KmlLane", "LaneIndex", "SignalAssociation", "associate",
           "load_traffic_lights", "match_lane", "read_csv_table", "read_kml", "read_signal_phases", "traffic_lights"]
