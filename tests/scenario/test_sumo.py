"""SUMO network conversion, traffic generation and the ``sumo`` loader.

Facts come from sumolib (lane counts, connections, speeds, signal programs), from SUMO's documented
conventions (front-bumper position, angle clockwise from north, default vehicle sizes) and from
hand-computed geometry; never from the generator's own output alone.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import shapely

from diffplan.errors import DataError
from diffplan.geometry import project_to_polyline, wrap_angle
from diffplan.scenario import sumo_gen
from diffplan.scenario.datatypes import AgentType, LaneKind, LaneMap, LightState, Scenario
from diffplan.scenario.loaders import detect_formats, get_loader
from diffplan.scenario.sumo_net import convert_network, lane_kind, offset_polyline

sumolib = pytest.importorskip("sumolib")
pytest.importorskip("libsumo")

NETWORK = "ingolstadt"
MINUTES, WARMUP, SEED = 0.5, 30.0, 3


def _sumolib_net(name: str = NETWORK) -> Any:
    return sumolib.net.readNet(str(sumo_gen.network_file(name)), withInternal=True, withPrograms=True)


@pytest.fixture(scope="module")
def net() -> Any:
    return _sumolib_net()


@pytest.fixture(scope="module")
def lane_map() -> LaneMap:
    return convert_network(sumo_gen.network_file(NETWORK))


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Two runs with the same arguments, one with another seed (each in its own output folder)."""
    out = {}
    for key, seed in (("a", SEED), ("b", SEED), ("other", SEED + 1)):
        root = tmp_path_factory.mktemp(f"sumo_{key}")
        out[key] = sumo_gen.generate(NETWORK, root, minutes=MINUTES, seed=seed, warmup_s=WARMUP)
    return out


@pytest.fixture(scope="module")
def log(logs: dict[str, Path]) -> Scenario:
    return get_loader("sumo").load_recording(logs["a"] / "sumo_log.npz")


# ---------------------------------------------------------------- network registry


def test_registered_networks_exist_and_include_a_real_signalised_one() -> None:
    names = [name for name, _ in sumo_gen.list_networks()]
    assert sumo_gen.DEFAULT_NETWORK in names and "cross" in names
    for name in names:
        assert sumo_gen.network_file(name).is_file()
        for extra in sumo_gen.NETWORKS[name].additional:
            assert (sumo_gen.sumo_home() / extra).is_file()
    # the default network is a real one: geo-referenced (a map projection) and with traffic lights
    real = _sumolib_net(sumo_gen.DEFAULT_NETWORK)
    assert real.hasGeoProj()
    assert len(real.getTrafficLights()) >= 1
    assert all(len(_sumolib_net(n).getTrafficLights()) >= 1 for n in names)


def test_unknown_network_and_bad_arguments(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="network"):
        sumo_gen.generate("atlantis", tmp_path)
    with pytest.raises(DataError, match="minutes"):
        sumo_gen.generate("cross", tmp_path, minutes=0.0)
    with pytest.raises(DataError, match="seed"):
        sumo_gen.generate("cross", tmp_path, seed=-1)
    assert list(tmp_path.iterdir()) == []


# ---------------------------------------------------------------- network conversion


def test_lane_kind_rules() -> None:
    assert lane_kind({"bicycle"}) is LaneKind.BIKE
    assert lane_kind({"bus", "taxi", "emergency"}) is LaneKind.BUS
    assert lane_kind({"passenger", "bus", "bicycle"}) is LaneKind.VEHICLE
    assert lane_kind({"delivery"}) is LaneKind.VEHICLE
    assert lane_kind({"pedestrian"}) is None
    assert lane_kind({"rail_urban"}) is None
    assert lane_kind(set()) is None


def test_offset_polyline_hand_computed_corner() -> None:
    # east 10 m then north 10 m; left of travel is +y on the first leg and -x on the second
    line = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]])
    np.testing.assert_allclose(offset_polyline(line, 1.0), [[0, 1], [9, 1], [9, 10]], atol=1e-12)
    np.testing.assert_allclose(offset_polyline(line, -1.0), [[0, -1], [11, -1], [11, 10]], atol=1e-12)


