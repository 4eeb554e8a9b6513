"""TAF-BW / INTERACTION recordings (format ``tafbw``): CSV tracks + Lanelet2 map (+ signal phases).

Layout (INTERACTION's, which TAF-BW follows)::

    <root>/maps/<recording>.osm
    <root>/recorded_trackfiles/<recording>/vehicle_tracks_NNN.csv      one recording per NNN
                                           pedestrian_tracks_NNN.csv   (INTERACTION, optional)
                                           meta_data.csv               (TAF-BW: one row per NNN)
                                           signal_phases_NNN.csv + *.kml  (TAF-BW, optional)

Tracks: ``track_id,frame_id,timestamp_ms,agent_type,x,y,vx,vy,psi_rad,length,width``, every field
required. Pedestrian files (INTERACTION) have no ``psi_rad,length,width``: their heading comes
from the motion (below) and their box from ``DEFAULT_SIZES``. Rows are indexed by
``timestamp_ms`` onto a 0.1 s grid starting at the first timestamp (``frame_id`` is not used: it
advances by 2 per step in TAF-BW k733_2020-09-15); ``valid`` marks the steps that have a row. A
negative ``timestamp_ms`` (it would shift the whole grid) and a span over ``MAX_DURATION_MS`` (one
stray row at 10^9 ms would allocate gigabytes) are DataErrors naming the row.
Track ids are the CSV strings. Agent types are matched case-insensitively against ``AGENT_TYPES``
("pedestrian/bicycle", INTERACTION's shared class, is PEDESTRIAN; motorcycles are CYCLIST, as in
the AV2 loader). Two rows for one track and timestamp (TAF-BW k733_2018-05-02 has 104, with
different positions) are resolved by keeping the row nearest the position extrapolated from the
track's previous two kept steps (constant velocity; the previous kept position when there is only
one), or nearest the next single row's position at a track start.

Kinematics (``velocity``): ``"csv"`` keeps the CSV ``vx, vy``; ``"positions"`` derives them from the
positions by central differences, (p[t+1] - p[t-1]) / (2 dt), one-sided at the ends of a run of
valid steps, the CSV value where a step has no valid neighbour; ``"auto"`` (default) uses the CSV
values when they agree with the positions (median of v_csv . v_pos / |v_pos|^2 over steps moving
faster than ``CONSISTENT_SPEED`` within ``CONSISTENT_RATIO``) and the derived ones otherwise. Both
TAF-BW recordings fail that check: in k733_2018-05-02 the CSV velocity points against the motion,
in k733_2020-09-15 it is about 0.58 times the speed the positions and timestamps give (the signal
timings confirm the timestamps). Heading is ``psi_rad``. Where psi points against the direction of
motion at more than ``PSI_OPPOSED_LIMIT`` of the steps faster than ``CONSISTENT_SPEED`` (TAF-BW
k733_2018-05-02 stores psi modulo pi: a third of its steps point backwards), psi is taken modulo
pi and turned by pi wherever it points against the reference direction: the velocity direction
where the speed is at least ``MOVING_SPEED``, held from the nearest earlier (else later) such step.
Otherwise psi is kept where the agent moves faster than ``MOVING_SPEED`` and turned by pi where it
is slower and points against the held direction of motion, for vehicles only (the tracker flips psi of cars that stop
and roll back a few centimetres; k733_2020-09-15 has such flips at the stop lines). Without
``psi_rad`` (pedestrian files) the reference direction is the heading (0 for a track that never moves).

Metadata (``meta_data.csv``, the row whose ``id`` is NNN): location from ``locationId``, start
time from ``date`` + ``startTime`` + ``timeZone`` (ISO 8601; the public release also writes times
without zero padding, ``11:30:1.698``, and those are read), speed limit ``speedLimit_kmh`` (given
to every lane, in m/s), map origin ``originLat/originLon``, licence CC BY-NC-SA 4.0. A folder
without ``meta_data.csv`` is read the INTERACTION way: map origin (0, 0), location = folder name,
no start time, speed limit or licence. A map whose lanes lie nowhere near the tracks (a wrong
origin) is a DataError rather than a silently misplaced map.

Map: ``maps/<recording>.osm`` under the dataset root (the recording folder's grandparent), else
the single ``maps/<locationId>*.osm``; read by :mod:`~diffplan.scenario.loaders.lanelet2_map`.
Traffic lights: :mod:`~diffplan.scenario.loaders.tafbw_signals`, where ``signal_phases_NNN.csv``
and one ``.kml`` exist. Every bad input is a :class:`~diffplan.errors.DataError`.
"""

