"""ScenarioNet nuScenes loader: the 8 shared mini scenes against their raw dicts, a hand-made map, bad input."""

from __future__ import annotations

import itertools
import os
import pickle
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import shapely

from diffplan.errors import DataError, UnsafePickleError
from diffplan.geometry import wrap_angle
from diffplan.scenario.datatypes import AgentType, LaneKind, Scenario
from diffplan.scenario.loaders import find_recordings, get_loader
from diffplan.scenario.loaders import scenarionet as sn
from diffplan.scenario.loaders.safe_pickle import safe_load

# the brief's type table, written out independently of the loader's
EXPECTED_TYPE = {"VEHICLE": AgentType.VEHICLE, "PEDESTRIAN": AgentType.PEDESTRIAN, "CYCLIST": AgentType.CYCLIST,
                 "TRAFFIC_CONE": AgentType.STATIC, "TRAFFIC_BARRIER": AgentType.STATIC}


@pytest.fixture(scope="module")
def scenes(data_root: Path) -> list[tuple[Path, dict[str, Any], Scenario]]:
    files = sn.find_recordings(data_root / "nuscenes-mini")
    out = []
    for f in files:
        raw = safe_load(f)
        assert isinstance(raw, dict)
        out.append((f, raw, sn.load_recording(f)))
    return out


def test_all_eight_scenes_load_through_the_registry(data_root: Path, scenes: list[Any]) -> None:
    assert len(scenes) == 8
    assert get_loader("scenarionet") is sn and get_loader("nuscenes") is sn  # the old name is an alias
    assert [r for _, r in find_recordings(data_root / "nuscenes-mini", "nuscenes")] == [f for f, _, _ in scenes]
    assert sn.find_recordings(scenes[0][0]) == [scenes[0][0]]
    for _, raw, s in scenes:
        assert s.current_step == 0 and s.route == ()
        assert s.ego_id == raw["metadata"]["sdc_id"]
        assert s.metadata.source == "nuscenes"
        assert s.metadata.recording == raw["id"] == s.id
        assert s.id.startswith("scene-")
        assert s.metadata.location == raw["metadata"]["map"]
        assert s.metadata.start_time == raw["metadata"]["date"]
        assert s.metadata.licence == "CC BY-NC-SA 4.0"


def test_track_counts_per_type_match_the_raw_dict(scenes: list[Any]) -> None:
    for f, raw, s in scenes:
        summary = raw["metadata"]["number_summary"]["num_objects_each_type"]
        assert Counter(t["type"] for t in raw["tracks"].values()) == Counter(summary), f.name
        expected = Counter(EXPECTED_TYPE[t] for t in Counter(summary).elements())
        assert Counter(AgentType(t) for t in s.tracks.types) == expected, f.name
        assert set(s.tracks.ids) == set(raw["tracks"])


def test_time_axis_and_ego(scenes: list[Any]) -> None:
    for f, raw, s in scenes:
        assert s.num_steps == raw["length"] == len(raw["metadata"]["ts"]), f.name
        np.testing.assert_allclose(np.diff(s.timestamps), 0.1, atol=1e-6)
        e = s.ego_index
        assert s.tracks.valid[e].all(), f.name
        # the Renault Zoe: 4.08 m long, 1.73 m wide (ScenarioNet stores the two swapped)
        np.testing.assert_allclose(s.tracks.length[e], 4.08)
        np.testing.assert_allclose(s.tracks.width[e], 1.73)
        np.testing.assert_allclose(s.tracks.x[e], raw["tracks"][s.ego_id]["state"]["position"][:, 0])


def test_valid_masks_and_positions_follow_the_raw_states(scenes: list[Any]) -> None:
    _, raw, s = scenes[0]
    for tid, t in raw["tracks"].items():
        i = s.tracks.index[tid]
        valid = t["state"]["valid"] > 0
        np.testing.assert_array_equal(s.tracks.valid[i], valid)
        np.testing.assert_allclose(s.tracks.y[i][valid], t["state"]["position"][valid, 1])
        np.testing.assert_allclose(s.tracks.heading[i][valid], t["state"]["heading"][valid])


