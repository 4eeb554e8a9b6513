"""Faults between real node processes and a test that plays the other side (real time, a few s each).

Tolerances are loose on purpose: the machine is shared and has two cores.
"""

from __future__ import annotations

import json
import subprocess
import time
from pathlib import Path

import numpy as np
from cyclonedds._clayer import ddspy_write  # fault injection: raw CDR bytes from a broken peer

from diffplan.deploy import messages as m
from diffplan.deploy.config import DeployConfig, ScenarioRef
from diffplan.deploy.dds import LATCHED_QOS, Bus, Outbox
from diffplan.planning.interface import PlannerInput, Trajectory
from diffplan.planning.log_replay import LogReplayPlanner
from diffplan.scenario.datatypes import AgentTracks
from diffplan.sim.timing import PlanSchedule
from tests.deploy.conftest import free_road
from tests.deploy.fakes import FakeWorld, log_replay_inputs, start_node, wait_for

PERIOD = 0.1


def start_planner(cfg: DeployConfig, folder: Path, processes: list[subprocess.Popen[bytes]],
                  ) -> tuple[subprocess.Popen[bytes], Path, Path]:
    stats = folder / "stats.json"
    proc, log = start_node("diffplan.deploy.planner_node", ["--planner", "idm", "--stats", str(stats)], cfg, folder,
                           processes)
    return proc, log, stats


def test_planner_node_ignores_duplicated_late_and_out_of_order_input_and_keeps_its_rate(
        deploy_cfg: DeployConfig, road_archive: Path, tmp_path: Path,
        processes: list[subprocess.Popen[bytes]]) -> None:
    inputs = log_replay_inputs(free_road(), 36)
    proc, log, stats_path = start_planner(deploy_cfg, tmp_path, processes)
    world, intruder = FakeWorld(deploy_cfg), FakeWorld(deploy_cfg)  # the intruder has other sessions
    assert wait_for(world.connected, 30.0), log.read_text()
    world.route(ScenarioRef("road", (str(road_archive),)))
    dropped = {5, 6, 12}
    sent: dict[int, list[object]] = {}
    t0 = time.monotonic()
    for k, inp in enumerate(inputs):
        if k not in dropped:
            sent[k] = world.state(inp)
        if k == 8:
            world.send(sent[8])  # duplicated: same sessions and sequence numbers
        if k == 15:
            world.send(sent[10])  # delayed: an old sequence number arrives after newer ones
        if k == 20:
            intruder.state(inputs[3])  # an old iteration from a new session
        if k == 25:
            world.state(inputs[25], iteration=900, stamp_ns=time.time_ns() - 3 * 10**9)  # late
        time.sleep(max(0.0, t0 + (k + 1) * PERIOD - time.monotonic()))
        world.collect()
    wall = time.monotonic() - t0
    time.sleep(0.3)
    plans = world.collect()
    # the world goes silent (no SHUTDOWN): the planner notices and exits by itself, cleanly
    assert proc.wait(timeout=deploy_cfg.world_timeout_s + 10.0) == 0, log.read_text()
    iterations = [p.input_iteration for p in plans]
    assert iterations and set(iterations) <= set(sent) - {5, 6, 12}, iterations
    assert iterations == sorted(iterations)  # never planned from an older input than before
    # its 5 Hz timer kept running: about wall * 5 plans once the first input came
    assert 0.5 * 5 * (wall - 1.0) <= len(plans) <= 5 * wall + 2, (len(plans), wall)
    gaps = np.diff([t for t, _ in world.received])
    assert float(np.median(gaps)) < 0.3
    rejected = json.loads(stats_path.read_text())["rejected"]
    assert rejected["duplicate"] >= 3 and rejected["late"] >= 3, rejected  # one per topic
    assert rejected["out_of_order"] >= 6, rejected  # the delayed seq and the old iteration, per topic
    assert "exits (world silent)" in log.read_text()


