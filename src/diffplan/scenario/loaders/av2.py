"""Argoverse 2 motion-forecasting loader (format ``av2-forecasting``).

A recording is one ``scenario_<id>.parquet`` (AV2 motion-forecasting schema, one row per track and
timestep, 10 Hz) with its ``log_map_archive_<id>.json`` beside it. Positions are city metres; the
ego track is ``"AV"``. The map is read by :mod:`diffplan.scenario.loaders.av2_map`.

Object types: vehicle, bus -> VEHICLE; pedestrian -> PEDESTRIAN; cyclist, motorcyclist -> CYCLIST;
static, background, construction, riderless_bicycle, unknown -> STATIC (AV2 leaves these without a
motion model or class; they are treated as obstacles). AV2 forecasting has no box sizes, so every
track gets a per-type default (``DEFAULT_SIZES``, length x width in metres; the AV gets the AV2
Ford Fusion Hybrid size). ``start_time`` stays empty: AV2 timestamps are not wall-clock dates.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from diffplan.errors import DataError
from diffplan.scenario.datatypes import DT, AgentTracks, AgentType, DataValidationError, Metadata, Scenario
from diffplan.scenario.loaders.av2_map import MAP_GLOB, find_map_file, load_map

if TYPE_CHECKING:
    import pyarrow as pa

SOURCE = "av2-forecasting"
LICENCE = "CC BY-NC-SA 4.0"
EGO_ID = "AV"
#: AV2 vehicle (Ford Fusion Hybrid, mirrors included), as estimated by py123d from the model and LiDAR
AV2_EGO_LENGTH, AV2_EGO_WIDTH = 4.869, 2.127

TYPES = {
    "vehicle": AgentType.VEHICLE, "bus": AgentType.VEHICLE,
    "pedestrian": AgentType.PEDESTRIAN,
    "cyclist": AgentType.CYCLIST, "motorcyclist": AgentType.CYCLIST,
    "static": AgentType.STATIC, "background": AgentType.STATIC, "construction": AgentType.STATIC,
    "riderless_bicycle": AgentType.STATIC, "unknown": AgentType.STATIC,
}
#: (length, width) per AV2 object type (close to the av2-api visualisation estimates)
DEFAULT_SIZES = {
    "vehicle": (4.5, 2.0), "bus": (12.0, 2.5), "pedestrian": (0.7, 0.7), "cyclist": (2.0, 0.7),
    "motorcyclist": (2.2, 0.9), "riderless_bicycle": (1.8, 0.6), "static": (1.0, 1.0),
    "background": (1.0, 1.0), "construction": (1.0, 1.0), "unknown": (1.0, 1.0),
}
COLUMNS = ("observed", "track_id", "object_type", "object_category", "timestep", "position_x", "position_y",
           "heading", "velocity_x", "velocity_y", "start_timestamp", "end_timestamp", "num_timestamps",
           "focal_track_id", "city")
_FLOAT_COLUMNS = ("position_x", "position_y", "heading", "velocity_x", "velocity_y")
_KINDS = {**dict.fromkeys(("timestep", "num_timestamps"), "iu"),
          **dict.fromkeys((*_FLOAT_COLUMNS, "start_timestamp", "end_timestamp"), "iuf"),
          **dict.fromkeys(("track_id", "object_type", "focal_track_id", "city"), "OUS")}
#: longest recording either AV2 loader accepts, in 0.1 s steps (10 min; AV2 forecasting scenarios
#: are 11 s, sensor logs ~15 s). Sizes come from the file, so they are bounded before allocating.
MAX_STEPS = 6000
#: most rows of one parquet or feather table (AV2 files hold ~1e4)
MAX_ROWS = 2_000_000
#: most (track, step) cells of the dense track arrays (~40 MB per array; real scenarios hold < 1e5)
MAX_CELLS = 5_000_000


def check_grid_size(path: Path, field: str, n: int, t: int, rows: int) -> None:
    """Refuse a (tracks, steps) grid that no real recording needs before it is allocated: more steps
    than MAX_STEPS or than rows (every step holds at least the ego's row), or more than MAX_CELLS."""
    if t > MAX_STEPS or t > rows:
        raise DataError(path, field, t, f"{t} steps: more than the {min(MAX_STEPS, rows)} allowed "
                        f"(at most {MAX_STEPS} = {MAX_STEPS * DT:.0f} s, and not more than the {rows} rows)")
    if n * t > MAX_CELLS:
        raise DataError(path, field, t, f"{n} tracks x {t} steps exceeds the {MAX_CELLS} cells a recording may hold")


def read_columns(path: Path, table: pa.Table, columns: Sequence[str],
                 kinds: Mapping[str, str] | None = None) -> dict[str, NDArray[np.generic]]:
    """Named columns of a pyarrow table as numpy arrays; a missing or null-holding column, or one whose
    numpy dtype kind is not in ``kinds[name]`` (e.g. "iu" integers, "iuf" numbers), is a DataError."""
    if table.num_rows > MAX_ROWS:
        raise DataError(path, "rows", table.num_rows, f"more than the {MAX_ROWS} rows a recording may hold")
    try:
        names = list(table.column_names)
    except UnicodeDecodeError as exc:  # a flipped byte in the schema: pyarrow decodes names lazily
        raise DataError(path, "schema", None, f"a column name is not UTF-8, the file is corrupted ({exc})") from None
    # a corrupted file can hold offsets that make each string span the whole buffer (gigabytes once
    # converted): check every buffer against its offsets first (raises ArrowInvalid)
    table.select([c for c in columns if c in names]).validate(full=True)
    out: dict[str, NDArray[np.generic]] = {}
    for name in columns:
        if name not in names:
            raise DataError(path, name, None, f"missing column (have {', '.join(names)})")
        col = table.column(name)
        if col.null_count:
            raise DataError(path, name, None, f"{col.null_count} null values")
        arr = col.to_numpy(zero_copy_only=False)
        allowed = (kinds or {}).get(name)
        if allowed is not None and arr.dtype.kind not in allowed:
            raise DataError(path, name, str(col.type), "wrong column type (expected "
                            f"{'integers' if allowed == 'iu' else 'numbers' if allowed == 'iuf' else 'text'})")
        out[name] = arr
    return out


def _read_parquet(path: Path) -> dict[str, NDArray[np.generic]]:
    import pyarrow as pa
    import pyarrow.parquet as pq

    try:
        table = pq.read_table(path)
        return read_columns(path, table, COLUMNS, _KINDS)
    except (OSError, pa.ArrowException) as e:
        raise DataError(path, "parquet", None, f"cannot read: {one_line(e)}") from None


def one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return text[:200] + ("..." if len(text) > 200 else "")


def _single(path: Path, cols: dict[str, NDArray[np.generic]], name: str) -> object:
    values = np.unique(cols[name])
    if len(values) != 1:
        raise DataError(path, name, values[:3].tolist(), "must be the same on every row")
    first = values[0]
    return first.item() if isinstance(first, np.generic) else first


def _num_steps(path: Path, cols: dict[str, NDArray[np.generic]]) -> int:
    """T from num_timestamps, checked against the start/end timestamps (ns) and the timestep column."""
    t = int(_single(path, cols, "num_timestamps"))  # type: ignore[call-overload]
    if t < 1:
        raise DataError(path, "num_timestamps", t, "must be at least 1")
    check_grid_size(path, "num_timestamps", 1, t, len(cols["timestep"]))
    span = (float(_single(path, cols, "end_timestamp")) - float(_single(path, cols, "start_timestamp"))) * 1e-9  # type: ignore[arg-type]
    if abs(span - (t - 1) * DT) > 0.5 * DT:
        raise DataError(path, "end_timestamp", span, f"span does not match {t} steps of {DT} s")
    steps = cols["timestep"].astype(np.int64)
    bad = np.flatnonzero((steps < 0) | (steps >= t))
    if bad.size:
        raise DataError(path, "timestep", int(steps[bad[0]]), f"outside [0, {t})")
    return t


def _check_rows(path: Path, cols: dict[str, NDArray[np.generic]], track_ids: NDArray[np.str_]) -> None:
    for name in _FLOAT_COLUMNS:
        arr = cols[name].astype(np.float64)
        bad = np.flatnonzero(~np.isfinite(arr))
        if bad.size:
            i = int(bad[0])
            raise DataError(path, name, float(arr[i]),
                            f"non-finite at track {track_ids[i]} timestep {cols['timestep'][i]}")
    for otype in np.unique(cols["object_type"].astype(str)):
        if otype not in TYPES:
            raise DataError(path, "object_type", otype, f"unknown object type; known: {', '.join(TYPES)}")


def _tracks(path: Path, cols: dict[str, NDArray[np.generic]], t: int) -> AgentTracks:
    tid = cols["track_id"].astype(str)
    _check_rows(path, cols, tid)
    ids, first, row_track = np.unique(tid, return_index=True, return_inverse=True)
    order = np.argsort(first)  # keep the file's track order
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    n, rows, steps = len(ids), rank[row_track], cols["timestep"].astype(np.int64)
    check_grid_size(path, "track_id", n, t, len(tid))
    counts = np.zeros((n, t), np.int64)
    np.add.at(counts, (rows, steps), 1)
    if (counts > 1).any():
        r, s = np.argwhere(counts > 1)[0]
        raise DataError(path, "timestep", int(s), f"track {ids[order[r]]} has several rows at this timestep")
    otype = cols["object_type"].astype(str)
    track_types = np.empty(n, dtype=object)
    for i, j in enumerate(order):
        kinds = np.unique(otype[tid == ids[j]])
        if len(kinds) != 1:
            raise DataError(path, "object_type", kinds.tolist(), f"track {ids[j]} changes object type")
        track_types[i] = kinds[0]
    arrays = {name: np.zeros((n, t)) for name in ("x", "y", "heading", "vx", "vy", "length", "width")}
    for name, col in zip(("x", "y", "heading", "vx", "vy"), _FLOAT_COLUMNS):
        arrays[name][rows, steps] = cols[col].astype(np.float64)
    valid = counts == 1
    out_ids = ids[order].astype(str)
    for i, otype_i in enumerate(track_types):
        size = (AV2_EGO_LENGTH, AV2_EGO_WIDTH) if out_ids[i] == EGO_ID else DEFAULT_SIZES[otype_i]
        arrays["length"][i, valid[i]], arrays["width"][i, valid[i]] = size
    types = np.array([int(TYPES[o]) for o in track_types], dtype=np.int8)
    return AgentTracks(ids=out_ids, types=types, valid=valid, **arrays)


def _scenario_id(parquet: Path) -> str:
    return parquet.stem.removeprefix("scenario_")


def _map_for(parquet: Path) -> Path:
    own = parquet.with_name(f"log_map_archive_{_scenario_id(parquet)}.json")
    return own if own.is_file() else find_map_file(parquet.parent)


def find_recordings(path: Path) -> list[Path]:
    """Every ``scenario_*.parquet`` under ``path`` (or the one ``path`` is or sits beside)."""
    path = Path(path)
    if path.is_file():
        if path.match("scenario_*.parquet"):
            return [path]
        path = path.parent
    return sorted(path.rglob("scenario_*.parquet"))


def load_recording(path: Path) -> Scenario:
    """One scenario parquet (or its folder) and its map archive as a validated Scenario."""
    path = Path(path)
    if path.is_dir():
        found = sorted(path.glob("scenario_*.parquet"))
        if len(found) != 1:
            raise DataError(path, "scenario", [p.name for p in found], "expected exactly one scenario_*.parquet")
        path = found[0]
    cols = _read_parquet(path)
    t = _num_steps(path, cols)
    tracks = _tracks(path, cols, t)
    if EGO_ID not in tracks.index:
        raise DataError(path, "track_id", EGO_ID, "no AV track")
    sid = _scenario_id(path)
    av2_map = load_map(_map_for(path))
    scenario = Scenario(
        id=sid,
        timestamps=np.arange(t, dtype=np.float64) * DT,
        tracks=tracks,
        map=av2_map.lane_map,
        metadata=Metadata(source=SOURCE, recording=sid, location=str(_single(path, cols, "city")), licence=LICENCE),
        ego_id=EGO_ID,
    )
    try:
        return scenario.validate()
    except DataValidationError as e:
        raise DataError(path, "scenario", sid, str(e)) from None


__all__ = ["COLUMNS", "DEFAULT_SIZES", "EGO_ID", "MAP_GLOB", "MAX_CELLS", "MAX_ROWS", "MAX_STEPS", "TYPES",
           "check_grid_size", "find_recordings", "load_recording", "one_line", "read_columns"]