def test_lane_count_equals_lane_features(scenes: list[Any]) -> None:
    for f, raw, s in scenes:
        lanes = [k for k, v in raw["map_features"].items() if v["type"].startswith("LANE_")]
        assert set(s.map.lanes) == set(lanes), f.name
        assert not s.map.crosswalks  # these mini conversions carry no CROSSWALK features
        for lid in lanes:
            lane = s.map.lanes[lid]
            assert np.isnan(lane.speed_limit)
            assert lane.is_intersection == (raw["map_features"][lid].get("polygon") is None)


def _raw_centre(raw: dict[str, Any], lid: str) -> np.ndarray:
    return np.asarray(raw["map_features"][lid]["polyline"], dtype=float)[:, :2]


def test_successors_are_geometrically_real_and_cover_inner_lanes(scenes: list[Any]) -> None:
    for f, raw, s in scenes:
        lanes = s.map.lanes
        for lid, lane in lanes.items():
            end = _raw_centre(raw, lid)
            for sid in lane.successors:
                start = _raw_centre(raw, sid)
                assert np.linalg.norm(end[-1] - start[0]) <= sn.SUCCESSOR_MAX_GAP, (f.name, lid, sid)
                h_end = np.arctan2(*(end[-1] - end[-2])[::-1])
                h_start = np.arctan2(*(start[1] - start[0])[::-1])
                assert abs(wrap_angle(h_end - h_start)) <= np.deg2rad(45) + 1e-9
                assert lid in lanes[sid].predecessors
        # lanes ending well inside the mapped region (not cut at the crop edge) mostly continue
        every_point = np.concatenate([ln.centerline for ln in lanes.values()])
        inner = shapely.MultiPoint(every_point).convex_hull.buffer(-30.0)
        ends = np.array([ln.centerline[-1] for ln in lanes.values()])
        has_next = np.array([bool(ln.successors) for ln in lanes.values()])
        keep = shapely.contains_xy(inner, ends[:, 0], ends[:, 1])
        assert keep.sum() > 50
        assert has_next[keep].mean() >= 0.85, f.name


def test_neighbours_are_symmetric(scenes: list[Any]) -> None:
    for f, _, s in scenes:
        for lid, lane in s.map.lanes.items():
            for other in lane.left_neighbors:
                assert lid in s.map.lanes[other].right_neighbors, f.name
            for other in lane.right_neighbors:
                assert lid in s.map.lanes[other].left_neighbors, f.name
        assert sum(bool(ln.left_neighbors) for ln in s.map.lanes.values()) > 0


def test_the_driven_ego_path_follows_the_derived_topology(scenes: list[Any]) -> None:
    for f, _, s in scenes:
        e, lanes = s.ego_index, s.map.lanes
        seq: list[str] = []
        for k in range(s.num_steps):
            lid = s.map.nearest_lane(s.tracks.x[e, k], s.tracks.y[e, k], s.tracks.heading[e, k])
            assert lid is not None, (f.name, k)
            if not seq or seq[-1] != lid:
                seq.append(lid)
        for a, b in itertools.pairwise(seq):
            la, lb = lanes[a], lanes[b]
            explained = (b in la.successors or a in lb.successors or b in la.left_neighbors + la.right_neighbors
                         or set(la.predecessors) & set(lb.predecessors)  # the two branches of a fork
                         or set(la.successors) & set(lb.successors))  # the two arms of a merge
            assert explained, (f.name, a, b)


def test_lane_surfaces_match_the_nuscenes_lane_polygons(scenes: list[Any]) -> None:
    for f, raw, s in scenes:
        ious = []
        for lid, feat in raw["map_features"].items():
            if feat["type"].startswith("LANE_") and feat.get("polygon") is not None:
                ref = shapely.Polygon(np.asarray(feat["polygon"])[:, :2]).buffer(0)
                mine = s.map.lanes[lid].polygon
                ious.append(ref.intersection(mine).area / ref.union(mine).area)
        assert np.median(ious) >= 0.6, f.name


def test_drivable_area_holds_the_ego(scenes: list[Any]) -> None:
    for f, _, s in scenes:
        e = s.ego_index
        inside = shapely.contains_xy(s.map.drivable_area, s.tracks.x[e], s.tracks.y[e])
        assert inside.mean() >= 0.99, f.name


