"""The LLM node: LLM calls only on scheduled steps, the planner node feeding the learned planner the
newest feature with its age, bad feature messages rejected, and the LLM node killed mid-run.

The LLM run is the ``small`` preset with random weights saved by the semantics package's own
``save_run``; the planner a tiny random checkpoint with a semantic branch (ungated, so that F_sem
changes its output). Real-time parts have loose tolerances: the machine is shared and has two cores.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import logging
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from diffplan.deploy import messages as m
from diffplan.deploy.config import DeployConfig, ScenarioRef
from diffplan.deploy.dds import Bus
from diffplan.deploy.launch import Launcher, LaunchResult, NodeSpec, alive
from diffplan.deploy.llm_node import LlmNode, load_source
from diffplan.deploy.planner_node import PlannerNode
from diffplan.deploy.sil import LlmKill
from diffplan.evaluation.planners import PlannerSpec
from diffplan.features.batch import FeatureConfig, PlanningBatch, collate
from diffplan.features.builder import features_from_sim
from diffplan.model.config import preset
from diffplan.model.planner_model import PlannerModel
from diffplan.model.semantics.encoder import SemanticEncoder, SemanticOutput, reference_instructions, scene_config
from diffplan.model.semantics.run import load_run
from diffplan.planning.interface import PlannerInitialization, PlannerInput
from diffplan.planning.learned import LearnedPlanner
from diffplan.sim.simulator import SimConfig
from tests.deploy.conftest import free_road
from tests.deploy.fakes import FakeWorld, log_replay_inputs, wait_for

torch.set_num_threads(1)  # a shared two-core machine

FEATURES = FeatureConfig(num_agents=8, num_lanes=16, num_ref_lines=3, num_crosswalks=2)


@pytest.fixture(scope="module")
def llm_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The ``small`` preset, random weights, saved as an LLM run."""
    from diffplan.model.semantics.alignment import AlignmentHeads
    from diffplan.model.semantics.llm import llm_preset
    from diffplan.model.semantics.run import EncoderSpec, build_encoder, save_run

    torch.manual_seed(0)
    spec = EncoderSpec(llm=llm_preset("small"), scene=scene_config(FEATURES))
    return save_run(tmp_path_factory.mktemp("llm") / "run", build_encoder(spec), AlignmentHeads(), spec,
                    {"note": "random weights"})


