"""Readable results: score tables (overall and per scenario type) and ``summary.json``."""

from __future__ import annotations

import json
import math
import platform
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
from rich.console import Console
from rich.table import Table

from diffplan.evaluation.runner import ScenarioResult
from diffplan.evaluation.stats import Interval, bootstrap_mean
from diffplan.metrics import CLS_METRICS
from diffplan.sim.timing import ReplanTiming

SHORT = {
    "no_ego_at_fault_collisions": "Coll.",
    "drivable_area_compliance": "Drivable",
    "ego_is_making_progress": "Making prog.",
    "driving_direction_compliance": "Direct.",
    "ego_progress_along_expert_route": "Prog.",
    "time_to_collision_within_bound": "TTC",
    "speed_limit_compliance": "Lim.",
    "ego_is_comfortable": "Comf.",
}


def metric_means(results: Sequence[ScenarioResult]) -> dict[str, float]:
    """Mean score of each CLS metric over the scenarios where it scored (planner failures count
    as 0 for every metric, so a failing planner cannot look good on the metric columns)."""
    out = {}
    for m in CLS_METRICS:
        vals = [0.0 if r.failure.startswith("planner:") else v for r in results
                if (v := r.metrics.get(m)) is not None or r.failure.startswith("planner:")]
        out[m] = float(np.mean([0.0 if v is None else v for v in vals])) if vals else float("nan")
    return out


def score(results: Sequence[ScenarioResult]) -> float:
    return 100.0 * float(np.mean([r.score for r in results])) if results else float("nan")


def score_interval(results: Sequence[ScenarioResult]) -> Interval:
    """The score with its 95 % percentile-bootstrap interval over the scenarios."""
    return bootstrap_mean([r.score for r in results])


def per_type(results: Sequence[ScenarioResult]) -> dict[str, dict[str, Any]]:
    groups: dict[str, list[ScenarioResult]] = {}
    for r in results:
        groups.setdefault(r.scenario_type or "-", []).append(r)
    return {t: {"score": score(g), "score_ci95": list(_ci(g)), "num_scenarios": len(g), **metric_means(g)}
            for t, g in sorted(groups.items())}


def per_source(results: Sequence[ScenarioResult]) -> dict[str, dict[str, Any]]:
    groups: dict[str, list[ScenarioResult]] = {}
    for r in results:
        groups.setdefault(r.source or "-", []).append(r)
    return {s: {"score": score(g), "score_ci95": list(_ci(g)), "num_scenarios": len(g)}
            for s, g in sorted(groups.items())}


def _ci(results: Sequence[ScenarioResult]) -> tuple[float, float]:
    iv = score_interval(results)
    return iv.low, iv.high


def summary(results: Sequence[ScenarioResult], planner: str, mode: str, data: Sequence[str],
            timing: ReplanTiming = ReplanTiming()) -> dict[str, Any]:
    def clean(v: Any) -> Any:
        return None if isinstance(v, float) and math.isnan(v) else v

    ms = [r.planner_ms_p50 for r in results if not math.isnan(r.planner_ms_p50)]
    ci = score_interval(results)
    return {
        "planner": planner,
        "mode": mode,
        "timing": asdict(timing),
        "data": list(data),
        "score": clean(score(results)),
        "score_ci95": [clean(ci.low), clean(ci.high)],
        "ci_method": "percentile bootstrap over scenarios, 10000 resamples, seed 0",
        "num_scenarios": len(results),
        "num_planner_failures": sum(r.failure.startswith("planner:") for r in results),
        "metrics": {k: clean(v) for k, v in metric_means(results).items()},
        "per_type": {t: {k: clean(v) if not isinstance(v, list) else [clean(x) for x in v] for k, v in d.items()}
                     for t, d in per_type(results).items()},
        "per_source": {s: {k: clean(v) if not isinstance(v, list) else [clean(x) for x in v] for k, v in d.items()}
                       for s, d in per_source(results).items()},
        "failures_per_source": metric_failures(results),
        "planner_step_ms_p50": clean(float(np.median(ms))) if ms else None,
        "machine": f"{platform.machine()} {platform.processor() or ''} python {platform.python_version()}".strip(),
        "per_scenario": [{"id": r.scenario_id, "type": r.scenario_type, "source": r.source, "score": r.score,
                          **{k: clean(v) for k, v in asdict(r).items() if k not in ("scenario_id", "scenario_type",
                                                                                     "source", "score")}}
                         for r in results],
    }