from __future__ import annotations

import csv
import logging
import re
from collections.abc import Mapping
from dataclasses import dataclass
from datetime import datetime, timedelta, timezone
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from numpy.typing import NDArray
from scipy.signal import savgol_filter

from diffplan.errors import DataError
from diffplan.scenario.datatypes import (
    DT,
    AgentTracks,
    AgentType,
    DataValidationError,
    LaneMap,
    Metadata,
    Scenario,
    TrafficLights,
)
from diffplan.scenario.loaders.lanelet2_map import load_lanelet2_map
from diffplan.scenario.loaders.tafbw_signals import load_traffic_lights, read_csv_table

SOURCE = "tafbw"
LICENCE = "CC BY-NC-SA 4.0"
STEP_MS = 100
GRID_TOLERANCE_MS = 10
MAX_DURATION_MS = 3_600_000  # 1 h (recordings run minutes): bounds the (tracks, steps) grid in memory
TRACKS_GLOB = "vehicle_tracks_*.csv"
TRACK_COLUMNS = ("track_id", "frame_id", "timestamp_ms", "agent_type", "x", "y", "vx", "vy", "psi_rad", "length",
                 "width")
META_COLUMNS = ("id", "frameRate_hz", "locationId", "speedLimit_kmh", "date", "startTime", "timeZone", "originLat",
                "originLon")
AGENT_TYPES: Mapping[str, AgentType] = {
    "car": AgentType.VEHICLE, "van": AgentType.VEHICLE, "truck": AgentType.VEHICLE, "bus": AgentType.VEHICLE,
    "vehicle": AgentType.VEHICLE, "trailer": AgentType.VEHICLE,
    "bike": AgentType.CYCLIST, "bicycle": AgentType.CYCLIST, "cyclist": AgentType.CYCLIST,
    "motorcycle": AgentType.CYCLIST, "motorbike": AgentType.CYCLIST,
    "pedestrian": AgentType.PEDESTRIAN, "person": AgentType.PEDESTRIAN, "pedestrian/bicycle": AgentType.PEDESTRIAN,
}
#: (length, width) in metres for rows without a box (INTERACTION pedestrian files)
DEFAULT_SIZES: Mapping[AgentType, tuple[float, float]] = {
    AgentType.VEHICLE: (4.5, 2.0), AgentType.PEDESTRIAN: (0.5, 0.5), AgentType.CYCLIST: (1.8, 0.6),
    AgentType.STATIC: (1.0, 1.0),
}
SAVGOL_WINDOW = 11  #: steps (1.1 s) of the smoothing derivative for position-derived velocities
MOVING_SPEED = 1.0  #: m/s above which the direction of motion defines the reference heading
CONSISTENT_SPEED = 2.0  #: m/s; steps this fast judge whether CSV velocities agree with the positions
CONSISTENT_RATIO = (0.8, 1.25)
MIN_CONSISTENCY_SAMPLES = 50
PSI_OPPOSED_LIMIT = 0.05  #: share of fast steps with psi against the motion above which psi is taken modulo pi
MAP_REACH = 50.0  #: m; some track position must lie this close to the map's bounding box
VELOCITY_MODES = ("auto", "csv", "positions")

log = logging.getLogger(__name__)
FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class RecordingMeta:
    """What ``meta_data.csv`` says about one recording (INTERACTION defaults where there is none)."""

    location: str
    start_time: str
    origin_lat: float
    origin_lon: float
    speed_limit: float  # m/s, NaN when unknown
    licence: str


