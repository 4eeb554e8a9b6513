"""TAF-BW / INTERACTION loader: tracks, Lanelet2 map, signal phases; checked against the raw files.

Expected values come from the CSV/OSM/KML files read here with the csv module and xml.etree, from
pyproj's UTM projection, from the data README and from associations checked by hand on a plot of
the map and the KML lanes; never from the loader itself.
"""

from __future__ import annotations

import csv
import math
import re
import shutil
import time
import xml.etree.ElementTree as ET
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np
import pytest
import shapely

from diffplan.errors import DataError
from diffplan.scenario.datatypes import DT, AgentType, LightState, Scenario
from diffplan.scenario.loaders import detect_formats, get_loader, tafbw
from diffplan.scenario.loaders.lanelet2_map import check_osm

REC_2018 = "k733_2018-05-02"
REC_2020 = "k733_2020-09-15"
J2735 = {  # the brief's mapping of SAE J2735 movement states
    "STOP_AND_REMAIN": LightState.RED, "PRE_MOVEMENT": LightState.RED,
    "PERMISSIVE_MOVEMENT_ALLOWED": LightState.GREEN, "PROTECTED_MOVEMENT_ALLOWED": LightState.GREEN,
    "PERMISSIVE_CLEARANCE": LightState.YELLOW, "PROTECTED_CLEARANCE": LightState.YELLOW,
    "DARK": LightState.UNKNOWN,
}


# ---------------------------------------------------------------- fixtures and raw-file helpers

@pytest.fixture(scope="module")
def root(data_root: Path) -> Path:
    path = data_root / "tafbw"
    if not path.is_dir():
        pytest.skip(f"TAF-BW data not found at {path}")
    return path


def _csv_path(root: Path, rec: str) -> Path:
    return root / "recorded_trackfiles" / rec / "vehicle_tracks_000.csv"


@pytest.fixture(scope="module")
def log_2018(root: Path) -> Scenario:
    return tafbw.load_recording(_csv_path(root, REC_2018))


@pytest.fixture(scope="module")
def log_2020(root: Path) -> Scenario:
    return tafbw.load_recording(_csv_path(root, REC_2020))


@pytest.fixture(scope="module")
def logs(log_2018: Scenario, log_2020: Scenario) -> dict[str, Scenario]:
    return {REC_2018: log_2018, REC_2020: log_2020}


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def _meta(root: Path, rec: str) -> dict[str, str]:
    return _rows(root / "recorded_trackfiles" / rec / "meta_data.csv")[0]


def _step(row: dict[str, str], t0: int) -> int:
    return (int(row["timestamp_ms"]) - t0) // 100


# ---------------------------------------------------------------- discovery, counts, time

def test_find_recordings_accepts_root_folder_and_file(root: Path) -> None:
    expected = [_csv_path(root, REC_2018), _csv_path(root, REC_2020)]
    assert tafbw.find_recordings(root) == expected
    assert tafbw.find_recordings(root / "recorded_trackfiles") == expected
    assert tafbw.find_recordings(root / "recorded_trackfiles" / REC_2020) == expected[1:]
    assert tafbw.find_recordings(expected[0]) == expected[:1]
    assert "tafbw" in detect_formats(root)
    assert get_loader("tafbw").find_recordings(root) == expected
    with pytest.raises(DataError, match=r"meta_data\.csv"):
        tafbw.find_recordings(root / "recorded_trackfiles" / REC_2020 / "meta_data.csv")


@pytest.mark.parametrize("rec, readme", [
    (REC_2018, {"Car": 132}),
    (REC_2020, {"Car": 57, "Bike": 13, "Pedestrian": 3, "Truck": 1}),
])
def test_agent_counts_by_type_match_the_csv_and_readme(root: Path, logs: dict[str, Scenario], rec: str,
                                                       readme: dict[str, int]) -> None:
    ids_by_type: dict[str, set[str]] = defaultdict(set)
    for row in _rows(_csv_path(root, rec)):
        ids_by_type[row["agent_type"]].add(row["track_id"])
    from_csv = {t: len(ids) for t, ids in ids_by_type.items()}
    assert from_csv == readme
    tracks = logs[rec].tracks
    got = Counter(AgentType(int(t)) for t in tracks.types)
    vehicles = from_csv.get("Car", 0) + from_csv.get("Truck", 0)
    assert got == Counter({AgentType.VEHICLE: vehicles, AgentType.CYCLIST: from_csv.get("Bike", 0),
                           AgentType.PEDESTRIAN: from_csv.get("Pedestrian", 0)}) - Counter()
    assert set(tracks.ids.tolist()) == set().union(*ids_by_type.values())


