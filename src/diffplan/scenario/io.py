"""Native on-disk form of a Scenario: one ``.npz`` of plain arrays plus a JSON header.

Loading never unpickles (object arrays are refused) and reads only the members it knows, each
after checking its declared uncompressed size (``MAX_MEMBER_BYTES``, ``MAX_TOTAL_BYTES``) against
the shape its ``.npy`` header declares: a zip bomb or a header claiming terabytes is refused before
anything is allocated. A truncated, edited or hostile file gives a one-line DataError.
"""

from __future__ import annotations

import io
import json
import math
import os
import tempfile
import zipfile
from dataclasses import asdict
from pathlib import Path
from typing import Any, cast

import numpy as np
import shapely
from numpy.typing import NDArray
from shapely.errors import GEOSException

from diffplan.errors import NPY_READ_ERRORS, DataError
from diffplan.scenario.datatypes import (
    AgentTracks,
    DataValidationError,
    Lane,
    LaneKind,
    LaneMap,
    Metadata,
    Scenario,
    TrafficLights,
)

FORMAT_VERSION = 1
_TRACK_ARRAYS = ("x", "y", "heading", "vx", "vy", "length", "width", "valid")


def _pack(polys: list[NDArray[np.float64]]) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    if not polys:
        return np.zeros((0, 2)), np.zeros(1, np.int64)
    offsets = np.concatenate([[0], np.cumsum([len(p) for p in polys])]).astype(np.int64)
    return np.concatenate(polys).astype(np.float64), offsets


def _unpack(points: NDArray[np.float64], offsets: NDArray[np.int64]) -> list[NDArray[np.float64]]:
    """Polylines from packed points; offsets must rise from 0 to len(points) (ValueError if not)."""
    if offsets.ndim != 1 or offsets.dtype.kind not in "iu" or len(offsets) < 1 or points.ndim != 2:
        raise ValueError(f"offsets {offsets.shape} {offsets.dtype} / points {points.shape} are not a packing")
    o = offsets.astype(np.int64)
    if o[0] != 0 or o[-1] != len(points) or (np.diff(o) < 0).any():
        raise ValueError(f"offsets do not rise from 0 to {len(points)}")
    return [points[o[i]:o[i + 1]] for i in range(len(o) - 1)]


def save_scenario(scenario: Scenario, path: str | Path) -> Path:
    """Write atomically (temp file + rename) so a crash never leaves a partial file."""
    path = Path(path)
    lanes = list(scenario.map.lanes.values())
    header = {
        "format_version": FORMAT_VERSION,
        "id": scenario.id,
        "ego_id": scenario.ego_id,
        "route": list(scenario.route),
        "current_step": scenario.current_step,
        "metadata": asdict(scenario.metadata),
        "lanes": [
            {"id": ln.id, "successors": list(ln.successors), "predecessors": list(ln.predecessors),
             "left_neighbors": list(ln.left_neighbors), "right_neighbors": list(ln.right_neighbors),
             "speed_limit": None if np.isnan(ln.speed_limit) else ln.speed_limit,
             "kind": int(ln.kind), "is_intersection": ln.is_intersection}
            for ln in lanes
        ],
        "light_lanes": list(scenario.traffic_lights.lane_ids),
    }
    arrays: dict[str, NDArray[np.generic]] = {
        "header": np.array(json.dumps(header)),
        "timestamps": scenario.timestamps,
        "track_ids": scenario.tracks.ids.astype(str),
        "track_types": scenario.tracks.types,
        "light_states": scenario.traffic_lights.states,
    }
    for name in _TRACK_ARRAYS:
        arrays[f"track_{name}"] = getattr(scenario.tracks, name)
    for name in ("centerline", "left_boundary", "right_boundary"):
        arrays[f"lane_{name}"], arrays[f"lane_{name}_offsets"] = _pack([getattr(ln, name) for ln in lanes])
    arrays["crosswalks"], arrays["crosswalk_offsets"] = _pack(list(scenario.map.crosswalks))
    # drivable areas: exterior rings only plus holes flattened with a ring->polygon index
    rings, owner, is_hole = [], [], []
    for i, poly in enumerate(scenario.map.drivable_areas):
        for j, ring in enumerate([poly.exterior, *poly.interiors]):
            rings.append(np.asarray(ring.coords, dtype=np.float64))
            owner.append(i)
            is_hole.append(j > 0)
    arrays["area_rings"], arrays["area_ring_offsets"] = _pack(rings)
    arrays["area_ring_owner"] = np.asarray(owner, np.int64)
    arrays["area_ring_is_hole"] = np.asarray(is_hole, bool)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp.npz")
    os.close(fd)
    try:
        np.savez_compressed(tmp, **arrays)  # type: ignore[arg-type]
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


