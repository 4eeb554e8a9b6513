"""Software-in-the-loop runs: the world, planner (and LLM) nodes as processes, then scores and a report.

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

With an LLM run (``SilRun.llm``) the LLM node runs as a third process, restarted like the planner
when it dies. A learned planner then takes its features from that node (its own in-process LLM is
turned off with ``llm=none`` unless the planner options name one). The report gives the node's
feature updates, LLM calls and time, and its restarts.

LLM-kill fault (``SilRun.kill_llm_after``): once that many features have been seen on the semantic
topic, the LLM node gets SIGKILL; a tap in this process records every feature and trajectory.
``llm_kill_recovered`` is True when (a) the launcher restarted the node, (b) a feature from a new
writer session with a later (episode, iteration) than any before the kill arrived, (c) the planner
node accepted features after the kill (its ``feature_updates`` exceed the features published before
it), and (d) the planner kept its rate during the outage: trajectories from the kill to the first
new feature at >= 80 % of the configured ``planner_hz`` (4 Hz at 5 Hz). Without the fault it is None.

Recording (``SilRun.record``): every episode as one MCAP file with Foxglove's schemas, written after
the run from the saved rollout and what a DDS tap heard (``diffplan.deploy.record``); the files are
listed in ``summary.json`` (``recordings``) and the report.
"""

from __future__ import annotations

import io
import json
import math
import os
import secrets
import signal
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from rich.console import Console
from rich.table import Table

from diffplan.deploy.config import DeployConfig, ScenarioLibrary, ScenarioRef
from diffplan.deploy.launch import Launcher, LaunchResult, NodeSpec
from diffplan.deploy.world_node import END_COLLISION, END_COMPLETED, load_rollout, write_json
from diffplan.errors import DataError
from diffplan.evaluation.planners import PlannerSpec
from diffplan.evaluation.report import SHORT
from diffplan.scenario.datatypes import DT
from diffplan.sim.datatypes import SimulationLog

if TYPE_CHECKING:
    from diffplan.deploy.record import RecordTap

SUCCESS_PROGRESS = 0.8
STUCK_SPEED = 0.5  #: m/s
STUCK_WINDOW_S = 3.0
STUCK_EXPERT_MOVE = 3.0  #: m


@dataclass(frozen=True)
class LlmSpec:
    """The LLM node: an LLM run directory behind a named schedule. ``checkpoint``: the planner
    checkpoint the node checks the run against (default: the learned planner's own)."""

    run: str
    schedule: str = "adaptive"
    checkpoint: str | None = None
    respawn: bool = True

    def validate(self) -> None:
        """Fail before any process starts: an unknown schedule or a missing / altered run."""
        from diffplan.model.semantics.run import run_digest
        from diffplan.model.semantics.scheduler import get_schedule

        get_schedule(self.schedule)
        run_digest(self.run)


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
    llm: LlmSpec | None = None  #: run the LLM node too
    kill_llm_after: int | None = None  #: fault: SIGKILL the LLM node after this many features
    record: Path | None = None  #: record each episode as MCAP: run.mcap -> run-000.mcap, run-001.mcap, ...

    def refs(self) -> list[ScenarioRef]:
        return [ScenarioRef(s, self.data, self.fmt) for s in self.scenario_ids]


@dataclass(frozen=True)
class Outcome:
    """What an episode's log scores, by the success rule of the module docstring."""

    score: float
    success: bool
    collided: bool
    at_fault: bool
    stuck: bool
    progress_ratio: float
    traversal_s: float | None
    failure: str  #: what zeroed the score (nuPlan multiplier metrics), if anything