@pytest.mark.parametrize("rec", [REC_2018, REC_2020])
def test_time_grid_matches_timestamps_and_meta(root: Path, logs: dict[str, Scenario], rec: str) -> None:
    rows = _rows(_csv_path(root, rec))
    stamps = [int(r["timestamp_ms"]) for r in rows]
    meta = _meta(root, rec)
    sc = logs[rec]
    assert float(meta["frameRate_hz"]) == 10.0
    assert sc.num_steps == (max(stamps) - min(stamps)) // 100 + 1
    assert np.allclose(np.diff(sc.timestamps), DT)
    span = sc.timestamps[-1] - sc.timestamps[0]
    assert abs(span - float(meta["duration"])) <= 1.5  # meta "duration" is whole seconds
    unique_rows = {(r["track_id"], r["timestamp_ms"]) for r in rows}
    assert int(sc.tracks.valid.sum()) == len(unique_rows)


@pytest.mark.parametrize("rec", [REC_2018, REC_2020])
def test_positions_and_sizes_come_from_the_csv(root: Path, logs: dict[str, Scenario], rec: str) -> None:
    rows = _rows(_csv_path(root, rec))
    t0 = min(int(r["timestamp_ms"]) for r in rows)
    count = Counter((r["track_id"], r["timestamp_ms"]) for r in rows)
    tr = logs[rec].tracks
    checked = 0
    for r in rows[::37]:
        if count[(r["track_id"], r["timestamp_ms"])] > 1:
            continue
        i, s = tr.index[r["track_id"]], _step(r, t0)
        assert tr.valid[i, s]
        assert (tr.x[i, s], tr.y[i, s]) == (float(r["x"]), float(r["y"]))
        assert (tr.length[i, s], tr.width[i, s]) == (float(r["length"]), float(r["width"]))
        checked += 1
    assert checked > 300


def test_duplicate_rows_keep_one_of_the_recorded_positions(root: Path, log_2018: Scenario) -> None:
    rows = _rows(_csv_path(root, REC_2018))
    t0 = min(int(r["timestamp_ms"]) for r in rows)
    groups: dict[tuple[str, int], list[tuple[float, float]]] = defaultdict(list)
    for r in rows:
        groups[(r["track_id"], int(r["timestamp_ms"]))].append((float(r["x"]), float(r["y"])))
    dups = {k: v for k, v in groups.items() if len(v) > 1}
    assert len(dups) == 104  # counted in the raw file: TAF-BW k733_2018 repeats these (track, time) pairs
    tr = log_2018.tracks
    for (tid, ts), candidates in dups.items():
        i, s = tr.index[tid], (ts - t0) // 100
        assert (tr.x[i, s], tr.y[i, s]) in candidates


def test_metadata_ego_route_and_start_time(root: Path, logs: dict[str, Scenario]) -> None:
    for rec, sc in logs.items():
        meta = _meta(root, rec)
        assert sc.metadata.source == "tafbw"
        assert sc.metadata.recording == f"{rec}/vehicle_tracks_000"
        assert sc.metadata.location == meta["locationId"] == "k733"
        assert sc.metadata.licence == "CC BY-NC-SA 4.0"
        assert (sc.ego_id, sc.route, sc.current_step) == (None, (), 0)
    # meta: 2020-09-15, 18:06:14.500, GMT+2
    assert logs[REC_2020].metadata.start_time == "2020-09-15T18:06:14.500+02:00"
    assert logs[REC_2018].metadata.start_time == "2018-05-02T12:55:16.370+02:00"
    assert all(lane.speed_limit == pytest.approx(50 / 3.6) for lane in logs[REC_2020].map.lanes.values())