#: every member an archive may hold (anything else in the zip is ignored, never decompressed)
MEMBERS = ("header", "timestamps", "track_ids", "track_types", "light_states",
           *(f"track_{n}" for n in _TRACK_ARRAYS),
           *(f"lane_{n}{o}" for n in ("centerline", "left_boundary", "right_boundary") for o in ("", "_offsets")),
           "crosswalks", "crosswalk_offsets", "area_rings", "area_ring_offsets", "area_ring_owner",
           "area_ring_is_hole")
#: bounds on what one archive may make us allocate: per member, and in all (decompressed bytes). A
#: 2-hour SUMO log of 500 vehicles is ~0.6 GB of track arrays; anything larger is corrupted or hostile.
MAX_MEMBER_BYTES = 1 << 30
MAX_TOTAL_BYTES = 2 << 30
_NPY_HEADER_MAX = 10_000
#: what a damaged archive raises while it is read, besides our own DataError
_ARCHIVE_ERRORS: tuple[type[BaseException], ...] = (*NPY_READ_ERRORS, zipfile.LargeZipFile, NotImplementedError,
                                                    RuntimeError)


def _read_member(path: Path, z: zipfile.ZipFile, info: zipfile.ZipInfo) -> NDArray[Any]:
    """One ``.npy`` member, refused before allocating when its declared uncompressed size is too
    large or disagrees with the shape x itemsize its header declares."""
    name = info.filename.removesuffix(".npy")
    if info.file_size > MAX_MEMBER_BYTES:
        raise DataError(path, name, info.file_size, f"declares {info.file_size} bytes (at most {MAX_MEMBER_BYTES})")
    with z.open(info) as f:
        version = np.lib.format.read_magic(f)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(f, max_header_size=_NPY_HEADER_MAX)
        elif version in ((2, 0), (3, 0)):
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(f, max_header_size=_NPY_HEADER_MAX)
        else:
            raise DataError(path, name, version, "unsupported .npy version")
        if dtype.hasobject:
            raise DataError(path, name, str(dtype), "object arrays are never loaded (they would unpickle)")
        nbytes = math.prod(shape) * dtype.itemsize
        if nbytes != info.file_size - f.tell():
            raise DataError(path, name, list(shape), f"shape x itemsize = {nbytes} bytes, but the member holds "
                            f"{info.file_size - f.tell()}")
        arr = np.empty(math.prod(shape), dtype=dtype)
        got = cast(io.BufferedIOBase, f).readinto(arr.view(np.uint8).data) if nbytes else 0
    if got != nbytes:
        raise DataError(path, name, got, f"truncated: {nbytes} bytes expected")
    return arr.reshape(shape[::-1]).T if fortran else arr.reshape(shape)


def _read_archive(path: Path) -> dict[str, NDArray[Any]]:
    with zipfile.ZipFile(path) as z:
        infos = {i.filename.removesuffix(".npy"): i for i in z.infolist() if i.filename.endswith(".npy")}
        known = [infos[m] for m in MEMBERS if m in infos]
        total = sum(i.file_size for i in known)
        if total > MAX_TOTAL_BYTES:
            raise DataError(path, "file", total, f"declares {total} uncompressed bytes (at most {MAX_TOTAL_BYTES})")
        return {i.filename.removesuffix(".npy"): _read_member(path, z, i) for i in known}