# ---------------------------------------------------------------- a hand-made scene

def _lane(x0: float, y0: float, x1: float, y1: float, polygon_width: float | None = None) -> dict[str, Any]:
    n = max(2, int(np.hypot(x1 - x0, y1 - y0)) + 1)
    pts = np.stack([np.linspace(x0, x1, n), np.linspace(y0, y1, n), np.zeros(n)], axis=1)
    feat: dict[str, Any] = {"type": "LANE_SURFACE_STREET", "polyline": pts}
    if polygon_width is None:
        feat["speed_limit_kmh"] = 100
    else:
        d = np.array([x1 - x0, y1 - y0]) / np.hypot(x1 - x0, y1 - y0)
        nrm = np.array([-d[1], d[0]]) * polygon_width / 2
        a, b = np.array([x0, y0]), np.array([x1, y1])
        feat["polygon"] = np.array([a + nrm, b + nrm, b - nrm, a - nrm])
    return feat


def _scene(t: int = 3) -> dict[str, Any]:
    state = {"position": np.zeros((t, 3)), "heading": np.zeros(t), "velocity": np.zeros((t, 2)),
             "valid": np.ones(t), "length": np.full((t, 1), 1.73), "width": np.full((t, 1), 4.08),
             "height": np.full((t, 1), 1.56)}
    cone = {k: v.copy() for k, v in state.items()}
    cone["length"][:], cone["width"][:] = 0.3, 0.3
    return {
        "id": "scene-test", "version": "nuscenesv1.0-mini", "length": t,
        "metadata": {"sdc_id": "ego", "ts": np.arange(t) * 0.1, "dataset": "nuscenes", "map": "boston-seaport",
                     "date": "2018-08-01"},
        "tracks": {"ego": {"type": "VEHICLE", "state": state, "metadata": {}},
                   "cone": {"type": "TRAFFIC_CONE", "state": cone, "metadata": {}}},
        "dynamic_map_states": {},
        "map_features": {
            "mid": _lane(0, 0, 30, 0, polygon_width=3.0),
            "left": _lane(0, 3.5, 30, 3.5),  # 3.5 m to the left of "mid" in its direction of travel
            "right": _lane(0, -3.5, 30, -3.5),
            "far": _lane(0, 7.0, 30, 7.0),  # two lanes over: nobody's neighbour but "left"'s
            "oncoming": _lane(30, -7.0, 0, -7.0),  # parallel but opposite: not a neighbour
            "next": _lane(30.5, 0, 60, 0),  # starts 0.5 m after "mid" ends: successor
            "gap": _lane(33, 3.5, 60, 3.5),  # starts 3 m after "left" ends: too far
            "turn": _lane(30, -3.5, 30 + 20 * np.cos(1.2), -3.5 + 20 * np.sin(1.2)),  # 69 deg turn: no
            "line": {"type": "ROAD_LINE_BROKEN_SINGLE_WHITE", "polyline": np.array([[0, 1.75], [30, 1.75]])},
            "cross": {"type": "CROSSWALK", "polygon": np.array([[5, -2], [8, -2], [8, 2], [5, 2]])},
        },
    }


def _dump(tmp_path: Path, scene: dict[str, Any], name: str = "sd_test.pkl") -> Path:
    path = tmp_path / name
    path.write_bytes(pickle.dumps(scene, protocol=4))
    return path


