"""Argoverse 2 loaders (forecasting parquet, sensor-log annotations) and the map archive reader."""

from __future__ import annotations

import json
import shutil
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.feather as pf
import pyarrow.parquet as pq
import pytest
import shapely

from diffplan.errors import DataError
from diffplan.scenario.datatypes import AgentType, Scenario
from diffplan.scenario.loaders import av2, av2_sensor, get_loader
from diffplan.scenario.loaders.av2_map import load_map


@pytest.fixture(scope="module")
def mf_dir(data_root: Path) -> Path:
    return data_root / "av2" / "forecasting_0a1e6f0a"


@pytest.fixture(scope="module")
def sensor_dir(data_root: Path) -> Path:
    return data_root / "av2" / "sensor_7fab2350"


@pytest.fixture(scope="module")
def mf(mf_dir: Path) -> Scenario:
    return av2.load_recording(mf_dir)


@pytest.fixture(scope="module")
def sensor(sensor_dir: Path) -> Scenario:
    return av2_sensor.load_recording(sensor_dir)


def _map_json(folder: Path) -> dict[str, Any]:
    (path,) = sorted(folder.glob("log_map_archive_*.json"))
    data: dict[str, Any] = json.loads(path.read_text())
    return data


# ---------------------------------------------------------------- motion forecasting

def test_forecasting_scenario_matches_the_readme_and_the_parquet(mf_dir: Path, mf: Scenario) -> None:
    assert get_loader("av2-forecasting") is av2
    (parquet,) = av2.find_recordings(mf_dir)
    table = pq.read_table(parquet)
    assert mf.num_steps == 110  # README: 11 s at 10 Hz
    np.testing.assert_allclose(np.diff(mf.timestamps), 0.1)
    unique = pc.unique(table.column("track_id")).to_pylist()
    assert len(unique) == 58 and mf.tracks.num_agents == 58  # README: 58 tracks including the AV
    assert set(mf.tracks.ids) == set(unique)
    assert mf.ego_id == "AV" and mf.tracks.valid[mf.ego_index].all()
    assert int(mf.tracks.valid.sum()) == table.num_rows
    assert mf.id == mf.metadata.recording == parquet.stem.removeprefix("scenario_")
    assert (mf.metadata.source, mf.metadata.location, mf.metadata.licence) == (
        "av2-forecasting", "austin", "CC BY-NC-SA 4.0")
    # per-type counts from the parquet with the brief's table
    brief = {"vehicle": AgentType.VEHICLE, "bus": AgentType.VEHICLE, "pedestrian": AgentType.PEDESTRIAN,
             "cyclist": AgentType.CYCLIST, "motorcyclist": AgentType.CYCLIST}
    per_track = dict(zip(table.column("track_id").to_pylist(), table.column("object_type").to_pylist()))
    expected = Counter(brief.get(t, AgentType.STATIC) for t in per_track.values())
    assert Counter(AgentType(t) for t in mf.tracks.types) == expected


def test_forecasting_states_are_the_parquet_rows(mf_dir: Path, mf: Scenario) -> None:
    table = pq.read_table(next(mf_dir.glob("scenario_*.parquet"))).to_pandas()
    for _, row in table.sample(50, random_state=0).iterrows():
        i, k = mf.tracks.index[row.track_id], int(row.timestep)
        assert mf.tracks.valid[i, k]
        assert (mf.tracks.x[i, k], mf.tracks.y[i, k]) == (row.position_x, row.position_y)
        assert (mf.tracks.vx[i, k], mf.tracks.heading[i, k]) == (row.velocity_x, row.heading)


def test_forecasting_map_counts_and_stored_centrelines(mf_dir: Path, mf: Scenario) -> None:
    raw = _map_json(mf_dir)
    assert len(mf.map.lanes) == len(raw["lane_segments"]) == 71
    assert len(mf.map.crosswalks) == len(raw["pedestrian_crossings"])
    assert len(mf.map.drivable_areas) == len(raw["drivable_areas"])
    for key, seg in raw["lane_segments"].items():
        lane = mf.map.lanes[key]
        np.testing.assert_array_equal(lane.centerline, [[p["x"], p["y"]] for p in seg["centerline"]])
        assert lane.is_intersection == seg["is_intersection"]
        assert np.isnan(lane.speed_limit)
        assert lane.kind.name == seg["lane_type"]


