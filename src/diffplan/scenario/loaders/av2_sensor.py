"""Argoverse 2 sensor-log annotations loader (format ``av2-sensor``).

A recording is one log folder: ``annotations.feather`` (3-D cuboids in the ego frame, one row per
track and lidar sweep ``timestamp_ns``), ``city_SE3_egovehicle.feather`` (ego poses in the city
frame) and the map archive (in the folder or its ``map/`` sub-folder; no stored centrelines, so
lane centrelines are boundary midlines, see :mod:`~diffplan.scenario.loaders.av2_map`).

- Frames: city_T_obj = city_T_ego(t) * ego_T_obj(t) with the ego pose at the annotation's own
  timestamp (nearest pose, at most ``MAX_POSE_GAP_NS`` away; AV2 stores an exact one). Heading is
  the yaw of the composed rotation.
- Time grid: the sweeps are ~10 Hz; each annotation timestamp is snapped to the nearest 0.1 s step
  after the first one, and a snapping error above ``MAX_SNAP_NS`` (or two sweeps on one step) is a
  DataError. Timestamps are seconds from the first sweep.
- Velocities: central differences of positions per track over the real sweep times, one-sided at a
  track's ends and gaps, 0 for a single sample.
- Ego: track ``"ego"`` from the poses at the sweep times (grid steps without a sweep use the pose
  nearest the grid time). The AV2 ego frame has its origin at the rear axle; the box centre is put
  ``AV2_REAR_AXLE_TO_CENTER`` m ahead of it, with the AV2 Ford Fusion Hybrid size.
- Categories (all 30 of the AV2 sensor taxonomy): road vehicles -> VEHICLE; bicycles, motorcycles
  and their riders (BICYCLE, BICYCLIST, MOTORCYCLE, MOTORCYCLIST, WHEELED_RIDER) -> CYCLIST, as
  nuScenes types its two-wheelers; people and animals on foot or in small devices (PEDESTRIAN,
  OFFICIAL_SIGNALER, STROLLER, WHEELCHAIR, WHEELED_DEVICE, DOG, ANIMAL) -> PEDESTRIAN; signs, cones,
  barrels, bollards and trailers carrying signs -> STATIC. Anything else is a DataError.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from diffplan.errors import DataError
from diffplan.scenario.datatypes import DT, AgentTracks, AgentType, DataValidationError, Metadata, Scenario
from diffplan.scenario.loaders.av2 import AV2_EGO_LENGTH, AV2_EGO_WIDTH, check_grid_size, one_line, read_columns
from diffplan.scenario.loaders.av2_map import find_map_file, load_map

SOURCE = "av2-sensor"
LICENCE = "CC BY-NC-SA 4.0"
EGO_ID = "ego"
ANNOTATIONS, POSES = "annotations.feather", "city_SE3_egovehicle.feather"
#: rear axle to box centre of the AV2 vehicle (py123d's estimate for the Ford Fusion Hybrid)
AV2_REAR_AXLE_TO_CENTER = 1.339
MAX_SNAP_NS = 20_000_000  # a sweep more than 20 ms off its 0.1 s step means the log is not 10 Hz
MAX_POSE_GAP_NS = 5_000_000  # poses come at ~100 Hz
GRID_NS = round(DT * 1e9)

_V, _P, _C, _S = AgentType.VEHICLE, AgentType.PEDESTRIAN, AgentType.CYCLIST, AgentType.STATIC
CATEGORIES = {
    **dict.fromkeys(("REGULAR_VEHICLE", "LARGE_VEHICLE", "BUS", "SCHOOL_BUS", "ARTICULATED_BUS", "BOX_TRUCK",
                     "TRUCK", "TRUCK_CAB", "VEHICULAR_TRAILER", "RAILED_VEHICLE"), _V),
    **dict.fromkeys(("BICYCLE", "BICYCLIST", "MOTORCYCLE", "MOTORCYCLIST", "WHEELED_RIDER"), _C),
    **dict.fromkeys(("PEDESTRIAN", "OFFICIAL_SIGNALER", "STROLLER", "WHEELCHAIR", "WHEELED_DEVICE", "DOG",
                     "ANIMAL"), _P),
    **dict.fromkeys(("BOLLARD", "CONSTRUCTION_CONE", "CONSTRUCTION_BARREL", "SIGN", "STOP_SIGN",
                     "MESSAGE_BOARD_TRAILER", "MOBILE_PEDESTRIAN_CROSSING_SIGN", "TRAFFIC_LIGHT_TRAILER"), _S),
}
CITIES = {"ATX": "austin", "DTW": "dearborn", "MIA": "miami", "PAO": "palo-alto", "PIT": "pittsburgh",
          "WDC": "washington-dc"}
_POSE_COLUMNS = ("timestamp_ns", "qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m")
_ANN_COLUMNS = ("timestamp_ns", "track_uuid", "category", "length_m", "width_m", "height_m",
                "qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m", "num_interior_pts")
#: no coordinate (m), size (m) or quaternion component of a log is this large; beyond it a value is
#: corrupted, and differences of two such coordinates would overflow
MAX_ABS_VALUE = 1e9
_MAP_NAME = re.compile(r"log_map_archive_(?P<log>[0-9a-f-]+)____(?P<city>[A-Z]+)_city_\d+\.json$")


def quat_to_matrix(q: NDArray[np.float64]) -> NDArray[np.float64]:
    """Rotation matrices (N, 3, 3) from unit quaternions (N, 4) ordered (w, x, y, z)."""
    w, x, y, z = (q / np.linalg.norm(q, axis=-1, keepdims=True)).T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def _read_feather(path: Path, columns: tuple[str, ...]) -> dict[str, NDArray[np.generic]]:
    import pyarrow as pa
    import pyarrow.feather as pf

    kinds = {name: "OUS" if name in ("track_uuid", "category") else "iu" if name == "timestamp_ns" else "iuf"
             for name in columns}
    try:
        table = pf.read_table(path)
        cols = read_columns(path, table, columns, kinds)
    except (OSError, pa.ArrowException) as e:
        raise DataError(path, "feather", None, f"cannot read: {one_line(e)}") from None
    ts = cols["timestamp_ns"].astype(np.int64)
    bad = np.flatnonzero(ts < 0)
    if bad.size:  # ns since the epoch; a negative one (or a uint64 beyond int64) is corrupted
        raise DataError(path, "timestamp_ns", int(ts[bad[0]]), f"negative at row {int(bad[0])}")
    cols["timestamp_ns"] = ts
    for name in columns:
        if kinds[name] != "iuf":
            continue
        arr = cols[name].astype(np.float64)
        bad = np.flatnonzero(~np.isfinite(arr) | (np.abs(arr) > MAX_ABS_VALUE))
        if bad.size:
            v = float(arr[bad[0]])
            why = "non-finite" if not np.isfinite(v) else f"beyond ±{MAX_ABS_VALUE:g}"
            raise DataError(path, name, v, f"{why} at row {int(bad[0])}")
        cols[name] = arr
    return cols


def _quats(path: Path, cols: dict[str, NDArray[np.generic]]) -> NDArray[np.float64]:
    q = np.stack([cols[k] for k in ("qw", "qx", "qy", "qz")], -1).astype(np.float64)
    norm = np.linalg.norm(q, axis=-1)
    bad = np.flatnonzero(np.abs(norm - 1.0) > 1e-3)
    if bad.size:
        raise DataError(path, "qw", q[bad[0]].tolist(), f"not a unit quaternion at row {int(bad[0])}")
    return q


def _grid(path: Path, stamps: NDArray[np.int64]) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """(sorted unique sweep timestamps, their 0.1 s step index), checking the snapping error."""
    sweeps = np.unique(stamps)
    rel = sweeps - sweeps[0]
    steps = np.rint(rel / GRID_NS).astype(np.int64)
    err = np.abs(rel - steps * GRID_NS)
    if err.max(initial=0) > MAX_SNAP_NS:
        i = int(np.argmax(err))
        raise DataError(path, "timestamp_ns", int(sweeps[i]), f"{err[i] / 1e6:.1f} ms off the 0.1 s grid")
    dup = np.flatnonzero(np.diff(steps) == 0)
    if dup.size:
        raise DataError(path, "timestamp_ns", int(sweeps[dup[0] + 1]), "two sweeps snap to the same 0.1 s step")
    return sweeps, steps


def _nearest_pose(pose_ts: NDArray[np.int64], query: NDArray[np.int64]) -> tuple[NDArray[np.intp], NDArray[np.bool_]]:
    """Index of the pose nearest each query time (pose_ts sorted) and whether it is close enough."""
    hi = np.clip(np.searchsorted(pose_ts, query), 1, len(pose_ts) - 1) if len(pose_ts) > 1 else np.zeros(
        len(query), np.intp)
    lo = np.maximum(hi - 1, 0)
    idx = np.where(np.abs(pose_ts[lo] - query) <= np.abs(pose_ts[hi] - query), lo, hi)
    return idx, np.abs(pose_ts[idx] - query) <= MAX_POSE_GAP_NS


def _differentiate(pos: NDArray[np.float64], times: NDArray[np.float64],
                   valid: NDArray[np.bool_]) -> NDArray[np.float64]:
    """Velocity (N, T, 2) by central differences over valid neighbours, one-sided at ends and gaps."""
    vel = np.zeros_like(pos)
    prev_ok = np.zeros_like(valid)
    prev_ok[:, 1:] = valid[:, 1:] & valid[:, :-1]
    next_ok = np.zeros_like(valid)
    next_ok[:, :-1] = valid[:, :-1] & valid[:, 1:]
    ip = np.arange(pos.shape[1])
    lo = np.where(prev_ok, ip - 1, ip)
    hi = np.where(next_ok, np.minimum(ip + 1, pos.shape[1] - 1), ip)
    moving = hi != lo
    rows = np.arange(pos.shape[0])[:, None]
    dt = times[rows, hi] - times[rows, lo]
    dp = pos[rows, hi] - pos[rows, lo]
    vel[moving] = dp[moving] / dt[moving][:, None]
    return vel


def _poses(folder: Path) -> tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.float64]]:
    """Sorted pose timestamps, rotations (M, 3, 3) and translations (M, 3)."""
    path = folder / POSES
    cols = _read_feather(path, _POSE_COLUMNS)
    ts = cols["timestamp_ns"].astype(np.int64)
    if len(ts) == 0:
        raise DataError(path, "timestamp_ns", 0, "no ego poses (the file has no rows)")
    order = np.argsort(ts, kind="stable")
    rot = quat_to_matrix(_quats(path, cols))
    trans = np.stack([cols["tx_m"], cols["ty_m"], cols["tz_m"]], -1).astype(np.float64)
    return ts[order], rot[order], trans[order]


def _ego_track(steps_ts: NDArray[np.int64], grid_steps: NDArray[np.int64], poses: tuple[
        NDArray[np.int64], NDArray[np.float64], NDArray[np.float64]]) -> dict[str, NDArray[np.float64]]:
    """The ego row on the grid: grid steps with a sweep use its time, the rest the grid time."""
    pose_ts, rot, trans = poses
    t = int(grid_steps[-1]) + 1
    query = steps_ts[0] + np.arange(t, dtype=np.int64) * GRID_NS
    query[grid_steps] = steps_ts
    idx, ok = _nearest_pose(pose_ts, query)
    yaw = np.arctan2(rot[idx, 1, 0], rot[idx, 0, 0])
    centre = trans[idx, :2] + AV2_REAR_AXLE_TO_CENTER * np.stack([np.cos(yaw), np.sin(yaw)], -1)
    times = (pose_ts[idx] - steps_ts[0]) * 1e-9
    vel = _differentiate(centre[None], times[None], ok[None])[0]
    return {"x": centre[:, 0], "y": centre[:, 1], "heading": yaw, "vx": vel[:, 0], "vy": vel[:, 1],
            "length": np.full(t, AV2_EGO_LENGTH), "width": np.full(t, AV2_EGO_WIDTH), "valid": ok}


def _object_rows(path: Path, cols: dict[str, NDArray[np.generic]], poses: tuple[
        NDArray[np.int64], NDArray[np.float64], NDArray[np.float64]]) -> dict[str, NDArray[np.float64]]:
    """City-frame x, y, yaw of every annotation row."""
    pose_ts, rot, trans = poses
    ts = cols["timestamp_ns"].astype(np.int64)
    idx, ok = _nearest_pose(pose_ts, ts)
    if not ok.all():
        i = int(np.flatnonzero(~ok)[0])
        raise DataError(path, "timestamp_ns", int(ts[i]), f"no ego pose within {MAX_POSE_GAP_NS / 1e6:.0f} ms")
    r_obj = quat_to_matrix(_quats(path, cols))
    t_obj = np.stack([cols["tx_m"], cols["ty_m"], cols["tz_m"]], -1).astype(np.float64)
    r_city = rot[idx] @ r_obj
    p_city = np.einsum("nij,nj->ni", rot[idx], t_obj) + trans[idx]
    return {"x": p_city[:, 0], "y": p_city[:, 1], "heading": np.arctan2(r_city[:, 1, 0], r_city[:, 0, 0])}


def _types(path: Path, uuid: NDArray[np.str_], category: NDArray[np.str_], ids: NDArray[np.str_],
           inverse: NDArray[np.intp]) -> NDArray[np.int8]:
    for cat in np.unique(category):
        if cat not in CATEGORIES:
            raise DataError(path, "category", str(cat), "unknown AV2 annotation category")
    codes = np.array([int(CATEGORIES[c]) for c in category], dtype=np.int8)
    types = np.full(len(ids), -1, dtype=np.int8)
    types[inverse] = codes
    if (types[inverse] != codes).any():
        i = int(np.flatnonzero(types[inverse] != codes)[0])
        raise DataError(path, "category", str(category[i]), f"track {uuid[i]} changes category")
    return types


def _object_tracks(path: Path, cols: dict[str, NDArray[np.generic]], sweeps: NDArray[np.int64],
                   grid_steps: NDArray[np.int64], poses: tuple[NDArray[np.int64], NDArray[np.float64],
                                                               NDArray[np.float64]]) -> AgentTracks:
    uuid, category = cols["track_uuid"].astype(str), cols["category"].astype(str)
    ids, inverse = np.unique(uuid, return_inverse=True)
    types = _types(path, uuid, category, ids, inverse)
    for name in ("length_m", "width_m"):
        bad = np.flatnonzero(cols[name] <= 0)  # type: ignore[operator]
        if bad.size:
            raise DataError(path, name, float(cols[name][bad[0]]), f"non-positive size of track {uuid[bad[0]]}")
    rows = _object_rows(path, cols, poses)
    step = grid_steps[np.searchsorted(sweeps, cols["timestamp_ns"].astype(np.int64))]
    n, t = len(ids), int(grid_steps[-1]) + 1
    counts = np.zeros((n, t), np.int64)
    np.add.at(counts, (inverse, step), 1)
    if (counts > 1).any():
        r, s = np.argwhere(counts > 1)[0]
        raise DataError(path, "timestamp_ns", int(sweeps[grid_steps == s][0]), f"track {ids[r]} appears twice")
    out = {k: np.zeros((n, t)) for k in ("x", "y", "heading", "length", "width")}
    for k in ("x", "y", "heading"):
        out[k][inverse, step] = rows[k]
    out["length"][inverse, step] = cols["length_m"]
    out["width"][inverse, step] = cols["width_m"]
    valid = counts == 1
    times = np.zeros((n, t))
    times[inverse, step] = (cols["timestamp_ns"].astype(np.int64) - sweeps[0]) * 1e-9
    vel = _differentiate(np.stack([out["x"], out["y"]], -1), times, valid)
    return AgentTracks(ids=ids.astype(str), types=types, vx=vel[..., 0], vy=vel[..., 1], valid=valid, **out)


def _with_ego(objects: AgentTracks, ego: dict[str, NDArray[np.float64]]) -> AgentTracks:
    def stack(name: str) -> NDArray[np.generic]:
        return np.concatenate([ego[name][None], getattr(objects, name)])

    return AgentTracks(
        ids=np.concatenate([np.array([EGO_ID]), objects.ids]).astype(str),
        types=np.concatenate([np.array([int(AgentType.VEHICLE)], np.int8), objects.types]),
        **{k: stack(k) for k in ("x", "y", "heading", "vx", "vy", "length", "width", "valid")},  # type: ignore[arg-type]
    )


def _log_and_city(folder: Path, map_file: Path) -> tuple[str, str]:
    m = _MAP_NAME.search(map_file.name)
    if m is None:
        return folder.name, ""
    return m["log"], CITIES.get(m["city"], m["city"].lower())


def find_recordings(path: Path) -> list[Path]:
    """Every log folder (holding ``city_SE3_egovehicle.feather``) under ``path``, or the one it is in."""
    path = Path(path)
    if path.is_file():
        path = path.parent.parent if path.parent.name == "map" else path.parent
    if (path / POSES).is_file():
        return [path]
    return sorted(p.parent for p in path.rglob(POSES))


def load_recording(path: Path) -> Scenario:
    """One AV2 sensor log folder as a validated Scenario (objects and the ego in the city frame)."""
    recs = find_recordings(Path(path))
    if len(recs) != 1:
        raise DataError(path, "log", [str(r) for r in recs], "expected exactly one AV2 sensor log folder")
    folder = recs[0]
    ann_path = folder / ANNOTATIONS
    cols = _read_feather(ann_path, _ANN_COLUMNS)
    if len(cols["timestamp_ns"]) == 0:
        raise DataError(ann_path, "timestamp_ns", 0, "no annotations")
    if EGO_ID in set(cols["track_uuid"].astype(str).tolist()):
        raise DataError(ann_path, "track_uuid", EGO_ID, "clashes with the ego track id")
    sweeps, grid_steps = _grid(ann_path, cols["timestamp_ns"].astype(np.int64))
    poses = _poses(folder)
    # every grid step gets an ego pose, and the poses come at ~100 Hz: more steps than pose rows is corrupted
    check_grid_size(ann_path, "timestamp_ns", len(np.unique(cols["track_uuid"])) + 1, int(grid_steps[-1]) + 1,
                    len(poses[0]))
    tracks = _with_ego(_object_tracks(ann_path, cols, sweeps, grid_steps, poses),
                       _ego_track(sweeps, grid_steps, poses))
    map_file = find_map_file(folder)
    log_id, city = _log_and_city(folder, map_file)
    scenario = Scenario(
        id=log_id,
        timestamps=np.arange(tracks.num_steps, dtype=np.float64) * DT,
        tracks=tracks,
        map=load_map(map_file).lane_map,
        metadata=Metadata(source=SOURCE, recording=log_id, location=city, licence=LICENCE),
        ego_id=EGO_ID,
    )
    try:
        return scenario.validate()
    except DataValidationError as e:
        raise DataError(folder, "scenario", log_id, str(e)) from None