@dataclass(frozen=True)
class EpisodeResult(Outcome):
    """An episode's outcome and its runtime figures from the world node."""

    scenario_id: str
    end: str
    detail: str
    sim_s: float
    wall_s: float
    trajectories: int
    planner_sessions: int
    stale_steps: int
    fallback_steps: int
    late_ticks: int
    latency_ms: tuple[float, ...]
    rejected: dict[str, int]
    #: per accepted plan, (its input iteration, the iteration it first drove or -1): the world node's record
    plan_steps: tuple[tuple[int, int], ...] = ()

    @property
    def planner_hz(self) -> float:
        return self.trajectories / self.wall_s if self.wall_s > 0 else 0.0


@dataclass(frozen=True)
class SilReport:
    episodes: tuple[EpisodeResult, ...]
    summary: dict[str, Any]
    launch: LaunchResult
    out_dir: Path
    recordings: tuple[Path, ...] = ()  #: the MCAP file of each episode (with ``SilRun.record``)


def planner_options(run: SilRun) -> tuple[tuple[str, str], ...]:
    """The planner's options; with an LLM node, a learned planner without its own LLM (``llm=none``)."""
    opts = run.planner.options
    if run.llm is not None and run.planner.name == "learned" and "llm" not in dict(opts):
        opts = (*opts, ("llm", "none"))
    return opts


def node_specs(run: SilRun, config_path: Path) -> list[NodeSpec]:
    """The world, planner and (with ``run.llm``) LLM node command lines."""
    cfg = ["--config", str(config_path)]
    world = ["--data", *run.data, "--scenario", *run.scenario_ids, "--seconds", str(run.seconds),
             "-o", str(run.out_dir / "world"), *cfg]
    if run.fmt:
        world += ["--format", run.fmt]
    planner = ["--planner", run.planner.name, "--stats", str(run.out_dir / "planner" / "stats-{pid}.json"), *cfg]
    if run.planner.checkpoint:
        planner += ["--checkpoint", run.planner.checkpoint]
    for k, v in planner_options(run):
        planner += ["--option", f"{k}={v}"]
    specs = [NodeSpec("world", "diffplan.deploy.world_node", tuple(world)),
             NodeSpec("planner", "diffplan.deploy.planner_node", tuple(planner), respawn=run.respawn_planner)]
    if run.llm is not None:
        llm = ["--llm", run.llm.run, "--schedule", run.llm.schedule, "--stats",
               str(run.out_dir / "llm" / "stats-{pid}.json"), *cfg]
        checkpoint = run.llm.checkpoint or (run.planner.checkpoint if run.planner.name == "learned" else None)
        if checkpoint:
            llm += ["--checkpoint", checkpoint]
        specs.append(NodeSpec("llm", "diffplan.deploy.llm_node", tuple(llm), respawn=run.llm.respawn))
    return specs