# ---------------------------------------------------------------- kinematics

@pytest.mark.parametrize("rec", [REC_2018, REC_2020])
def test_velocity_is_the_smoothed_derivative_of_the_csv_positions(root: Path, logs: dict[str, Scenario],
                                                                  rec: str) -> None:
    # both recordings' CSV velocities disagree with their positions, so "auto" derives them: the
    # Savitzky-Golay derivative (11 steps, order 2) over each run of consecutive steps
    from scipy.signal import savgol_filter

    rows = _rows(_csv_path(root, rec))
    t0 = min(int(r["timestamp_ms"]) for r in rows)
    by_track: dict[str, dict[int, list[tuple[float, float]]]] = defaultdict(lambda: defaultdict(list))
    for r in rows:
        by_track[r["track_id"]][_step(r, t0)].append((float(r["x"]), float(r["y"])))
    tr = logs[rec].tracks
    checked = 0
    for tid, steps in list(by_track.items())[:20]:
        keys = sorted(steps)
        if any(len(steps[k]) > 1 for k in keys) or keys[-1] - keys[0] + 1 != len(keys) or len(keys) < 11:
            continue  # only gap-free tracks without duplicate rows
        xs = np.array([steps[k][0][0] for k in keys])
        ys = np.array([steps[k][0][1] for k in keys])
        i = tr.index[tid]
        np.testing.assert_allclose(tr.vx[i, keys[0]:keys[-1] + 1], savgol_filter(xs, 11, 2, deriv=1, delta=0.1),
                                   atol=1e-9)
        np.testing.assert_allclose(tr.vy[i, keys[0]:keys[-1] + 1], savgol_filter(ys, 11, 2, deriv=1, delta=0.1),
                                   atol=1e-9)
        checked += 1
    assert checked >= 5


@pytest.mark.parametrize("rec", [REC_2018, REC_2020])
def test_heading_points_along_the_motion(root: Path, logs: dict[str, Scenario], rec: str) -> None:
    tr = logs[rec].tracks
    dx = tr.x[:, 2:] - tr.x[:, :-2]
    dy = tr.y[:, 2:] - tr.y[:, :-2]
    fast = tr.valid[:, 2:] & tr.valid[:, :-2] & tr.valid[:, 1:-1] & (np.hypot(dx, dy) > 2.0 * 0.2)
    against = np.cos(tr.heading[:, 1:-1] - np.arctan2(dy, dx))[fast] < 0.0
    assert fast.sum() > 3000
    assert against.mean() < 0.01


def test_raw_psi_of_2018_is_modulo_pi_and_2020_is_kept(root: Path, logs: dict[str, Scenario]) -> None:
    for rec, sc in logs.items():
        rows = _rows(_csv_path(root, rec))
        t0 = min(int(r["timestamp_ms"]) for r in rows)
        once = Counter((r["track_id"], r["timestamp_ms"]) for r in rows)
        diffs = [math.cos(sc.tracks.heading[sc.tracks.index[r["track_id"]], _step(r, t0)] - float(r["psi_rad"]))
                 for r in rows if once[(r["track_id"], r["timestamp_ms"])] == 1]
        turned = np.mean(np.array(diffs) < 0.0)
        assert np.allclose(np.abs(diffs), 1.0, atol=1e-9)  # heading is psi or psi + pi
        if rec == REC_2018:
            assert 0.2 < turned < 0.5  # psi in [-pi/2, pi/2]: every westbound step is turned
        else:
            assert turned < 0.02  # only psi flips of cars rolling a few cm at a stop line are turned


# ---------------------------------------------------------------- map

def _osm_relations(path: Path) -> dict[int, dict[str, str]]:
    root = ET.parse(path).getroot()
    return {int(r.get("id", "0")): {t.get("k", ""): t.get("v", "") for t in r.iter("tag")}
            for r in root.iter("relation")}


