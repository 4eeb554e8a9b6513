"""The remote planner is just another planner: same scores as the local planner, timeouts recorded
as planner failures, its server process gone afterwards."""

from __future__ import annotations

import secrets
from dataclasses import replace

import numpy as np
import pytest

from diffplan.deploy import remote
from diffplan.deploy.launch import alive
from diffplan.errors import DiffplanError
from diffplan.evaluation.planners import PlannerSpec
from diffplan.evaluation.runner import evaluate, evaluate_scenario
from diffplan.sim.simulator import SimConfig
from tests.evaluation.test_evaluation import scenarios


def remote_spec(**options: str) -> PlannerSpec:
    return PlannerSpec("remote", options=tuple(options.items()))


@pytest.mark.slow
@pytest.mark.parametrize(("planner", "steps", "which"), [("idm", 40, slice(None)), ("pdm-closed", 10, slice(1, 2))])
def test_remote_scores_equal_local_scores(planner: str, steps: int, which: slice) -> None:
    scns = scenarios()[which]  # a free road, and a stopped car that the log drives into
    # Bit-for-bit equality is guaranteed by construction: the planner is deterministic, and every
    # input and output (the plan's start pose included) crosses the bus as float64 without loss.
    # A dropped start pose once showed here as a last-bit difference in the acceleration only.
    cfg = SimConfig(mode="reactive", steps=steps)
    try:
        local = [evaluate_scenario(s, PlannerSpec(planner), cfg) for s in scns]
        far = [evaluate_scenario(s, remote_spec(planner=planner), cfg) for s in scns]
        server = [p for p, _ in remote._servers.values()]
    finally:
        remote.close_servers()
    assert len(server) == 1  # one server process served every scenario
    for (a, run_a), (b, run_b) in zip(local, far, strict=True):
        assert not b.failure.startswith("planner:"), b.failure
        assert (a.scenario_id, a.score, a.metrics, a.steps) == (b.scenario_id, b.score, b.metrics, b.steps)
        for f in ("x", "y", "heading", "vx", "ax", "steering_angle"):  # the very same rollout, bit for bit
            assert np.array_equal(getattr(run_a.log.ego, f), getattr(run_b.log.ego, f)), f
        assert np.array_equal(run_a.log.agents.x, run_b.log.agents.x)
    assert alive([p.pid for p in server]) == []


def test_a_timeout_or_a_missing_server_is_a_planner_failure() -> None:
    scn = scenarios()[:1]
    cfg = SimConfig(mode="reactive", steps=5)
    nobody = f"0/nobody_{secrets.token_hex(4)}"
    (res,) = evaluate(scn, remote_spec(endpoint=nobody, init_timeout_s="0.5"), cfg, progress=False)
    assert res.score == 0.0 and "RemotePlannerError" in res.failure and "no planner server" in res.failure
    try:
        (slow,) = evaluate(scn, remote_spec(planner="idm", timeout_s="0.001"), cfg, progress=False)
    finally:
        remote.close_servers()
    assert slow.score == 0.0 and "no reply from the planner server within 0.001 s" in slow.failure


def test_bad_remote_options_fail_before_any_process_starts() -> None:
    with pytest.raises(DiffplanError, match="needs --option planner=NAME"):
        remote.RemotePlanner.from_options({})
    with pytest.raises(DiffplanError, match="unknown; known: log-replay, idm"):
        remote.RemotePlanner.from_options({"planner": "remote"})
    with pytest.raises(DiffplanError, match="expected DOMAIN/NAMESPACE"):
        remote.RemotePlanner.from_options({"endpoint": "localhost"})
    assert remote._servers == {}


def test_log_replay_cannot_run_remotely_and_says_why() -> None:
    scn = [replace(scenarios()[0], id="free2")]
    try:
        (res,) = evaluate(scn, remote_spec(planner="log-replay"), SimConfig(steps=3), progress=False)
    finally:
        remote.close_servers()
    assert res.score == 0.0 and "initialisation failed" in res.failure and "no ego" in res.failure
