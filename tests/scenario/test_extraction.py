"""Scenario extraction and the scenario-type rules on hand-made tracks."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from diffplan.scenario.datatypes import AgentTracks, AgentType, LightState, Metadata, Scenario, TrafficLights
from diffplan.scenario.extraction import ExtractionConfig, _valid_runs, cut_window, ego_windows, scenario_tags
from diffplan.scenario.mapmatch import route_from_path
from tests.scenes import straight_lanes

T = 171


def tracks_from(paths: list[tuple[np.ndarray, np.ndarray]], valid: list[np.ndarray] | None = None) -> AgentTracks:
    """Tracks from (x, y) arrays per agent; headings and velocities by differences."""
    xs = np.stack([p[0] for p in paths])
    ys = np.stack([p[1] for p in paths])
    vx = np.gradient(xs, 0.1, axis=1)
    vy = np.gradient(ys, 0.1, axis=1)
    heading = np.arctan2(vy, vx)
    n = len(paths)
    return AgentTracks(ids=np.array([f"a{i}" for i in range(n)]), types=np.zeros(n, np.int8), x=xs, y=ys,
                       heading=heading, vx=vx, vy=vy, length=np.full((n, T), 4.5), width=np.full((n, T), 2.0),
                       valid=np.stack(valid) if valid else np.ones((n, T), bool))


def log(tracks: AgentTracks, lights: TrafficLights | None = None) -> Scenario:
    return Scenario(id="log", timestamps=np.arange(tracks.num_steps) * 0.1, tracks=tracks, map=straight_lanes(),
                    metadata=Metadata(source="synthetic", recording="rec/1"),
                    traffic_lights=lights or TrafficLights()).validate()


def tags_for(tracks: AgentTracks, lights: TrafficLights | None = None) -> set[str]:
    scn = cut_window(log(tracks, lights), "a0", 0)
    assert scn is not None
    return scenario_tags(scn)


t = np.arange(T) * 0.1


def test_valid_runs() -> None:
    v = np.array([0, 1, 1, 0, 1, 1, 1, 0], bool)
    assert _valid_runs(v) == [(1, 3), (4, 7)]


def test_windows_skip_parked_and_teleporting_tracks_and_split_at_gaps() -> None:
    moving = (10 * t, np.zeros(T))
    parked = (np.full(T, 50.0), np.full(T, 3.5))
    jumpy_x = 10 * t
    jumpy_x[100:] += 30.0  # a 30 m jump in one step is a tracking error
    long_t = np.arange(400) * 0.1
    cfg = ExtractionConfig()
    assert [w[0] for w in ego_windows(log(tracks_from([moving, parked, (jumpy_x, np.zeros(T))])), cfg)] == ["a0"]
    # one long track with a gap: windows only inside the valid runs, every 5 s
    xs = (8 * long_t, np.zeros(400))
    valid = np.ones(400, bool)
    valid[200] = False
    tr = tracks_from([xs], [valid])
    tr = AgentTracks(**{**{f: getattr(tr, f) for f in ("ids", "types", "x", "y", "heading", "vx", "vy", "valid")},
                        "length": np.full((1, 400), 4.5), "width": np.full((1, 400), 2.0)})
    starts = [s for _, s in ego_windows(log(tr), cfg)]
    assert starts == [0, 201] or starts == [0, 201, 251][:len(starts)]
    assert all(s + cfg.window_steps <= 200 or s > 200 for s in starts)


def test_route_follows_the_path_and_extends_ahead() -> None:
    lm = straight_lanes()
    x = np.linspace(10, 150, 50)
    route = route_from_path(lm, np.stack([x, np.zeros_like(x)], -1), np.zeros_like(x))
    assert route[:2] == ("L0_0", "L0_1")
    assert "L0_2" in route  # 60 m extension beyond the path end at x = 150


def test_lane_change_tag() -> None:
    y = np.interp(t, [0, 3.0, 6.0, 20], [0, 0, 3.5, 3.5])
    tags = tags_for(tracks_from([(10 * t, y)]))
    assert "changing_lane" in tags


def test_following_lead_tag_and_nominal() -> None:
    assert "following_lane_with_lead" in tags_for(tracks_from([(8 * t, np.zeros(T)), (20 + 8 * t, np.zeros(T))]))
    alone = tags_for(tracks_from([(8 * t, np.zeros(T)), (20 + 8 * t, np.full(T, 3.5))]))
    assert alone == {"nominal"}


def test_high_speed_tag() -> None:
    assert "high_speed" in tags_for(tracks_from([(13 * t, np.zeros(T))]))


def test_stationary_at_red_light_and_starting_from_standstill() -> None:
    # stopped at x = 190 (lane L0_1) until t = 4 s with L0_2 red, then pulls away
    x = 190 + np.concatenate([np.zeros(40), 0.5 * 2.0 * (np.arange(T - 40) * 0.1) ** 2])
    x[:15] = np.linspace(175, 190, 15)  # arrives early in the history
    red = TrafficLights(("L0_2",), np.full((1, T), int(LightState.RED), np.int8))
    tr = tracks_from([(x, np.zeros(T))])
    scn = cut_window(log(tr, red), "a0", 0)
    assert scn is not None
    tags = scenario_tags(scn)
    assert "stationary_at_red_light" in tags and "starting_from_standstill" in tags
    assert scn.metadata.scenario_type == "stationary_at_red_light"  # first by priority
    green = replace(red, states=np.full((1, T), int(LightState.GREEN), np.int8))
    assert "stationary_at_red_light" not in scenario_tags(replace(scn, traffic_lights=green))


def test_cut_window_shape_and_ids() -> None:
    scn = cut_window(log(tracks_from([(8 * t, np.zeros(T))])), "a0", 0)
    assert scn is not None
    assert scn.num_steps == 171 and scn.current_step == 20 and scn.ego_id == "a0"
    assert scn.id == "rec_1-a0-00000"
    assert scn.tracks.types[0] == AgentType.VEHICLE


def test_a_window_whose_expert_leaves_the_mapped_road_is_no_scenario() -> None:
    # drivable y in [-1.75, 5.25]; a 2 m wide car at y = -1.0 has its corners 0.25 m outside (within
    # nuPlan's 0.3 m), at y = -1.5 0.75 m outside: the map lacks the road it drives on
    assert cut_window(log(tracks_from([(10 * t, np.full(T, -1.0))])), "a0", 0) is not None
    assert cut_window(log(tracks_from([(10 * t, np.full(T, -1.5))])), "a0", 0) is None
    # drifting off the road 5 s into the simulated horizon is as bad
    y = np.where(t < 7.0, 0.0, -3.0)
    assert cut_window(log(tracks_from([(10 * t, y)])), "a0", 0) is None
    # only the simulated horizon counts: off the road in the 2 s history only is fine
    y = np.where(t < 1.5, -3.0, 0.0)
    assert cut_window(log(tracks_from([(10 * t, y)])), "a0", 0) is not None
    # the check can be switched off
    off = ExtractionConfig(max_off_map_m=None)
    assert cut_window(log(tracks_from([(10 * t, np.full(T, -1.5))])), "a0", 0, off) is not None


def test_window_search_reads_each_window_not_the_whole_log() -> None:
    """Per window, only that window's speeds are computed (recomputing the whole log's (N, T)
    speeds for every window made the search quadratic: a 10^6-row log took minutes)."""
    from tests.features.hand_scenes import log_of, straight, tracks

    class WholeLogSpeedForbidden(AgentTracks):
        @property
        def speed(self) -> np.ndarray:  # type: ignore[override]
            raise AssertionError("the whole log's speeds were computed")

    log = log_of(tracks([straight(0, 3.5 * k, 10.0, steps=1000) for k in range(5)]))
    guarded = replace(log, tracks=WholeLogSpeedForbidden(**{f: getattr(log.tracks, f) for f in (
        "ids", "types", "x", "y", "heading", "vx", "vy", "length", "width", "valid")}))
    cfg = ExtractionConfig(max_speed_mps=100.0)
    assert ego_windows(guarded, cfg) == ego_windows(log, cfg)
    assert len(ego_windows(log, cfg)) == 5 * ((1000 - cfg.window_steps) // cfg.stride_steps + 1)
    assert log.tracks.speed is log.tracks.speed  # computed once where it is needed whole


def _on_ramp_map():  # type: ignore[no-untyped-def]
    """Two lanes for 200 m, then the left one ends: an acceleration lane (L1_1 has no successor)."""
    m = straight_lanes()
    lanes = {k: v for k, v in m.lanes.items() if k not in ("L1_2", "L1_3")}
    lanes["L1_1"] = replace(lanes["L1_1"], successors=())
    for k in ("L0_2", "L0_3"):
        lanes[k] = replace(lanes[k], left_neighbors=())
    return replace(m, lanes=lanes)


def test_merging_tag_on_an_ending_lane_and_on_a_merge_point() -> None:
    y = np.interp(t, [0, 4.0, 7.0, 20], [3.5, 3.5, 0.0, 0.0])  # leaves the ending lane before x = 200
    ramp = replace(log(tracks_from([(120 + 10 * t, y)])), map=_on_ramp_map())
    scn = cut_window(ramp, "a0", 0)
    assert scn is not None and "merging" in scenario_tags(scn) and scn.metadata.scenario_type == "merging"
    # the same lane change on a road where both lanes go on is an ordinary lane change
    plain = cut_window(log(tracks_from([(120 + 10 * t, y)])), "a0", 0)
    assert plain is not None and "merging" not in scenario_tags(plain) and "changing_lane" in scenario_tags(plain)
    # every lane ends at the map's edge (highD's road section): a lane change there is no merge
    edge = replace(log(tracks_from([(120 + 10 * t, y)])), map=straight_lanes(segments=1))
    edge_scn = cut_window(edge, "a0", 0)
    assert edge_scn is not None and "merging" not in scenario_tags(edge_scn)
    assert "changing_lane" in scenario_tags(edge_scn)
    # a zipper merge by topology: the right lane's next segment has two predecessors
    m = straight_lanes()
    lanes = dict(m.lanes)
    lanes["L1_1"] = replace(lanes["L1_1"], successors=("L0_2",))
    lanes["L0_2"] = replace(lanes["L0_2"], predecessors=("L0_1", "L1_1"))
    zipper = replace(log(tracks_from([(120 + 10 * t, np.zeros(T))])), map=replace(m, lanes=lanes))
    through = cut_window(zipper, "a0", 0)
    assert through is not None and "merging" in scenario_tags(through)
