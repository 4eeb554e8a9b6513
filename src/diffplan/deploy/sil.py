"""Software-in-the-loop runs: the world and planner nodes as processes, then scores and a report.

``run_sil`` loads the scenarios (to fail fast on a bad id, and to score afterwards), starts the
nodes with the :class:`~diffplan.deploy.launch.Launcher`, waits for the world to finish, scores
every saved rollout with nuPlan's metrics and writes ``report.txt`` (the tables), ``summary.json``
and one rollout animation into the output folder (with the nodes' logs and raw results).

Definitions used in the report:

- success: the episode ran its full duration (the world ends it on any collision), with no
  at-fault collision, not stuck, and ego progress along the expert route >= 80 % of the expert's
  (nuPlan's ``ego_progress_along_expert_route`` ratio);
- stuck: below 0.5 m/s for the last 3 s while the expert moved more than 3 m in that time;
- collision rate: episodes in which the ego box touched any agent (at fault or not);
- traversal time: simulated time at which the ego first reaches 80 % of the expert's progress,
  over successful episodes;
- planner frequency: trajectories accepted by the world per second of episode wall time;
- deadline misses: planner computes over ``planner_deadline_s`` plus skipped ticks (all planner
  processes, restarts included);
- latency: from the world publishing the state a plan was made from to the world first applying
  that plan (both wall clocks of one host).

The LLM node does not exist yet (issue #7): ``llm_kill_recovered`` is None.
"""

from __future__ import annotations

import io
import json
import math
import secrets
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from rich.console import Console
from rich.table import Table

from diffplan.deploy.config import DeployConfig, ScenarioLibrary, ScenarioRef
from diffplan.deploy.launch import Launcher, LaunchResult, NodeSpec
from diffplan.deploy.world_node import END_COMPLETED, load_rollout, write_json
from diffplan.errors import DataError
from diffplan.evaluation.planners import PlannerSpec
from diffplan.evaluation.report import SHORT
from diffplan.scenario.datatypes import DT
from diffplan.sim.datatypes import SimulationLog

SUCCESS_PROGRESS = 0.8
STUCK_SPEED = 0.5  #: m/s
STUCK_WINDOW_S = 3.0
STUCK_EXPERT_MOVE = 3.0  #: m


@dataclass(frozen=True)
class SilRun:
    """One SIL run: scenarios by id within ``data``, a planner, and where results go."""

    data: tuple[str, ...]
    scenario_ids: tuple[str, ...]
    planner: PlannerSpec
    out_dir: Path
    fmt: str | None = None
    seconds: float = 15.0
    deploy: DeployConfig = field(default_factory=DeployConfig)
    respawn_planner: bool = True
    animate: str | None = None  #: scenario id to animate (default: the first)
    animation: bool = True  #: write the rollout animation

    def refs(self) -> list[ScenarioRef]:
        return [ScenarioRef(s, self.data, self.fmt) for s in self.scenario_ids]


@dataclass(frozen=True)
class EpisodeResult:
    scenario_id: str
    end: str
    detail: str
    score: float
    success: bool
    collided: bool
    at_fault: bool
    stuck: bool
    progress_ratio: float
    traversal_s: float | None
    sim_s: float
    wall_s: float
    trajectories: int
    planner_sessions: int
    stale_steps: int
    fallback_steps: int
    late_ticks: int
    latency_ms: tuple[float, ...]
    rejected: dict[str, int]
    failure: str = ""  #: what zeroed the score (nuPlan multiplier metrics), if anything

    @property
    def planner_hz(self) -> float:
        return self.trajectories / self.wall_s if self.wall_s > 0 else 0.0


@dataclass(frozen=True)
class SilReport:
    episodes: tuple[EpisodeResult, ...]
    summary: dict[str, Any]
    launch: LaunchResult
    out_dir: Path