def test_hand_made_topology_and_boundaries(tmp_path: Path) -> None:
    s = sn.load_recording(_dump(tmp_path, _scene()))
    lanes = s.map.lanes
    assert set(lanes) == {"mid", "left", "right", "far", "oncoming", "next", "gap", "turn"}
    assert lanes["mid"].successors == ("next",) and lanes["next"].predecessors == ("mid",)
    assert lanes["left"].successors == () and lanes["right"].successors == ()
    assert lanes["mid"].left_neighbors == ("left",) and lanes["mid"].right_neighbors == ("right",)
    assert lanes["left"].left_neighbors == ("far",) and lanes["far"].right_neighbors == ("left",)
    assert lanes["oncoming"].left_neighbors == () and lanes["oncoming"].right_neighbors == ()
    # widths: the 3.0 m polygon, else the 3.5 m default; boundaries offset to the left / right
    np.testing.assert_allclose(lanes["mid"].left_boundary[:, 1], 1.5, atol=1e-9)
    np.testing.assert_allclose(lanes["mid"].right_boundary[:, 1], -1.5, atol=1e-9)
    np.testing.assert_allclose(lanes["left"].left_boundary[:, 1], 3.5 + 1.75, atol=1e-9)
    np.testing.assert_allclose(lanes["oncoming"].left_boundary[:, 1], -7.0 - 1.75, atol=1e-9)  # heading west
    assert not lanes["mid"].is_intersection and lanes["left"].is_intersection
    assert len(s.map.crosswalks) == 1 and s.map.crosswalks[0].shape == (4, 2)
    assert any(p.equals(shapely.Polygon([(0, 1.5), (30, 1.5), (30, -1.5), (0, -1.5)])) for p in s.map.drivable_areas)
    types = dict(zip(s.tracks.ids, s.tracks.types))
    assert types == {"ego": AgentType.VEHICLE, "cone": AgentType.STATIC}


def test_boundary_rings_become_a_drivable_area_with_holes(tmp_path: Path) -> None:
    scene = _scene()
    outer = np.array([[-10, -10], [70, -10], [70, 10], [-10, 10], [-10, -10]], dtype=float)
    hole = np.array([[20, -2], [25, -2], [25, 2], [20, 2], [20, -2]], dtype=float)
    scene["map_features"]["boundary_0"] = {"type": "ROAD_LINE_SOLID_SINGLE_WHITE", "polyline": outer}
    scene["map_features"]["boundary_1"] = {"type": "ROAD_LINE_SOLID_SINGLE_WHITE", "polyline": hole}
    s = sn.load_recording(_dump(tmp_path, scene))
    area = [p for p in s.map.drivable_areas if p.area > 1000]
    assert len(area) == 1
    assert area[0].area == pytest.approx(80 * 20 - 5 * 4)
    assert not area[0].contains(shapely.Point(22, 0)) and area[0].contains(shapely.Point(0, 0))


# ---------------------------------------------------------------- bad input

def _error(tmp_path: Path, scene: dict[str, Any]) -> DataError:
    path = _dump(tmp_path, scene)
    with pytest.raises(DataError) as info:
        sn.load_recording(path)
    assert info.value.path == str(path)
    return info.value


def test_unknown_object_type(tmp_path: Path) -> None:
    scene = _scene()
    scene["tracks"]["cone"]["type"] = "SPACESHIP"
    err = _error(tmp_path, scene)
    assert (err.field, err.value) == ("tracks[cone].type", "SPACESHIP")


def test_nan_position_at_a_valid_step(tmp_path: Path) -> None:
    scene = _scene()
    scene["tracks"]["cone"]["state"]["position"][1, 0] = np.nan
    err = _error(tmp_path, scene)
    assert err.field == "tracks[cone].state.x" and isinstance(err.value, float) and np.isnan(err.value)


def test_nan_at_an_invalid_step_is_ignored(tmp_path: Path) -> None:
    scene = _scene()
    scene["tracks"]["cone"]["state"]["valid"][1] = 0
    scene["tracks"]["cone"]["state"]["position"][1, 0] = np.nan
    s = sn.load_recording(_dump(tmp_path, scene))
    assert not s.tracks.valid[s.tracks.index["cone"], 1]


def test_missing_ego_and_bad_time_axis(tmp_path: Path) -> None:
    scene = _scene()
    scene["metadata"]["sdc_id"] = "nobody"
    assert _error(tmp_path, scene).field == "metadata.sdc_id"
    scene = _scene()
    scene["metadata"]["ts"] = np.array([0.0, 0.5, 1.0])
    assert _error(tmp_path, scene).field == "metadata.ts"
    scene = _scene()
    scene["length"] = 4
    assert _error(tmp_path, scene).field == "length"