@dataclass(frozen=True, eq=False)
class _Rows:
    """All track rows of one recording (vehicle and pedestrian files concatenated)."""

    files: tuple[Path, ...]
    file_index: NDArray[np.intp]  # which file each row came from
    line: NDArray[np.intp]  # line number inside that file
    columns: Mapping[str, NDArray[Any]]


# ---------------------------------------------------------------- discovery

def find_recordings(path: Path) -> list[Path]:
    """The ``vehicle_tracks_NNN.csv`` files under a dataset root, ``recorded_trackfiles/``, one
    recording folder, or the file itself."""
    path = Path(path)
    if not path.exists():
        raise DataError(path, "path", str(path), "does not exist")
    if path.is_file():
        if not path.match(TRACKS_GLOB):
            raise DataError(path, "file name", path.name, f"not a {TRACKS_GLOB} track file")
        return [path]
    for pattern in (TRACKS_GLOB, f"*/{TRACKS_GLOB}", f"recorded_trackfiles/*/{TRACKS_GLOB}"):
        found = sorted(path.glob(pattern))
        if found:
            return found
    return []


def _number(csv_path: Path) -> str:
    return csv_path.stem.removeprefix("vehicle_tracks_")


# ---------------------------------------------------------------- metadata and map

def read_meta(folder: Path, number: str) -> RecordingMeta:
    """The ``meta_data.csv`` row of recording ``number``, or INTERACTION defaults without the file."""
    path = folder / "meta_data.csv"
    if not path.is_file():
        return RecordingMeta(folder.name, "", 0.0, 0.0, float("nan"), "")
    try:
        with path.open(newline="") as f:
            rows = list(csv.DictReader(f, restval=""))
    except (OSError, UnicodeDecodeError, csv.Error) as e:
        raise DataError(path, "file", str(path), f"cannot read: {e}") from None
    header = set(rows[0]) if rows else set()
    for col in META_COLUMNS:
        if col not in header:
            raise DataError(path, col, None, "missing column")
    matching = [r for r in rows if _same_number(r["id"], number)]
    if len(matching) != 1:
        raise DataError(path, "id", number, f"expected one row for recording {number}, found {len(matching)}")
    row = matching[0]
    rate = _meta_float(path, row, "frameRate_hz")
    if abs(rate - 1.0 / DT) > 1e-6:
        raise DataError(path, "frameRate_hz", row["frameRate_hz"], "only 10 Hz recordings are supported")
    lat, lon = _meta_float(path, row, "originLat"), _meta_float(path, row, "originLon")
    if abs(lat) > 90.0 or abs(lon) > 180.0:
        raise DataError(path, "originLat/originLon", (lat, lon), "not a latitude/longitude")
    speed = _meta_float(path, row, "speedLimit_kmh")
    if speed <= 0.0:
        raise DataError(path, "speedLimit_kmh", row["speedLimit_kmh"], "must be positive")
    location = row["locationId"].strip()
    if not location:
        raise DataError(path, "locationId", row["locationId"], "empty")
    return RecordingMeta(location, _start_time(path, row), lat, lon, speed / 3.6, LICENCE)


def _same_number(meta_id: str, number: str) -> bool:
    a, b = meta_id.strip(), number.strip()
    return a == b or (a.isdigit() and b.isdigit() and int(a) == int(b))


def _meta_float(path: Path, row: Mapping[str, str], name: str) -> float:
    try:
        value = float(row[name])
    except (TypeError, ValueError):
        raise DataError(path, name, row[name], "must be a number") from None
    if not np.isfinite(value):
        raise DataError(path, name, row[name], "must be finite")
    return value


_TZ = re.compile(r"^(?:GMT|UTC)\s*(?:([+-])(\d{1,2})(?::?(\d{2}))?)?$", re.IGNORECASE)