def node_specs(run: SilRun, config_path: Path) -> list[NodeSpec]:
    """The world and planner node command lines (an LLM node will be one more spec)."""
    cfg = ["--config", str(config_path)]
    world = ["--data", *run.data, "--scenario", *run.scenario_ids, "--seconds", str(run.seconds),
             "-o", str(run.out_dir / "world"), *cfg]
    if run.fmt:
        world += ["--format", run.fmt]
    planner = ["--planner", run.planner.name, "--stats", str(run.out_dir / "planner" / "stats-{pid}.json"), *cfg]
    if run.planner.checkpoint:
        planner += ["--checkpoint", run.planner.checkpoint]
    for k, v in run.planner.options:
        planner += ["--option", f"{k}={v}"]
    return [NodeSpec("world", "diffplan.deploy.world_node", tuple(world)),
            NodeSpec("planner", "diffplan.deploy.planner_node", tuple(planner), respawn=run.respawn_planner)]


def unique_namespace(cfg: DeployConfig) -> DeployConfig:
    """A private namespace, so that concurrent runs on one machine never hear each other."""
    return cfg if cfg.namespace else replace(cfg, namespace=f"sil_{secrets.token_hex(4)}")


def run_sil(run: SilRun, library: ScenarioLibrary | None = None,
            on_launch: Callable[[Launcher], None] | None = None, console: Console | None = None) -> SilReport:
    """Run, score, report. ``on_launch`` is called with the launcher once the nodes are started."""
    library = library or ScenarioLibrary()
    scenarios = {r.scenario_id: library.get(r) for r in run.refs()}  # a bad id fails here, before any process
    run.out_dir.mkdir(parents=True, exist_ok=True)
    config_path = run.out_dir / "deploy.json"
    config_path.write_text(run.deploy.to_json())
    budget = len(run.scenario_ids) * (run.seconds + run.deploy.startup_timeout_s) + 60.0
    with Launcher(run.out_dir / "logs") as launcher:
        for spec in node_specs(run, config_path):
            launcher.start(spec)
        if on_launch is not None:
            on_launch(launcher)
        launch = launcher.run_until("world", budget)
    raw = _read_json(run.out_dir / "world" / "world_results.json", [])
    planner_stats = [_read_json(p, {}) for p in sorted((run.out_dir / "planner").glob("stats-*.json"))]
    episodes, logs = [], []
    for rec in raw:
        sim_log = load_rollout(run.out_dir / "world" / rec["rollout"], scenarios[rec["scenario_id"]])
        episodes.append(judge(sim_log, rec))
        logs.append(sim_log)
    summary = summarize(episodes, planner_stats, launch, run)
    write_json(run.out_dir / "summary.json", summary)
    report = SilReport(tuple(episodes), summary, launch, run.out_dir)
    animated = _animate(run, episodes, logs)
    write_report(report, console, animated)
    return report


def _read_json(path: Path, default: Any) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return default


def _stuck(sim_log: SimulationLog) -> bool:
    n = max(1, round(STUCK_WINDOW_S / DT))
    speed = sim_log.ego.speed[-n:]
    expert = sim_log.expert().center(sim_log.vehicle)[-n - 1:]
    moved = float(np.linalg.norm(np.diff(expert, axis=0), axis=-1).sum()) if len(expert) > 1 else 0.0
    return bool((speed < STUCK_SPEED).all() and moved > STUCK_EXPERT_MOVE)


def _traversal_s(sim_log: SimulationLog) -> float | None:
    from diffplan.metrics.progress import route_progress

    progress = route_progress(sim_log)
    if progress is None or progress[1] < 2.0:
        return None
    steps, expert = progress
    reached = np.flatnonzero(np.cumsum(steps) >= SUCCESS_PROGRESS * expert)
    return float(sim_log.timestamps[reached[0]]) if len(reached) else None


