"""Paired comparison of evaluation runs: is planner B better than planner A on the same scenarios?

Two marginal intervals that overlap do not say that two planners are the same; the paired bootstrap
of the per-scenario difference (``stats.paired_difference``) does. This module reads the
``summary.json`` files that ``diffplan evaluate`` writes, checks that they are comparable (the same
closed-loop mode, scenarios in common) and compares each run with the first one.

A run may be a group of seeds (``read_seeds``): the same planner trained with different seeds and
scored on the same scenarios. Its score per scenario is the mean over the seeds, so the bootstrap
over scenarios and the paired difference are those of the seed-averaged planner; the spread of the
seeds' own scores (mean ± sample std) is kept beside it. That interval is over scenarios only: it
says how sure we are about these seeds' average, not about a new seed. When either side is a seed
group, each comparison also carries the two-level bootstrap over seeds and scenarios
(``stats.seeds_and_scenarios_difference``), the test of "B beats A by more than the seeds
disagree"; with ``paired_seeds`` seed i of each group is drawn together with seed i of the
reference (runs that share a seed and their initial weights, such as two fine-tunes of one model).
"""

from __future__ import annotations

import json
import math
import statistics
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from diffplan.errors import DataError, DiffplanError
from diffplan.evaluation.stats import (
    Interval,
    PairedComparison,
    bootstrap_mean,
    mean_std_text,
    paired_difference,
    seeds_and_scenarios_difference,
)


@dataclass(frozen=True)
class RunScores:
    """One evaluation run: who drove, in which mode, and its score per scenario id (in [0, 1])."""

    path: Path
    planner: str
    mode: str
    scores: dict[str, float]
    label: str = ""
    seed_scores: tuple[float, ...] = ()  # a seed group's per-seed scores (× 100); () for one run
    seed_runs: tuple[dict[str, float], ...] = ()  # a seed group's per-seed scores by scenario; () for one run

    @property
    def runs(self) -> tuple[dict[str, float], ...]:
        """The per-seed score maps: the seeds of a group, or the run itself."""
        return self.seed_runs or (self.scores,)

    @property
    def name(self) -> str:
        return self.label or self.planner

    @property
    def seeds_text(self) -> str:
        """``mean ± std (n=seeds)`` of a seed group; ``-`` for a single run."""
        if not self.seed_scores:
            return "-"
        return f"{mean_std_text(self.seed_scores)} (n={len(self.seed_scores)})"


@dataclass(frozen=True)
class Row:
    """A run against the reference on the scenarios both ran."""

    run: RunScores
    common: Interval  # this run's score on the common scenarios
    reference: Interval  # the reference's score on the same scenarios
    paired: PairedComparison | None  # None for the reference itself
    over_seeds: Interval | None = None  # B − A resampling seeds and scenarios (when a side has seeds)


def read_run(path: str | Path) -> RunScores:
    """The per-scenario scores of an evaluation output folder or its ``summary.json``."""
    p = Path(path)
    if p.is_dir():
        p = p / "summary.json"
    try:
        raw = json.loads(p.read_text())
    except FileNotFoundError:
        raise DataError(p, "file", str(p), "no summary.json here (the output of `diffplan evaluate -o`)") from None
    except (OSError, UnicodeDecodeError) as e:
        raise DataError(p, "file", str(p), f"cannot be read: {e}") from None
    except json.JSONDecodeError as e:
        raise DataError(p, "json", f"line {e.lineno}", f"not a JSON summary: {e.msg}") from None
    if not isinstance(raw, dict):
        raise DataError(p, "summary", type(raw).__name__, "a summary is a JSON object")
    for key in ("planner", "mode"):
        if not isinstance(raw.get(key), str):
            raise DataError(p, key, raw.get(key), "missing or not a string")
    rows = raw.get("per_scenario")
    if not isinstance(rows, list) or not rows:
        raise DataError(p, "per_scenario", type(rows).__name__, "a non-empty list of per-scenario results")
    scores: dict[str, float] = {}
    for i, row in enumerate(rows):
        sid = row.get("id") if isinstance(row, dict) else None
        value = row.get("score") if isinstance(row, dict) else None
        if not isinstance(sid, str) or not sid:
            raise DataError(p, f"per_scenario[{i}].id", sid, "a scenario id string")
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) \
                or not 0.0 <= value <= 1.0:
            raise DataError(p, f"per_scenario[{i}].score", value, "a scenario score in [0, 1]")
        if sid in scores:
            raise DataError(p, f"per_scenario[{i}].id", sid, "scenario listed twice")
        scores[sid] = float(value)
    return RunScores(p, raw["planner"], raw["mode"], scores)