def test_planner_node_survives_malformed_and_oversized_messages(
        deploy_cfg: DeployConfig, road_archive: Path, tmp_path: Path,
        processes: list[subprocess.Popen[bytes]]) -> None:
    inputs = log_replay_inputs(free_road(), 30)
    proc, log, stats_path = start_planner(deploy_cfg, tmp_path, processes)
    world = FakeWorld(deploy_cfg)
    features = world.bus.outbox("semantic_feature", m.SemanticFeatureMsg)
    assert wait_for(world.connected, 30.0), log.read_text()
    world.route(ScenarioRef("road", (str(road_archive),)))
    big = inputs[0].agents.select([0] * 600)
    crowd = AgentTracks(**{**{f: getattr(big, f) for f in ("types", "x", "y", "heading", "vx", "vy", "length",
                                                              "width", "valid")},
                           "ids": np.array([f"a{i}" for i in range(600)])})
    t0 = time.monotonic()
    for k, inp in enumerate(inputs):
        if k == 10:  # 600 agents: over the 512 limit
            world.objects_out.write(m.encode_objects(world.objects_out.next_meta(), 0, "road", k, crowd))
        elif k == 14:  # a payload corrupted on the way: a sequence length one too large
            raw = bytearray(m.encode_ego_state(world.ego_out.next_meta(), 0, "road", k, inp.time_s,
                                               inp.ego_history).serialize())
            n = raw.find(len(inp.ego_history.x).to_bytes(4, "little"))
            raw[n:n + 4] = (len(inp.ego_history.x) + 1).to_bytes(4, "little")
            assert ddspy_write(world.ego_out._writer._ref, bytes(raw)) == 0
        elif k == 18:  # a peer speaking another schema version
            msg = m.encode_ego_state(world.ego_out.next_meta(), 0, "road", k, inp.time_s, inp.ego_history)
            world.ego_out.write(m.EgoStateMsg(msg.header, m.StreamInfo(2, msg.info.session, msg.info.seq),
                                              *[getattr(msg, f) for f in ("episode", "scenario_id", "iteration",
                                                                          "sim_time", "ego")]))
        else:
            world.state(inp)
        if k == 20:
            bad = m.encode_semantic_feature(features.next_meta(), 0, "road", k, np.zeros(m.FEATURE_DIM), 0.5, 3)
            features.write(m.SemanticFeatureMsg(*[getattr(bad, f) for f in bad.__dataclass_fields__][:-1],
                                                [float("nan")] * m.FEATURE_DIM))
        if k == 22:
            features.write(m.encode_semantic_feature(features.next_meta(), 0, "road", k, np.ones(m.FEATURE_DIM),
                                                     0.5, 3))
        time.sleep(max(0.0, t0 + (k + 1) * PERIOD - time.monotonic()))
        world.collect()
        assert proc.poll() is None, log.read_text()
    time.sleep(0.3)
    plans = world.collect()
    world.route(ScenarioRef("road", (str(road_archive),)), status=m.RouteStatus.SHUTDOWN)
    assert proc.wait(timeout=15.0) == 0, log.read_text()
    iterations = {p.input_iteration for p in plans}
    assert not iterations & {10, 14, 18}  # incomplete iterations are never planned from
    assert max(iterations) >= 24  # and planning went on after every bad message
    stats = json.loads(stats_path.read_text())
    assert stats["rejected"]["oversized"] >= 1 and stats["rejected"]["version"] >= 1, stats["rejected"]
    assert stats["rejected"]["invalid"] >= 2, stats["rejected"]  # the corrupt ego state, the NaN feature
    assert stats["feature_updates"] == 1 and stats["ticks_with_feature"] >= 1
    text = log.read_text()
    assert "rejected oversized" in text and "agents.ids=600" in text
    assert "exits (SHUTDOWN from the world)" in text


