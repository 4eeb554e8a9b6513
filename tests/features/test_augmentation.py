"""Surrounding-agent-centric augmentation: filters, the five behaviour rules, subjects, modes."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from diffplan.errors import DataError
from diffplan.features.builder import features_from_scenario
from diffplan.scenario.augmentation import (
    AugmentConfig,
    BehaviourConfig,
    SampleSpec,
    behaviours_at,
    combine,
    lateral_acceleration,
    min_ttc,
    plan_samples,
    recenter,
    sample_steps,
    track_filter,
)
from diffplan.scenario.datatypes import AgentType, LaneMap
from tests.features.hand_scenes import DT, T, circle, junction_map, log_of, path_track, straight, tracks

t = np.arange(T) * DT


def one(row: dict[str, np.ndarray], valid: np.ndarray | None = None):  # type: ignore[no-untyped-def]
    return tracks([row], None if valid is None else [valid])


# ------------------------------------------------------------------ filters

def test_filter_accepts_a_clean_track() -> None:
    assert track_filter(one(straight(0, 0, 10.0)), 0, 0, T) is None


def test_filter_rejects_gaps_and_windows_outside_the_log() -> None:
    valid = np.ones(T, bool)
    valid[60] = False
    tr = one(straight(0, 0, 10.0), valid)
    assert track_filter(tr, 0, 0, 101) == "validity"
    assert track_filter(tr, 0, 61, 162) is None
    assert track_filter(tr, 0, 100, T + 1) == "validity"


def test_filter_rejects_teleports_and_box_flips() -> None:
    jump = straight(0, 0, 10.0)
    jump["x"] = jump["x"].copy()
    jump["x"][80:] += 30.0  # a 31 m move in 0.1 s
    assert track_filter(one(jump), 0, 0, T) == "continuity"
    flip = straight(0, 0, 10.0)
    flip["heading"] = flip["heading"].copy()
    flip["heading"][50] += np.pi  # the box turned around for one frame
    assert track_filter(one(flip), 0, 0, T) == "continuity"


def test_filter_rejects_implausible_motion() -> None:
    assert track_filter(one(straight(0, 0, 45.0)), 0, 0, T) == "plausibility"  # 162 km/h
    hard = path_track(np.cumsum(np.maximum(20.0 - 12.0 * np.maximum(t - 5.0, 0.0), 0.0)) * DT, np.zeros(T))
    assert track_filter(one(hard), 0, 0, T) == "plausibility"  # braking at 12 m/s^2
    firm = path_track(np.cumsum(np.maximum(20.0 - 6.0 * np.maximum(t - 5.0, 0.0), 0.0)) * DT, np.zeros(T))
    assert track_filter(one(firm), 0, 0, T) is None  # 6 m/s^2 is a real emergency stop
    wobble = straight(0, 0, 10.0)
    wobble["heading"] = 0.4 * np.sin(2 * np.pi * t)  # 2.5 rad/s yaw oscillation, small per-step changes
    assert track_filter(one(wobble), 0, 0, T) == "plausibility"


# ------------------------------------------------------------------ behaviours

def test_lane_change_rule() -> None:
    y = np.interp(t, [0, 5.0, 8.0, 20], [0, 0, 3.5, 3.5])
    changer = log_of(tracks([path_track(10 + 10 * t, y)]))
    assert "lane_change" in behaviours_at(changer, "a0", 20)
    assert "lane_change" not in behaviours_at(changer, "a0", 90)  # the change was before the horizon
    keeper = log_of(tracks([straight(10, 0, 10.0)]))
    assert "lane_change" not in behaviours_at(keeper, "a0", 20)
    # weaving along the boundary for a few steps is matching noise, not a change
    wobble = np.where((t > 6.0) & (t < 6.3), 1.9, 0.0)
    assert "lane_change" not in behaviours_at(log_of(tracks([path_track(10 + 10 * t, wobble)])), "a0", 20)


def test_intersection_rule() -> None:
    jm = junction_map()
    through = log_of(tracks([straight(50, 0, 10.0)]), lane_map=jm)  # crosses J (x 100..130) in the horizon
    assert "intersection" in behaviours_at(through, "a0", 20)
    waiting = log_of(tracks([path_track(np.full(T, 110.0), np.zeros(T), heading=np.zeros(T))]), lane_map=jm)
    assert "intersection" not in behaviours_at(waiting, "a0", 20)  # inside J but not moving through
    before = log_of(tracks([straight(0, 0, 1.0)]), lane_map=jm)
    assert "intersection" not in behaviours_at(before, "a0", 20)
    # a 90 deg turn counts on a map without intersection flags (straight_lanes has none)
    turn = log_of(tracks([circle(50, 30, 30, 6.0)]))
    assert "intersection" in behaviours_at(turn, "a0", 20)
    assert "intersection" not in behaviours_at(log_of(tracks([straight(10, 0, 6.0)])), "a0", 20)


def test_min_ttc_hand_computed() -> None:
    # closing on a stopped car: centre gap 20 m, boxes 4.5 m long -> contact after 15.5 m at 10 m/s
    tr = tracks([straight(0, 0, 10.0), straight(20, 0, 0.0)])
    assert min_ttc(tr, 0, [0]) == pytest.approx(1.6)  # first 0.1 s sample at or after 1.55 s
    # crossing paths: both at 10 m/s towards (15, 0); boxes touch when |dx|, |dy| <= 2.25 + 1.0
    cross = tracks([straight(0, 0, 10.0), straight(15, -15, 10.0, heading=np.pi / 2)])
    assert min_ttc(cross, 0, [0]) == pytest.approx(1.2)
    # same speed in the same lane, or side by side in the next lane: no collision
    assert min_ttc(tracks([straight(0, 0, 10.0), straight(15, 0, 10.0)]), 0, [0]) == np.inf
    assert min_ttc(tracks([straight(0, 0, 10.0), straight(0, 3.5, 12.0)]), 0, range(0, 100, 5)) == np.inf
    # boxes that already overlap (a tracking artefact) are skipped
    assert min_ttc(tracks([straight(0, 0, 10.0), straight(1, 0.5, 0.0)]), 0, [0]) == np.inf


def test_low_ttc_rule() -> None:
    # at step 20 the follower (12 m/s) is 18 m behind a slow car (4 m/s): TTC (18 - 4.5) / 8 = 1.69 s
    close = log_of(tracks([straight(-24, 0, 12.0), straight(10, 0, 4.0)]))
    assert "low_ttc" in behaviours_at(close, "a0", 20, horizon=0)
    assert "low_ttc" not in behaviours_at(close, "a0", 20, replace(BehaviourConfig(), ttc_s=1.5), horizon=0)


def test_lateral_acceleration_rule() -> None:
    fast = circle(0, 0, 20.0, 8.0)
    lat = lateral_acceleration(fast["vx"], fast["vy"])
    np.testing.assert_allclose(lat[5:-5], 8.0**2 / 20.0, rtol=0.02)  # v^2 / R, turning left (positive)
    assert "high_lateral_accel" in behaviours_at(log_of(tracks([fast])), "a0", 20)
    slow = circle(0, 0, 20.0, 4.0)  # 0.8 m/s^2
    assert "high_lateral_accel" not in behaviours_at(log_of(tracks([slow])), "a0", 20)


def test_high_speed_rule() -> None:
    assert "high_speed" in behaviours_at(log_of(tracks([straight(0, 0, 15.0)])), "a0", 20)
    assert "high_speed" not in behaviours_at(log_of(tracks([straight(0, 0, 10.0)])), "a0", 20)
    assert behaviours_at(log_of(tracks([straight(0, 0, 10.0)])), "a0", 20) == ()


# ------------------------------------------------------------------ subjects and modes

def test_sample_times() -> None:
    cfg = AugmentConfig()
    assert list(sample_steps(T, cfg)) == [20, 30, 40, 50, 60, 70, 80, 90]
    assert list(sample_steps(100, cfg)) == []


def test_recorded_ego_gives_one_sample_per_sample_time() -> None:
    scn = log_of(tracks([straight(0, 0, 8.0), straight(30, 3.5, 13.0)]), ego_id="a0")
    specs, rep = plan_samples(scn, AugmentConfig(mode="none"))
    assert [(s.subject_id, s.step, s.augmented) for s in specs] == [("a0", c, False) for c in range(20, 91, 10)]
    assert rep.original == 8 and rep.added == 0 and rep.samples_per_source == {"synthetic": 8}


def test_designated_ego_is_the_longest_usable_track_not_the_most_interesting() -> None:
    valid_short = np.arange(T) < 130  # usable only while the future fits: sample steps 20..40
    y = np.interp(t, [0, 5.0, 8.0, 20], [0, 0, 3.5, 3.5])
    rows = [path_track(10 + 12 * t, y), straight(0, 0, 8.0), straight(0, 3.5, 8.0)]
    scn = log_of(tracks(rows, [valid_short, np.ones(T, bool), np.ones(T, bool)], ids=["lc", "zz", "mm"]))
    specs, _ = plan_samples(scn, AugmentConfig(mode="none"))
    # "zz" and "mm" tie on length: the smaller id wins; the lane-changing fast car is shorter
    assert {s.subject_id for s in specs} == {"mm"} and len(specs) == 8


def test_episode_windows_switch_the_designated_ego() -> None:
    n = 500
    tt = np.arange(n) * DT
    p = path_track(5 * tt, np.zeros(n))
    q = path_track(5 * tt, np.full(n, 3.5))
    scn = log_of(tracks([p, q], [np.arange(n) < 260, np.arange(n) >= 150], ids=["p", "q"]))
    specs, _ = plan_samples(scn, AugmentConfig(mode="none"))
    by_step = {s.step: s.subject_id for s in specs}
    # episode 0 = sample steps 20..210, episode 1 = 220..410; "p" is usable up to step 178, "q" from 170
    assert {by_step[c] for c in by_step if c < 220} == {"p"} and max(c for c in by_step if c < 220) == 170
    assert {by_step[c] for c in by_step if c >= 220} == {"q"}


def _busy_scene():  # type: ignore[no-untyped-def]
    """Ego a0 at 8 m/s; a1 changes lanes, a2 is fast, a3 and a4 cruise in the ego's lane at its speed,
    a5 is 100 m away, a6 teleports."""
    y = np.interp(t, [0, 4.0, 7.0, 20], [3.5, 3.5, 0.0, 0.0])
    jump = straight(-20, 3.5, 13.0)
    jump["x"] = jump["x"].copy()
    jump["x"][100:] += 20.0
    rows = [straight(0, 0, 8.0), path_track(15 + 8 * t, y), straight(-10, 3.5, 13.5), straight(-15, 0, 8.0),
            straight(30, 0, 8.0), straight(100, 0, 8.0), jump]
    return log_of(tracks(rows), ego_id="a0")


def test_interaction_mode_picks_candidates_with_behaviours_within_the_radius() -> None:
    scn = _busy_scene()
    specs, rep = plan_samples(scn, AugmentConfig(mode="interaction", radius_m=50.0))
    added = [s for s in specs if s.augmented]
    assert {s.subject_id for s in added} <= {"a1", "a2"}
    assert {s.subject_id for s in added if s.step == 20} == {"a1", "a2"}
    assert all(s.distance_m <= 50.0 for s in added)
    assert rep.added == len(added) and rep.original == 8
    assert rep.added_per_behaviour["lane_change"] == sum("lane_change" in s.behaviours for s in added) > 0
    assert rep.added_per_behaviour["high_speed"] >= sum(s.subject_id == "a2" for s in added)
    assert rep.rejected["continuity"] > 0  # a6 is screened and rejected
    wide, _ = plan_samples(scn, AugmentConfig(mode="interaction", radius_m=150.0))
    assert len(wide) >= len(specs)
    capped, _ = plan_samples(scn, AugmentConfig(mode="interaction", max_targets=1))
    assert max(sum(s.step == c and s.augmented for s in capped) for c in range(20, 91, 10)) == 1


def test_random_mode_matches_the_count_and_draws_from_filtered_candidates() -> None:
    scn = _busy_scene()
    inter, _ = plan_samples(scn, AugmentConfig(mode="interaction"))
    rand, rep = plan_samples(scn, AugmentConfig(mode="random", seed=3))
    for c in range(20, 91, 10):
        assert sum(s.augmented and s.step == c for s in rand) == sum(s.augmented and s.step == c for s in inter)
    assert {s.subject_id for s in rand if s.augmented} <= {"a1", "a2", "a3", "a4"}  # never a5 (far) or a6
    again, _ = plan_samples(scn, AugmentConfig(mode="random", seed=3))
    assert again == rand
    picks = {tuple(s.subject_id for s in plan_samples(scn, AugmentConfig(mode="random", seed=k))[0] if s.augmented)
             for k in range(6)}
    assert len(picks) > 1  # the seed matters
    assert rep.added == sum(s.augmented for s in rand)


def test_recentre_makes_the_target_the_subject_with_its_own_route() -> None:
    scn = _busy_scene()
    spec = SampleSpec("a1", 20, True, ("lane_change",), 15.0)
    scn2 = recenter(scn, spec)
    assert scn2.ego_id == "a1" and scn2.current_step == 20
    assert scn2.route[0] == "L1_0" and "L0_0" in scn2.route  # starts in the left lane, ends in the right
    f = features_from_scenario(scn2, "a1", 20, scn2.route)
    # the original ego (a0) is now an agent 15 m behind and 3.5 m to the right of the target
    ego_row = int(np.argmin(np.hypot(f.agent_history[:, -1, 0] + 15.0, f.agent_history[:, -1, 1] + 3.5)))
    np.testing.assert_allclose(f.agent_history[ego_row, -1, :2], [-15.0, -3.5], atol=1e-3)
    np.testing.assert_allclose(f.ego_future[-1, :2], [8.0 * 8.0, -3.5], atol=0.05)
    with pytest.raises(DataError, match="subject_id"):
        recenter(scn, SampleSpec("nobody", 20, True))
    hidden = replace(scn, tracks=replace(scn.tracks, valid=scn.tracks.valid.copy()))
    hidden.tracks.valid[1, 20] = False
    with pytest.raises(DataError, match="not observed"):
        recenter(hidden, spec)


def test_only_vehicles_are_candidates_and_reports_combine() -> None:
    rows = [straight(0, 0, 8.0), straight(10, 3.5, 15.0), straight(-10, 3.5, 15.0)]
    scn = log_of(tracks(rows, types=[AgentType.VEHICLE, AgentType.CYCLIST, AgentType.VEHICLE]), ego_id="a0")
    specs, rep = plan_samples(scn, AugmentConfig(mode="interaction"))
    assert {s.subject_id for s in specs if s.augmented} == {"a2"}
    empty_map = replace(scn, map=LaneMap(lanes={}))
    specs2, rep2 = plan_samples(empty_map, AugmentConfig(mode="interaction"))
    total = combine([rep, rep2], "interaction", 50.0)
    assert total.added == rep.added + rep2.added and total.samples_per_source["synthetic"] == len(specs) + len(specs2)


def test_every_vehicle_rule_adds_each_usable_vehicle_once_per_sample_time() -> None:
    scn = _busy_scene()  # a0 ego; a1..a5 usable vehicles (a5 100 m away: outside any radius); a6 teleports
    inter, _ = plan_samples(scn, AugmentConfig(mode="interaction", radius_m=50.0))
    every, rep = plan_samples(scn, AugmentConfig(mode="interaction", radius_m=50.0, subjects="all"))
    assert [s for s in every if s.rule == "designated"] == inter  # the designated rule's samples are kept as they are
    for c in range(20, 91, 10):
        at = [s.subject_id for s in every if s.step == c]
        assert len(at) == len(set(at))  # one sample per vehicle and time
        assert set(at) == {"a0", "a1", "a2", "a3", "a4", "a5"}  # a5 too: the rule has no radius
    # a3, a4 show no behaviour, a5 is outside the radius, a1 once its lane change is over
    assert {s.subject_id for s in every if s.rule == "all"} == {"a1", "a3", "a4", "a5"}
    assert {s.step for s in every if s.rule == "all" and s.subject_id == "a1"} == \
        {s.step for s in inter if s.step not in {i.step for i in inter if i.subject_id == "a1"}}
    assert all(s.augmented and s.behaviours == () for s in every if s.rule == "all")
    assert "a6" not in {s.subject_id for s in every}  # the filters still apply
    assert rep.added == sum(s.augmented for s in every)


def test_short_futures_make_subjects_of_vehicles_that_leave_the_log() -> None:
    leaves = np.arange(T) < 75  # observed 7.5 s: 2 s of history and at most 5.4 s of future
    scn = log_of(tracks([straight(0, 0, 8.0), straight(20, 3.5, 9.0)], [np.ones(T, bool), leaves]), ego_id="a0")
    full, _ = plan_samples(scn, AugmentConfig(mode="none", subjects="all"))
    assert {s.subject_id for s in full} == {"a0"}
    short, _ = plan_samples(scn, AugmentConfig(mode="none", subjects="all", min_future_steps=30))
    a1 = [s.step for s in short if s.subject_id == "a1"]
    assert a1 == [20, 30, 40]  # needs 30 observed future steps: step 40 + 30 < 75 <= 50 + 30
    assert [s.step for s in short if s.subject_id == "a0"] == list(range(20, T - 30, 10))
    f = features_from_scenario(recenter(scn, SampleSpec("a1", 40, True, rule="all")), "a1", 40, ())
    assert int(f.ego_future_valid.sum()) == 74 - 40  # observed steps 41..74; the rest masked
    assert not f.ego_future_valid[34:].any()


@pytest.mark.parametrize("kw, field", [({"mode": "all"}, "augment"), ({"subjects": "some"}, "subjects"),
                                       ({"min_future_steps": 0}, "min_future_steps"),
                                       ({"min_future_steps": 81}, "min_future_steps"), ({"radius_m": -1.0}, "radius"),
                                       ({"radius_m": float("nan")}, "radius"), ({"sample_every": 0}, "sample_every"),
                                       ({"max_targets": -2}, "max_targets")])
def test_bad_options(kw: dict[str, object], field: str) -> None:
    with pytest.raises(DataError, match=field):
        plan_samples(log_of(tracks([straight(0, 0, 8.0)]), ego_id="a0"), AugmentConfig(**kw))  # type: ignore[arg-type]