def test_dropped_references_are_exactly_those_outside_the_crop(mf_dir: Path, sensor_dir: Path) -> None:
    for folder in (mf_dir, sensor_dir):
        path = next(folder.glob("log_map_archive_*.json"))
        raw = json.loads(path.read_text())["lane_segments"]
        ids = {int(k) for k in raw}
        outside = sum(r not in ids for seg in raw.values() for r in seg["successors"] + seg["predecessors"])
        outside += sum(seg[n] is not None and seg[n] not in ids for seg in raw.values()
                       for n in ("left_neighbor_id", "right_neighbor_id"))
        parsed = load_map(path)
        assert parsed.dropped_references == outside > 0
        for key, seg in raw.items():
            kept = parsed.lane_map.lanes[key].successors
            assert kept == tuple(str(r) for r in seg["successors"] if r in ids)


def test_the_av_drives_inside_lanes(mf: Scenario) -> None:
    e = mf.ego_index
    inside = [bool(mf.map.lanes_containing(mf.tracks.x[e, k], mf.tracks.y[e, k])) for k in range(mf.num_steps)]
    assert np.mean(inside) >= 0.9


# ---------------------------------------------------------------- sensor log

def test_sensor_log_matches_the_readme_and_the_feathers(sensor_dir: Path, sensor: Scenario) -> None:
    assert get_loader("av2-sensor") is av2_sensor
    assert av2_sensor.find_recordings(sensor_dir.parent) == [sensor_dir]
    ann = pf.read_table(sensor_dir / "annotations.feather")
    assert sensor.num_steps == 156  # README: 15.5 s at 10 Hz -> 156 sweeps
    np.testing.assert_allclose(np.diff(sensor.timestamps), 0.1)
    uuids = pc.unique(ann.column("track_uuid")).to_pylist()
    assert sensor.tracks.num_agents == len(uuids) + 1
    assert sensor.ego_id == "ego" and sensor.tracks.valid[sensor.ego_index].all()
    assert int(sensor.tracks.valid.sum()) == ann.num_rows + sensor.num_steps
    assert sensor.metadata.recording == "7fab2350-7eaf-3b7e-a39d-6937a4c1bede"
    assert sensor.metadata.location == "pittsburgh"
    per_track = dict(zip(ann.column("track_uuid").to_pylist(), ann.column("category").to_pylist()))
    counts = Counter(AgentType(t) for t, i in zip(sensor.tracks.types, sensor.tracks.ids) if i != "ego")
    assert counts[AgentType.VEHICLE] == sum(c in ("REGULAR_VEHICLE", "BOX_TRUCK", "TRUCK_CAB", "VEHICULAR_TRAILER")
                                            for c in per_track.values())
    assert counts[AgentType.STATIC] == sum(c in ("BOLLARD", "CONSTRUCTION_CONE") for c in per_track.values())


def test_sensor_ego_follows_the_pose_file(sensor_dir: Path, sensor: Scenario) -> None:
    poses = pf.read_table(sensor_dir / "city_SE3_egovehicle.feather").to_pandas().set_index("timestamp_ns")
    sweeps = np.unique(pf.read_table(sensor_dir / "annotations.feather").column("timestamp_ns").to_numpy())
    e = sensor.ego_index
    for k in (0, 77, 155):
        p = poses.loc[sweeps[k]]
        yaw = 2 * np.arctan2(p.qz, p.qw)  # the ego is close to level: yaw from the z rotation alone
        assert abs(np.angle(np.exp(1j * (sensor.tracks.heading[e, k] - yaw)))) < 0.02
        centre = np.array([p.tx_m, p.ty_m]) + 1.339 * np.array([np.cos(yaw), np.sin(yaw)])
        np.testing.assert_allclose([sensor.tracks.x[e, k], sensor.tracks.y[e, k]], centre, atol=0.05)
    np.testing.assert_allclose(sensor.tracks.length[e], 4.869)


def test_sensor_map_uses_boundary_midlines(sensor_dir: Path, sensor: Scenario) -> None:
    raw = _map_json(sensor_dir)
    assert len(sensor.map.lanes) == len(raw["lane_segments"]) == 183
    for key, seg in raw["lane_segments"].items():
        left = np.array([[p["x"], p["y"]] for p in seg["left_lane_boundary"]])
        right = np.array([[p["x"], p["y"]] for p in seg["right_lane_boundary"]])
        cl = sensor.map.lanes[key].centerline
        np.testing.assert_allclose(cl[0], (left[0] + right[0]) / 2)
        np.testing.assert_allclose(cl[-1], (left[-1] + right[-1]) / 2)