def test_lane_count_equals_sumolib(net: Any, lane_map: LaneMap) -> None:
    road = 0
    bike = 0
    for edge in net.getEdges(withInternal=True):
        if edge.getFunction() not in ("", "internal"):
            continue
        for lane in edge.getLanes():
            if lane.allows("passenger") or lane.allows("bicycle") or lane.allows("bus"):
                road += 1
                bike += lane.allows("bicycle") and not lane.allows("passenger") and not lane.allows("bus")
    assert len(lane_map.lanes) == road
    assert sum(ln.kind == LaneKind.BIKE for ln in lane_map.lanes.values()) == bike > 0
    internal = {ln.getID() for e in net.getEdges(withInternal=True) if e.getFunction() == "internal"
                for ln in e.getLanes()}
    for lid, lane in lane_map.lanes.items():
        assert lane.is_intersection == (lid in internal)


def test_topology_follows_sumo_connections(net: Any, lane_map: LaneMap) -> None:
    lanes = lane_map.lanes
    for lid, lane in lanes.items():
        for s in lane.successors:
            assert lid in lanes[s].predecessors
        for p in lane.predecessors:
            assert lid in lanes[p].successors
    checked = 0
    for edge in net.getEdges(withInternal=False):
        for lane in edge.getLanes():
            if lane.getID() not in lanes:
                continue
            assert all(c.getViaLaneID() for c in lane.getOutgoing()), "every connection has an internal lane"
            # a connection is usable when its internal lane is open to some road vehicle
            conns = [c for c in lane.getOutgoing() if c.getViaLaneID() in lanes]
            if conns:
                assert lanes[lane.getID()].successors, lane.getID()
            for c in conns:
                via = c.getViaLaneID()
                assert via in lanes[lane.getID()].successors
                assert lanes[via].predecessors == (lane.getID(),)
                assert lanes[via].is_intersection
                checked += 1
    assert checked > 50


def test_speed_limits_and_widths(net: Any, lane_map: LaneMap) -> None:
    for lid, lane in lane_map.lanes.items():
        sl = net.getLane(lid)
        assert lane.speed_limit == sl.getSpeed()
        centre = lane.centerline
        if len(centre) == 2 and np.linalg.norm(centre[1] - centre[0]) > 1.0:  # straight lane
            mid = lambda b: 0.5 * (b[0] + b[-1])  # noqa: E731
            assert np.linalg.norm(mid(lane.left_boundary) - mid(lane.right_boundary)) == pytest.approx(sl.getWidth())
            _, d, _ = project_to_polyline(lane.left_boundary, centre)
            np.testing.assert_allclose(d, sl.getWidth() / 2)  # left is +90 deg from the direction of travel


def test_neighbours_by_lane_index(net: Any, lane_map: LaneMap) -> None:
    multi = [e for e in net.getEdges(withInternal=False)
             if sum(ln.allows("passenger") for ln in e.getLanes()) >= 3]
    assert multi
    for edge in multi:
        ids = [ln.getID() for ln in edge.getLanes() if ln.getID() in lane_map.lanes]
        idx = {ln.getID(): ln.getIndex() for ln in edge.getLanes()}
        for lid in ids:
            lane = lane_map.lanes[lid]
            for other in lane.left_neighbors:
                assert idx[other] == idx[lid] + 1
            for other in lane.right_neighbors:
                assert idx[other] == idx[lid] - 1
        top = max(ids, key=idx.__getitem__)
        assert lane_map.lanes[top].left_neighbors == ()
        assert all(lane_map.lanes[lid].left_neighbors for lid in ids if lid != top)


def test_crosswalks_and_junction_areas(net: Any, lane_map: LaneMap) -> None:
    crossings = [ln for e in net.getEdges(withInternal=True) if e.getFunction() == "crossing" for ln in e.getLanes()]
    assert len(lane_map.crosswalks) == len(crossings) > 0
    for cw in lane_map.crosswalks:
        assert cw.shape[1] == 2 and np.allclose(cw[0], cw[-1])
    area = lane_map.drivable_area
    for tls in net.getTrafficLights():
        for node in {c[0].getEdge().getToNode() for c in tls.getConnections()}:
            x, y = node.getCoord()[:2]
            assert area.contains(shapely.Point(x, y))


def test_zero_length_internal_lanes_are_bridged() -> None:
    """grid6 (shipped with SUMO) has internal lanes whose shape is one repeated point."""
    path = sumo_gen.sumo_home() / "tools/game/grid6/grid6.net.xml"
    net = sumolib.net.readNet(str(path), withInternal=True)
    lanes = convert_network(path).lanes
    point_like = {ln.getID(): ln for e in net.getEdges(withInternal=True) if e.getFunction() == "internal"
                  for ln in e.getLanes() if len({tuple(p) for p in ln.getShape()}) < 2}
    assert point_like
    bridged = 0
    for edge in net.getEdges(withInternal=False):
        for lane in edge.getLanes():
            for c in lane.getOutgoing():
                via = c.getViaLaneID()
                if via in point_like:
                    assert via not in lanes
                    after = {n.getViaLaneID() or n.getToLane().getID() for n in point_like[via].getOutgoing()}
                    assert after and after <= set(lanes[lane.getID()].successors)
                    bridged += 1
    assert bridged == len(point_like)