_DATE = re.compile(r"^(\d{4})-(\d{1,2})-(\d{1,2})$")
_TIME = re.compile(r"^(\d{1,2}):(\d{1,2}):(\d{1,2})(?:\.(\d{1,6}))?$")  # the release writes 11:30:1.698 too


def _start_time(path: Path, row: Mapping[str, str]) -> str:
    m = _TZ.match(row["timeZone"].strip())
    if m is None:
        raise DataError(path, "timeZone", row["timeZone"], "expected GMT or UTC with an optional offset, e.g. GMT+2")
    sign, hours, minutes = m.groups()
    offset = timedelta(hours=int(hours or 0), minutes=int(minutes or 0)) * (-1 if sign == "-" else 1)
    d, t = _DATE.match(row["date"].strip()), _TIME.match(row["startTime"].strip())
    try:
        if d is None or t is None:
            raise ValueError
        micro = int((t[4] or "0").ljust(6, "0"))  # ".698" is 698 ms, whatever the padding of the seconds
        start = datetime(int(d[1]), int(d[2]), int(d[3]), int(t[1]), int(t[2]), int(t[3]), micro)
    except ValueError:
        raise DataError(path, "date/startTime", f"{row['date']} {row['startTime']}",
                        "not a date (YYYY-M-D) and time (H:M:S[.fff])") from None
    return start.replace(tzinfo=timezone(offset)).isoformat(timespec="milliseconds")


def find_map(csv_path: Path, location: str) -> Path:
    """``maps/<recording>.osm`` under the dataset root, else the single ``maps/<location>*.osm``."""
    folder = csv_path.parent
    maps = folder.parent.parent / "maps"
    own = maps / f"{folder.name}.osm"
    if own.is_file():
        return own
    found = sorted(maps.glob(f"{location}*.osm")) if maps.is_dir() else []
    if len(found) == 1:
        return found[0]
    if found:
        raise DataError(maps, "map", [p.name for p in found], f"several maps match location {location!r}")
    raise DataError(maps, "map", own.name, f"no map for recording {folder.name} (nor a {location}*.osm)")


# ---------------------------------------------------------------- track rows

def _read_rows(csv_path: Path) -> _Rows:
    floats = {c: "float" for c in ("x", "y", "vx", "vy", "psi_rad", "length", "width")}
    kinds = {"track_id": "str", "frame_id": "int", "timestamp_ms": "int", "agent_type": "str", **floats}
    parts = [(csv_path, read_csv_table(csv_path, kinds))]
    pedestrians = csv_path.with_name(f"pedestrian_tracks_{_number(csv_path)}.csv")
    if pedestrians.is_file():
        ped_kinds = {**kinds, "psi_rad": "float?", "length": "float?", "width": "float?"}
        parts.append((pedestrians, read_csv_table(pedestrians, ped_kinds, optional=("psi_rad", "length", "width"))))
    columns: dict[str, NDArray[Any]] = {}
    for name in kinds:
        columns[name] = np.concatenate([p[name] if name in p else np.full(len(p["x"]), np.nan) for _, p in parts])
    sizes = [len(p["x"]) for _, p in parts]
    if sizes[0] == 0:
        raise DataError(csv_path, "rows", 0, "no track rows")
    file_index = np.repeat(np.arange(len(parts)), sizes)
    line = np.concatenate([np.arange(n) + 2 for n in sizes])
    return _Rows(tuple(p for p, _ in parts), file_index, line, columns)


def _fail(rows: _Rows, i: int, field: str, value: object, reason: str) -> DataError:
    return DataError(rows.files[rows.file_index[i]], field, value, f"line {rows.line[i]}: {reason}")


def _agent_types(rows: _Rows) -> NDArray[np.int8]:
    inverse, names = pd.factorize(rows.columns["agent_type"])
    codes = np.empty(len(names), np.int8)
    for k, name in enumerate(names):
        key = str(name).lower()
        if key not in AGENT_TYPES:
            raise _fail(rows, int(np.argmax(inverse == k)), "agent_type", str(name),
                        f"unknown agent type (known: {', '.join(AGENT_TYPES)}, any case)")
        codes[k] = int(AGENT_TYPES[key])
    return codes[inverse]


