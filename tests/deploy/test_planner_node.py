"""The planner node in one process: the semantic-feature hook ("the last feature, or none") and the
pairing of ego state, objects and lights by iteration."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from diffplan.deploy import messages as m
from diffplan.deploy.config import DeployConfig, ScenarioRef
from diffplan.deploy.dds import Bus
from diffplan.deploy.planner_node import InputAssembler, PlannerNode, SemanticFeatureConsumer
from diffplan.evaluation.planners import PlannerSpec
from diffplan.planning.idm_planner import IDMPlanner
from diffplan.sim.simulator import SimConfig, SimWorld
from tests.deploy.conftest import free_road
from tests.deploy.fakes import FakeWorld, log_replay_inputs, wait_for


class RecordingPlanner(IDMPlanner):
    """IDM that also takes the semantic feature, as the learned planner will."""

    def __init__(self) -> None:
        super().__init__()
        self.seen: list[tuple[np.ndarray | None, float | None]] = []

    def set_semantic_feature(self, feature: np.ndarray | None, age_s: float | None) -> None:
        self.seen.append((None if feature is None else feature.copy(), age_s))


def test_the_planner_gets_the_newest_fresh_feature_or_none(deploy_cfg: DeployConfig, road_archive: Path) -> None:
    node = PlannerNode(Bus(deploy_cfg), PlannerSpec("idm"))
    world = FakeWorld(deploy_cfg)
    features = world.bus.outbox("semantic_feature", m.SemanticFeatureMsg)
    assert wait_for(world.connected, 10.0)
    world.route(ScenarioRef("road", (str(road_archive),)))
    inputs = log_replay_inputs(free_road(), 3)
    world.state(inputs[0])
    assert wait_for(lambda: (node.drain(), node.planner is not None and node.inputs.newest() is not None)[1], 10.0)
    rec = RecordingPlanner()
    rec.initialize(SimWorld(free_road(), SimConfig()).initialization())
    node.planner = rec
    assert isinstance(rec, SemanticFeatureConsumer)
    assert node.tick()
    assert rec.seen[-1] == (None, None)  # no LLM node: planning goes on without a feature
    vec = np.linspace(0, 1, m.FEATURE_DIM)
    features.write(m.encode_semantic_feature(features.next_meta(), 0, "road", 0, vec, 0.8, 3))
    features.write(m.encode_semantic_feature(features.next_meta(time.time_ns() - 10**10), 0, "road", 1, -vec, 0.8,
                                             3))  # 10 s old on arrival: late
    assert wait_for(lambda: (node.drain(), node.feature is not None)[1], 10.0)
    world.state(inputs[1])
    assert wait_for(lambda: (node.drain(), node.inputs.newest()[0].iteration == 1)[1], 10.0)  # type: ignore[index]
    assert node.tick()
    feature, age = rec.seen[-1]
    assert feature is not None and np.allclose(feature, vec) and age is not None and 0 <= age < 2.0
    assert node.feature_in.rejected["late"] == 1
    node.feature = m.SemanticFeature(m.MsgMeta(time.time_ns() - 5 * 10**9, 1, 9), 0, "road", 0, 0.5, 3,
                                     vec.astype(np.float32))  # kept, but now older than feature_max_age_s
    assert node.tick()
    feature, age = rec.seen[-1]
    assert feature is None and age is not None and age > deploy_cfg.feature_max_age_s
    assert node.stats.ticks_with_feature == 1


def test_inputs_pair_by_iteration_and_drop_older_or_foreign_frames() -> None:
    inputs = log_replay_inputs(free_road(), 4)
    meta = m.MsgMeta(time.time_ns(), 1, 1)

    def frames(k: int, episode: int = 0) -> dict[str, object]:
        inp = inputs[k]
        return {"ego": m.EgoFrame(meta, episode, "road", k, inp.time_s, inp.ego_history),
                "objects": m.ObjectsFrame(meta, episode, "road", k, inp.agents),
                "lights": m.LightsFrame(meta, episode, "road", k, inp.traffic_lights)}

    asm = InputAssembler()
    asm.reset(0)
    f2, f3 = frames(2), frames(3)
    for kind in ("ego", "objects", "lights"):
        assert asm.add(kind, f2[kind], "t") is None  # type: ignore[arg-type]
    assert asm.add("ego", f3["ego"], "t") is None  # type: ignore[arg-type]
    assert asm.add("objects", f3["objects"], "t") is None  # type: ignore[arg-type]
    newest = asm.newest()
    assert newest is not None and newest[0].iteration == 2  # iteration 3 still lacks its lights
    old = asm.add("ego", frames(1)["ego"], "t")  # type: ignore[arg-type]
    assert old is not None and old.category == m.Reason.OUT_OF_ORDER
    other = asm.add("ego", frames(3, episode=1)["ego"], "t")  # type: ignore[arg-type]
    assert other is not None and other.category == m.Reason.OTHER_EPISODE
    assert asm.add("lights", f3["lights"], "t") is None  # type: ignore[arg-type]
    newest = asm.newest()
    assert newest is not None and newest[0].iteration == 3
    assert np.array_equal(newest[0].ego_history.x, inputs[3].ego_history.x)


def test_warm_up_plans_once_from_the_worlds_first_state_and_initialises_again() -> None:
    from diffplan.deploy.planner_node import warm_up
    from diffplan.planning.interface import PlannerInitialization, PlannerInput, Trajectory

    class Counting(IDMPlanner):
        def __init__(self) -> None:
            super().__init__()
            self.events: list[str] = []
            self.inputs: list[PlannerInput] = []

        def initialize(self, init: PlannerInitialization) -> None:
            self.events.append("init")
            super().initialize(init)

        def compute_trajectory(self, inp: PlannerInput) -> Trajectory:
            self.events.append("plan")
            self.inputs.append(inp)
            return super().compute_trajectory(inp)

    scn = free_road()
    world = SimWorld(scn, SimConfig(mode="reactive"))
    init = world.initialization()
    planner = Counting()
    planner.initialize(init)
    warm_up(planner, scn, init)
    assert planner.events == ["init", "plan", "init"]  # the warm-up's state does not carry into the episode
    # its input is the one the world node publishes first: the scenario's state at t = 0
    (inp,) = planner.inputs
    expected = log_replay_inputs(scn, 1)[0]
    assert inp.iteration == 0 and np.array_equal(inp.ego_history.x, expected.ego_history.x)
    assert np.array_equal(inp.agents.x, expected.agents.x)