def test_lane_count_equals_lanelet_relations(root: Path, logs: dict[str, Scenario]) -> None:
    for rec, sc in logs.items():
        rels = _osm_relations(root / "maps" / f"{rec}.osm")
        lanelets = {str(i) for i, tags in rels.items() if tags.get("type") == "lanelet"
                    and tags.get("subtype") != "crosswalk"}
        assert len(lanelets) == 38
        assert set(sc.map.lanes) == lanelets


def test_projection_agrees_with_pyproj_utm(root: Path, log_2020: Scenario) -> None:
    pyproj = pytest.importorskip("pyproj")
    osm = ET.parse(root / "maps" / f"{REC_2020}.osm").getroot()
    nodes = {n.get("id"): (float(n.get("lat", "nan")), float(n.get("lon", "nan"))) for n in osm.iter("node")}
    ways = {w.get("id"): [nd.get("ref") for nd in w.iter("nd")] for w in osm.iter("way")}
    rel = next(r for r in osm.iter("relation") if r.get("id") == "-103588")
    left_way = next(m.get("ref") for m in rel.iter("member") if m.get("role") == "left")
    meta = _meta(root, REC_2020)
    utm = pyproj.Proj(proj="utm", zone=32, ellps="WGS84")  # 8.44 deg E lies in UTM zone 32
    e0, n0 = utm(float(meta["originLon"]), float(meta["originLat"]))
    boundary = log_2020.map.lanes["-103588"].left_boundary
    for ref in (ways[left_way][0], ways[left_way][-1]):
        lat, lon = nodes[ref]
        e, n = utm(lon, lat)
        expected = np.array([e - e0, n - n0])
        assert np.min(np.linalg.norm(boundary - expected, axis=1)) < 0.01


@pytest.mark.parametrize("rec, inside_min", [(REC_2018, 0.75), (REC_2020, 0.65)])
def test_vehicle_positions_lie_on_the_lanes(logs: dict[str, Scenario], rec: str, inside_min: float) -> None:
    # measured 0.82 / 0.74 inside: the rest drive beyond the mapped area or on a lane the map lacks
    sc = logs[rec]
    tr = sc.tracks
    rows = tr.valid & (tr.types == int(AgentType.VEHICLE))[:, None]
    x, y = tr.x[rows], tr.y[rows]
    area = sc.map.drivable_area
    inside = shapely.contains_xy(area, x, y)
    near = shapely.distance(area, shapely.points(x, y)) <= 1.0
    assert inside.mean() >= inside_min
    assert near.mean() >= 0.9  # measured 0.99 / 0.96


def test_topology_is_symmetric_and_continuous(log_2020: Scenario) -> None:
    lanes = log_2020.map.lanes
    pairs = 0
    for lid, lane in lanes.items():
        for s in lane.successors:
            assert lid in lanes[s].predecessors
            assert np.linalg.norm(lane.centerline[-1] - lanes[s].centerline[0]) < 0.5
            pairs += 1
        for p in lane.predecessors:
            assert lid in lanes[p].successors
        for n in lane.left_neighbors:
            assert lid in lanes[n].right_neighbors
            assert 2.0 < np.linalg.norm(lane.centerline.mean(0) - lanes[n].centerline.mean(0)) < 6.0
        for n in lane.right_neighbors:
            assert lid in lanes[n].left_neighbors
    assert pairs >= 30
    log_2020.map.validate()


def test_intersection_flags_on_hand_checked_lanes(log_2020: Scenario) -> None:
    lanes = log_2020.map.lanes
    # read off a plot of the map: W approach, E exit, free right-turn slip lanes; left turn, straight,
    # right turn through the box
    for lid in ("-104125", "-104130", "-104342", "-104341", "-103632"):
        assert not lanes[lid].is_intersection, lid
    for lid in ("-103593", "-104123", "-103588", "-103596"):
        assert lanes[lid].is_intersection, lid
    flagged = [lane for lane in lanes.values() if lane.is_intersection]
    assert len(flagged) == 17  # the connectors between stop lines and exits
    assert all(lane.successors for lane in flagged)


# ---------------------------------------------------------------- traffic lights