def _grid_steps(rows: _Rows) -> tuple[NDArray[np.int64], int]:
    ts = rows.columns["timestamp_ms"]
    if (ts < 0).any():
        i = int(np.argmax(ts < 0))
        raise _fail(rows, i, "timestamp_ms", int(ts[i]), "negative: times count from the recording's start")
    t0 = int(ts.min())
    if int(ts.max()) - t0 > MAX_DURATION_MS:
        i = int(np.argmax(ts))
        raise _fail(rows, i, "timestamp_ms", int(ts[i]), f"the recording would span {(int(ts[i]) - t0) / 1000:.0f} s "
                    f"(at most {MAX_DURATION_MS // 1000} s): a timestamp far outside the recording?")
    steps = np.round((ts - t0) / STEP_MS).astype(np.int64)
    off = np.abs(ts - t0 - steps * STEP_MS) > GRID_TOLERANCE_MS
    if off.any():
        i = int(np.argmax(off))
        raise _fail(rows, i, "timestamp_ms", int(ts[i]), "not on the 0.1 s grid of the recording")
    return steps, t0


def _keep_rows(agent: NDArray[np.intp], step: NDArray[np.int64], x: FloatArray, y: FloatArray) -> NDArray[np.bool_]:
    """One row per (agent, step): duplicates resolved as the module docstring says."""
    order = np.lexsort((np.arange(len(agent)), step, agent))
    a, s = agent[order], step[order]
    same = np.r_[False, (a[1:] == a[:-1]) & (s[1:] == s[:-1])]
    keep = np.ones(len(agent), dtype=bool)
    if not same.any():
        return keep
    group = np.cumsum(~same) - 1
    size = np.bincount(group)
    for ag in np.unique(a[size[group] > 1]):
        idx = order[a == ag]  # this agent's rows in step order
        groups = np.split(idx, np.nonzero(np.diff(step[idx]))[0] + 1)
        chosen: list[int] = []
        for k, rows in enumerate(groups):
            if len(rows) > 1:
                target = _predicted(chosen, groups[k + 1:], int(step[rows[0]]), step, x, y)
                best = int(rows[0])
                if target is not None:
                    best = int(rows[np.argmin(np.hypot(x[rows] - target[0], y[rows] - target[1]))])
                keep[rows] = False
                keep[best] = True
                chosen.append(best)
            else:
                chosen.append(int(rows[0]))
    return keep


def _predicted(chosen: list[int], later: list[NDArray[np.intp]], at: int, step: NDArray[np.int64], x: FloatArray,
               y: FloatArray) -> tuple[float, float] | None:
    """Where the track should be at step ``at``: from the last two kept rows, else the nearest single row."""
    if len(chosen) >= 2:
        a, b = chosen[-2], chosen[-1]
        f = (at - step[b]) / (step[b] - step[a])
        return x[b] + f * (x[b] - x[a]), y[b] + f * (y[b] - y[a])
    if chosen:
        return x[chosen[-1]], y[chosen[-1]]
    nxt = next((g for g in later if len(g) == 1), None)
    return (x[nxt[0]], y[nxt[0]]) if nxt is not None else None


# ---------------------------------------------------------------- kinematics

def smoothed_velocity(x: FloatArray, y: FloatArray, valid: NDArray[np.bool_]) -> tuple[FloatArray, FloatArray]:
    """(N, T) velocities as the Savitzky-Golay derivative (window SAVGOL_WINDOW, order 2) of the
    positions over each run of consecutive valid steps; runs shorter than the window fall back to
    central differences. Roadside tracks jitter by centimetres per step, which plain differences
    turn into accelerations of tens of m/s^2."""
    vx, vy = velocity_from_positions(x, y, valid)
    for i in range(valid.shape[0]):
        padded = np.concatenate([[False], valid[i], [False]]).astype(np.int8)
        edges = np.flatnonzero(np.diff(padded))
        for a, b in zip(edges[0::2], edges[1::2]):
            if b - a >= SAVGOL_WINDOW:
                vx[i, a:b] = savgol_filter(x[i, a:b], SAVGOL_WINDOW, 2, deriv=1, delta=DT)
                vy[i, a:b] = savgol_filter(y[i, a:b], SAVGOL_WINDOW, 2, deriv=1, delta=DT)
    return vx, vy