def test_sensor_motion_is_plausible(sensor: Scenario) -> None:
    e = sensor.ego_index
    inside = [bool(sensor.map.lanes_containing(sensor.tracks.x[e, k], sensor.tracks.y[e, k]))
              for k in range(0, sensor.num_steps, 5)]
    assert np.mean(inside) >= 0.9
    moving = sensor.tracks.valid & (sensor.tracks.speed > 3.0) & (sensor.tracks.types[:, None] == AgentType.VEHICLE)
    course = np.arctan2(sensor.tracks.vy, sensor.tracks.vx)
    assert np.median(np.abs(np.angle(np.exp(1j * (course - sensor.tracks.heading))))[moving]) < 0.1
    assert sensor.tracks.speed[sensor.tracks.valid].max() < 30.0


# ---------------------------------------------------------------- a hand-made sensor log

_LANE = {"id": 1, "is_intersection": False, "lane_type": "VEHICLE", "successors": [], "predecessors": [],
         "left_neighbor_id": None, "right_neighbor_id": None,
         "left_lane_boundary": [{"x": 0.0, "y": 2.0, "z": 0.0}, {"x": 0.0, "y": 40.0, "z": 0.0}],
         "right_lane_boundary": [{"x": 20.0, "y": 2.0, "z": 0.0}, {"x": 20.0, "y": 40.0, "z": 0.0}]}


def _quat_z(yaw: float) -> dict[str, float]:
    return {"qw": float(np.cos(yaw / 2)), "qx": 0.0, "qy": 0.0, "qz": float(np.sin(yaw / 2))}


def _hand_log(tmp_path: Path, ego_x: list[float] | None = None, category: str = "REGULAR_VEHICLE") -> Path:
    """Ego parked at (10, 20) facing +y (yaw 90 deg); one car 0, 1, 2 m ahead of it in its frame."""
    folder = tmp_path / "log"
    folder.mkdir(exist_ok=True)
    t0 = 315966253660357000
    sweeps = [t0, t0 + 100_000_000, t0 + 200_000_000]
    pose_ts = sorted([*sweeps, t0 + 50_000_000, t0 + 150_000_000])
    poses = {"timestamp_ns": pose_ts, **{k: [v] * 5 for k, v in _quat_z(np.pi / 2).items()},
             "tx_m": [10.0] * 5, "ty_m": [20.0] * 5, "tz_m": [0.0] * 5}
    pf.write_feather(pa.table(poses), folder / "city_SE3_egovehicle.feather")
    ann = {"timestamp_ns": sweeps, "track_uuid": ["car"] * 3, "category": [category] * 3,
           "length_m": [4.0] * 3, "width_m": [2.0] * 3, "height_m": [1.5] * 3,
           **{k: [v] * 3 for k, v in _quat_z(0.0).items()},
           "tx_m": ego_x or [0.0, 1.0, 2.0], "ty_m": [0.0] * 3, "tz_m": [0.0] * 3, "num_interior_pts": [10] * 3}
    pf.write_feather(pa.table(ann), folder / "annotations.feather")
    archive = {"lane_segments": {"1": _LANE}, "pedestrian_crossings": {}, "drivable_areas": {}}
    name = "log_map_archive_00000000-0000-0000-0000-000000000000____PIT_city_1.json"
    (folder / name).write_text(json.dumps(archive))
    return folder


def test_hand_made_ego_frame_to_city_transform(tmp_path: Path) -> None:
    s = av2_sensor.load_recording(_hand_log(tmp_path))
    car, ego = s.tracks.index["car"], s.ego_index
    # ego-frame (0, 0) is the ego pose itself; +x in the ego frame is +y in the city (yaw 90 deg)
    np.testing.assert_allclose(s.tracks.x[car], [10.0, 10.0, 10.0], atol=1e-9)
    np.testing.assert_allclose(s.tracks.y[car], [20.0, 21.0, 22.0], atol=1e-9)
    np.testing.assert_allclose(s.tracks.heading[car], np.pi / 2, atol=1e-9)
    np.testing.assert_allclose(s.tracks.vy[car], 10.0, atol=1e-6)  # 1 m per 0.1 s, central and one-sided
    np.testing.assert_allclose(s.tracks.vx[car], 0.0, atol=1e-6)
    np.testing.assert_allclose(s.tracks.x[ego], 10.0, atol=1e-9)
    np.testing.assert_allclose(s.tracks.y[ego], 20.0 + 1.339, atol=1e-9)  # box centre ahead of the rear axle
    np.testing.assert_allclose(s.tracks.speed[ego], 0.0, atol=1e-9)
    assert s.metadata.recording == "00000000-0000-0000-0000-000000000000"
    np.testing.assert_allclose(s.map.lanes["1"].centerline, [[10.0, 2.0], [10.0, 40.0]])