def _phases(root: Path) -> dict[int, dict[int, LightState]]:
    out: dict[int, dict[int, LightState]] = defaultdict(dict)
    for r in _rows(root / "recorded_trackfiles" / REC_2020 / "signal_phases_000.csv"):
        out[int(r["signal_group_id"])][int(r["timestamp_ms"])] = J2735[r["movement_state"]]
    return out


def test_lights_follow_their_signal_group(root: Path, log_2020: Scenario) -> None:
    tl = log_2020.traffic_lights
    assert tl.states.shape == (len(tl.lane_ids), log_2020.num_steps)
    assert any({LightState.RED, LightState.GREEN} <= set(row.tolist()) for row in tl.states)
    phases = _phases(root)
    t0 = min(int(r["timestamp_ms"]) for r in _rows(_csv_path(root, REC_2020)))
    # hand-checked on the KML/map plot: Lane 61 (W) -> 25 via -104122 (group 10; -104125 is its
    # approach with only that group), Lane 41 (SW) -> 25 via -103588 (group 6), Lane 23 (E) -> 45
    # via -104118 (group 5), Lane 44 (SW) -> 63 via -103590 (group 8)
    for lid, group in (("-104122", 10), ("-104125", 10), ("-103588", 6), ("-104118", 5), ("-103590", 8)):
        for step in range(0, log_2020.num_steps, 7):
            expected = phases[group].get(t0 + 100 * step, LightState.UNKNOWN)
            assert tl.state_at(lid, step) == expected, (lid, step)
    # Lane 44 also has groups 7 and 8: its approach lanelet carries no state
    assert "-103632" not in tl.lane_ids
    assert log_2020.traffic_lights.state_at("-104130", 0) == LightState.UNKNOWN  # an exit lane


def test_recording_without_signals_has_no_lights(log_2018: Scenario) -> None:
    assert log_2018.traffic_lights.lane_ids == ()


# ---------------------------------------------------------------- bad input, on small copies in tmp_path

def _copy(root: Path, tmp: Path, rec: str, lines: int | None = 400) -> Path:
    """A copy of one recording (tracks cut to ``lines`` lines) and its map in the dataset layout."""
    src = root / "recorded_trackfiles" / rec
    dst = tmp / "tafbw" / "recorded_trackfiles" / rec
    dst.mkdir(parents=True)
    for f in src.iterdir():
        if f.name.startswith("vehicle_tracks") and lines is not None:
            dst.joinpath(f.name).write_text("".join(f.open().readlines()[:lines]))
        else:
            shutil.copyfile(f, dst / f.name)
    (tmp / "tafbw" / "maps").mkdir()
    shutil.copyfile(root / "maps" / f"{rec}.osm", tmp / "tafbw" / "maps" / f"{rec}.osm")
    return dst / "vehicle_tracks_000.csv"


def _edit(path: Path, old: str, new: str, count: int = 1) -> None:
    text = path.read_text()
    assert old in text
    path.write_text(text.replace(old, new, count))


def _expect(path: Path, *parts: str) -> None:
    with pytest.raises(DataError) as err:
        tafbw.load_recording(path)
    msg = str(err.value)
    for part in parts:
        assert part in msg, (part, msg)


def test_small_copy_loads(root: Path, tmp_path: Path) -> None:
    sc = tafbw.load_recording(_copy(root, tmp_path, REC_2018))
    assert sc.tracks.valid.sum() == 399


def test_missing_column(root: Path, tmp_path: Path) -> None:
    path = _copy(root, tmp_path, REC_2018)
    lines = [ln.split(",") for ln in path.read_text().splitlines()]
    path.write_text("\n".join(",".join(f[:6] + f[7:]) for f in lines) + "\n")  # drop vx
    _expect(path, str(path), "vx", "missing column")


def test_nan_position(root: Path, tmp_path: Path) -> None:
    path = _copy(root, tmp_path, REC_2018)
    _edit(path, "191,1021,200,Car,-26.2149,", "191,1021,200,Car,nan,")
    _expect(path, str(path), "x='nan'", "line 4")


def test_nan_velocity(root: Path, tmp_path: Path) -> None:
    path = _copy(root, tmp_path, REC_2018)
    _edit(path, "-26.2149,-14.4062,0.007,", "-26.2149,-14.4062,,")
    _expect(path, str(path), "vx=''", "line 4")


