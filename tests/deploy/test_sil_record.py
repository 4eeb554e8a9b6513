"""``diffplan sil --record``: one MCAP file per episode whose steps, plans and features are the run's."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from diffplan.deploy import messages as m
from diffplan.deploy.config import DeployConfig
from diffplan.deploy.dds import Bus
from diffplan.deploy.record import TOPIC_TIMING, RecordTap, episode_path, record_episode
from diffplan.deploy.sil import SilRun, run_sil
from diffplan.deploy.world_node import load_rollout
from diffplan.errors import DiffplanError
from diffplan.evaluation.planners import PlannerSpec
from diffplan.planning.interface import Trajectory
from diffplan.planning.log_replay import LogReplayPlanner
from diffplan.sim.simulator import SimConfig, run_scenario
from diffplan.viz import mcap_record as mr
from tests.deploy.conftest import free_road
from tests.deploy.fakes import wait_for
from tests.viz.mcap_read import read_mcap


def test_sil_writes_one_file_per_episode_with_the_runs_steps_and_plans(deploy_cfg: DeployConfig,
                                                                       road_archive: Path, tmp_path: Path) -> None:
    run = SilRun(data=(str(road_archive),), scenario_ids=("road", "road"), planner=PlannerSpec("idm"),
                 out_dir=tmp_path / "run", seconds=1.5, deploy=deploy_cfg, animation=False,
                 record=tmp_path / "rec" / "run.mcap")
    report = run_sil(run)
    assert report.launch.ok and [e.end for e in report.episodes] == ["completed", "completed"], report.launch
    files = [tmp_path / "rec" / "run-000.mcap", tmp_path / "rec" / "run-001.mcap"]
    assert list(report.recordings) == files and report.summary["recordings"] == [str(p) for p in files]
    assert sorted((tmp_path / "rec").iterdir()) == files  # no temporary left
    assert "recording_error" not in report.summary
    scenario = free_road()
    for e, (path, ep) in enumerate(zip(files, report.episodes)):
        sim_log = load_rollout(run.out_dir / "world" / "rollouts" / f"{e:03d}.npz", scenario)
        f = read_mcap(path)
        assert f.metadata["diffplan"]["episode"] == str(e) and f.metadata["diffplan"]["planner"] == "idm"
        steps = [round(k * 0.1 * 1e9) for k in range(sim_log.num_steps)]
        assert len(steps) == 16  # t = 0 and 15 steps of 0.1 s
        for topic in (mr.TOPIC_EGO_POSE, mr.TOPIC_EGO_BOX, mr.TOPIC_AGENTS):
            assert [r.log_time for r in f.topics[topic]] == steps, topic
        assert f.message_counts[mr.TOPIC_EGO_POSE] == len(steps) and len(f.topics[mr.TOPIC_MAP]) == 1
        assert mr.TOPIC_LIGHTS not in f.topics and mr.TOPIC_LLM_FEATURE not in f.topics  # none in this run
        centre = sim_log.ego.center(sim_log.vehicle)
        for k, r in enumerate(f.topics[mr.TOPIC_EGO_POSE]):
            assert r.schema == "foxglove.PoseInFrame"
            assert (r.message.pose.position.x, r.message.pose.position.y) == pytest.approx(tuple(centre[k]))
        lead = f.topics[mr.TOPIC_AGENTS][-1].message.entities[0].cubes[0].pose.position
        assert lead.x == pytest.approx(float(sim_log.agents.x[0, -1]))
        # every plan the world accepted is recorded (at most the planner's published ones), at the
        # time of the iteration it was planned from, starting just ahead of the ego then
        plans = f.topics[mr.TOPIC_PLAN]
        assert ep.trajectories <= len(plans) == len(f.topics[TOPIC_TIMING])
        times = [r.log_time for r in plans]
        assert times == sorted(times) and set(times) <= set(steps)
        for r in plans:
            k = steps.index(r.log_time)
            first = r.message.entities[0].lines[0].points[0]
            assert abs(first.x - sim_log.ego.x[k]) < 3.0 and abs(first.y - sim_log.ego.y[k]) < 1.0
        assert all(r.message["compute_ms"] > 0 for r in f.topics[TOPIC_TIMING])


def test_the_tap_records_the_llm_nodes_features_and_the_scheduler_complexity(deploy_cfg: DeployConfig,
                                                                             tmp_path: Path) -> None:
    scn = free_road()
    sim_log = run_scenario(scn, LogReplayPlanner(scn), SimConfig(mode="reactive", steps=12)).log
    tap = RecordTap(deploy_cfg)
    tap.start()
    bus = Bus(deploy_cfg)
    features = bus.outbox("semantic_feature", m.SemanticFeatureMsg)
    plans = bus.outbox("trajectory", m.TrajectoryMsg)
    assert features.wait_matched(10.0) and plans.wait_matched(10.0)
    sent = [(0, 0.7, 3), (3, 0.5, 9), (20, 0.1, 29)]  # (iteration, C_t, K); 20 lies after the episode's end
    stamp = time.time_ns() - 200_000_000  # the ego state it was computed from: 0.2 s ago
    for k, (it, c, reuse) in enumerate(sent):
        vec = np.full(m.FEATURE_DIM, float(k + 1), np.float32)
        features.write(m.encode_semantic_feature(features.next_meta(stamp), 0, "road", it, vec, c, reuse))
    features.write(m.encode_semantic_feature(features.next_meta(stamp), 1, "road", 1, vec, 0.9, 3))  # episode 1
    poses = np.stack([np.arange(1, 81) * 1.0, np.zeros(80), np.zeros(80)], -1)
    plans.write(m.encode_trajectory(plans.next_meta(stamp), 0, "road", 4, 0.012, "idm", Trajectory(poses)))
    assert wait_for(lambda: len(tap.features) == 4 and len(tap.plans) == 1, 10.0)
    tap.stop()
    path = record_episode(tmp_path / "ep.mcap", 0, sim_log, tap, {(0, 3): 42.0}, {"planner": "log-replay"})
    f = read_mcap(path)
    feats, cx = f.topics[mr.TOPIC_LLM_FEATURE], f.topics[mr.TOPIC_COMPLEXITY]
    assert [r.log_time for r in feats] == [r.log_time for r in cx] == [0, 300_000_000]
    assert {r.schema for r in feats} == {"diffplan.llm.feature"} and {r.schema for r in cx} == {
        "diffplan.scheduler.complexity"}
    norm = float(np.sqrt(m.FEATURE_DIM))
    assert [(r.message["call"], r.message["iteration"], r.message["llm_ms"]) for r in feats] == [
        (1, 0, None), (2, 3, 42.0)]
    assert [r.message["norm"] for r in feats] == pytest.approx([norm, 2 * norm], rel=1e-6)
    assert all(0.2 <= r.message["age_s"] < 10.0 for r in feats)
    assert [(r.message["reuse_frames"], r.message["reuse_s"]) for r in cx] == [(3, pytest.approx(0.3)),
                                                                              (9, pytest.approx(0.9))]
    assert [r.message["complexity"] for r in cx] == pytest.approx([0.7, 0.5])
    (plan,) = f.topics[mr.TOPIC_PLAN]
    assert plan.log_time == 400_000_000 and plan.message.entities[0].lines[0].points[0].x == 1.0
    (timing,) = f.topics[TOPIC_TIMING]
    assert timing.message["compute_ms"] == pytest.approx(12.0) and timing.message["age_s"] >= 0.2


def test_a_bad_record_path_fails_before_any_process(deploy_cfg: DeployConfig, road_archive: Path,
                                                    tmp_path: Path) -> None:
    def run(record: Path) -> SilRun:
        return SilRun(data=(str(road_archive),), scenario_ids=("road",), planner=PlannerSpec("idm"),
                      out_dir=tmp_path / "out", deploy=deploy_cfg, record=record)

    with pytest.raises(DiffplanError, match=r"run.txt: the name must end in .mcap \(episodes go to run-000.mcap"):
        run_sil(run(tmp_path / "run.txt"))
    (tmp_path / "d.mcap").mkdir()
    with pytest.raises(DiffplanError, match="is a folder"):
        run_sil(run(tmp_path / "d.mcap"))
    assert not (tmp_path / "out").exists()
    assert episode_path(Path("x/run.mcap"), 12) == Path("x/run-012.mcap")
