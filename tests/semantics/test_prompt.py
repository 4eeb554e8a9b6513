"""Navigation instructions: the rule by hand, the left/right sign in right- and left-hand traffic
(Singapore) intersections, merging of runs, and the prompt template."""

from __future__ import annotations

import numpy as np
import pytest

from diffplan.errors import DataError
from diffplan.features.batch import FeatureConfig
from diffplan.features.builder import reference_lines
from diffplan.geometry import to_local, wrap_angle
from diffplan.model.semantics import prompt as nav
from diffplan.scenario.datatypes import Lane, LaneMap

W = 3.5  # lane width


def _lane(lid: str, centre: np.ndarray, succ: tuple[str, ...] = (), pred: tuple[str, ...] = ()) -> Lane:
    d = np.gradient(centre, axis=0)
    n = np.stack([-d[:, 1], d[:, 0]], -1) / np.linalg.norm(d, axis=-1, keepdims=True)  # left normal
    return Lane(id=lid, centerline=centre, left_boundary=centre + n * W / 2, right_boundary=centre - n * W / 2,
                successors=succ, predecessors=pred, speed_limit=13.9)


def _arc(start: tuple[float, float], centre: tuple[float, float], radius: float, ccw: bool) -> np.ndarray:
    a0 = np.arctan2(start[1] - centre[1], start[0] - centre[0])
    a = a0 + np.linspace(0.0, np.pi / 2, 40) * (1 if ccw else -1)
    return np.stack([centre[0] + radius * np.cos(a), centre[1] + radius * np.sin(a)], -1)


def turn_map(traffic: str, turn: str) -> tuple[LaneMap, float]:
    """An eastbound approach (x from -40 to 0) into a four-arm junction centred at (10, 0), a
    quarter-circle connector and a 40 m exit lane. Right-hand traffic keeps to the right (the
    eastbound lane at y = -W/2), left-hand traffic (Singapore) to the left (y = +W/2). A left turn
    ends northbound in the lane on the driver's side of the road: x = 10 + W/2 in right-hand
    traffic (a wide turn), x = 10 - W/2 in left-hand traffic (a tight one); right turns mirror that."""
    y0 = -W / 2 if traffic == "right" else W / 2
    left = turn == "left"
    centre = (0.0, 10.0) if left else (0.0, -10.0)
    conn = _arc((0.0, y0), centre, abs(centre[1] - y0), ccw=left)
    end = conn[-1]
    exit_x = 10 + (W / 2 if (traffic == "right") == left else -W / 2)
    assert np.allclose(end, [exit_x, centre[1]], atol=1e-9)  # the geometry described above
    direction = 1.0 if left else -1.0
    out_lane = np.stack([np.full(41, end[0]), end[1] + direction * np.linspace(0, 40, 41)], -1)
    approach = np.stack([np.linspace(-40, 0, 41), np.full(41, y0)], -1)
    lanes = {"in": _lane("in", approach, succ=("conn",)), "conn": _lane("conn", conn, succ=("out",), pred=("in",)),
             "out": _lane("out", out_lane, pred=("conn",))}
    return LaneMap(lanes=lanes), y0


def test_turn_radius_differs_between_traffic_sides_as_built() -> None:
    """The hand-built geometry: a left turn is wide in right-hand traffic and tight in left-hand."""
    for traffic, wide in (("right", "left"), ("left", "right")):
        radii = {}
        for turn in ("left", "right"):
            lm, _ = turn_map(traffic, turn)
            conn = lm.lanes["conn"].centerline
            radii[turn] = float(np.linalg.norm(conn[0] - conn[-1])) / np.sqrt(2)
        assert radii[wide] > radii["left" if wide == "right" else "right"] + 2.0


@pytest.mark.parametrize("traffic", ["right", "left"])
@pytest.mark.parametrize("turn", ["left", "right"])
def test_reference_path_instructions_have_the_right_sign_in_both_traffic_sides(traffic: str, turn: str) -> None:
    lane_map, y0 = turn_map(traffic, turn)
    xy = np.array([-15.0, y0])
    lines = reference_lines(lane_map, ("in", "conn", "out"), xy, 0.0, FeatureConfig())
    assert lines and lines[0].lanes[:2] == ("in", "conn")
    pts = to_local(lines[0].points, xy, 0.0)
    heading = np.asarray(wrap_angle(lines[0].heading - 0.0))
    items = nav.from_reference(pts, heading, np.ones(len(pts), bool))
    assert nav.commands_of(items) == ("go straight", f"turn {turn}")
    # the first 30 m of arc length (chords of the curved part are a little shorter)
    assert sum(m.distance_m for m in items) == pytest.approx(30.0, abs=0.05)
    # the turn starts where the path heading passes 0.5 rad: 15 m straight, then 0.5 R into the arc
    radius = float(np.linalg.norm(lane_map.lanes["conn"].centerline[-1] - lane_map.lanes["conn"].centerline[0])) \
        / np.sqrt(2)
    assert items[0].distance_m == pytest.approx(15.0 + 0.5 * radius, abs=1.2)
    text = nav.instruction_text(items)
    assert text.startswith("go straight in ") and f"turn {turn} in " in text