def test_truncated_last_line(root: Path, tmp_path: Path) -> None:
    path = _copy(root, tmp_path, REC_2018)
    text = path.read_text()
    path.write_text(text[: text.rstrip("\n").rfind(",", 0, len(text) - 30)])
    last = path.read_text().splitlines()[-1]
    _expect(path, str(path), "line 400", last, "truncated")


def test_unknown_agent_type(root: Path, tmp_path: Path) -> None:
    path = _copy(root, tmp_path, REC_2018)
    _edit(path, "191,1023,300,Car,", "191,1023,300,Hovercraft,")
    _expect(path, str(path), "agent_type='Hovercraft'", "line 5")


def test_timestamp_off_the_grid(root: Path, tmp_path: Path) -> None:
    path = _copy(root, tmp_path, REC_2018)
    _edit(path, "191,1020,100,Car", "191,1020,150,Car")
    _expect(path, str(path), "timestamp_ms=150")


def test_dangling_relation_member(root: Path, tmp_path: Path) -> None:
    path = _copy(root, tmp_path, REC_2018)
    osm = tmp_path / "tafbw" / "maps" / f"{REC_2018}.osm"
    text = osm.read_text()
    osm.write_text(re.sub(r"  <way id='-103070'.*?</way>\n", "", text, flags=re.S))
    _expect(path, str(osm), "relation -103588 member way", "-103070")


def test_dangling_way_node(root: Path, tmp_path: Path) -> None:
    path = _copy(root, tmp_path, REC_2018)
    osm = tmp_path / "tafbw" / "maps" / f"{REC_2018}.osm"
    _edit(osm, "<nd ref='-102245' />", "<nd ref='-999999' />")
    _expect(path, str(osm), "way -103070 node", "-999999")


def test_check_osm_counts_what_lanelet2_would_drop(root: Path, tmp_path: Path) -> None:
    osm = tmp_path / "map.osm"
    shutil.copyfile(root / "maps" / f"{REC_2018}.osm", osm)
    assert len(check_osm(osm).lanelet_ids) == 38
    _edit(osm, "<member type='way' ref='-103070' role='right' />", "")
    with pytest.raises(DataError, match=r"relation -103588 member role=.right."):
        check_osm(osm)


def test_missing_map(root: Path, tmp_path: Path) -> None:
    path = _copy(root, tmp_path, REC_2018)
    (tmp_path / "tafbw" / "maps" / f"{REC_2018}.osm").unlink()
    _expect(path, str(tmp_path / "tafbw" / "maps"), "map=", f"{REC_2018}.osm")


def test_map_falls_back_to_the_location_map(root: Path, tmp_path: Path) -> None:
    path = _copy(root, tmp_path, REC_2018)
    maps = tmp_path / "tafbw" / "maps"
    (maps / f"{REC_2018}.osm").rename(maps / "k733_any.osm")
    assert len(tafbw.load_recording(path).map.lanes) == 38


def test_wrong_origin_is_caught(root: Path, tmp_path: Path) -> None:
    path = _copy(root, tmp_path, REC_2018)
    _edit(path.with_name("meta_data.csv"), "49.005306,8.4374089", "49.105306,8.4374089")  # 11 km north
    _expect(path, "origin", "no track position")


def test_interaction_layout_without_meta_uses_origin_zero(root: Path, tmp_path: Path) -> None:
    # INTERACTION projects its maps about (0, 0); TAF-BW tracks read that way miss the map entirely
    path = _copy(root, tmp_path, REC_2018)
    path.with_name("meta_data.csv").unlink()
    _expect(path, "origin=(0.0, 0.0)", "no track position")


def test_bad_movement_state(root: Path, tmp_path: Path) -> None:
    path = _copy(root, tmp_path, REC_2020)
    signals = path.with_name("signal_phases_000.csv")
    _edit(signals, "1,300,STOP_AND_REMAIN", "1,300,GREENISH")
    _expect(path, str(signals), "movement_state='GREENISH'", "line 5")