def test_malformed_state_and_map(tmp_path: Path) -> None:
    scene = _scene()
    scene["tracks"]["cone"]["state"]["velocity"] = np.zeros((2, 2))
    err = _error(tmp_path, scene)
    assert err.field == "tracks[cone].state.velocity" and err.value == (2, 2)
    scene = _scene()
    del scene["tracks"]["ego"]["state"]["heading"]
    assert _error(tmp_path, scene).field == "tracks[ego].state.heading"
    scene = _scene()
    scene["map_features"]["mid"]["polyline"] = np.zeros((4, 3))
    assert _error(tmp_path, scene).field == "map_features[mid].polyline"
    scene = _scene()  # a 2-point lane 2,000 km long: 1 m resampling would need 2e6 points
    scene["map_features"]["far"]["polyline"] = np.array([[0.0, 7.0], [2e6, 7.0]])
    err = _error(tmp_path, scene)
    assert err.field == "map_features[far].polyline" and err.path.endswith("sd_test.pkl") and "points" in err.reason
    scene = _scene()
    scene["map_features"]["far"]["polyline"] = np.array([[0.0, 7.0], [1e30, 7.0]])
    assert _error(tmp_path, scene).field == "map_features[far].polyline"
    scene = _scene()
    scene["metadata"]["dataset"] = "kitti"
    err = _error(tmp_path, scene)
    assert (err.field, err.value) == ("metadata.dataset", "kitti") and "waymo" in err.reason
    assert "\n" not in str(err)