class LlmKill:
    """The LLM-kill fault: SIGKILL the LLM node once ``after`` features were published, and record
    every feature (arrival time, writer session, episode, iteration) and trajectory arrival."""

    def __init__(self, cfg: DeployConfig, after: int) -> None:
        self.cfg = cfg
        self.after = after
        self.features: list[tuple[float, int, int, int]] = []
        self.trajectories: list[float] = []
        self.killed_at: float | None = None
        self.killed_pid: int | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.error = ""

    def start(self, launcher: Launcher) -> None:
        from diffplan.deploy import messages as msg
        from diffplan.deploy.dds import Bus

        tap = Bus(self.cfg)  # created here, so that it has matched before the nodes publish
        features = tap.inbox("semantic_feature", msg.SemanticFeatureMsg, msg.decode_semantic_feature, admit=False)
        plans = tap.inbox("trajectory", msg.TrajectoryMsg, msg.decode_trajectory, admit=False)

        def watch() -> None:
            try:
                observe()
            except Exception as exc:  # reported in the result; the run itself goes on
                self.error = f"{type(exc).__name__}: {exc}"

        def observe() -> None:
            while not self._stop.is_set():
                tap.wait(0.05)
                now = time.monotonic()
                self.trajectories.extend(now for _ in plans.poll())
                self.features.extend((now, f.meta.session, f.episode, f.iteration) for f in features.poll())
                if self.killed_at is None and len(self.features) >= self.after:
                    pid = launcher.pid("llm")
                    if pid is None:
                        continue
                    try:
                        os.kill(pid, signal.SIGKILL)
                    except ProcessLookupError:
                        continue
                    self.killed_at, self.killed_pid = time.monotonic(), pid

        self._thread = threading.Thread(target=watch, name="llm-kill", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)

    def result(self, planner_stats: Sequence[dict[str, Any]], restarts: int, planner_hz: float) -> dict[str, Any]:
        """The recovery figures and the verdict (see the module docstring)."""
        out: dict[str, Any] = {"kill_after_features": self.after, "killed": self.killed_at is not None,
                               "llm_restarts": restarts, "recovered": False, "tap_error": self.error or None}
        if self.killed_at is None:
            return out
        t_kill = self.killed_at
        before = [f for f in self.features if f[0] <= t_kill]
        sessions = {f[1] for f in before}
        last = max(((f[2], f[3]) for f in before), default=(-1, -1))
        fresh = [f for f in self.features if f[0] > t_kill and f[1] not in sessions and (f[2], f[3]) > last]
        updates = sum(int(s.get("feature_updates", 0)) for s in planner_stats)
        out.update(features_before_kill=len(before), last_before_kill=list(last),
                   features_after_restart=len(fresh), planner_feature_updates=updates,
                   planner_updates_after_kill=updates - len(before))
        if not fresh:
            return out
        t_back = fresh[0][0]
        window = [t for t in self.trajectories if t_kill < t <= t_back]
        gaps = np.diff([t_kill, *window, t_back])
        hz = len(window) / (t_back - t_kill) if t_back > t_kill else 0.0
        out.update(first_after_restart=[fresh[0][2], fresh[0][3]], outage_s=t_back - t_kill, outage_planner_hz=hz,
                   outage_max_gap_s=float(gaps.max()))
        out["recovered"] = bool(restarts >= 1 and updates > len(before) and hz >= 0.8 * planner_hz)
        return out


def unique_namespace(cfg: DeployConfig) -> DeployConfig:
    """A private namespace, so that concurrent runs on one machine never hear each other."""
    return cfg if cfg.namespace else replace(cfg, namespace=f"sil_{secrets.token_hex(4)}")


def run_sil(run: SilRun, library: ScenarioLibrary | None = None,
            on_launch: Callable[[Launcher], None] | None = None, console: Console | None = None) -> SilReport:
    """Run, score, report. ``on_launch`` is called with the launcher once the nodes are started."""
    library = library or ScenarioLibrary()
    scenarios = {r.scenario_id: library.get(r) for r in run.refs()}  # a bad id fails here, before any process
    if run.llm is not None:
        run.llm.validate()
    elif run.kill_llm_after is not None:
        raise DataError("<sil run>", "kill_llm_after", run.kill_llm_after, "the LLM-kill fault needs an LLM node")
    tap = None
    if run.record is not None:
        from diffplan.deploy.record import RecordTap, check_record_path

        check_record_path(run.record)
        tap = RecordTap(run.deploy)
    run.out_dir.mkdir(parents=True, exist_ok=True)
    config_path = run.out_dir / "deploy.json"
    config_path.write_text(run.deploy.to_json())
    budget = len(run.scenario_ids) * (run.seconds + run.deploy.startup_timeout_s) + 60.0
    fault = LlmKill(run.deploy, run.kill_llm_after) if run.kill_llm_after is not None else None
    with Launcher(run.out_dir / "logs") as launcher:
        try:
            if fault is not None:
                fault.start(launcher)
            if tap is not None:
                tap.start()
            for spec in node_specs(run, config_path):
                launcher.start(spec)
            if on_launch is not None:
                on_launch(launcher)
            launch = launcher.run_until("world", budget)
        finally:
            if fault is not None:
                fault.stop()
            if tap is not None:
                tap.stop()
    raw = _read_json(run.out_dir / "world" / "world_results.json", [])
    planner_stats = [_read_json(p, {}) for p in sorted((run.out_dir / "planner").glob("stats-*.json"))]
    llm_stats = [_read_json(p, {}) for p in sorted((run.out_dir / "llm").glob("stats-*.json"))]
    episodes, logs = [], []
    for rec in raw:
        sim_log = load_rollout(run.out_dir / "world" / rec["rollout"], scenarios[rec["scenario_id"]])
        episodes.append(judge(sim_log, rec))
        logs.append(sim_log)
    summary = summarize(episodes, planner_stats, launch, run, llm_stats)
    recordings = _record(run, tap, raw, logs, llm_stats)
    summary["recordings"] = [str(p) for p in recordings]
    if tap is not None and tap.error:
        summary["recording_error"] = tap.error
    if fault is not None:
        summary["llm_fault"] = fault.result(planner_stats, launch.respawns.get("llm", 0), run.deploy.planner_hz)
        summary["llm_kill_recovered"] = summary["llm_fault"]["recovered"]
    write_json(run.out_dir / "summary.json", summary)
    report = SilReport(tuple(episodes), summary, launch, run.out_dir, tuple(recordings))
    animated = _animate(run, episodes, logs)
    write_report(report, console, animated)
    return report