def test_kml_sink_without_group(root: Path, tmp_path: Path) -> None:
    path = _copy(root, tmp_path, REC_2020)
    kml = path.with_name("k733_map.kml")
    _edit(kml, "<value>1, 2, 2</value>", "<value>1, 2</value>")
    _expect(path, str(kml), "Lane 1 SignalGroup", "1, 2")


def test_interaction_pedestrian_file(root: Path, tmp_path: Path) -> None:
    """INTERACTION keeps pedestrians in pedestrian_tracks_NNN.csv without psi/length/width."""
    path = _copy(root, tmp_path, REC_2018)
    ped = path.with_name("pedestrian_tracks_000.csv")
    lines = ["track_id,frame_id,timestamp_ms,agent_type,x,y,vx,vy"]
    lines += [f"P1,{k},{100 * k},pedestrian/bicycle,{-20.0 + 0.15 * k},-20.0,1.5,0.0" for k in range(10)]
    ped.write_text("\n".join(lines) + "\n")
    tr = tafbw.load_recording(path).tracks
    i = tr.index["P1"]
    assert tr.types[i] == AgentType.PEDESTRIAN
    assert tr.valid[i].sum() == 10
    assert np.allclose(tr.heading[i][tr.valid[i]], 0.0)  # walking east
    assert np.allclose(tr.length[i][tr.valid[i]], tafbw.DEFAULT_SIZES[AgentType.PEDESTRIAN][0])
    ped.write_text("\n".join([lines[0], "191,0,0,pedestrian,0,0,0,0"]) + "\n")
    _expect(path, str(ped), "track_id='191'", "pedestrian file")


# ---------------------------------------------------------------- a hand-made Lanelet2 map

def _synthetic_osm(path: Path) -> None:
    """Road lanelets -1 -> -2 along +x, a bicycle lane beside -1, a crosswalk and a parking area."""
    lat0, lon0 = 49.0, 8.4
    m_lat, m_lon = 1 / 111_200.0, 1 / 72_950.0  # degrees per metre near 49 N (approximate is enough)
    pts = {1: (0, 1.5), 2: (20, 1.5), 3: (40, 1.5), 4: (0, -1.5), 5: (20, -1.5), 6: (40, -1.5),
           7: (0, -3.0), 8: (20, -3.0), 9: (42, -1.5), 10: (42, 1.5), 11: (46, -1.5), 12: (46, 1.5),
           13: (0, 10), 14: (10, 10), 15: (10, 20), 16: (0, 20)}
    nodes = "".join(f"<node id='{i}' lat='{lat0 + y * m_lat:.9f}' lon='{lon0 + x * m_lon:.9f}'/>"
                    for i, (x, y) in pts.items())
    ways = {101: [1, 2], 102: [2, 3], 103: [4, 5], 104: [5, 6], 105: [7, 8], 106: [9, 10], 107: [11, 12],
            108: [13, 14, 15, 16, 13]}
    way_xml = "".join(f"<way id='{w}'>" + "".join(f"<nd ref='{n}'/>" for n in refs)
                      + "<tag k='type' v='line_thin'/><tag k='subtype' v='solid'/></way>" for w, refs in ways.items())

    def lanelet(rid: int, left: int, right: int, subtype: str) -> str:
        return (f"<relation id='{rid}'><member type='way' ref='{left}' role='left'/>"
                f"<member type='way' ref='{right}' role='right'/><tag k='type' v='lanelet'/>"
                f"<tag k='subtype' v='{subtype}'/><tag k='location' v='urban'/></relation>")

    rels = (lanelet(-1, 101, 103, "road") + lanelet(-2, 102, 104, "road") + lanelet(-3, 103, 105, "bicycle_lane")
            + lanelet(-4, 107, 106, "crosswalk")
            + "<relation id='-5'><member type='way' ref='108' role='outer'/><tag k='type' v='multipolygon'/>"
              "<tag k='subtype' v='parking'/></relation>")
    path.write_text(f"<?xml version='1.0' encoding='UTF-8'?><osm version='0.6'>{nodes}{way_xml}{rels}</osm>")