def _areas(rings: list[NDArray[np.float64]], owner: NDArray[np.generic],
           is_hole: NDArray[np.generic]) -> list[shapely.Polygon]:
    """Polygons from rings with their owner index: owners 0..K-1, each starting with its exterior."""
    if owner.ndim != 1 or owner.dtype.kind not in "iu" or is_hole.shape != owner.shape or len(owner) != len(rings):
        raise ValueError(f"area_ring_owner {owner.shape} {owner.dtype} / area_ring_is_hole {is_hole.shape} do not "
                         f"index the {len(rings)} area rings")
    groups: dict[int, list[int]] = {}
    for r, o in enumerate(owner.tolist()):
        groups.setdefault(o, []).append(r)
    if sorted(groups) != list(range(len(groups))):
        raise ValueError("area_ring_owner is not the polygon indices 0..K-1")
    areas = []
    for k in range(len(groups)):
        first, *holes = groups[k]
        if bool(is_hole[first]) or not all(bool(is_hole[h]) for h in holes):
            raise ValueError(f"drivable area {k}: its first ring must be the exterior and the rest holes")
        areas.append(shapely.Polygon(rings[first], [rings[h] for h in holes]))
    return areas


def load_scenario(path: str | Path) -> Scenario:
    """Read an archive written by ``save_scenario``; anything malformed is a one-line DataError."""
    path = Path(path)
    try:
        data = _read_archive(path)
    except DataError:
        raise
    except _ARCHIVE_ERRORS as exc:
        raise DataError(path, "file", path.name, f"not a readable scenario archive ({exc})") from None
    except MemoryError:
        raise DataError(path, "file", path.name, "declares arrays too large to load") from None
    header: dict[str, Any] = {}
    try:
        raw = data["header"]
        if raw.dtype.kind != "U" or raw.ndim != 0:
            raise DataError(path, "header", f"{raw.dtype} {raw.shape}", "expected one JSON string")
        parsed = json.loads(str(raw))
        if not isinstance(parsed, dict):
            raise DataError(path, "header", type(parsed).__name__, "the JSON header is not an object")
        header = parsed
        if header.get("format_version") != FORMAT_VERSION:
            raise DataError(path, "format_version", header.get("format_version"), f"expected {FORMAT_VERSION}")
        polys = {n: _unpack(data[f"lane_{n}"], data[f"lane_{n}_offsets"])
                 for n in ("centerline", "left_boundary", "right_boundary")}
        lanes = {}
        for i, meta in enumerate(header["lanes"]):
            lanes[meta["id"]] = Lane(
                id=meta["id"], centerline=polys["centerline"][i], left_boundary=polys["left_boundary"][i],
                right_boundary=polys["right_boundary"][i], successors=tuple(meta["successors"]),
                predecessors=tuple(meta["predecessors"]), left_neighbors=tuple(meta["left_neighbors"]),
                right_neighbors=tuple(meta["right_neighbors"]),
                speed_limit=float("nan") if meta["speed_limit"] is None else float(meta["speed_limit"]),
                kind=LaneKind(meta["kind"]), is_intersection=bool(meta["is_intersection"]))
        if len(lanes) != len(polys["centerline"]):
            raise DataError(path, "lanes", len(lanes), f"the header lists {len(lanes)} lanes (or repeats an id), "
                            f"the arrays hold {len(polys['centerline'])}")
        rings = _unpack(data["area_rings"], data["area_ring_offsets"])
        areas = _areas(rings, data["area_ring_owner"], data["area_ring_is_hole"])
        tracks = AgentTracks(ids=data["track_ids"].astype(str), types=data["track_types"],
                             **{n: data[f"track_{n}"] for n in _TRACK_ARRAYS})
        scenario = Scenario(
            id=header["id"], timestamps=data["timestamps"], tracks=tracks,
            map=LaneMap(lanes=lanes, crosswalks=tuple(_unpack(data["crosswalks"], data["crosswalk_offsets"])),
                        drivable_areas=tuple(areas)),
            metadata=Metadata(**header["metadata"]),
            traffic_lights=TrafficLights(tuple(header["light_lanes"]), data["light_states"]),
            ego_id=header["ego_id"], route=tuple(header["route"]), current_step=int(header["current_step"]))
        return scenario.validate()
    except DataError:
        raise
    except DataValidationError as exc:
        raise DataError(path, "scenario", header.get("id", "?"), str(exc)) from None
    except (KeyError, TypeError, ValueError, IndexError, AttributeError, OverflowError, RecursionError,
            GEOSException) as exc:
        reason = " ".join(str(exc).split())[:200]
        raise DataError(path, "content", type(exc).__name__, f"malformed scenario archive: {reason}") from None
