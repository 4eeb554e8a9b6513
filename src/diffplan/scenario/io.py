"""Native on-disk form of a Scenario: one ``.npz`` of plain arrays plus a JSON header.

Loading never unpickles (``allow_pickle=False``); a truncated or edited file gives a DataError.
"""

from __future__ import annotations

import json
import os
import tempfile
import zipfile
from dataclasses import asdict
from pathlib import Path

import numpy as np
import shapely
from numpy.typing import NDArray

from diffplan.errors import DataError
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
    return [points[offsets[i]:offsets[i + 1]] for i in range(len(offsets) - 1)]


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


def load_scenario(path: str | Path) -> Scenario:
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (zipfile.BadZipFile, EOFError, OSError, ValueError) as exc:
        raise DataError(path, "file", path.name, f"not a readable scenario archive ({exc})") from None
    try:
        header = json.loads(str(data["header"]))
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
        rings = _unpack(data["area_rings"], data["area_ring_offsets"])
        areas = []
        for i in sorted(set(data["area_ring_owner"].tolist())):
            mine = [r for r, o, h in zip(rings, data["area_ring_owner"], data["area_ring_is_hole"]) if o == i]
            areas.append(shapely.Polygon(mine[0], mine[1:]))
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
    except (KeyError, TypeError, ValueError, IndexError, json.JSONDecodeError) as exc:
        raise DataError(path, "content", type(exc).__name__, f"malformed scenario archive: {exc}") from None