def test_hand_made_map_kinds_topology_crosswalk_and_area(tmp_path: Path) -> None:
    from diffplan.scenario.datatypes import LaneKind
    from diffplan.scenario.loaders.lanelet2_map import load_lanelet2_map

    osm = tmp_path / "tiny.osm"
    _synthetic_osm(osm)
    loaded = load_lanelet2_map(osm, 49.0, 8.4, speed_limit=10.0)
    lanes = loaded.lane_map.lanes
    assert set(lanes) == {"-1", "-2", "-3"}  # the crosswalk lanelet is a crosswalk, not a lane
    assert lanes["-1"].successors == ("-2",) and lanes["-2"].predecessors == ("-1",)
    assert lanes["-3"].kind == LaneKind.BIKE and lanes["-1"].kind == LaneKind.VEHICLE
    # UTM grid north is 0.45 deg off true north at 8.4 E (zone 32 meridian 9 E): 0.16 m over 20 m
    assert np.allclose(lanes["-1"].centerline[[0, -1]], [[0, 0], [20, 0]], atol=0.25)
    assert not any(lane.is_intersection for lane in lanes.values())
    (crosswalk,) = loaded.lane_map.crosswalks
    assert shapely.Polygon(crosswalk).area == pytest.approx(4 * 3, rel=0.02)
    (parking,) = loaded.lane_map.drivable_areas
    assert parking.area == pytest.approx(100, rel=0.02)


# ---------------------------------------------------------------- format variants and hostile values

def test_start_time_without_zero_padding_is_read(root: Path, tmp_path: Path) -> None:
    path = _copy(root, tmp_path, REC_2018)
    _edit(path.with_name("meta_data.csv"), "2018-05-02,Wed,12:55:16.370", "2018-5-2,Wed,12:5:6.37")
    sc = tafbw.load_recording(path)
    assert sc.metadata.start_time == "2018-05-02T12:05:06.370+02:00"


def test_bad_start_time_is_refused(root: Path, tmp_path: Path) -> None:
    path = _copy(root, tmp_path, REC_2018)
    _edit(path.with_name("meta_data.csv"), "12:55:16.370", "12:61:16.370")
    _expect(path, "meta_data.csv", "date/startTime", "12:61:16.370")


def test_invalid_utf8_is_a_one_line_error(root: Path, tmp_path: Path) -> None:
    path = _copy(root, tmp_path, REC_2018)
    data = path.read_bytes()
    cut = data.index(b"\n191,1023,300,Car,") + 1
    path.write_bytes(data[:cut] + b"191,1023,300,C\xff\xfer," + data[cut + len(b"191,1023,300,Car,"):])
    with pytest.raises(DataError) as err:
        tafbw.load_recording(path)
    assert err.value.path == str(path) and err.value.field == "line 5"
    assert "UTF-8" in err.value.reason and "\n" not in str(err.value)


def test_invalid_utf8_in_signal_phases(root: Path, tmp_path: Path) -> None:
    path = _copy(root, tmp_path, REC_2020)
    signals = path.with_name("signal_phases_000.csv")
    lines = signals.read_bytes().split(b"\n")
    lines[3] = lines[3].replace(b"_", b"\xc3(", 1)
    signals.write_bytes(b"\n".join(lines))
    with pytest.raises(DataError) as err:
        tafbw.load_recording(path)
    assert err.value.path == str(signals) and err.value.field == "line 4" and "UTF-8" in err.value.reason


def test_far_timestamp_is_refused_without_allocating(root: Path, tmp_path: Path) -> None:
    path = _copy(root, tmp_path, REC_2018)
    _edit(path, "191,1023,300,Car", "191,1023,1000000000,Car")
    start = time.perf_counter()
    _expect(path, str(path), "timestamp_ms=1000000000", "line 5", "span")
    assert time.perf_counter() - start < 2.0


def test_negative_timestamp_is_refused(root: Path, tmp_path: Path) -> None:
    path = _copy(root, tmp_path, REC_2018)
    _edit(path, "191,1020,100,Car", "191,1020,-100,Car")
    _expect(path, str(path), "timestamp_ms=-100", "line 3", "negative")