def velocity_from_positions(x: FloatArray, y: FloatArray, valid: NDArray[np.bool_]) -> tuple[FloatArray, FloatArray]:
    """(N, T) velocities by central differences over valid neighbours; NaN where a step has none."""
    prev = np.zeros_like(valid)
    nxt = np.zeros_like(valid)
    prev[:, 1:] = valid[:, 1:] & valid[:, :-1]
    nxt[:, :-1] = valid[:, :-1] & valid[:, 1:]
    out = []
    for p in (x, y):
        back = np.full_like(p, np.nan)
        fwd = np.full_like(p, np.nan)
        back[:, 1:] = (p[:, 1:] - p[:, :-1]) / DT
        fwd[:, :-1] = (p[:, 1:] - p[:, :-1]) / DT
        v = np.where(prev & nxt, (np.nan_to_num(back) + np.nan_to_num(fwd)) / 2.0,
                     np.where(nxt, fwd, np.where(prev, back, np.nan)))
        out.append(np.where(valid, v, np.nan))
    return out[0], out[1]


def csv_velocity_agrees(vx: FloatArray, vy: FloatArray, px: FloatArray, py: FloatArray) -> bool | None:
    """Whether CSV velocities match the position-derived ones (None: too few moving steps to tell)."""
    speed2 = px**2 + py**2
    moving = np.isfinite(speed2) & (speed2 >= CONSISTENT_SPEED**2)
    if moving.sum() < MIN_CONSISTENCY_SAMPLES:
        return None
    ratio = float(np.median((vx[moving] * px[moving] + vy[moving] * py[moving]) / speed2[moving]))
    return CONSISTENT_RATIO[0] <= ratio <= CONSISTENT_RATIO[1]


def psi_is_modulo_pi(psi: FloatArray, vx: FloatArray, vy: FloatArray, valid: NDArray[np.bool_]) -> bool:
    """Whether psi points against the motion at more than ``PSI_OPPOSED_LIMIT`` of the fast steps."""
    moving = valid & np.isfinite(psi) & (np.hypot(vx, vy) >= CONSISTENT_SPEED)
    if moving.sum() < MIN_CONSISTENCY_SAMPLES:
        return False
    opposed = np.cos(psi[moving] - np.arctan2(vy[moving], vx[moving])) < 0.0
    return bool(opposed.mean() > PSI_OPPOSED_LIMIT)


def resolve_heading(psi: FloatArray, vx: FloatArray, vy: FloatArray, valid: NDArray[np.bool_],
                    modulo_pi: bool, vehicle: NDArray[np.bool_] | None = None) -> FloatArray:
    """Heading (N, T) from psi and the direction of motion (module docstring)."""
    moving = valid & (np.hypot(vx, vy) >= MOVING_SPEED)
    ref = pd.DataFrame(np.where(moving, np.arctan2(vy, vx), np.nan)).ffill(axis=1).bfill(axis=1).to_numpy()
    has_psi = np.isfinite(psi)
    # below MOVING_SPEED the tracker's psi can flip by pi (a car rolling back a few cm at a stop
    # line): there the held direction of motion decides, at every step when psi is modulo pi
    slow_vehicle = ~moving & (np.ones(len(psi), bool) if vehicle is None else vehicle)[:, None]
    turn = np.isfinite(ref) & (np.cos(psi - ref) < 0.0) & (modulo_pi | slow_vehicle)
    psi = np.where(turn, psi + np.pi, psi)
    heading = np.where(has_psi, psi, np.nan_to_num(ref))
    return np.where(valid, (heading + np.pi) % (2.0 * np.pi) - np.pi, 0.0)