def judge(sim_log: SimulationLog, rec: dict[str, Any]) -> EpisodeResult:
    """Score one episode and apply the success rule (see the module docstring)."""
    from diffplan.metrics import score_log
    from diffplan.metrics.collisions import collisions

    try:
        score = score_log(sim_log)
    except DataError as exc:  # e.g. an episode that ended after a step or two cannot be filtered for comfort
        return _unscored(sim_log, rec, f"not scorable: {exc.reason}")
    cols = collisions(sim_log)
    at_fault = any(c.at_fault for c in cols)
    ratio = score.metric_scores.get("ego_progress_along_expert_route")
    ratio = 0.0 if ratio is None else float(ratio)
    stuck = _stuck(sim_log)
    success = rec["end"] == END_COMPLETED and not at_fault and not stuck and ratio >= SUCCESS_PROGRESS
    return EpisodeResult(
        scenario_id=rec["scenario_id"], end=rec["end"], detail=rec.get("detail", ""), score=float(score.score),
        success=success, collided=bool(cols) or rec["end"] == "collision", at_fault=at_fault, stuck=stuck,
        progress_ratio=ratio, traversal_s=_traversal_s(sim_log) if success else None,
        sim_s=float(sim_log.timestamps[-1]), wall_s=float(rec["wall_s"]), trajectories=int(rec["trajectories"]),
        planner_sessions=int(rec["planner_sessions"]), stale_steps=int(rec["stale_steps"]),
        fallback_steps=int(rec["fallback_steps"]), late_ticks=int(rec["late_ticks"]),
        latency_ms=tuple(rec["latency_ms"]), rejected=dict(rec["rejected"]), failure=score.failure)


def _unscored(sim_log: SimulationLog, rec: dict[str, Any], why: str) -> EpisodeResult:
    detail = "; ".join(x for x in (rec.get("detail", ""), why) if x)
    return EpisodeResult(
        scenario_id=rec["scenario_id"], end=rec["end"], detail=detail, score=0.0, success=False,
        collided=rec["end"] == "collision", at_fault=False, stuck=False, progress_ratio=0.0, traversal_s=None,
        sim_s=float(sim_log.timestamps[-1]), wall_s=float(rec["wall_s"]), trajectories=int(rec["trajectories"]),
        planner_sessions=int(rec["planner_sessions"]), stale_steps=int(rec["stale_steps"]),
        fallback_steps=int(rec["fallback_steps"]), late_ticks=int(rec["late_ticks"]),
        latency_ms=tuple(rec["latency_ms"]), rejected=dict(rec["rejected"]), failure=why)


def _pct(values: Sequence[float], q: float) -> float | None:
    return float(np.percentile(values, q)) if len(values) else None


def _mean(values: Sequence[float]) -> float | None:
    return float(np.mean(values)) if len(values) else None


def summarize(episodes: Sequence[EpisodeResult], planner_stats: Sequence[dict[str, Any]], launch: LaunchResult,
              run: SilRun) -> dict[str, Any]:
    n = len(episodes)
    wall = sum(e.wall_s for e in episodes)
    latency = [x for e in episodes for x in e.latency_ms]
    compute = [x for s in planner_stats for x in s.get("compute_ms", [])]
    traversal = [e.traversal_s for e in episodes if e.traversal_s is not None]
    rejected: dict[str, int] = {}
    for d in [e.rejected for e in episodes] + [s.get("rejected", {}) for s in planner_stats]:
        for k, v in d.items():
            rejected[k] = rejected.get(k, 0) + int(v)
    return {
        "planner": run.planner.name,
        "num_scenarios": n,
        "num_requested": len(run.scenario_ids),
        "seconds_per_scenario": run.seconds,
        "success_rate": sum(e.success for e in episodes) / n if n else None,
        "collision_rate": sum(e.collided for e in episodes) / n if n else None,
        "at_fault_collision_rate": sum(e.at_fault for e in episodes) / n if n else None,
        "mean_traversal_s": _mean(traversal),
        "score": 100.0 * float(np.mean([e.score for e in episodes])) if n else None,
        "planner_hz": sum(e.trajectories for e in episodes) / wall if wall > 0 else None,
        "deadline_misses": sum(int(s.get("deadline_misses", 0)) for s in planner_stats),
        "planner_ticks": sum(int(s.get("ticks", 0)) for s in planner_stats),
        "planner_compute_ms_p50": _pct(compute, 50),
        "planner_compute_ms_p99": _pct(compute, 99),
        "latency_ms_p50": _pct(latency, 50),
        "latency_ms_p90": _pct(latency, 90),
        "latency_ms_p99": _pct(latency, 99),
        "latency_ms_max": max(latency) if latency else None,
        "realtime_factor": sum(e.sim_s for e in episodes) / wall if wall > 0 else None,
        "stale_steps": sum(e.stale_steps for e in episodes),
        "fallback_steps": sum(e.fallback_steps for e in episodes),
        "late_world_ticks": sum(e.late_ticks for e in episodes),
        "planner_restarts": launch.respawns.get("planner", 0),
        "rejected_messages": rejected,
        "llm_node": "absent (issue #7: the semantic pipeline does not exist yet)",
        "llm_kill_recovered": None,
        "launch_failure": launch.failure or None,
        "namespace": run.deploy.namespace,
        "per_scenario": [{k: v for k, v in e.__dict__.items() if k != "latency_ms"} | {
            "planner_hz": e.planner_hz, "latency_ms_p50": _pct(e.latency_ms, 50)} for e in episodes],
    }