def test_bad_network_file(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="does not exist"):
        convert_network(tmp_path / "missing.net.xml")
    bad = tmp_path / "bad.net.xml"
    bad.write_text(sumo_gen.network_file("cross").read_text()[:5000])
    with pytest.raises(DataError, match=r"bad\.net\.xml"):
        convert_network(bad)


# ---------------------------------------------------------------- conversions


def test_sumo_angle_and_front_bumper_conventions() -> None:
    # SUMO angle: 0 = north, 90 = east, clockwise
    np.testing.assert_allclose(sumo_gen.heading_from_sumo(np.array([90.0, 0.0, 180.0, 45.0])),
                               [0.0, np.pi / 2, -np.pi / 2, np.pi / 4], atol=1e-12)
    assert abs(float(wrap_angle(sumo_gen.heading_from_sumo(270.0) - np.pi))) < 1e-12
    # a 4 m car whose front bumper is at (10, 0) driving east has its centre 2 m further west
    np.testing.assert_allclose(sumo_gen.box_centre(10.0, 0.0, 0.0, 4.0), (8.0, 0.0), atol=1e-12)
    np.testing.assert_allclose(sumo_gen.box_centre(0.0, 10.0, np.pi / 2, 4.0), (0.0, 8.0), atol=1e-12)


def test_logged_poses_lie_on_lanes_facing_along_them(log: Scenario) -> None:
    tr, m = log.tracks, log.map
    rows, steps = np.nonzero(tr.valid & (tr.types != AgentType.PEDESTRIAN)[:, None])
    inside = [bool(m.lanes_containing(tr.x[i, k], tr.y[i, k])) for i, k in zip(rows[::5], steps[::5])]
    assert np.mean(inside) > 0.99
    errors = []
    for i, k in zip(rows[::7], steps[::7]):
        if tr.speed[i, k] < 1.0:
            continue
        lid = m.nearest_lane(tr.x[i, k], tr.y[i, k], tr.heading[i, k], max_distance=3.0)
        if lid is None or m.lanes[lid].is_intersection:
            continue
        _, _, lane_heading = project_to_polyline(np.array([[tr.x[i, k], tr.y[i, k]]]), m.lanes[lid].centerline)
        errors.append(abs(float(wrap_angle(lane_heading[0] - tr.heading[i, k]))))
    assert len(errors) > 100
    assert np.median(errors) < 0.01 and np.percentile(errors, 90) < 0.1


def test_cars_stop_with_their_front_bumper_at_the_red_stop_line(log: Scenario) -> None:
    """The first car waiting at a red light has its FRONT (centre + length/2) within ~1 m of the lane end."""
    tr, m, tl = log.tracks, log.map, log.traffic_lights
    gaps = []
    for k in range(0, log.num_steps, 25):
        red_in = {p for lid, st in zip(tl.lane_ids, tl.states[:, k]) if st == LightState.RED
                  for p in m.lanes[lid].predecessors}
        first: dict[str, float] = {}
        for i in np.flatnonzero(tr.valid[:, k] & (tr.speed[:, k] < 0.05) & (tr.types == AgentType.VEHICLE)):
            lid = m.nearest_lane(tr.x[i, k], tr.y[i, k], tr.heading[i, k], max_distance=2.0)
            if lid in red_in:
                s, _, _ = project_to_polyline(np.array([[tr.x[i, k], tr.y[i, k]]]), m.lanes[lid].centerline)
                front_gap = m.lanes[lid].length - (s[0] + tr.length[i, k] / 2)
                first[lid] = min(first.get(lid, np.inf), front_gap)
        gaps += list(first.values())
    assert len(gaps) >= 5
    assert all(-0.2 < g < 1.5 for g in gaps), gaps