def _tracks(rows: _Rows, velocity: str) -> tuple[AgentTracks, int]:
    c = rows.columns
    types_per_row = _agent_types(rows)
    steps, t0 = _grid_steps(rows)
    agent, ids = pd.factorize(c["track_id"], sort=True)
    _check_collision(rows, agent)
    _check_one_type(rows, agent, types_per_row)
    _check_sizes(rows)
    keep = _keep_rows(agent, steps, c["x"], c["y"])
    if not keep.all():
        log.warning("%s: %d duplicate (track, timestamp) rows resolved", rows.files[0], int((~keep).sum()))
    n, t = len(ids), int(steps.max()) + 1
    a, s = agent[keep], steps[keep]
    grid: dict[str, FloatArray] = {}
    for name in ("x", "y", "vx", "vy", "psi_rad", "length", "width"):
        arr = np.full((n, t), np.nan)
        arr[a, s] = c[name][keep]
        grid[name] = arr
    valid = np.zeros((n, t), dtype=bool)
    valid[a, s] = True
    types = np.zeros(n, np.int8)
    types[agent] = types_per_row
    _fill_sizes(grid, types)
    vx, vy = _velocities(grid, valid, velocity)
    modulo_pi = psi_is_modulo_pi(grid["psi_rad"], vx, vy, valid)
    heading = resolve_heading(grid["psi_rad"], vx, vy, valid, modulo_pi, types == AgentType.VEHICLE)
    arrays = {k: np.where(valid, v, 0.0) for k, v in
              (("x", grid["x"]), ("y", grid["y"]), ("vx", vx), ("vy", vy), ("length", grid["length"]),
               ("width", grid["width"]))}
    tracks = AgentTracks(ids=np.asarray(ids, dtype=str), types=types, heading=heading, valid=valid, **arrays)
    return tracks, t0


def _check_one_type(rows: _Rows, agent: NDArray[np.intp], types: NDArray[np.int8]) -> None:
    _, first = np.unique(agent, return_index=True)
    differs = types[first][agent] != types
    if differs.any():
        i = int(np.argmax(differs))
        raise _fail(rows, i, "agent_type", str(rows.columns["agent_type"][i]),
                    f"track {rows.columns['track_id'][i]} changes its agent type")


def _check_collision(rows: _Rows, agent: NDArray[np.intp]) -> None:
    if len(rows.files) < 2:
        return
    files_per_agent = pd.Series(rows.file_index).groupby(agent).nunique()
    shared = files_per_agent.index[files_per_agent.to_numpy() > 1]
    if len(shared):
        i = int(np.argmax((agent == shared[0]) & (rows.file_index > 0)))  # report the pedestrian file's row
        raise _fail(rows, i, "track_id", str(rows.columns["track_id"][i]),
                    "used in both the vehicle and the pedestrian file")


def _check_sizes(rows: _Rows) -> None:
    for name in ("length", "width"):
        col = rows.columns[name]
        bad = np.isfinite(col) & (col <= 0.0)
        if bad.any():
            i = int(np.argmax(bad))
            raise _fail(rows, i, name, float(col[i]), "box sizes must be positive")


def _fill_sizes(grid: dict[str, FloatArray], types: NDArray[np.int8]) -> None:
    for k, name in enumerate(("length", "width")):
        default = np.array([DEFAULT_SIZES[AgentType(int(t))][k] for t in types])[:, None]
        grid[name] = np.where(np.isnan(grid[name]), default, grid[name])


def _velocities(grid: dict[str, FloatArray], valid: NDArray[np.bool_], velocity: str) -> tuple[FloatArray, FloatArray]:
    if velocity == "csv":
        return grid["vx"], grid["vy"]
    px, py = smoothed_velocity(grid["x"], grid["y"], valid)
    if velocity == "auto" and csv_velocity_agrees(grid["vx"], grid["vy"], px, py) is not False:
        return grid["vx"], grid["vy"]
    # a step without a valid neighbour has no derivative: keep the CSV value there
    return np.where(np.isfinite(px), px, grid["vx"]), np.where(np.isfinite(py), py, grid["vy"])


