"""Evaluate a planner on many scenarios: simulate, score with nuPlan's metrics, collect results.

Scenarios are independent and each run is deterministic, so results do not depend on the number
of workers. With ``workers > 1`` the scenarios run in a pool of local worker processes
(``parallel_map``: multiprocessing's ``forkserver`` context, one compute thread each), which opens
no network listener at all. Ray is only the scale-out path onto an existing cluster, given
explicitly by ``ray_address``; joining one opens Ray's own listeners (core worker gRPC servers on
the wildcard address; Ray 2.60 has no setting to keep them on loopback).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, TypeVar

import numpy as np
from tqdm import tqdm

from diffplan.evaluation import rollout
from diffplan.evaluation.planners import PlannerSpec, build_planner
from diffplan.evaluation.rollout import Rollout
from diffplan.metrics import CLS_METRICS, ScenarioScore, score_log
from diffplan.parallel import forkserver_context as _forkserver_context
from diffplan.parallel import worker_init
from diffplan.planning.interface import Planner
from diffplan.scenario.datatypes import DataValidationError, Scenario
from diffplan.sim.simulator import RunResult, SimConfig, run_scenario

R = TypeVar("R")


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
        return evaluate_planner(scenario, planner, cfg)
    finally:
        planner.close()


def evaluate_planner(scenario: Scenario, planner: Planner, cfg: SimConfig) -> tuple[ScenarioResult, RunResult]:
    """Simulate and score one scenario with a planner built by the caller (e.g. a model being
    trained); a planner failure scores 0 with its reason. The caller closes the planner."""
    run = run_scenario(scenario, planner, cfg)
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


def _evaluate_recorded(scenario: Scenario, spec: PlannerSpec, cfg: SimConfig,
                       record: bool = True) -> tuple[ScenarioResult, Rollout | None]:
    """The result and, with ``record``, the run's record (None for a scenario that did not run)."""
    try:
        result, run = evaluate_scenario(scenario, spec, cfg)
    except DataValidationError as exc:
        meta = scenario.metadata
        return ScenarioResult(scenario.id, meta.scenario_type, meta.source, 0.0, dict.fromkeys(CLS_METRICS),
                              f"scenario: invalid ({exc})", {"scenario": str(exc)}), None
    return result, (rollout.from_run(run, result) if record else None)


#: one compute thread per worker process: the workers share the cores, and OpenBLAS threads that
#: wait for a busy core cost several times the CPU of one thread (measured: a 200 x 200 matmul 4x)
def forkserver_context() -> Any:
    """The clean worker context (``diffplan.parallel``), this module preloaded in its server."""
    return _forkserver_context([__name__])


def parallel_map(fn: Callable[..., R], jobs: Sequence[tuple[Any, ...]], workers: int = 1,
                 ray: Any | None = None) -> Iterator[tuple[int, R]]:
    """``(i, fn(*jobs[i]))`` for every job, in the order the jobs finish: as Ray tasks of one CPU
    each when ``ray`` (a joined cluster, see ``ray_cluster``) is given, else in ``workers`` local
    processes, or in this process when ``workers <= 1`` or there is a single job.

    The local processes come from the ``forkserver`` context (no torch/numba state or threads
    inherited) and talk to this one over pipes only. ``fn`` must be importable by name; a task
    that raises, or a worker that dies, raises here and cancels the jobs not started. Ray tasks
    are not retried either (``max_retries=0``)."""
    if ray is not None:
        remote = ray.remote(num_cpus=1, max_retries=0)(fn)
        pending = {remote.remote(*args): i for i, args in enumerate(jobs)}
        waiting = list(pending)
        while waiting:
            finished, waiting = ray.wait(waiting, num_returns=1)
            for ref in finished:
                yield pending[ref], ray.get(ref)
        return
    if workers <= 1 or len(jobs) <= 1:
        for i, args in enumerate(jobs):
            yield i, fn(*args)
        return
    from concurrent.futures import ProcessPoolExecutor, as_completed

    pool = ProcessPoolExecutor(min(workers, len(jobs)), mp_context=forkserver_context(), initializer=worker_init)
    try:
        futures = {pool.submit(fn, *args): i for i, args in enumerate(jobs)}
        for future in as_completed(futures):
            yield futures[future], future.result()
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


@contextmanager
def ray_cluster(address: str | None) -> Iterator[Any]:
    """The ``ray`` module joined to the cluster at ``address`` (shut down on exit), or None
    without an address. Joining opens Ray's listeners in this process; it is never implicit."""
    if not address:
        yield None
        return
    import ray

    ray.init(address=address, log_to_driver=False, configure_logging=False)
    try:
        yield ray
    finally:
        ray.shutdown()


def evaluate(scenarios: Sequence[Scenario], spec: PlannerSpec, cfg: SimConfig, workers: int = 1,
             ray_address: str | None = None, progress: bool = True,
             on_result: Callable[[ScenarioResult], None] | None = None,
             on_rollout: Callable[[Rollout], None] | None = None) -> list[ScenarioResult]:
    """Results in the order of ``scenarios``."""
    each = None if on_rollout is None else (lambda _, record: on_rollout(record))
    return evaluate_grid(scenarios, [(spec, cfg)], workers, ray_address, progress, on_result, each)[0]


def evaluate_grid(scenarios: Sequence[Scenario], runs: Sequence[tuple[PlannerSpec, SimConfig]], workers: int = 1,
                  ray_address: str | None = None, progress: bool = True,
                  on_result: Callable[[ScenarioResult], None] | None = None,
                  on_rollout: Callable[[int, Rollout], None] | None = None) -> list[list[ScenarioResult]]:
    """Every (planner, config) of ``runs`` on every scenario, as one pool of tasks when
    ``workers > 1`` or ``ray_address`` is given (``parallel_map``): per run, the results in the
    order of ``scenarios``; ``on_result`` sees each one as it finishes, and ``on_rollout``, when
    given, the index into ``runs`` and the record of each scenario run (``evaluation.rollout``;
    made in the worker, so recording costs the pool nothing but the transfer)."""
    tasks = [(k, i) for k in range(len(runs)) for i in range(len(scenarios))]
    results: list[list[ScenarioResult | None]] = [[None] * len(scenarios) for _ in runs]
    desc = runs[0][0].name + f" {runs[0][1].mode}" if len(runs) == 1 else f"{len(runs)} planner runs"
    with ray_cluster(ray_address) as ray, tqdm(total=len(tasks), desc=desc, disable=not progress, unit="scn") as bar:
        if ray is not None:  # one object per scenario and run, shared by every task
            scns: Sequence[Any] = [ray.put(s) for s in scenarios]
            run_args: Sequence[tuple[Any, Any]] = [(ray.put(spec), ray.put(cfg)) for spec, cfg in runs]
        else:
            scns, run_args = scenarios, runs
        jobs = [(scns[i], *run_args[k], on_rollout is not None) for k, i in tasks]
        for t, (res, record) in parallel_map(_evaluate_recorded, jobs, workers, ray):
            k, i = tasks[t]
            results[k][i] = res
            if on_result:
                on_result(res)
            if on_rollout and record is not None:
                on_rollout(k, record)
            bar.update(1)
    return [[r for r in row if r is not None] for row in results]