def test_hostile_and_truncated_files(tmp_path: Path, data_root: Path) -> None:
    marker = tmp_path / "PWNED"

    class Evil:
        def __reduce__(self) -> tuple[object, tuple[str]]:
            return os.system, (f"touch {marker}",)

    scene = _scene()
    scene["metadata"]["payload"] = Evil()
    with pytest.raises(UnsafePickleError):
        sn.load_recording(_dump(tmp_path, scene))
    assert not marker.exists()
    whole = (data_root / "nuscenes-mini" / "sd_nuscenes_v1.0-mini_scene-0757.pkl").read_bytes()
    cut = tmp_path / "sd_cut.pkl"
    cut.write_bytes(whole[: len(whole) // 3])
    with pytest.raises(DataError) as info:
        sn.load_recording(cut)
    assert info.value.field == "pickle"


def test_time_axis_jitter_is_snapped_and_large_steps_refused(tmp_path: Path) -> None:
    scene = _scene(t=4)
    scene["metadata"]["ts"] = np.array([0.0, 0.0989, 0.2106, 0.3])  # Waymo-like jitter (<= 11 ms)
    s = sn.load_recording(_dump(tmp_path, scene))
    np.testing.assert_allclose(s.timestamps, [0.0, 0.1, 0.2, 0.3])
    scene["metadata"]["ts"] = np.array([0.0, 0.1, 0.3, 0.4])
    err = _error(tmp_path, scene)
    assert err.field == "metadata.ts" and err.value == pytest.approx(0.2)


# ---------------------------------------------------------------- Waymo (womd), checked against the raw dicts

WAYMO_IDS = {"dd0c8c27": 198, "6f85f27e": 197, "250011f4": 198, "b36a6d0b": 200, "eb4b91b1": 199,
             "c403d599": 91, "8a346109": 91}  # the README's ids (prefixes), steps measured on the files
EXPECTED_WAYMO_TYPE = {"VEHICLE": AgentType.VEHICLE, "PEDESTRIAN": AgentType.PEDESTRIAN, "CYCLIST": AgentType.CYCLIST}
# Waymo's TrafficSignalLaneState names and enum codes -> our GREEN 0 / YELLOW 1 / RED 2 / UNKNOWN 3
EXPECTED_LIGHT = {"LANE_STATE_UNKNOWN": 3, "LANE_STATE_ARROW_STOP": 2, "LANE_STATE_ARROW_CAUTION": 1,
                  "LANE_STATE_ARROW_GO": 0, "LANE_STATE_STOP": 2, "LANE_STATE_CAUTION": 1, "LANE_STATE_GO": 0,
                  "LANE_STATE_FLASHING_STOP": 2, "LANE_STATE_FLASHING_CAUTION": 1, None: 3}
EXPECTED_CODE = dict(enumerate([3, 2, 1, 0, 2, 1, 0, 2, 1]))


@pytest.fixture(scope="module")
def waymo(data_root: Path) -> list[tuple[Path, dict[str, Any], Scenario]]:
    out = []
    for f in find_recordings(data_root / "womd", "scenarionet"):
        raw = safe_load(f[1])
        assert isinstance(raw, dict)
        out.append((f[1], raw, get_loader(f[0]).load_recording(f[1])))
    return out


def _raw_lanes(raw: dict[str, Any]) -> dict[str, dict[str, Any]]:
    return {k: v for k, v in raw["map_features"].items() if v["type"].startswith("LANE_") and len(v["polyline"]) >= 2}


def test_waymo_ids_steps_and_sources(waymo: list[Any]) -> None:
    assert len(waymo) == 7
    seen = {}
    for f, raw, s in waymo:
        assert s.id == raw["id"] == raw["metadata"]["scenario_id"] and s.id in f.name
        assert s.metadata.source == "waymo" and s.metadata.recording == s.id
        assert "Waymo" in s.metadata.licence
        assert s.num_steps == raw["length"] == len(raw["metadata"]["ts"])
        np.testing.assert_allclose(s.timestamps, np.arange(s.num_steps) * 0.1)
        assert np.abs(s.timestamps - raw["metadata"]["ts"]).max() < 0.06  # Waymo's clock drifts 48 ms in 20 s
        seen[s.id[:8]] = s.num_steps
    assert seen == WAYMO_IDS


def test_waymo_tracks_types_and_ego(waymo: list[Any]) -> None:
    for f, raw, s in waymo:
        assert s.tracks.num_agents == len(raw["tracks"]), f.name
        assert 33 <= s.tracks.num_agents <= 182
        assert set(s.tracks.ids) == set(raw["tracks"])
        assert Counter(AgentType(t) for t in s.tracks.types) == Counter(
            EXPECTED_WAYMO_TYPE[t["type"]] for t in raw["tracks"].values())
        assert s.ego_id == raw["metadata"]["sdc_id"]
        e, state = s.ego_index, raw["tracks"][s.ego_id]["state"]
        valid = state["valid"] > 0
        np.testing.assert_array_equal(s.tracks.valid[e], valid)
        np.testing.assert_allclose(s.tracks.x[e][valid], state["position"][valid, 0], rtol=0, atol=1e-4)
        # box centres as stored, size not swapped: Waymo's ego is 5.29 m long, 2.33 m wide
        size = state["size"] if "size" in state else np.stack([np.ravel(state["length"]), np.ravel(state["width"])], 1)
        np.testing.assert_allclose(s.tracks.length[e][valid], size[valid, 0], rtol=1e-6)
        np.testing.assert_allclose(s.tracks.width[e][valid], size[valid, 1], rtol=1e-6)
        assert np.median(s.tracks.length[e][valid]) > np.median(s.tracks.width[e][valid])


def test_waymo_lanes_carry_the_stored_topology(waymo: list[Any]) -> None:
    for f, raw, s in waymo:
        raw_lanes = _raw_lanes(raw)
        lanes = s.map.lanes
        assert set(lanes) == set(raw_lanes), f.name
        with_topology = [k for k, v in raw_lanes.items() if len(v["entry_lanes"]) or len(v["exit_lanes"])]
        assert sum(bool(ln.successors or ln.predecessors) for ln in lanes.values()) == len(with_topology), f.name
        assert len(with_topology) >= 0.75 * len(lanes)
        stubs = set(raw["map_features"]) - set(raw_lanes)
        for lid, feat in raw_lanes.items():
            exits = [str(x) for x in feat["exit_lanes"]]
            if not set(exits) & stubs:
                assert lanes[lid].successors == tuple(exits), (f.name, lid)
            else:
                assert set(exits) - stubs <= set(lanes[lid].successors)
            # a neighbour beside two index ranges is listed twice
            left = list(dict.fromkeys(n["feature_id"] for n in feat["left_neighbor"] if n["feature_id"] in raw_lanes))
            right = list(dict.fromkeys(n["feature_id"] for n in feat["right_neighbor"]
                                       if n["feature_id"] in raw_lanes))
            assert lanes[lid].left_neighbors == tuple(left) and lanes[lid].right_neighbors == tuple(right)
            assert lanes[lid].kind == (LaneKind.BIKE if feat["type"] == "LANE_BIKE_LANE" else LaneKind.VEHICLE)
            mph = float(feat["speed_limit_mph"])
            if mph > 0:
                assert lanes[lid].speed_limit == pytest.approx(mph * 0.44704, rel=1e-4)
            else:
                assert np.isnan(lanes[lid].speed_limit)


def test_waymo_lane_widths_follow_the_boundaries(waymo: list[Any]) -> None:
    for f, _, s in waymo:
        widths = np.concatenate([np.linalg.norm(ln.left_boundary - ln.right_boundary, axis=1)
                                 for ln in s.map.lanes.values()])
        lo, hi = sn.HALF_WIDTH_RANGE
        assert widths.min() >= 2 * lo - 1e-6 and widths.max() <= 2 * hi + 1e-6
        assert 3.0 <= np.median(widths) <= 4.2, f.name


def test_waymo_traffic_lights_crosswalks_and_area(waymo: list[Any]) -> None:
    lit = 0
    for f, raw, s in waymo:
        signals = raw["dynamic_map_states"]
        lanes = {str(v["lane"]) if v.get("lane") is not None else k for k, v in signals.items()} & set(s.map.lanes)
        assert set(s.traffic_lights.lane_ids) == lanes, f.name
        lit += bool(lanes)
        for k, v in signals.items():
            lane = str(v["lane"]) if v.get("lane") is not None else k
            if lane not in s.map.lanes:
                continue  # a signal on a lane outside the map is dropped
            row = s.traffic_lights.lane_ids.index(lane)
            states = v["state"]["object_state"]
            expected = [EXPECTED_CODE[int(c)] for c in states] if isinstance(states, np.ndarray) else [
                EXPECTED_LIGHT[c] for c in states]
            np.testing.assert_array_equal(s.traffic_lights.states[row], expected)
        crosswalks = [v for v in raw["map_features"].values() if v["type"] in ("CROSSWALK", "CROSS_WALK")]
        assert len(s.map.crosswalks) == len(crosswalks)
        e = s.ego_index
        v = s.tracks.valid[e]
        assert shapely.contains_xy(s.map.drivable_area, s.tracks.x[e][v], s.tracks.y[e][v]).mean() >= 0.97, f.name
    assert lit == 6  # the README: traffic-light states in 6 of the 7 files


def test_waymo_junction_lanes(waymo: list[Any]) -> None:
    for f, raw, s in waymo:
        flagged = {k for k, v in _raw_lanes(raw).items() if v.get("interpolating")}
        mine = {k for k, ln in s.map.lanes.items() if ln.is_intersection}
        if flagged:
            assert mine == flagged, f.name
        else:  # MetaDrive 0.3 conversions: lanes crossing unrelated lanes
            assert 0.1 * len(s.map.lanes) <= len(mine) <= 0.5 * len(s.map.lanes), f.name


def _waymo_scene() -> dict[str, Any]:
    scene = _scene(t=3)
    scene["metadata"]["dataset"] = "waymo"
    x = np.stack([np.linspace(0, 30, 31), np.zeros(31), np.zeros(31)], 1)

    def lane(pts: np.ndarray, entry: list[int], exit_: list[int], **kw: Any) -> dict[str, Any]:
        return {"type": "LANE_SURFACE_STREET", "polyline": pts, "speed_limit_mph": 25.0, "interpolating": False,
                "entry_lanes": entry, "exit_lanes": exit_, "left_boundaries": [], "right_boundaries": [],
                "left_neighbor": [], "right_neighbor": [], **kw}

    def bound(fid: str, a: int, b: int) -> dict[str, str]:
        return {"lane_start_index": str(a), "lane_end_index": str(b), "boundary_type": "UNKNOWN",
                "boundary_feature_id": fid}

    scene["map_features"] = {
        "1": lane(x, [], [2], left_boundaries=[bound("10", 0, 30)], right_boundaries=[bound("11", 0, 30)],
                  left_neighbor=[{"feature_id": "4", "self_start_index": "0", "self_end_index": "30"}]),
        "2": lane(np.array([[30.0, 0, 0]]), [1], [3]),  # a one-point stub between 1 and 3
        "3": lane(x + np.array([31.0, 0, 0]), [2], []),
        "4": lane(x + np.array([0, 3.6, 0]), [], [], right_neighbor=[{"feature_id": "1"}]),
        "10": {"type": "ROAD_LINE_BROKEN_SINGLE_WHITE", "polyline": np.array([[0, 1.8, 0], [30, 1.8, 0]])},
        "11": {"type": "ROAD_EDGE_BOUNDARY", "polyline": np.array([[0, -3.0, 0], [30, -3.0, 0]])},
        "20": {"type": "CROSS_WALK", "polyline": np.array([[5, -2, 0], [8, -2, 0], [8, 2, 0], [5, 2, 0]])},
    }
    scene["dynamic_map_states"] = {
        "1": {"type": "TRAFFIC_LIGHT", "lane": 1, "state": {"object_state": ["LANE_STATE_GO", None,
                                                                             "LANE_STATE_FLASHING_STOP"]}},
        "3": {"type": "TRAFFIC_LIGHT", "state": {"object_state": np.array([6, 5, 0], np.int32),
                                                 "lane": np.array([3, 3, 0], np.int32)}},
        "99": {"type": "TRAFFIC_LIGHT", "lane": 99, "state": {"object_state": ["LANE_STATE_GO"] * 3}},
    }
    return scene


def test_hand_made_waymo_scene(tmp_path: Path) -> None:
    s = sn.load_recording(_dump(tmp_path, _waymo_scene()))
    lanes = s.map.lanes
    assert set(lanes) == {"1", "3", "4"}
    assert lanes["1"].successors == ("3",) and lanes["3"].predecessors == ("1",)  # through the stub
    assert lanes["1"].left_neighbors == ("4",) and lanes["4"].right_neighbors == ("1",)
    # left: the road line 1.8 m away; right: the curb 3 m away, capped by the line side's 1.8 m
    np.testing.assert_allclose(lanes["1"].left_boundary[:, 1], 1.8, atol=1e-9)
    np.testing.assert_allclose(lanes["1"].right_boundary[:, 1], -1.8, atol=1e-9)
    np.testing.assert_allclose(lanes["4"].left_boundary[:, 1], 3.6 + sn.WAYMO_LANE_WIDTH / 2, atol=1e-9)
    assert lanes["1"].speed_limit == pytest.approx(11.176)
    assert s.metadata.source == "waymo" and len(s.map.crosswalks) == 1
    assert s.traffic_lights.lane_ids == ("1", "3")  # lane 99 is not in the map
    np.testing.assert_array_equal(s.traffic_lights.states, [[0, 3, 2], [0, 1, 3]])
    # Waymo's size is not swapped (only nuScenes' converter swaps the ego's)
    assert s.tracks.length[s.ego_index, 0] == pytest.approx(1.73)


def test_bad_waymo_input(tmp_path: Path) -> None:
    scene = _waymo_scene()
    scene["dynamic_map_states"]["1"]["state"]["object_state"][1] = "LANE_STATE_PURPLE"
    err = _error(tmp_path, scene)
    assert (err.field, err.value) == ("dynamic_map_states[1].state.object_state[1]", "LANE_STATE_PURPLE")
    scene = _waymo_scene()
    scene["dynamic_map_states"]["3"]["state"]["object_state"][0] = 12
    assert _error(tmp_path, scene).field == "dynamic_map_states[3].state.object_state"
    scene = _waymo_scene()
    scene["map_features"]["1"]["speed_limit_mph"] = "fast"
    assert _error(tmp_path, scene).field == "map_features[1].speed_limit_mph"
    scene = _waymo_scene()
    scene["map_features"]["1"]["left_boundaries"][0]["lane_start_index"] = "x"
    assert _error(tmp_path, scene).field == "map_features[1].left_boundaries[0].lane_start_index"
    scene = _waymo_scene()
    scene["map_features"]["1"]["exit_lanes"] = 7
    assert _error(tmp_path, scene).field == "map_features[1].exit_lanes"