def _record(run: SilRun, tap: RecordTap | None, raw: Sequence[dict[str, Any]], logs: Sequence[SimulationLog],
            llm_stats: Sequence[dict[str, Any]]) -> list[Path]:
    if run.record is None or tap is None:
        return []
    from diffplan.deploy.record import episode_path, llm_times, record_episode

    llm_ms = llm_times(llm_stats)
    meta = {"planner": run.planner.name, "source": "diffplan sil"}
    return [record_episode(episode_path(run.record, int(rec["episode"])), int(rec["episode"]), sim_log, tap, llm_ms,
                           {**meta, "end": str(rec["end"])}) for rec, sim_log in zip(raw, logs)]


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


def outcome(sim_log: SimulationLog, end: str | None = None) -> Outcome:
    """Score a log that ended with ``end`` (``END_COMPLETED``, ``END_COLLISION``, ...) and apply the
    success rule; ``None``: a log that ran its course, counted as ended by its first contact if it
    has one (as the world node ends an episode). Raises DataError for a log the metrics cannot
    score (e.g. a step or two long)."""
    from diffplan.metrics import score_log
    from diffplan.metrics.collisions import collisions

    score = score_log(sim_log)
    cols = collisions(sim_log)
    if end is None:
        end = END_COLLISION if cols else END_COMPLETED
    at_fault = any(c.at_fault for c in cols)
    ratio = score.metric_scores.get("ego_progress_along_expert_route")
    ratio = 0.0 if ratio is None else float(ratio)
    stuck = _stuck(sim_log)
    success = end == END_COMPLETED and not at_fault and not stuck and ratio >= SUCCESS_PROGRESS
    return Outcome(score=float(score.score), success=success, collided=bool(cols) or end == END_COLLISION,
                   at_fault=at_fault, stuck=stuck, progress_ratio=ratio,
                   traversal_s=_traversal_s(sim_log) if success else None, failure=score.failure)