def test_single_sample_track_has_zero_velocity(tmp_path: Path) -> None:
    folder = _hand_log(tmp_path)
    table = pf.read_table(folder / "annotations.feather")
    table = table.set_column(1, "track_uuid", pa.array(["a", "b", "c"]))
    pf.write_feather(table, folder / "annotations.feather")
    s = av2_sensor.load_recording(folder)
    for tid in "abc":
        assert s.tracks.valid[s.tracks.index[tid]].sum() == 1
        np.testing.assert_array_equal(s.tracks.speed[s.tracks.index[tid]], 0.0)


# ---------------------------------------------------------------- bad input (tmp_path copies)

def _copy_mf(tmp_path: Path, mf_dir: Path) -> tuple[Path, Path]:
    dst = tmp_path / "mf"
    shutil.copytree(mf_dir, dst)
    return next(dst.glob("scenario_*.parquet")), next(dst.glob("log_map_archive_*.json"))


def _raises(path: Path, loader: Any, target: Path) -> DataError:
    with pytest.raises(DataError) as info:
        loader.load_recording(path)
    assert info.value.path == str(target)
    return info.value


def test_forecasting_bad_parquet(tmp_path: Path, mf_dir: Path) -> None:
    parquet, _ = _copy_mf(tmp_path, mf_dir)
    table = pq.read_table(parquet)
    pq.write_table(table.drop_columns(["heading"]), parquet)
    assert _raises(parquet, av2, parquet).field == "heading"

    x = table.column("position_x").to_numpy().copy()
    x[5] = np.nan
    pq.write_table(table.set_column(table.schema.get_field_index("position_x"), "position_x", pa.array(x)), parquet)
    err = _raises(parquet, av2, parquet)
    assert err.field == "position_x" and isinstance(err.value, float) and np.isnan(err.value)

    kinds = table.column("object_type").to_pylist()
    kinds[7] = "spaceship"
    i = table.schema.get_field_index("object_type")
    pq.write_table(table.set_column(i, "object_type", pa.array(kinds)), parquet)
    err = _raises(parquet, av2, parquet)
    assert (err.field, err.value) == ("object_type", "spaceship")

    parquet.write_bytes(b"PAR1 not really")
    assert _raises(parquet, av2, parquet).field == "parquet"


