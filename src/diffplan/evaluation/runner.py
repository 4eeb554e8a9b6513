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
from diffplan.scenario.datatypes import Scenario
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
    """Simulate and score one scenario; a planner failure scores 0 with its reason."""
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
    score: ScenarioScore = score_log(run.log)
    result = ScenarioResult(scenario.id, meta.scenario_type, meta.source, float(score.score),
                            dict(score.metric_scores), score.failure, dict(score.failures), p50, p99, len(ms), mean)
    return result, run


def _evaluate_only(scenario: Scenario, spec: PlannerSpec, cfg: SimConfig) -> ScenarioResult:
    return evaluate_scenario(scenario, spec, cfg)[0]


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
    desc = f"{spec.name} {cfg.mode}"
    if workers <= 1 and not ray_address:
        out = []
        for scn in tqdm(scenarios, desc=desc, disable=not progress, unit="scn"):
            res = _evaluate_only(scn, spec, cfg)
            out.append(res)
            if on_result:
                on_result(res)
        return out
    with local_ray(workers, ray_address) as ray:
        remote = ray.remote(num_cpus=1)(_evaluate_only)
        spec_ref, cfg_ref = ray.put(spec), ray.put(cfg)
        pending = {remote.remote(ray.put(s), spec_ref, cfg_ref): i for i, s in enumerate(scenarios)}
        results: list[ScenarioResult | None] = [None] * len(scenarios)
        with tqdm(total=len(scenarios), desc=desc, disable=not progress, unit="scn") as bar:
            waiting = list(pending)
            while waiting:
                done, waiting = ray.wait(waiting, num_returns=1)
                for ref in done:
                    res = ray.get(ref)
                    results[pending[ref]] = res
                    if on_result:
                        on_result(res)
                    bar.update(1)
        return [r for r in results if r is not None]