def judge(sim_log: SimulationLog, rec: dict[str, Any]) -> EpisodeResult:
    """Score one episode and apply the success rule (see the module docstring)."""
    detail = rec.get("detail", "")
    try:
        o = outcome(sim_log, rec["end"])
    except DataError as exc:  # e.g. an episode that ended after a step or two cannot be filtered for comfort
        why = f"not scorable: {exc.reason}"
        detail = "; ".join(x for x in (detail, why) if x)
        o = Outcome(score=0.0, success=False, collided=rec["end"] == END_COLLISION, at_fault=False, stuck=False,
                    progress_ratio=0.0, traversal_s=None, failure=why)
    return EpisodeResult(
        **asdict(o), scenario_id=rec["scenario_id"], end=rec["end"], detail=detail,
        sim_s=float(sim_log.timestamps[-1]), wall_s=float(rec["wall_s"]), trajectories=int(rec["trajectories"]),
        planner_sessions=int(rec["planner_sessions"]), stale_steps=int(rec["stale_steps"]),
        fallback_steps=int(rec["fallback_steps"]), late_ticks=int(rec["late_ticks"]),
        latency_ms=tuple(rec["latency_ms"]), rejected=dict(rec["rejected"]),
        plan_steps=tuple((int(made), int(drove)) for made, drove in rec.get("plan_steps", ())))


def _pct(values: Sequence[float], q: float) -> float | None:
    return float(np.percentile(values, q)) if len(values) else None


def _mean(values: Sequence[float]) -> float | None:
    return float(np.mean(values)) if len(values) else None


def _llm_summary(run: SilRun, llm_stats: Sequence[dict[str, Any]], launch: LaunchResult) -> dict[str, Any]:
    if run.llm is None:
        return {"llm_node": "absent (run with an LLM run to start it)", "llm_updates": None, "llm_restarts": None,
                "llm_ms_p50": None, "llm_skipped_iterations": None, "llm_rejected_messages": {}}
    llm_ms = [float(u[4]) for s in llm_stats for u in s.get("updates", [])]
    updates = sum(int(s.get("published", 0)) for s in llm_stats)
    restarts = launch.respawns.get("llm", 0)
    text = (f"{Path(run.llm.run).name}, schedule {run.llm.schedule}: {updates} feature updates from "
            f"{len(llm_stats)} process(es), {restarts} restart(s)")
    rejected: dict[str, int] = {}
    for s in llm_stats:
        for k, v in s.get("rejected", {}).items():
            rejected[k] = rejected.get(k, 0) + int(v)
    return {"llm_node": text, "llm_updates": updates, "llm_restarts": restarts, "llm_ms_p50": _pct(llm_ms, 50),
            "llm_skipped_iterations": sum(int(s.get("skipped", 0)) for s in llm_stats),
            "llm_rejected_messages": rejected}


def summarize(episodes: Sequence[EpisodeResult], planner_stats: Sequence[dict[str, Any]], launch: LaunchResult,
              run: SilRun, llm_stats: Sequence[dict[str, Any]] = ()) -> dict[str, Any]:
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
        **_llm_summary(run, llm_stats, launch),
        "planner_ticks_with_feature": sum(int(s.get("ticks_with_feature", 0)) for s in planner_stats),
        "llm_kill_recovered": None,
        "launch_failure": launch.failure or None,
        "namespace": run.deploy.namespace,
        "per_scenario": [{k: v for k, v in e.__dict__.items() if k not in ("latency_ms", "plan_steps")} | {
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
                "stale_steps", "fallback_steps", "late_world_ticks", "planner_restarts", "llm_updates",
                "llm_restarts", "llm_ms_p50", "planner_ticks_with_feature", "llm_kill_recovered"):
        v = s[key]
        totals.add_row(key, "null" if v is None else _fmt(v) if isinstance(v, float) else str(v))
    totals.add_row("rejected_messages", json.dumps(s["rejected_messages"]))
    totals.add_row("llm_node", s["llm_node"])
    if "llm_fault" in s:
        totals.add_row("llm_fault", json.dumps({k: round(v, 3) if isinstance(v, float) else v
                                                for k, v in s["llm_fault"].items()}))
    if s["launch_failure"]:
        totals.add_row("launch_failure", s["launch_failure"])
    if animation is not None:
        totals.add_row("animation", str(animation))
    for path in report.recordings:
        totals.add_row("recording", str(path))
    for c in filter(None, (rec, console)):
        c.print(table)
        c.print(totals)
    path = report.out_dir / "report.txt"
    path.write_text(rec.export_text())
    return path