def test_world_node_ignores_bad_trajectories_and_keeps_10_hz(
        deploy_cfg: DeployConfig, road_archive: Path, tmp_path: Path,
        processes: list[subprocess.Popen[bytes]]) -> None:
    scn = free_road()
    expert = LogReplayPlanner(scn)
    out_dir = tmp_path / "world"
    proc, log = start_node("diffplan.deploy.world_node", ["--data", str(road_archive), "--scenario", "road",
                                                          "--seconds", "3", "-o", str(out_dir)], deploy_cfg, tmp_path,
                           processes)
    bus = Bus(deploy_cfg)
    plans, other = bus.outbox("trajectory", m.TrajectoryMsg), bus.outbox("trajectory", m.TrajectoryMsg)
    states = bus.inbox("ego_state", m.EgoStateMsg, m.decode_ego_state)
    bus.inbox("route", m.RouteMsg, m.decode_route, qos=LATCHED_QOS)
    done: set[int] = set()
    frames: dict[int, m.EgoFrame] = {}

    no_agents = scn.tracks.select([])

    def plan(frame: m.EgoFrame, outbox: Outbox[m.TrajectoryMsg] = plans, episode: int = 0,
             iteration: int | None = None, stamp_ns: int | None = None,
             traj: Trajectory | None = None) -> m.TrajectoryMsg:
        """A log-replay plan from ``frame``, stamped with its stamp (or the given one)."""
        traj = traj or expert.compute_trajectory(PlannerInput(frame.iteration, frame.time_s, frame.ego, no_agents, {}))
        return m.encode_trajectory(outbox.next_meta(frame.meta.stamp_ns if stamp_ns is None else stamp_ns), episode,
                                   "road", frame.iteration if iteration is None else iteration, 0.001, "test", traj)

    end = time.monotonic() + 40.0
    while proc.poll() is None and time.monotonic() < end:
        bus.wait(0.05)
        for f in states.poll():
            frames[f.iteration] = f
        k = max(frames, default=-1)
        if k < 0 or k in done or k % 2:
            continue
        done.add(k)
        f = frames[k]
        msg = plan(f)
        plans.write(msg)
        if k == 6:
            plans.write(msg)  # duplicate
        elif k == 10:
            other.write(plan(frames[4], other))  # planned from an older state than the held plan
        elif k == 12:
            plans.write(plan(f, stamp_ns=time.time_ns() - 3 * 10**9))  # late
        elif k == 14:
            plans.write(plan(f, episode=7))  # another episode
        elif k == 16:
            plans.write(plan(f, traj=Trajectory(np.full((80, 3), np.nan))))  # non-finite
        elif k == 18:
            plans.write(plan(f, traj=Trajectory(np.zeros((5, 3)))))  # too short
        elif k == 20:
            plans.write(plan(f, iteration=999))  # from the future
    assert proc.wait(timeout=10.0) == 0, log.read_text()
    (rec,) = json.loads((out_dir / "world_results.json").read_text())
    assert rec["end"] == "completed" and rec["steps"] == 30, rec
    assert rec["fallback_steps"] == 0 and rec["planner_sessions"] == 1
    # its record of the accepted plans: the step each was made from (the even ones sent, none of the
    # refused) and the step it first drove (at once or a tick or two later, or -1: replaced before it drove)
    made = [a for a, _ in rec["plan_steps"]]
    assert made == sorted(set(made)) and set(made) <= set(range(0, 30, 2)) and made[0] == 0, rec["plan_steps"]
    assert all(d == -1 or a <= d <= a + 3 for a, d in rec["plan_steps"]), rec["plan_steps"]
    assert PlanSchedule.from_record(rec["plan_steps"]).plans[0] == (0, 0)
    rej = rec["rejected"]
    assert rej["duplicate"] >= 1 and rej["out_of_order"] >= 1 and rej["late"] >= 1, rej
    assert rej["other_episode"] >= 1 and rej["invalid"] >= 3, rej
    assert 2.9 <= rec["wall_s"] <= 6.0, rec["wall_s"]  # 30 steps at 10 Hz (slack for a loaded machine)
    assert "rejected invalid" in log.read_text()