def _future_from_path(xy: np.ndarray, speed: float = 5.0) -> tuple[np.ndarray, np.ndarray]:
    """80 time steps at constant speed along a subject-frame path (x, y) sampled densely."""
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=-1))])
    t = np.arange(1, 81) * 0.1
    px, py = np.interp(speed * t, s, xy[:, 0]), np.interp(speed * t, s, xy[:, 1])
    d = np.gradient(np.stack([px, py], -1), axis=0)
    heading = np.arctan2(d[:, 1], d[:, 0])
    return np.stack([px, py, heading, np.full(80, speed)], -1), np.ones(80, bool)


@pytest.mark.parametrize("traffic", ["right", "left"])
def test_expert_future_turning_counter_clockwise_is_a_left_turn(traffic: str) -> None:
    """AsyncDriver's data generator calls Δθ > 0.5 'turn right'; counter-clockwise is left."""
    for turn in ("left", "right"):
        lane_map, y0 = turn_map(traffic, turn)
        world = np.concatenate([lane_map.lanes["in"].centerline[30:], lane_map.lanes["conn"].centerline[1:],
                                lane_map.lanes["out"].centerline[1:]])
        fut, valid = _future_from_path(to_local(world, np.array([-10.0, y0]), 0.0))
        cmds = nav.commands_of(nav.from_future(fut, valid))
        assert cmds[0] == "go straight" and f"turn {turn}" in cmds
        assert f"turn {'right' if turn == 'left' else 'left'}" not in cmds


def test_rule_by_hand_thresholds_stop_and_merging() -> None:
    # headings relative to now: 0.4 straight, 0.6 left, -0.6 right; steps: 0.05 m is a stop
    labels = nav.label_steps(np.array([0.0, 0.4, 0.6, -0.6, 0.0, 0.2]), np.array([1.0, 1.0, 1.0, 1.0, 0.05, 0.1]))
    assert labels == ["go straight", "go straight", "turn left", "turn right", "stop", "stop"]
    # a turn is a turn even when slow; Δθ wraps (2π - 0.1 is -0.1)
    assert nav.label_steps(np.array([0.7, 2 * np.pi - 0.1]), np.array([0.0, 1.0])) == ["turn left", "go straight"]
    merged = nav.merge_runs(["go straight"] * 3 + ["stop"] * 2 + ["go straight"], np.array([1.0, 2.0, 0.5, 0.0, 0.05,
                                                                                             3.0]))
    assert [(m.command, round(m.distance_m, 6)) for m in merged] == [("go straight", 3.5), ("stop", 0.05),
                                                                      ("go straight", 3.0)]
    assert nav.instruction_text(merged) == "go straight in 3.5 meters. stop. go straight in 3.0 meters."


def test_future_with_a_stop_and_a_gap() -> None:
    """10 steps at 1 m per step, 10 standing steps, then moving again; invalid steps after a gap
    are not read."""
    x = np.concatenate([np.arange(1, 11) * 1.0, np.full(10, 10.0), 10.0 + np.arange(1, 61) * 0.5])
    fut = np.stack([x, np.zeros(80), np.zeros(80), np.zeros(80)], -1)
    valid = np.ones(80, bool)
    items = nav.from_future(fut, valid)
    assert [(m.command, round(m.distance_m, 6)) for m in items] == [("go straight", 10.0), ("stop", 0.0),
                                                                     ("go straight", 30.0)]
    valid[25] = False
    assert [(m.command, round(m.distance_m, 6)) for m in nav.from_future(fut, valid)] == [
        ("go straight", 10.0), ("stop", 0.0), ("go straight", 2.5)]
    assert nav.from_future(fut, np.zeros(80, bool)) == [] and nav.instruction_text([]) == ""


def test_reference_lines_pick_the_first_real_line() -> None:
    pts = np.zeros((3, 40, 2))
    pts[1, :, 0] = np.arange(40.0)
    heading = np.zeros((3, 40))
    pvalid = np.zeros((3, 40), bool)
    pvalid[1] = True
    items = nav.from_reference_lines(pts, heading, pvalid, np.array([True, True, False]))
    assert [(m.command, m.distance_m) for m in items] == [("go straight", 30.0)]  # line 0 has no real point
    assert nav.from_reference_lines(pts, heading, pvalid, np.zeros(3, bool)) == []


def test_prompt_template_is_checked_and_split_at_the_scene_span() -> None:
    p = nav.PromptConfig(system="Drive well.", template="{system} <map></map> go: {navigation}")
    assert p.split("turn left in 3.0 meters.") == ("Drive well. <map>", "</map> go: turn left in 3.0 meters.")
    assert p.prefix() == "Drive well. <map>"
    for bad in ("{system} {navigation}", "{system} <map></map> <map></map> {navigation}",
                "{navigation} <map></map> {system}", "<map></map> {navigation}"):
        with pytest.raises(DataError, match="template"):
            nav.PromptConfig(template=bad)
    with pytest.raises(DataError, match="system"):
        nav.PromptConfig(system="see <map>")
    assert "<map></map>" in nav.DEFAULT_TEMPLATE and nav.PromptConfig().system == nav.DEFAULT_SYSTEM_PROMPT