def _animate(run: SilRun, episodes: Sequence[EpisodeResult], logs: Sequence[SimulationLog]) -> Path | None:
    if not episodes or not run.animation:
        return None
    from diffplan.viz.animate import animate_log

    want = run.animate or episodes[0].scenario_id
    k = next((i for i, e in enumerate(episodes) if e.scenario_id == want), 0)
    e = episodes[k]
    return animate_log(logs[k], run.out_dir / "animations" / f"{e.scenario_id}.gif",
                       title=f"SIL {run.planner.name}: {e.scenario_id} ({e.end}, score {e.score:.2f})")


def _fmt(v: float | None, spec: str = ".2f") -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, spec)


def write_report(report: SilReport, console: Console | None = None, animation: Path | None = None) -> Path:
    """Print the per-scenario and summary tables, and save them as ``report.txt``."""
    rec = Console(record=True, width=160, file=io.StringIO())
    table = Table(title=f"SIL run: {report.summary['planner']} ({report.summary['num_scenarios']} scenarios; ok = "
                        "success, prog. = progress ratio, lat. = median latency, sess. = planner sessions)")
    table.add_column("scenario", min_width=30, overflow="fold")
    for col in ("end", "score", "ok", "coll.", "prog.", "trav. s", "wall s", "Hz", "lat. ms", "stale", "fallb.",
                "sess.", "zeroed by"):
        table.add_column(col, justify="left" if col in ("end", "zeroed by") else "right", overflow="fold")
    for e in report.episodes:
        zeroed = [SHORT.get(p.split(":")[0], p.split(":")[0]) for p in e.failure.split("; ") if p]
        table.add_row(e.scenario_id, e.end, _fmt(e.score), "yes" if e.success else "no",
                      ("fault" if e.at_fault else "yes") if e.collided else "no", _fmt(e.progress_ratio),
                      _fmt(e.traversal_s, ".1f"), _fmt(e.wall_s, ".1f"), _fmt(e.planner_hz, ".1f"),
                      _fmt(_pct(e.latency_ms, 50), ".0f"), str(e.stale_steps), str(e.fallback_steps),
                      str(e.planner_sessions), ", ".join(zeroed))
    s = report.summary
    totals = Table(title="summary")
    totals.add_column("figure")
    totals.add_column("value", justify="right")
    for key in ("success_rate", "collision_rate", "at_fault_collision_rate", "mean_traversal_s", "score",
                "planner_hz", "deadline_misses", "planner_ticks", "planner_compute_ms_p50", "planner_compute_ms_p99",
                "latency_ms_p50", "latency_ms_p90", "latency_ms_p99", "latency_ms_max", "realtime_factor",
                "stale_steps", "fallback_steps", "late_world_ticks", "planner_restarts", "llm_kill_recovered"):
        v = s[key]
        totals.add_row(key, "null" if v is None else _fmt(v) if isinstance(v, float) else str(v))
    totals.add_row("rejected_messages", json.dumps(s["rejected_messages"]))
    totals.add_row("llm_node", s["llm_node"])
    if s["launch_failure"]:
        totals.add_row("launch_failure", s["launch_failure"])
    if animation is not None:
        totals.add_row("animation", str(animation))
    for c in filter(None, (rec, console)):
        c.print(table)
        c.print(totals)
    path = report.out_dir / "report.txt"
    path.write_text(rec.export_text())
    return path
