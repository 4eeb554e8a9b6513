"""The MCAP recorder: Foxglove's schemas, one message per call at the run's times, contents that read
back as written; and a whole closed-loop log."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from diffplan.planning.idm_planner import IDMPlanner
from diffplan.scenario.datatypes import AgentType, LightState
from diffplan.sim.simulator import SimConfig, run_scenario
from diffplan.viz import mcap_record as mr
from diffplan.viz.mcap_record import McapRecorder, record_log
from tests.scenes import road_scenario
from tests.viz.mcap_read import read_mcap

SCENE = "foxglove.SceneUpdate"


def _ids(update: object) -> list[str]:
    return [e.id for e in update.entities]  # type: ignore[attr-defined]


def _rgba(c: object) -> tuple[float, ...]:
    return (c.r, c.g, c.b, c.a)  # type: ignore[attr-defined]


def _yaw(q: object) -> float:
    return 2 * math.atan2(q.z, q.w)  # type: ignore[attr-defined]


def test_each_call_is_one_message_with_foxglove_schemas_at_the_given_times(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    steps = 6
    lane = np.array([[0.0, 0.0], [50.0, 0.0]])
    with McapRecorder(path, metadata={"scenario_id": "s1", "planner": "idm"}) as rec:
        rec.map(0.0, lanes=[lane, lane + np.array([0, 3.5])], boundaries=[lane + np.array([0, 1.75])],
                drivable=[np.array([[0, -2], [50, -2], [50, 5], [0, 5]])],
                crosswalks=[np.array([[20, -2], [22, -2], [22, 5], [20, 5]])], route=[lane])
        for k in range(steps):
            t = k * 0.1
            rec.ego(t, 1.0 + k, 0.5, 0.1 * k, 5.0 + k, 4.8, 1.9, accel=0.5)
            # agent "b" leaves after step 2, "c" comes at step 4
            ids = ["a", "b"] if k <= 2 else ["a"] if k < 4 else ["a", "c"]
            n = len(ids)
            rec.agents(t, ids, [int(AgentType.VEHICLE)] * (n - 1) + [int(AgentType.PEDESTRIAN)],
                       np.arange(n) + 10.0 + k, np.full(n, 3.5), np.zeros(n), np.full(n, 4.5), np.full(n, 2.0))
            rec.lights(t, [lane], [int(LightState.RED) if k >= 3 else int(LightState.GREEN)])
            if k % 2 == 0:
                xy = np.stack([np.linspace(k, k + 20, 21), np.zeros(21)], -1)
                candidates = np.stack([xy + np.array([0, dy]) for dy in (0, 1, 2)])
                rec.plan(t, np.concatenate([xy, np.zeros((21, 1))], -1), candidates)
            rec.series(t, mr.TOPIC_COMPLEXITY, {"complexity": 0.1 * k, "reuse_frames": 9.0})
            if k == 3:
                rec.series(0.35, mr.TOPIC_LLM_FEATURE, {"age_s": float("nan"), "norm": 2.0, "call": 1.0})
        counts = dict(rec.counts)
    assert path.exists() and not (tmp_path / "run.mcap.tmp").exists()
    f = read_mcap(path)
    expected = {mr.TOPIC_MAP: 1, mr.TOPIC_EGO_POSE: steps, mr.TOPIC_TF: steps, mr.TOPIC_EGO_BOX: steps,
                mr.TOPIC_EGO_STATE: steps, mr.TOPIC_AGENTS: steps, mr.TOPIC_LIGHTS: steps, mr.TOPIC_PLAN: 3,
                mr.TOPIC_COMPLEXITY: steps, mr.TOPIC_LLM_FEATURE: 1}
    assert {k: len(v) for k, v in f.topics.items()} == expected == counts == f.message_counts
    schemas = {topic: {(r.schema, r.schema_encoding) for r in reads} for topic, reads in f.topics.items()}
    assert schemas == {mr.TOPIC_MAP: {(SCENE, "protobuf")}, mr.TOPIC_EGO_BOX: {(SCENE, "protobuf")},
                       mr.TOPIC_AGENTS: {(SCENE, "protobuf")}, mr.TOPIC_LIGHTS: {(SCENE, "protobuf")},
                       mr.TOPIC_PLAN: {(SCENE, "protobuf")},
                       mr.TOPIC_EGO_POSE: {("foxglove.PoseInFrame", "protobuf")},
                       mr.TOPIC_TF: {("foxglove.FrameTransforms", "protobuf")},
                       mr.TOPIC_EGO_STATE: {("diffplan.ego.state", "jsonschema")},
                       mr.TOPIC_COMPLEXITY: {("diffplan.scheduler.complexity", "jsonschema")},
                       mr.TOPIC_LLM_FEATURE: {("diffplan.llm.feature", "jsonschema")}}
    assert f.metadata == {"diffplan": {"scenario_id": "s1", "planner": "idm"}}
    step_ns = [round(k * 0.1 * 1e9) for k in range(steps)]
    for topic in (mr.TOPIC_EGO_POSE, mr.TOPIC_AGENTS, mr.TOPIC_LIGHTS, mr.TOPIC_COMPLEXITY):
        assert [r.log_time for r in f.topics[topic]] == step_ns, topic
    assert [r.log_time for r in f.topics[mr.TOPIC_PLAN]] == step_ns[::2]
    assert f.topics[mr.TOPIC_LLM_FEATURE][0].log_time == 350_000_000
    file_times = [t for _, t in f.file_order]
    assert file_times == sorted(file_times)  # stored as called, here in time order

    for k, r in enumerate(f.topics[mr.TOPIC_EGO_POSE]):
        p = r.message.pose
        assert r.message.frame_id == "map"
        assert (p.position.x, p.position.y) == pytest.approx((1.0 + k, 0.5))
        assert _yaw(p.orientation) == pytest.approx(0.1 * k)
        assert r.message.timestamp.seconds * 10**9 + r.message.timestamp.nanos == step_ns[k]
    tf = f.topics[mr.TOPIC_TF][3].message.transforms[0]
    assert (tf.parent_frame_id, tf.child_frame_id, tf.translation.x) == ("map", "ego", pytest.approx(4.0))
    cube = f.topics[mr.TOPIC_EGO_BOX][2].message.entities[0].cubes[0]
    assert (cube.size.x, cube.size.y, cube.pose.position.x) == pytest.approx((4.8, 1.9, 3.0))
    assert f.topics[mr.TOPIC_EGO_STATE][2].message == pytest.approx(
        {"x": 3.0, "y": 0.5, "heading": 0.2, "speed": 7.0, "accel": 0.5})

    agents = [r.message for r in f.topics[mr.TOPIC_AGENTS]]
    assert [_ids(a) for a in agents] == [["a", "b"]] * 3 + [["a"]] + [["a", "c"]] * 2
    assert [[d.id for d in a.deletions] for a in agents] == [[], [], [], ["b"], [], []]
    c = agents[4].entities[1]
    assert (c.cubes[0].pose.position.x, c.cubes[0].size.x, c.texts[0].text) == (pytest.approx(15.0), 4.5, "c")
    assert c.metadata[0].value == "pedestrian" and c.frame_id == "map"

    colours = [_rgba(r.message.entities[0].lines[0].color) for r in f.topics[mr.TOPIC_LIGHTS]]
    red, green = mr.LIGHT_COLOURS[LightState.RED], mr.LIGHT_COLOURS[LightState.GREEN]
    assert colours == [pytest.approx(green)] * 3 + [pytest.approx(red)] * 3

    plan = f.topics[mr.TOPIC_PLAN][1].message
    assert _ids(plan) == ["plan", "candidates"]
    line, cands = plan.entities[0].lines[0], plan.entities[1].lines
    assert [(q.x, q.y) for q in line.points][:2] == [(2.0, 0.0), (3.0, 0.0)] and len(line.points) == 21
    assert len(cands) == 3 and cands[2].points[0].y == 2.0
    assert line.thickness > cands[0].thickness

    scene = f.topics[mr.TOPIC_MAP][0].message
    assert _ids(scene) == ["drivable", "boundaries", "lanes", "crosswalks", "route"]
    layers = {e.id: e.lines for e in scene.entities}
    assert len(layers["lanes"]) == 2 and layers["lanes"][1].points[0].y == 3.5
    assert layers["drivable"][0].type == 1  # a line loop
    assert [r.message["complexity"] for r in f.topics[mr.TOPIC_COMPLEXITY]] == pytest.approx([0.1 * k for k in
                                                                                            range(steps)])
    assert f.topics[mr.TOPIC_LLM_FEATURE][0].message == {"age_s": None, "norm": 2.0, "call": 1.0}


def test_a_closed_loop_log_reads_back_step_by_step(tmp_path: Path) -> None:
    scn = road_scenario([(0, 0, 0, 10.0), (40, 0, 0, 8.0), (30, 3.5, 0, 9.0)],
                        lights={"L0_1": LightState.YELLOW, "L1_1": LightState.RED})
    result = run_scenario(scn, IDMPlanner(), SimConfig(mode="reactive", steps=25))
    sim_log = result.log
    plans = [(k * 0.1, np.stack([sim_log.ego.x[k:], sim_log.ego.y[k:]], -1), None) for k in range(0, 20, 5)]
    series = [(0.3, mr.TOPIC_LLM_FEATURE, {"norm": 1.0}), (1.2, mr.TOPIC_LLM_FEATURE, {"norm": 2.0})]
    path = tmp_path / "log.mcap"
    with McapRecorder(path) as rec:
        record_log(rec, sim_log, plans, series)
    f = read_mcap(path)
    n = sim_log.num_steps
    assert n == 26
    for topic in (mr.TOPIC_EGO_POSE, mr.TOPIC_EGO_BOX, mr.TOPIC_AGENTS, mr.TOPIC_LIGHTS):
        assert [r.log_time for r in f.topics[topic]] == [round(t * 1e9) for t in sim_log.timestamps], topic
    assert len(f.topics[mr.TOPIC_PLAN]) == 4 and len(f.topics[mr.TOPIC_MAP]) == 1
    assert [r.log_time for r in f.topics[mr.TOPIC_LLM_FEATURE]] == [300_000_000, 1_200_000_000]
    file_times = [t for _, t in f.file_order]
    assert file_times == sorted(file_times)
    centre = sim_log.ego.center(sim_log.vehicle)
    for k, r in enumerate(f.topics[mr.TOPIC_EGO_POSE]):
        pos = r.message.pose.position
        assert (pos.x, pos.y) == pytest.approx(tuple(centre[k]), abs=1e-9)
    box = f.topics[mr.TOPIC_EGO_BOX][0].message.entities[0].cubes[0].size
    assert (box.x, box.y) == pytest.approx((sim_log.vehicle.length, sim_log.vehicle.width))
    speeds = [r.message["speed"] for r in f.topics[mr.TOPIC_EGO_STATE]]
    assert speeds == pytest.approx(sim_log.ego.speed.tolist())
    a = sim_log.agents
    for k in (0, 10, 25):
        update = f.topics[mr.TOPIC_AGENTS][k].message
        rows = np.flatnonzero(a.valid[:, k])
        assert _ids(update) == [str(i) for i in a.ids[rows]]
        xs = [e.cubes[0].pose.position.x for e in update.entities]
        assert xs == pytest.approx(a.x[rows, k].tolist())
    lights = f.topics[mr.TOPIC_LIGHTS][5].message.entities[0].lines
    assert [ln.points[0].y for ln in lights] == [0.0, 3.5]  # the lit lanes' centrelines
    assert _rgba(lights[0].color) == pytest.approx(mr.LIGHT_COLOURS[LightState.YELLOW])
    assert _rgba(lights[1].color) == pytest.approx(mr.LIGHT_COLOURS[LightState.RED])
    layers = {e.id: e.lines for e in f.topics[mr.TOPIC_MAP][0].message.entities}
    assert len(layers["lanes"]) == len(scn.map.lanes) and len(layers["boundaries"]) == 2 * len(scn.map.lanes)
    assert len(layers["route"]) == len(scn.route) and layers["drivable"]
    plan = f.topics[mr.TOPIC_PLAN][2].message.entities[0].lines[0].points
    assert (plan[0].x, plan[0].y) == pytest.approx((sim_log.ego.x[10], sim_log.ego.y[10]))


def test_an_exception_leaves_no_file_and_a_clean_close_no_temporary(tmp_path: Path) -> None:
    path = tmp_path / "sub" / "crash.mcap"
    with pytest.raises(RuntimeError, match="boom"), McapRecorder(path) as rec:
        rec.ego(0.0, 0.0, 0.0, 0.0, 1.0, 4.0, 2.0)
        raise RuntimeError("boom")
    assert list(path.parent.iterdir()) == []
    rec = McapRecorder(path)
    rec.series(0.0, "/x", {"a": 1.0})
    assert rec.close() == path and list(path.parent.iterdir()) == [path]
    with pytest.raises(ValueError, match="closed"):
        rec.series(0.1, "/x", {"a": 1.0})


@pytest.mark.parametrize(("call", "message"), [
    (lambda r: r.ego(-0.1, 0, 0, 0, 1, 4, 2), "finite seconds >= 0"),
    (lambda r: r.ego(0.0, float("nan"), 0, 0, 1, 4, 2), "must be finite"),
    (lambda r: r.plan(0.0, np.zeros(5)), r"expected \(N >= 2, 2\) points, got shape \(5,\)"),
    (lambda r: r.plan(0.0, np.zeros((5, 2)), np.zeros((5, 2))), r"candidates at t=0.0: expected \(C, K, 2 or 3\)"),
    (lambda r: r.agents(0.0, ["a", "b"], [0, 0], [0, 1], [0], [0, 0], [4, 4], [2, 2]), "2 ids but shapes"),
    (lambda r: r.agents(0.0, ["a", "a"], [0, 0], [0, 1], [0, 0], [0, 0], [4, 4], [2, 2]), "duplicate ids"),
    (lambda r: r.lights(0.0, [np.zeros((2, 2))], [7]), r"unknown light states \[7\]"),
    (lambda r: r.lights(0.0, [np.zeros((2, 2))], [0, 1]), "1 polylines but 2 states"),
    (lambda r: r.map(0.0, lanes=[], drivable=[np.zeros((2, 2))]), r"map drivable\[0\]: expected \(N >= 3, 2\)"),
    (lambda r: r.predictions(0.0, [np.zeros((3, 2))], [0, 0]), "1 paths but 2 types"),
    (lambda r: r.predictions(0.0, [np.full((3, 2), np.nan)], [0]), r"prediction 0 at t=0.0: points must be finite"),
    (lambda r: r.series(0.0, "/agents", {"a": 1.0}), "not be a scene topic"),
    (lambda r: (r.series(0.0, "/s", {"a": 1.0}), r.series(0.1, "/s", {"b": 1.0})), r"fields \['b'\] are not"),
])
def test_bad_input_is_a_clear_error(tmp_path: Path, call: object, message: str) -> None:
    with McapRecorder(tmp_path / "bad.mcap") as rec, pytest.raises(ValueError, match=message):
        call(rec)  # type: ignore[operator]
