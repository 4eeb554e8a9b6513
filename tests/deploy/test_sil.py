"""Whole SIL runs: world and planner processes started by the launcher (real time, a few s each)."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from diffplan.deploy import messages as m
from diffplan.deploy.config import DeployConfig
from diffplan.deploy.dds import Bus
from diffplan.deploy.launch import Launcher, alive
from diffplan.deploy.sil import SilRun, run_sil
from diffplan.evaluation.planners import PlannerSpec


def after_plans(cfg: DeployConfig, n: int, action: Callable[[], None]) -> Callable[[Launcher], None]:
    """A launch hook: run ``action`` once the world has been sent ``n`` trajectories."""
    def hook(_: Launcher) -> None:
        def watch() -> None:
            tap = Bus(cfg)
            plans = tap.inbox("trajectory", m.TrajectoryMsg, m.decode_trajectory, admit=False)
            seen, end = 0, time.monotonic() + 60.0
            while seen < n and time.monotonic() < end:
                tap.wait(0.1)
                seen += len(plans.poll())
            action()
        threading.Thread(target=watch, daemon=True).start()
    return hook


def every_pid(report_pids: dict[str, list[int]]) -> list[int]:
    return [p for pids in report_pids.values() for p in pids]


@pytest.mark.slow
def test_planner_killed_mid_run_is_restarted_and_the_world_drives_on(
        deploy_cfg: DeployConfig, road_archive: Path, tmp_path: Path) -> None:
    # a warm restart can take under the default 0.5 s: count any plan older than one planner period
    # (0.2 s) plus a world step as stale, so that a slower outage shows in the report
    deploy_cfg = dataclasses.replace(deploy_cfg, stale_trajectory_s=0.25)
    run = SilRun(data=(str(road_archive),), scenario_ids=("road",), planner=PlannerSpec("idm"),
                 out_dir=tmp_path / "run", seconds=6.0, deploy=deploy_cfg, animation=False)
    killed: list[int] = []
    holder: dict[str, Launcher] = {}

    def kill_planner() -> None:
        pid = holder["launcher"].pid("planner")
        assert pid is not None
        os.kill(pid, signal.SIGKILL)
        killed.append(pid)

    hook = after_plans(deploy_cfg, 8, kill_planner)
    report = run_sil(run, on_launch=lambda launcher: (holder.update(launcher=launcher), hook(launcher)))
    (ep,) = report.episodes
    assert killed and report.launch.ok, report.launch
    assert report.launch.respawns["planner"] == 1 and len(report.launch.pids["planner"]) == 2
    assert ep.end == "completed" and abs(ep.sim_s - 6.0) < 1e-9, ep
    assert ep.planner_sessions == 2  # plans came from the first and from the restarted planner
    # meanwhile the world tracked the last plan from the current time on, never braking to a stop
    # (the clock starts with the first plan, so any fallback step would be the outage's); the held
    # plan counts as stale only when the restart outlasts 0.25 s, which a warm one under load need
    # not (CI saw a restart with no stale step)
    assert ep.fallback_steps == 0
    assert not ep.collided
    assert report.summary["planner_restarts"] == 1
    assert alive(every_pid(report.launch.pids)) == []


def test_world_stopping_ends_the_other_nodes_cleanly(deploy_cfg: DeployConfig, road_archive: Path,
                                                    tmp_path: Path) -> None:
    run = SilRun(data=(str(road_archive),), scenario_ids=("road",), planner=PlannerSpec("idm"),
                 out_dir=tmp_path / "run", seconds=14.0, deploy=deploy_cfg, respawn_planner=False, animation=False)
    holder: dict[str, Launcher] = {}

    def kill_world() -> None:
        pid = holder["launcher"].pid("world")
        assert pid is not None
        os.kill(pid, signal.SIGKILL)

    hook = after_plans(deploy_cfg, 5, kill_world)
    t0 = time.monotonic()
    report = run_sil(run, on_launch=lambda launcher: (holder.update(launcher=launcher), hook(launcher)))
    assert time.monotonic() - t0 < 14.0 + deploy_cfg.startup_timeout_s
    assert report.launch.returncodes["world"] == -signal.SIGKILL
    assert "world" in report.launch.failure and report.summary["launch_failure"]
    assert report.launch.returncodes["planner"] == 0  # it shut down in order
    assert report.episodes == ()
    assert alive(every_pid(report.launch.pids)) == []
    assert "planner node exits" in (run.out_dir / "logs" / "planner.log").read_text()


def _children_of(marker: str) -> list[int]:
    """Pids of live processes whose command line mentions ``marker``."""
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if marker in (d / "cmdline").read_bytes().decode(errors="replace"):
                    out.append(int(d.name))
            except OSError:
                continue
    return alive(out)


@pytest.mark.slow
def test_sil_command_writes_the_report_and_leaves_no_process(deploy_cfg: DeployConfig, road_archive: Path,
                                                             tmp_path: Path) -> None:
    out = tmp_path / "sil-out"
    cmd = [sys.executable, "-m", "diffplan.cli", "sil", "--data", str(road_archive), "--scenario", "road",
           "--planner", "idm", "--seconds", "3", "--namespace", deploy_cfg.namespace,
           "--domain", str(deploy_cfg.domain_id), "-o", str(out)]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=180)
    assert res.returncode == 0, res.stdout + res.stderr
    summary = json.loads((out / "summary.json").read_text())
    for key in ("success_rate", "collision_rate", "mean_traversal_s", "planner_hz", "deadline_misses",
                "llm_kill_recovered", "latency_ms_p50", "latency_ms_p99"):
        assert key in summary, key
    assert summary["num_scenarios"] == 1 and summary["llm_kill_recovered"] is None
    assert summary["per_scenario"][0]["end"] == "completed"
    assert 1.5 <= summary["planner_hz"] <= 6.0, summary["planner_hz"]  # 5 Hz, with slack for a loaded machine
    assert (out / "animations" / "road.gif").stat().st_size > 0
    text = (out / "report.txt").read_text()
    assert "success_rate" in text and "road" in text
    assert _children_of(str(out)) == []


def test_sil_command_rejects_bad_input_before_starting_anything(road_archive: Path,
                                                                          tmp_path: Path) -> None:
    res = subprocess.run([sys.executable, "-m", "diffplan.cli", "sil", "--data", str(road_archive), "--scenario",
                          "nope", "-o", str(tmp_path / "x")], capture_output=True, text=True, timeout=120)
    assert res.returncode == 2
    assert res.stderr.strip().splitlines() == [
        f"diffplan: error: {road_archive}: scenario='nope': no closed-loop scenario with this id in the data "
        "(list them with `diffplan data inspect`)"]
    assert not (tmp_path / "x" / "logs").exists()
    res = subprocess.run([sys.executable, "-m", "diffplan.cli", "sil", "--data", str(road_archive), "--scenario",
                          "road", "--planner", "pdm-open", "-o", str(tmp_path / "y")], capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 2 and "--planner: invalid choice: 'pdm-open' (choose from 'log-replay'" in res.stderr
    assert not (tmp_path / "y").exists()