def test_bad_map_json(tmp_path: Path, mf_dir: Path) -> None:
    parquet, archive = _copy_mf(tmp_path, mf_dir)
    text = archive.read_text()
    archive.write_text(text[: len(text) // 2])
    assert _raises(parquet, av2, archive).field == "json"

    raw = json.loads(text)
    key = next(iter(raw["lane_segments"]))
    raw["lane_segments"][key]["successors"] = ["not-an-id"]
    archive.write_text(json.dumps(raw))
    err = _raises(parquet, av2, archive)
    assert (err.field, err.value) == (f"lane_segments[{key}].successors", ["not-an-id"])

    raw = json.loads(text)
    raw["lane_segments"][key]["left_neighbor_id"] = 1.5
    archive.write_text(json.dumps(raw))
    assert _raises(parquet, av2, archive).field == f"lane_segments[{key}].left_neighbor_id"

    raw = json.loads(text)
    raw["lane_segments"][key]["right_lane_boundary"][0]["x"] = None
    archive.write_text(json.dumps(raw))
    assert _raises(parquet, av2, archive).field == f"lane_segments[{key}].right_lane_boundary[0].x"

    raw = json.loads(text)
    raw["lane_segments"][key]["lane_type"] = "TRAM"
    archive.write_text(json.dumps(raw))
    assert _raises(parquet, av2, archive).value == "TRAM"


def test_sensor_bad_feathers(tmp_path: Path, sensor_dir: Path) -> None:
    folder = tmp_path / "log"
    shutil.copytree(sensor_dir, folder)
    ann_path = folder / "annotations.feather"
    table = pf.read_table(ann_path)
    pf.write_feather(table.drop_columns(["tx_m"]), ann_path)
    assert _raises(folder, av2_sensor, ann_path).field == "tx_m"

    tx = table.column("tx_m").to_numpy().copy()
    tx[3] = np.nan
    pf.write_feather(table.set_column(table.schema.get_field_index("tx_m"), "tx_m", pa.array(tx)), ann_path)
    err = _raises(folder, av2_sensor, ann_path)
    assert err.field == "tx_m" and isinstance(err.value, float) and np.isnan(err.value)

    cats = table.column("category").to_pylist()
    cats[0] = "UFO"
    pf.write_feather(table.set_column(table.schema.get_field_index("category"), "category", pa.array(cats)), ann_path)
    err = _raises(folder, av2_sensor, ann_path)
    assert (err.field, err.value) == ("category", "UFO")

    pose_path = folder / "city_SE3_egovehicle.feather"
    poses = pf.read_table(pose_path)
    pf.write_feather(table, ann_path)
    pf.write_feather(poses.drop_columns(["qz"]), pose_path)
    assert _raises(folder, av2_sensor, pose_path).field == "qz"


def test_sensor_off_grid_sweep_and_missing_pose(tmp_path: Path) -> None:
    folder = _hand_log(tmp_path)
    ann_path = folder / "annotations.feather"
    table = pf.read_table(ann_path)
    ts = table.column("timestamp_ns").to_numpy().copy()
    ts[2] += 40_000_000  # 40 ms late: not a 10 Hz sweep
    pf.write_feather(table.set_column(0, "timestamp_ns", pa.array(ts)), ann_path)
    err = _raises(folder, av2_sensor, ann_path)
    assert (err.field, err.value) == ("timestamp_ns", int(ts[2]))

    ts[2] -= 30_000_000  # 10 ms late: on the grid, but 10 ms from the nearest pose
    pf.write_feather(table.set_column(0, "timestamp_ns", pa.array(ts)), ann_path)
    err = _raises(folder, av2_sensor, ann_path)
    assert err.field == "timestamp_ns" and "pose" in err.reason


def test_sensor_unknown_category_and_missing_map(tmp_path: Path) -> None:
    folder = _hand_log(tmp_path, category="HOVERCRAFT")
    assert _raises(folder, av2_sensor, folder / "annotations.feather").value == "HOVERCRAFT"
    folder = _hand_log(tmp_path)
    for p in folder.glob("log_map_archive_*.json"):
        p.unlink()
    assert _raises(folder, av2_sensor, folder).field == "map"


def test_shapes_of_crosswalk_polygons_are_simple(mf: Scenario, sensor: Scenario) -> None:
    for s in (mf, sensor):
        for cw in s.map.crosswalks:
            assert shapely.Polygon(cw).is_valid


# ---------------------------------------------------------------- hostile input: sizes, parse limits, corruption

def test_declared_step_count_is_bounded_before_allocating(tmp_path: Path, mf_dir: Path) -> None:
    """num_timestamps = 10^6 with a matching timestamp span once allocated > 1 GB of track arrays."""
    parquet, _ = _copy_mf(tmp_path, mf_dir)
    table = pq.read_table(parquet)
    t = 1_000_000
    start = table.column("start_timestamp").to_numpy()[0]
    i = table.schema.get_field_index("num_timestamps")
    table = table.set_column(i, "num_timestamps", pa.array(np.full(table.num_rows, t, np.int64)))
    j = table.schema.get_field_index("end_timestamp")
    table = table.set_column(j, "end_timestamp", pa.array(np.full(table.num_rows, start + (t - 1) * 1e8)))
    pq.write_table(table, parquet)
    err = _raises(parquet, av2, parquet)
    assert (err.field, err.value) == ("num_timestamps", t) and "steps" in err.reason


def test_sensor_timestamp_span_is_bounded_before_allocating(tmp_path: Path) -> None:
    """Two sweeps 10^5 s apart would make a 10^6-step grid for the ego and every track."""
    folder = _hand_log(tmp_path)
    ann_path = folder / "annotations.feather"
    table = pf.read_table(ann_path)
    ts = table.column("timestamp_ns").to_numpy().copy()
    ts[2] = ts[0] + 100_000 * 10**9
    pf.write_feather(table.set_column(0, "timestamp_ns", pa.array(ts)), ann_path)
    err = _raises(folder, av2_sensor, ann_path)
    assert err.field == "timestamp_ns" and "steps" in err.reason


def test_sensor_pose_file_without_rows(tmp_path: Path) -> None:
    folder = _hand_log(tmp_path)
    pose_path = folder / "city_SE3_egovehicle.feather"
    pf.write_feather(pf.read_table(pose_path).slice(0, 0), pose_path)
    err = _raises(folder, av2_sensor, pose_path)
    assert (err.field, err.value) == ("timestamp_ns", 0) and "no ego poses" in err.reason


def test_sensor_wrongly_typed_and_negative_columns(tmp_path: Path) -> None:
    folder = _hand_log(tmp_path)
    ann_path = folder / "annotations.feather"
    table = pf.read_table(ann_path)
    i = table.schema.get_field_index("tx_m")
    pf.write_feather(table.set_column(i, "tx_m", pa.array(["a", "b", "c"])), ann_path)
    assert _raises(folder, av2_sensor, ann_path).field == "tx_m"
    pf.write_feather(table.set_column(0, "timestamp_ns", pa.array([-5, 0, 100_000_000])), ann_path)
    err = _raises(folder, av2_sensor, ann_path)
    assert (err.field, err.value) == ("timestamp_ns", -5)


@pytest.mark.parametrize("which", ["annotations.feather", "city_SE3_egovehicle.feather"])
def test_sensor_bit_flipped_feathers(tmp_path: Path, sensor_dir: Path, which: str) -> None:
    """Byte flips across the first 4 KB (schema, first buffers): a clean load or a DataError, never an
    ArrowException."""
    folder = tmp_path / "log"
    shutil.copytree(sensor_dir, folder)
    target = folder / which
    good = target.read_bytes()
    for pos in range(0, min(len(good), 4096), 211):
        bad = bytearray(good)
        bad[pos] ^= 0xFF
        target.write_bytes(bytes(bad))
        try:
            av2_sensor.load_recording(folder)
        except DataError as e:
            assert "\n" not in str(e)


def test_map_json_parser_limits(tmp_path: Path, mf_dir: Path) -> None:
    parquet, archive = _copy_mf(tmp_path, mf_dir)
    raw = json.loads(archive.read_text())
    archive.write_text('{"lane_segments": ' + "[" * 100_000 + "]" * 100_000 + "}")  # RecursionError in json
    err = _raises(parquet, av2, archive)
    assert err.field == "json" and "nested too deeply" in err.reason
    archive.write_text('{"lane_segments": {}, "x": ' + "9" * 4400 + "}")  # beyond int max str digits
    assert _raises(parquet, av2, archive).field == "json"
    key = next(iter(raw["lane_segments"]))
    bad = json.loads(json.dumps(raw))
    bad["lane_segments"]["\u00b2"] = bad["lane_segments"].pop(key)  # isdigit() but not an int
    archive.write_text(json.dumps(bad))
    err = _raises(parquet, av2, archive)
    assert (err.field, err.value) == ("lane_segments[\u00b2].id", int(key))
    bad = json.loads(json.dumps(raw))
    bad["lane_segments"][key]["left_lane_boundary"][0]["x"] = 1e30
    archive.write_text(json.dumps(bad))
    err = _raises(parquet, av2, archive)
    assert (err.field, err.value) == (f"lane_segments[{key}].left_lane_boundary[0].x", 1e30)


def test_forecasting_wrongly_typed_column(tmp_path: Path, mf_dir: Path) -> None:
    parquet, _ = _copy_mf(tmp_path, mf_dir)
    table = pq.read_table(parquet)
    i = table.schema.get_field_index("timestep")
    pq.write_table(table.set_column(i, "timestep", pa.array([str(v) for v in table.column(i).to_pylist()])), parquet)
    err = _raises(parquet, av2, parquet)
    assert err.field == "timestep" and "integers" in err.reason


def test_absurd_positions_are_refused(tmp_path: Path, mf_dir: Path) -> None:
    parquet, _ = _copy_mf(tmp_path, mf_dir)
    table = pq.read_table(parquet)
    x = table.column("position_x").to_numpy().copy()
    x[3] = 1e30
    pq.write_table(table.set_column(table.schema.get_field_index("position_x"), "position_x", pa.array(x)), parquet)
    err = _raises(parquet, av2, parquet)
    assert err.field == "scenario" and "x 1e+30 beyond the plausible" in err.reason