def read_seeds(paths: Sequence[str | Path]) -> RunScores:
    """A group of seed runs as one run: per scenario the mean over the seeds. The runs must share
    planner, mode and scenarios (seeds of one planner on one benchmark); one path is a plain run."""
    runs = [read_run(p) for p in paths]
    if len(runs) == 1:
        return runs[0]
    first = runs[0]
    for r in runs[1:]:
        for key in ("planner", "mode"):
            if getattr(r, key) != getattr(first, key):
                raise DataError(r.path, key, getattr(r, key),
                                f"a seed group's runs share it; {first.path} has {getattr(first, key)!r}")
        if set(r.scores) != set(first.scores):
            missing, extra = sorted(set(first.scores) - set(r.scores)), sorted(set(r.scores) - set(first.scores))
            raise DataError(r.path, "per_scenario", f"{len(r.scores)} ids",
                            f"seeds must score the same scenarios as {first.path} "
                            f"(missing {missing[:3]}, extra {extra[:3]})")
    mean = {k: statistics.fmean(r.scores[k] for r in runs) for k in first.scores}
    seeds = tuple(100.0 * statistics.fmean(r.scores.values()) for r in runs)
    return RunScores(first.path, first.planner, first.mode, mean, seed_scores=seeds,
                     seed_runs=tuple(r.scores for r in runs))


def compare(runs: Sequence[RunScores], allow_mixed_modes: bool = False, paired_seeds: bool = False) -> list[Row]:
    """Each run against ``runs[0]`` (the reference) on the scenarios the two have in common; with
    ``paired_seeds`` every seed group has as many seeds as a reference group, in the same order (a
    single run on either side is compared unpaired)."""
    if len(runs) < 2:
        raise DiffplanError(f"compare: {len(runs)} run given; it needs a reference and at least one more")
    ref = runs[0]
    if paired_seeds:  # a single run (a rule-based planner, one seed) has no seeds to pair
        for r in runs[1:]:
            if min(len(r.runs), len(ref.runs)) > 1 and len(r.runs) != len(ref.runs):
                raise DataError(r.path, "seeds", len(r.runs),
                                f"paired seeds: the reference {ref.path} has {len(ref.runs)} seed(s); pair them "
                                "seed by seed in the same order")
    if not allow_mixed_modes:
        for r in runs[1:]:
            if r.mode != ref.mode:
                raise DataError(r.path, "mode", r.mode,
                                f"the reference {ref.path} ran {ref.mode!r}: scores of different closed-loop "
                                f"modes are not comparable")
    rows = [Row(ref, bootstrap_mean(list(ref.scores.values())), bootstrap_mean(list(ref.scores.values())), None)]
    for r in runs[1:]:
        common = sorted(set(ref.scores) & set(r.scores))
        if not common:
            raise DataError(r.path, "per_scenario", f"{len(r.scores)} ids",
                            f"no scenario in common with the reference {ref.path}")
        shared = set(common)
        # each run's interval in its own scenario order, so that on a full overlap it is the very
        # interval `diffplan evaluate` printed for it
        pair = paired_seeds and len(ref.runs) == len(r.runs)
        over_seeds = (seeds_and_scenarios_difference(ref.runs, r.runs, paired_seeds=pair)
                      if len(ref.runs) > 1 or len(r.runs) > 1 else None)
        rows.append(Row(r, bootstrap_mean([v for k, v in r.scores.items() if k in shared]),
                        bootstrap_mean([v for k, v in ref.scores.items() if k in shared]),
                        paired_difference(ref.scores, r.scores), over_seeds))
    return rows


def as_dict(rows: Sequence[Row], paired_seeds: bool = False) -> dict[str, Any]:
    ref = rows[0].run
    out: dict[str, Any] = {"reference": {"path": str(ref.path), "planner": ref.name, "mode": ref.mode,
                                         "score": rows[0].common.as_dict(), "seed_scores": list(ref.seed_scores)},
                           "ci_method": "paired percentile bootstrap over common scenarios, 10000 resamples, seed 0",
                           "ci_method_over_seeds": "two-level percentile bootstrap over seeds ("
                                                   + ("paired seed by seed" if paired_seeds else "each group's own")
                                                   + ") and common scenarios, 10000 resamples, seed 0",
                           "comparisons": []}
    for row in rows[1:]:
        assert row.paired is not None
        pc = row.paired
        out["comparisons"].append({
            "path": str(row.run.path), "planner": row.run.name, "mode": row.run.mode,
            "seed_scores": list(row.run.seed_scores),
            "num_common": pc.difference.n, "score": row.common.as_dict(), "reference_score": row.reference.as_dict(),
            "difference": pc.difference.as_dict(), "significant": pc.significant,
            "difference_over_seeds": None if row.over_seeds is None else row.over_seeds.as_dict(),
            "significant_over_seeds": None if row.over_seeds is None else row.over_seeds.excludes_zero,
            "better": pc.better, "worse": pc.worse, "same": pc.same,
            "only_reference": list(pc.only_a), "only_this": list(pc.only_b)})
    return out


__all__ = ["Row", "RunScores", "as_dict", "compare", "read_run", "read_seeds"]
