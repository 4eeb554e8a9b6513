"""Evaluate a planner on many scenarios: simulate, score with nuPlan's metrics, collect results.

Scenarios are independent and each run is deterministic, so results do not depend on the number
of workers. With ``workers > 1`` the scenarios run as Ray tasks on a local Ray started bound to
loopback (node address 127.0.0.1, no dashboard, token authentication with a per-run token kept in
the environment, session files in a temporary folder removed afterwards, processes shut down), or
on an existing cluster given by ``ray_address``. Ray 2.60's core gRPC servers still listen on the
wildcard address and it offers no setting to restrict them; the token is what guards them.
"""

from __future__ import annotations

import os
import secrets
import shutil
import tempfile
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any

import numpy as np
from tqdm import tqdm

from diffplan.evaluation.planners import PlannerSpec, build_planner
from diffplan.metrics import CLS_METRICS, ScenarioScore, score_log
from diffplan.scenario.datatypes import DataValidationError, Scenario
from diffplan.sim.simulator import RunResult, SimConfig, run_scenario


@dataclass(frozen=True)
class ScenarioResult:
    """One scenario's outcome. ``metrics`` holds each CLS metric's score (None where it did not
    score); ``failure`` names what zeroed the score (a multiplier metric or the planner)."""

    scenario_id: str
    scenario_type: str
    source: str
    score: float
    metrics: dict[str, float | None]
    failure: str
    reasons: dict[str, str] = field(default_factory=dict)
    planner_ms_p50: float = float("nan")
    planner_ms_p99: float = float("nan")
    steps: int = 0
    planner_ms_mean: float = float("nan")


def evaluate_scenario(scenario: Scenario, spec: PlannerSpec, cfg: SimConfig) -> tuple[ScenarioResult, RunResult]:
    """Simulate and score one scenario; a planner failure scores 0 with its reason. An invalid
    scenario raises DataValidationError (``evaluate`` records it as that scenario's failure)."""
    scenario.validate()
    planner = build_planner(spec, scenario)
    try:
        run = run_scenario(scenario, planner, cfg)
    finally:
        planner.close()
    ms = run.planner_ms
    p50 = float(np.percentile(ms, 50)) if len(ms) else float("nan")
    p99 = float(np.percentile(ms, 99)) if len(ms) else float("nan")
    mean = float(np.mean(ms)) if len(ms) else float("nan")
    meta = scenario.metadata
    if run.failure:
        result = ScenarioResult(scenario.id, meta.scenario_type, meta.source, 0.0, dict.fromkeys(CLS_METRICS),
                                f"planner: {run.failure}", {"planner": run.failure}, p50, p99, len(ms), mean)
        return result, run
    try:
        score: ScenarioScore = score_log(run.log)
    except (ValueError, FloatingPointError, IndexError, DataValidationError) as exc:
        # a log the metrics cannot score (e.g. a NaN in the expert's future at a valid step) fails this
        # scenario with its reason; the other scenarios of the evaluation go on
        why = f"{type(exc).__name__}: {exc}"
        result = ScenarioResult(scenario.id, meta.scenario_type, meta.source, 0.0, dict.fromkeys(CLS_METRICS),
                                f"metrics: {why}", {"metrics": why}, p50, p99, len(ms), mean)
        return result, run
    result = ScenarioResult(scenario.id, meta.scenario_type, meta.source, float(score.score),
                            dict(score.metric_scores), score.failure, dict(score.failures), p50, p99, len(ms), mean)
    return result, run


def _evaluate_only(scenario: Scenario, spec: PlannerSpec, cfg: SimConfig) -> ScenarioResult:
    try:
        return evaluate_scenario(scenario, spec, cfg)[0]
    except DataValidationError as exc:
        meta = scenario.metadata
        return ScenarioResult(scenario.id, meta.scenario_type, meta.source, 0.0, dict.fromkeys(CLS_METRICS),
                              f"scenario: invalid ({exc})", {"scenario": str(exc)})


@lru_cache(maxsize=1)
def _process_token() -> str:
    return secrets.token_hex(32)


@contextmanager
def local_ray(workers: int, address: str | None = None) -> Iterator[Any]:
    """A Ray runtime: join ``address``, or start a private local one bound to 127.0.0.1 whose
    session files live in a temporary folder removed on exit."""
    if address:
        import ray

        ray.init(address=address, log_to_driver=False, configure_logging=False)
        try:
            yield ray
        finally:
            ray.shutdown()
        return
    tmp = tempfile.mkdtemp(prefix="diffplan-ray-")
    # token auth with a per-process token held only in the environment (no ~/.ray/auth_token file);
    # one per process, because Ray's core keeps the first token it loaded for later runtimes too
    env = {"RAY_USAGE_STATS_ENABLED": "0", "RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN": _process_token()}
    saved = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    import ray
    from ray._raylet import Config  # type: ignore[attr-defined]

    Config.initialize("")  # re-read RAY_AUTH_MODE if ray was imported before (as Ray's own token setup does)
    try:
        ray.init(num_cpus=workers, include_dashboard=False, _node_ip_address="127.0.0.1", _temp_dir=tmp,
                 log_to_driver=False, configure_logging=False)
        yield ray
    finally:
        ray.shutdown()
        shutil.rmtree(tmp, ignore_errors=True)
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def evaluate(scenarios: Sequence[Scenario], spec: PlannerSpec, cfg: SimConfig, workers: int = 1,
             ray_address: str | None = None, progress: bool = True,
             on_result: Callable[[ScenarioResult], None] | None = None) -> list[ScenarioResult]:
    """Results in the order of ``scenarios``."""
    return evaluate_grid(scenarios, [(spec, cfg)], workers, ray_address, progress, on_result)[0]


def evaluate_grid(scenarios: Sequence[Scenario], runs: Sequence[tuple[PlannerSpec, SimConfig]], workers: int = 1,
                  ray_address: str | None = None, progress: bool = True,
                  on_result: Callable[[ScenarioResult], None] | None = None) -> list[list[ScenarioResult]]:
    """Every (planner, config) of ``runs`` on every scenario, in one Ray runtime when ``workers > 1``
    (started once, not once per planner): per run, the results in the order of ``scenarios``."""
    tasks = [(k, i) for k in range(len(runs)) for i in range(len(scenarios))]
    results: list[list[ScenarioResult | None]] = [[None] * len(scenarios) for _ in runs]
    desc = runs[0][0].name + f" {runs[0][1].mode}" if len(runs) == 1 else f"{len(runs)} planner runs"
    with tqdm(total=len(tasks), desc=desc, disable=not progress, unit="scn") as bar:
        def done(k: int, i: int, res: ScenarioResult) -> None:
            results[k][i] = res
            if on_result:
                on_result(res)
            bar.update(1)

        if workers <= 1 and not ray_address:
            for k, i in tasks:
                done(k, i, _evaluate_only(scenarios[i], *runs[k]))
        else:
            with local_ray(workers, ray_address) as ray:
                remote = ray.remote(num_cpus=1)(_evaluate_only)
                scn_refs = [ray.put(s) for s in scenarios]
                run_refs = [(ray.put(spec), ray.put(cfg)) for spec, cfg in runs]
                pending = {remote.remote(scn_refs[i], *run_refs[k]): (k, i) for k, i in tasks}
                waiting = list(pending)
                while waiting:
                    finished, waiting = ray.wait(waiting, num_returns=1)
                    for ref in finished:
                        done(*pending[ref], ray.get(ref))
    return [[r for r in row if r is not None] for row in results]