def write_summary(path: Path, data: dict[str, Any]) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(data, indent=2))
    tmp.replace(path)
    return path


def wide_console() -> Console:
    """A console that does not squeeze the metric columns when output is not a terminal."""
    c = Console()
    return c if c.is_terminal else Console(width=150)


def metric_failures(results: Sequence[ScenarioResult]) -> dict[str, dict[str, int]]:
    """source -> metric -> scenarios where that metric scored below 1 (planner failures as
    "planner", unscorable scenarios as "scenario"/"metrics")."""
    out: dict[str, dict[str, int]] = {}
    for r in results:
        counts = out.setdefault(r.source or "-", {})
        for m in r.reasons:
            counts[m] = counts.get(m, 0) + 1
    return {k: out[k] for k in sorted(out)}


def _print_failures(results: Sequence[ScenarioResult], console: Console) -> None:
    fails = metric_failures(results)
    metrics = [m for m in (*CLS_METRICS, "planner", "scenario", "metrics") if any(m in f for f in fails.values())]
    if not metrics:
        return
    table = Table(title="scenarios where a metric scored below 1, per source")
    table.add_column("source")
    table.add_column("n", justify="right")
    for m in metrics:
        table.add_column(SHORT.get(m, m), justify="right")
    sizes = {src: sum(r.source == src or (not r.source and src == "-") for r in results) for src in fails}
    for src, counts in fails.items():
        table.add_row(src, str(sizes[src]), *(str(counts.get(m, 0)) for m in metrics))
    console.print(table)


def print_tables(results: Sequence[ScenarioResult], title: str, console: Console | None = None) -> None:
    console = console or wide_console()
    table = Table(title=title)
    table.add_column("scenario type")
    table.add_column("n", justify="right")
    table.add_column("Score", justify="right")
    table.add_column("95 % CI", justify="right")
    for m in CLS_METRICS:
        table.add_column(SHORT[m], justify="right")
    overall = {"score": score(results), "score_ci95": list(_ci(results)), "num_scenarios": len(results),
               **metric_means(results)}
    rows: list[tuple[str, dict[str, Any]]] = [("[b]all[/b]", overall)]
    rows += list(per_type(results).items())
    for name, d in rows:
        lo, hi = d["score_ci95"]
        table.add_row(name, str(int(d["num_scenarios"])), f"{d['score']:.2f}", f"{lo:.1f}-{hi:.1f}",
                      *(f"{100 * d[m]:.1f}" if not math.isnan(d[m]) else "-" for m in CLS_METRICS))
    console.print(table)
    sources = per_source(results)
    if len(sources) > 1:
        by_src = Table(title="per source")
        for col in ("source", "n", "Score", "95 % CI"):
            by_src.add_column(col, justify="left" if col == "source" else "right")
        for name, d in sources.items():
            lo, hi = d["score_ci95"]
            by_src.add_row(name, str(d["num_scenarios"]), f"{d['score']:.2f}", f"{lo:.1f}-{hi:.1f}")
        console.print(by_src)
    _print_failures(results, console)
    failed = [r for r in results if r.score < 1e-9]
    if failed:
        worst = Table(title=f"scenarios scoring 0 ({len(failed)})")
        worst.add_column("scenario")
        worst.add_column("type")
        worst.add_column("why")
        for r in failed[:15]:
            worst.add_row(r.scenario_id, r.scenario_type, r.failure[:110])
        console.print(worst)