# ---------------------------------------------------------------- the recording

def _check_map_reach(map_path: Path, lane_map: LaneMap, tracks: AgentTracks, meta: RecordingMeta) -> None:
    if not lane_map.lanes:
        return
    pts = np.concatenate([lane.centerline for lane in lane_map.lanes.values()])
    lo, hi = pts.min(axis=0) - MAP_REACH, pts.max(axis=0) + MAP_REACH
    x, y = tracks.x[tracks.valid], tracks.y[tracks.valid]
    if len(x) and not ((x >= lo[0]) & (x <= hi[0]) & (y >= lo[1]) & (y <= hi[1])).any():
        raise DataError(map_path, "origin", (meta.origin_lat, meta.origin_lon),
                        f"no track position lies within {MAP_REACH:g} m of the map: wrong map or projection origin")


def _traffic_lights(csv_path: Path, lane_map: LaneMap, projection: Any, t0: int, t: int) -> TrafficLights:
    signals = csv_path.with_name(f"signal_phases_{_number(csv_path)}.csv")
    if not signals.is_file():
        return TrafficLights()
    kmls = sorted(csv_path.parent.glob("*.kml"))
    if not kmls:
        log.warning("%s: signal phases without a .kml: no lane can be associated", signals)
        return TrafficLights()
    if len(kmls) > 1:
        raise DataError(csv_path.parent, "kml", [p.name for p in kmls], "expected one .kml per recording folder")
    lights, association = load_traffic_lights(signals, kmls[0], lane_map, projection, t0, t)
    log.info("%s: %d of %d KML connections mapped to lanelets", kmls[0], association.num_mapped,
             len(association.connections))
    return lights


def load_recording(path: Path, velocity: str = "auto") -> Scenario:
    """One ``vehicle_tracks_NNN.csv`` (or its folder, if it holds one) as a validated Scenario log.

    ``velocity``: ``"auto"``, ``"csv"`` or ``"positions"`` (module docstring).
    """
    if velocity not in VELOCITY_MODES:
        raise ValueError(f"velocity must be one of {VELOCITY_MODES}, not {velocity!r}")
    path = Path(path)
    if path.is_dir():
        found = sorted(path.glob(TRACKS_GLOB))
        if len(found) != 1:
            raise DataError(path, "recording", [p.name for p in found], f"expected exactly one {TRACKS_GLOB}")
        path = found[0]
    if not path.is_file():
        raise DataError(path, "path", str(path), "does not exist")
    folder = path.parent
    meta = read_meta(folder, _number(path))
    map_path = find_map(path, meta.location)
    tracks, t0 = _tracks(_read_rows(path), velocity)
    loaded = load_lanelet2_map(map_path, meta.origin_lat, meta.origin_lon, meta.speed_limit)
    _check_map_reach(map_path, loaded.lane_map, tracks, meta)
    t = tracks.num_steps
    recording = f"{folder.name}/{path.stem}"
    scenario = Scenario(
        id=recording,
        timestamps=np.arange(t, dtype=np.float64) * DT,
        tracks=tracks,
        map=loaded.lane_map,
        metadata=Metadata(source=SOURCE, recording=recording, location=meta.location, start_time=meta.start_time,
                          licence=meta.licence),
        traffic_lights=_traffic_lights(path, loaded.lane_map, loaded.projection, t0, t),
        ego_id=None,
        route=(),
        current_step=0,
    )
    try:
        return scenario.validate()
    except DataValidationError as e:
        raise DataError(path, "scenario", recording, str(e)) from None


__all__ = ["AGENT_TYPES", "DEFAULT_SIZES", "LICENCE", "SOURCE", "TRACK_COLUMNS", "RecordingMeta", "csv_velocity_agrees",
           "find_map", "find_recordings", "load_recording", "psi_is_modulo_pi", "read_meta", "resolve_heading",
           "velocity_from_positions"]