@pytest.fixture(scope="module")
def planner_ckpt(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from diffplan.training.checkpoint import save_weights

    cfg = dataclasses.replace(preset("tiny"), dim=32, fourier_bands=8, num_modes=4, semantic_dim=128,
                              semantic_gate=False, features=FEATURES)
    torch.manual_seed(1)
    run = tmp_path_factory.mktemp("m3")
    save_weights(run / "model.safetensors", PlannerModel(cfg).state_dict(), cfg)
    return run


def fake_init() -> PlannerInitialization:
    """What a node builds from FakeWorld's route message (route L0_0, goal at the origin)."""
    scn = free_road()
    return PlannerInitialization(scenario_id="road", map=scn.map, route=("L0_0",), goal=np.zeros(3),
                                 vehicle=SimConfig().vehicle)


def drained(node: LlmNode | PlannerNode, pred: Callable[[], bool]) -> Callable[[], bool]:
    """``pred`` after the node has taken its new messages."""
    def check() -> bool:
        node.drain()
        return pred()
    return check


def feed(world: FakeWorld, node: LlmNode | PlannerNode, inp: PlannerInput) -> None:
    """Send one iteration and wait until the node holds it complete."""
    world.state(inp)

    def has() -> bool:
        node.drain()
        newest = node.inputs.newest()
        return newest is not None and newest[0].iteration == inp.iteration

    assert wait_for(has, 10.0)


@pytest.mark.parametrize("schedule", ["fixed-3", "adaptive"])
def test_llm_node_calls_the_llm_only_on_scheduled_steps(schedule: str, llm_run: Path, planner_ckpt: Path,
                                                        deploy_cfg: DeployConfig, road_archive: Path,
                                                        monkeypatch: pytest.MonkeyPatch,
                                                        caplog: pytest.LogCaptureFixture) -> None:
    current = [-1]
    forwards: list[int] = []  # the iteration at each LLM forward, counted at the encoder itself
    original = SemanticEncoder.forward

    def counted(self: SemanticEncoder, batch: PlanningBatch, instructions: list[str]) -> SemanticOutput:
        forwards.append(current[0])
        return original(self, batch, instructions)

    monkeypatch.setattr(SemanticEncoder, "forward", counted)
    node = LlmNode(Bus(deploy_cfg), load_source(str(llm_run), schedule, str(planner_ckpt)))
    world = FakeWorld(deploy_cfg)
    tap = world.bus.inbox("semantic_feature", m.SemanticFeatureMsg, m.decode_semantic_feature)
    assert wait_for(lambda: world.connected() and node.feature_out.matched() > 0, 10.0)
    world.route(ScenarioRef("road", (str(road_archive),)))
    inputs = log_replay_inputs(free_road(), 12)
    received: list[m.SemanticFeature] = []
    for inp in inputs:
        current[0] = inp.iteration
        feed(world, node, inp)
        node.process()
        received += tap.poll()
    t_fed = time.monotonic()  # the node last heard the world before this (its silence clock runs from then)

    def all_received() -> bool:
        received.extend(tap.poll())
        return len(received) >= len(forwards)

    assert wait_for(all_received, 5.0)
    iterations = [f.iteration for f in received]
    assert node.stats.steps == 12 and node.stats.skipped == 0
    assert iterations == forwards == [u[1] for u in node.stats.updates]
    if schedule == "fixed-3":  # K = 3: the LLM at 0, 3, 6, 9 and nowhere else
        assert forwards == [0, 3, 6, 9]
        assert all(f.reuse_frames == 3 and f.complexity == 0.0 for f in received)
        # the feature of iteration 3 is the frozen encoder's output on that iteration's scene
        encoder = load_run(llm_run).encoder
        batch = collate([features_from_sim(fake_init(), inputs[3], FEATURES)])
        expected = encoder.features(batch, reference_instructions(batch))[0].numpy()
        assert np.allclose(received[1].feature, expected, atol=1e-5)
        assert received[1].meta.stamp_ns <= time.time_ns()
        # the world goes silent: the node exits by itself, world_timeout_s after it last heard it (the
        # checks above may take a while on a loaded machine: the lower bound counts from the last feed)
        t_run = time.monotonic()
        with caplog.at_level(logging.INFO, logger="diffplan.deploy.llm"):
            node.run()
        assert time.monotonic() - t_fed >= deploy_cfg.world_timeout_s - 0.5
        assert time.monotonic() - t_run < deploy_cfg.world_timeout_s + 5.0
        assert "LLM node exits (world silent): 12 steps, 4 LLM calls" in caplog.text
    else:  # Eq. 8 on the published C_t, and the next call exactly K frames later (Eq. 9)
        assert forwards[0] == 0
        for f, nxt in zip(received, [*iterations[1:], None]):
            c, k = f.complexity, f.reuse_frames
            assert 0.0 <= c <= 1.0 and k == (3 if c >= 0.65 else 9 if c >= 0.35 else 29)
            assert nxt == (f.iteration + k if f.iteration + k < 12 else None)


def test_the_planner_node_feeds_the_learned_planner_the_newest_feature_and_its_age(
        planner_ckpt: Path, deploy_cfg: DeployConfig, road_archive: Path) -> None:
    node = PlannerNode(Bus(deploy_cfg), PlannerSpec("learned", str(planner_ckpt), (("llm", "none"),)))
    world = FakeWorld(deploy_cfg)
    features = world.bus.outbox("semantic_feature", m.SemanticFeatureMsg)
    assert wait_for(lambda: world.connected() and features.matched() > 0, 10.0)
    world.route(ScenarioRef("road", (str(road_archive),)))
    inputs = log_replay_inputs(free_road(), 3)
    feed(world, node, inputs[0])
    assert wait_for(drained(node, lambda: node.planner is not None), 30.0)
    planner = node.planner
    assert isinstance(planner, LearnedPlanner) and planner.semantic is None  # no LLM of its own

    def model_best(inp: PlannerInput, vec: np.ndarray | None) -> torch.Tensor:
        """The reference: the planner's model called directly on the step's features."""
        batch = collate([features_from_sim(fake_init(), inp, FEATURES)])
        sem = None if vec is None else torch.from_numpy(vec.astype(np.float32))[None, None]
        with torch.inference_mode():
            return planner.model(batch, sem).best

    assert node.tick()  # no LLM node yet: the no-feature path
    assert planner.last_output is not None and torch.allclose(planner.last_output.best, model_best(inputs[0], None))
    rng = np.random.default_rng(0)
    a, b, c = (rng.normal(size=m.FEATURE_DIM) for _ in range(3))
    now = time.time_ns()
    features.write(m.encode_semantic_feature(features.next_meta(now), 0, "road", 0, a, 0.2, 29))
    features.write(m.encode_semantic_feature(features.next_meta(now - 1_500_000_000), 0, "road", 2, b, 0.7, 3))
    features.write(m.encode_semantic_feature(features.next_meta(now), 0, "road", 1, c, 0.5, 9))  # an older update
    assert wait_for(drained(node, lambda: node.feature_in.accepted == 3), 10.0)
    feed(world, node, inputs[1])
    assert node.tick()
    # the newest update (iteration 2) is used, with its age since the scene it describes
    assert planner.remote_feature_age_s is not None and 1.5 <= planner.remote_feature_age_s < 3.0
    best = planner.last_output.best
    assert torch.allclose(best, model_best(inputs[1], b), atol=1e-5)
    assert not torch.allclose(best, model_best(inputs[1], None), atol=1e-3)  # the feature changes the plan
    assert not torch.allclose(best, model_best(inputs[1], c), atol=1e-3)
    # the same feature, now older than feature_max_age_s: the planner is given none
    node.feature = m.SemanticFeature(m.MsgMeta(time.time_ns() - 5 * 10**9, 1, 99), 0, "road", 2, 0.7, 3,
                                     b.astype(np.float32))
    feed(world, node, inputs[2])
    assert node.tick()
    assert planner.remote_feature_age_s is not None and planner.remote_feature_age_s > deploy_cfg.feature_max_age_s
    assert torch.allclose(planner.last_output.best, model_best(inputs[2], None), atol=1e-5)
    assert node.stats.ticks_with_feature == 1 and node.stats.feature_updates == 2  # the older update was not kept


def test_malformed_and_oversized_feature_messages_are_rejected_with_a_logged_reason(
        deploy_cfg: DeployConfig, road_archive: Path, caplog: pytest.LogCaptureFixture) -> None:
    node = PlannerNode(Bus(deploy_cfg), PlannerSpec("idm"))
    world = FakeWorld(deploy_cfg)
    out = world.bus.outbox("semantic_feature", m.SemanticFeatureMsg)
    assert wait_for(lambda: world.connected() and out.matched() > 0, 10.0)
    world.route(ScenarioRef("road", (str(road_archive),)))
    feed(world, node, log_replay_inputs(free_road(), 1)[0])
    good = m.encode_semantic_feature(out.next_meta(), 0, "road", 0, np.ones(m.FEATURE_DIM), 0.5, 3)

    def variant(version: int = m.SCHEMA_VERSION, **fields: Any) -> m.SemanticFeatureMsg:
        """The good message with some fields changed, under the next sequence number."""
        return dataclasses.replace(good, info=m.StreamInfo(version, out.session, out.next_meta().seq), **fields)

    with caplog.at_level(logging.WARNING, logger="diffplan.deploy"):
        out.write(variant(scenario_id="r" * 5000))  # a string over max_string_chars
        out.write(variant(feature=[float("nan")] * m.FEATURE_DIM))
        out.write(variant(complexity=-1.0))
        out.write(variant(version=m.SCHEMA_VERSION + 1))
        out.write(variant(header=m.Header(m.Time(1, 2 * 10**9), m.FRAME_ID)))  # not a valid time
        out.write(variant(feature=[2.0] * m.FEATURE_DIM))  # and then a good one
        assert wait_for(drained(node, lambda: node.feature is not None), 10.0)
        time.sleep(0.2)
        node.drain()
    rejected = node.feature_in.rejected
    assert rejected == {"oversized": 1, "invalid": 3, "version": 1}, rejected
    assert node.feature is not None and np.array_equal(node.feature.feature, np.full(m.FEATURE_DIM, 2.0, np.float32))
    assert node.tick()  # and planning goes on
    text = caplog.text
    assert "rejected oversized message #1" in text
    assert "scenario_id=5000: 5000 elements exceed the limit of 1024" in text
    assert "feature=nan: non-finite value" in text and "complexity=-1.0" in text
    assert "rejected version message" in text and "not a valid time" in text


def test_the_llm_kill_verdict_on_hand_made_timelines() -> None:
    cfg = DeployConfig()

    def verdict(features: list[tuple[float, int, int, int]], trajectories: list[float], updates: int,
                restarts: int = 1) -> dict[str, object]:
        fault = LlmKill(cfg, after=2)
        fault.features, fault.trajectories, fault.killed_at, fault.killed_pid = features, trajectories, 2.5, 1
        return fault.result([{"feature_updates": updates}], restarts, cfg.planner_hz)

    every_200ms = [0.2 * k for k in range(1, 40)]
    ok = [(1.0, 7, 0, 0), (2.0, 7, 0, 3), (6.5, 8, 0, 40)]  # killed at 2.5 s, back at 6.5 s with iteration 40
    r = verdict(ok, every_200ms, updates=3)
    assert r["recovered"] is True and r["outage_s"] == pytest.approx(4.0)
    assert r["outage_planner_hz"] == pytest.approx(20 / 4.0)  # plans at 2.6 ... 6.4 s
    assert r["first_after_restart"] == [0, 40] and r["planner_updates_after_kill"] == 1
    assert verdict(ok, every_200ms, updates=2)["recovered"] is False  # the planner never took a new feature
    assert verdict(ok, every_200ms, updates=3, restarts=0)["recovered"] is False
    stalled = [t for t in every_200ms if not 3.0 < t < 5.0]  # no plan for 2 s of the 4 s outage
    assert verdict(ok, stalled, updates=3)["recovered"] is False
    same_session = [*ok[:2], (6.5, 7, 0, 40)]  # the killed writer's session: not a restarted node
    assert verdict(same_session, every_200ms, updates=3)["recovered"] is False
    assert verdict([*ok[:2], (6.5, 8, 0, 1)], every_200ms, updates=3)["recovered"] is False  # iteration went back
    never = LlmKill(cfg, after=2).result([], 0, cfg.planner_hz)
    assert never["killed"] is False and never["recovered"] is False


@pytest.mark.slow
def test_llm_node_killed_mid_run_the_planner_keeps_its_rate_and_picks_up_the_restarted_node(
        llm_run: Path, deploy_cfg: DeployConfig, road_archive: Path, tmp_path: Path) -> None:
    """The planner node (main) and the LLM node (respawned) under the launcher; this test plays the
    world at 10 Hz for as long as the LLM node needs to start twice (seconds each on a loaded machine)."""
    config = tmp_path / "deploy.json"
    config.write_text(deploy_cfg.to_json())
    cfg_args = ("--config", str(config))
    planner = NodeSpec("planner", "diffplan.deploy.planner_node",
                       ("--planner", "idm", "--stats", str(tmp_path / "planner-{pid}.json"), *cfg_args))
    llm = NodeSpec("llm", "diffplan.deploy.llm_node", ("--llm", str(llm_run), "--schedule", "fixed-3", "--stats",
                                                       str(tmp_path / "llm-{pid}.json"), *cfg_args), respawn=True)
    fault = LlmKill(deploy_cfg, after=2)
    world = FakeWorld(deploy_cfg)
    inputs = log_replay_inputs(free_road(), 100)
    done: dict[str, LaunchResult] = {}
    with Launcher(tmp_path / "logs") as launcher:
        fault.start(launcher)
        launcher.start(planner)
        launcher.start(llm)
        waiter = threading.Thread(target=lambda: done.update(r=launcher.run_until("planner", 150.0)), daemon=True)
        waiter.start()
        assert wait_for(world.connected, 30.0)
        world.route(ScenarioRef("road", (str(road_archive),)))

        def back() -> bool:
            """A feature from a new writer session since the kill (checked by the verdict below)."""
            return fault.killed_at is not None and any(f[0] > fault.killed_at for f in fault.features)

        t0, k, end_k = time.monotonic(), 0, None
        while (end_k is None or k < end_k) and time.monotonic() - t0 < 120.0:
            world.state(inputs[k % len(inputs)], iteration=k)  # the scene repeats, the iteration goes on
            k += 1
            if end_k is None and back():
                end_k = k + 10  # one more second of driving with the restarted node
            time.sleep(max(0.0, t0 + k * 0.1 - time.monotonic()))
        world.route(ScenarioRef("road", (str(road_archive),)), status=m.RouteStatus.SHUTDOWN)
        waiter.join(60.0)
        fault.stop()
    launch = done["r"]
    planner_stats = [json.loads(p.read_text()) for p in tmp_path.glob("planner-*.json")]
    r = fault.result(planner_stats, launch.respawns["llm"], deploy_cfg.planner_hz)
    logs = (tmp_path / "logs" / "llm.log").read_text()
    assert end_k is not None, (r, logs)
    assert launch.ok and launch.returncodes == {"planner": 0, "llm": 0}, launch  # both left on SHUTDOWN
    assert r["killed"] and launch.respawns["llm"] == 1 and len(launch.pids["llm"]) == 2, r
    assert r["features_after_restart"] >= 1 and r["first_after_restart"] > r["last_before_kill"], r
    assert r["planner_updates_after_kill"] >= 1, r  # the planner node took the restarted node's features
    assert r["outage_planner_hz"] >= 4.0 and r["outage_max_gap_s"] < 1.0, r  # 5 Hz throughout the outage
    assert r["recovered"] is True
    # each LLM process called the LLM on every third iteration it processed (fixed-3), and published every call
    for path in tmp_path.glob("llm-*.json"):
        stats = json.loads(path.read_text())
        its = [u[1] for u in stats["updates"]]
        assert stats["published"] == len(its) == stats["calls"], stats
        assert all(b - a >= 3 for a, b in itertools.pairwise(its)), its
    assert alive([p for pids in launch.pids.values() for p in pids]) == []
    assert "LLM node exits (SHUTDOWN from the world)" in logs