def test_vehicle_classes_and_default_sizes(net: Any, log: Scenario) -> None:
    tr = log.tracks
    prefix = np.array([str(i).split(".")[0] for i in tr.ids])
    assert {"car", "bicycle"} <= set(prefix.tolist())
    cars, bikes = prefix == "car", prefix == "bicycle"
    assert (tr.types[cars] == AgentType.VEHICLE).all() and (tr.types[bikes] == AgentType.CYCLIST).all()
    # SUMO's default vehicle type sizes: passenger 5.0 x 1.8, bicycle 1.6 x 0.65
    assert np.allclose(tr.length[cars][tr.valid[cars]], 5.0) and np.allclose(tr.width[cars][tr.valid[cars]], 1.8)
    assert np.allclose(tr.length[bikes][tr.valid[bikes]], 1.6)
    # SUMO's default pedestrian is 0.215 m long and 0.478 m wide; people use the crossings
    peds = prefix == "pedestrian"
    assert peds.any() and (tr.types[peds] == AgentType.PEDESTRIAN).all()
    assert np.allclose(tr.length[peds][tr.valid[peds]], 0.215)
    crossings = shapely.union_all([shapely.Polygon(cw) for cw in log.map.crosswalks])
    on_crossing = shapely.contains_xy(crossings, tr.x[peds][tr.valid[peds]], tr.y[peds][tr.valid[peds]])
    assert on_crossing.sum() > 10
    # bicycles ride on lanes that admit bicycles (sumolib's permissions), mostly the bike lanes
    samples = [log.map.lanes_containing(tr.x[i, k], tr.y[i, k])
               for i in np.flatnonzero(bikes) for k in np.flatnonzero(tr.valid[i])[::10]]
    assert np.mean([any(net.getLane(lid).allows("bicycle") for lid in lids) for lids in samples]) > 0.99
    assert np.mean([any(log.map.lanes[lid].kind == LaneKind.BIKE for lid in lids) for lids in samples]) > 0.5


def test_speed_matches_displacement(log: Scenario) -> None:
    tr = log.tracks
    both = tr.valid[:, 1:] & tr.valid[:, :-1] & (tr.types != AgentType.PEDESTRIAN)[:, None]
    step = np.hypot(np.diff(tr.x, axis=1), np.diff(tr.y, axis=1))[both]
    # SUMO moves each vehicle by its new speed times the step
    assert np.median(np.abs(step - tr.speed[:, 1:][both] * 0.1)) < 0.01


# ---------------------------------------------------------------- traffic lights


def test_light_letter_mapping() -> None:
    expect = {"G": LightState.GREEN, "g": LightState.GREEN, "y": LightState.YELLOW, "Y": LightState.YELLOW,
              "r": LightState.RED, "R": LightState.RED, "u": LightState.RED, "s": LightState.RED,
              "o": LightState.UNKNOWN, "O": LightState.UNKNOWN, "?": LightState.UNKNOWN}
    for char, state in expect.items():
        assert sumo_gen.light_state(char) is state, char


def test_lights_live_on_internal_lanes_and_change(log: Scenario) -> None:
    tl = log.traffic_lights
    assert len(tl.lane_ids) > 10
    assert all(log.map.lanes[lid].is_intersection for lid in tl.lane_ids)
    assert (np.diff(tl.states, axis=1) != 0).any(axis=1).sum() >= 5
    assert {LightState.GREEN, LightState.YELLOW, LightState.RED} <= set(np.unique(tl.states).tolist())


def test_light_states_follow_the_static_program(net: Any, log: Scenario) -> None:
    """gneJ21 runs one static program: its phase at time t is known from the program alone."""
    program = net.getTLS("gneJ21").getPrograms()["P0"]
    durations = np.array([ph.duration for ph in program.getPhases()], dtype=float)
    ends = np.cumsum(durations)
    t = WARMUP + log.timestamps
    phase = np.searchsorted(ends, t % ends[-1], side="right")
    near_switch = np.min(np.abs((t % ends[-1])[:, None] - np.concatenate([[0.0], ends])[None]), axis=1) < 0.15
    row = {lid: i for i, lid in enumerate(log.traffic_lights.lane_ids)}
    checked = 0
    for edge in net.getEdges(withInternal=False):
        for lane in edge.getLanes():
            for c in lane.getOutgoing():
                if c.getTLSID() != "gneJ21" or c.getViaLaneID() not in row:
                    continue
                states = [program.getPhases()[p].state[c.getTLLinkIndex()] for p in phase]
                expect = np.array([sumo_gen.light_state(ch) for ch in states])
                got = log.traffic_lights.states[row[c.getViaLaneID()]]
                assert (got == expect)[~near_switch].all(), c.getViaLaneID()
                checked += 1
    assert checked > 10


# ---------------------------------------------------------------- generation and loader


def test_generation_is_deterministic_per_seed(logs: dict[str, Path]) -> None:
    loader = get_loader("sumo")
    a, b, other = (loader.load_recording(logs[k]) for k in ("a", "b", "other"))
    assert a.tracks.ids.tolist() == b.tracks.ids.tolist()
    for name in ("x", "y", "heading", "vx", "vy", "length", "width", "valid"):
        assert np.array_equal(getattr(a.tracks, name), getattr(b.tracks, name)), name
    assert np.array_equal(a.traffic_lights.states, b.traffic_lights.states)
    assert a.tracks.ids.tolist() != other.tracks.ids.tolist() or not np.array_equal(a.tracks.x, other.tracks.x)


def test_output_folder_and_metadata(logs: dict[str, Path], log: Scenario) -> None:
    import libsumo

    folder = logs["a"]
    assert folder.name == f"{NETWORK}_s{SEED}"
    assert sorted(p.name for p in folder.iterdir()) == ["generation.json", "sumo_log.npz"]
    assert [p.name for p in folder.parent.iterdir()] == [folder.name]  # no staging leftovers
    info = json.loads((folder / "generation.json").read_text())
    assert info["network"] == NETWORK and info["seed"] == SEED and info["minutes"] == MINUTES
    assert info["warmup_s"] == WARMUP and info["sumo_version"] == libsumo.getVersion()[1]
    assert info["agents"] == log.tracks.num_agents and info["rows"] == int(log.tracks.valid.sum())
    assert log.num_steps == round(MINUTES * 600) and log.timestamps[0] == 0.0
    assert log.ego_id is None and log.current_step == 0 and log.route == ()
    assert log.metadata.source == "sumo" and log.metadata.recording == f"{NETWORK}_s{SEED}"
    assert log.metadata.location == NETWORK and "EPL-2.0" in log.metadata.licence


def test_loader_round_trip(logs: dict[str, Path], lane_map: LaneMap) -> None:
    root = logs["a"].parent
    assert "sumo" in detect_formats(root)
    loader = get_loader("sumo")
    assert loader.find_recordings(root) == [logs["a"] / "sumo_log.npz"]
    assert loader.find_recordings(logs["a"] / "generation.json") == [logs["a"] / "sumo_log.npz"]
    scenario = loader.load_recording(logs["a"])
    assert set(scenario.map.lanes) == set(lane_map.lanes)
    some = next(iter(lane_map.lanes))
    np.testing.assert_array_equal(scenario.map.lanes[some].centerline, lane_map.lanes[some].centerline)


def test_loader_skips_unfinished_staging_folders(logs: dict[str, Path], tmp_path: Path) -> None:
    data = (logs["a"] / "sumo_log.npz").read_bytes()
    for folder in ("done_s0", ".done_s1.abc.tmp"):
        (tmp_path / folder).mkdir()
        (tmp_path / folder / "sumo_log.npz").write_bytes(data)
    assert get_loader("sumo").find_recordings(tmp_path) == [tmp_path / "done_s0" / "sumo_log.npz"]


def test_truncated_log_gives_data_error(logs: dict[str, Path], tmp_path: Path) -> None:
    data = (logs["a"] / "sumo_log.npz").read_bytes()
    bad = tmp_path / "broken_s0" / "sumo_log.npz"
    bad.parent.mkdir()
    bad.write_bytes(data[: len(data) // 2])
    with pytest.raises(DataError, match=r"sumo_log\.npz"):
        get_loader("sumo").load_recording(bad)


def test_failed_run_leaves_nothing(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def boom(*args: object, **kwargs: object) -> None:
        raise RuntimeError("simulated SUMO failure")

    monkeypatch.setattr(sumo_gen, "_simulate", boom)
    with pytest.raises(RuntimeError, match="simulated"):
        sumo_gen.generate("cross", tmp_path, minutes=0.1, seed=0, warmup_s=0.0)
    assert list(tmp_path.iterdir()) == []


def test_rerun_replaces_the_previous_recording(tmp_path: Path) -> None:
    first = sumo_gen.generate("cross", tmp_path, minutes=0.1, seed=1, warmup_s=10.0)
    second = sumo_gen.generate("cross", tmp_path, minutes=0.2, seed=1, warmup_s=10.0)
    assert first == second and [p.name for p in tmp_path.iterdir()] == ["cross_s1"]
    assert json.loads((second / "generation.json").read_text())["minutes"] == 0.2
