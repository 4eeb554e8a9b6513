"""Markdown tables in the paper's layout: mean ± std over seeds, the paper's numbers beside.

A value over several seeds reads ``mean ± std`` with the sample standard deviation (ddof = 1); a
single value (a rule-based planner, or one seed) reads as the number alone. Scores are the
benchmark score (mean CLS x 100 over the test scenarios); metric columns are each metric's mean
score x 100; runtime is the mean over scenarios of the median planner step time (ms). Metric
tables add the score's 95 % percentile-bootstrap interval over scenarios (``score_interval``), and
a row we have no planner for (``Row.absent``, so far only in the baselines table) reads ``-`` with
its reason, beside the paper's number. The generalisation table (``columns`` "groups") has a
column per test group (``scenario.sources.SOURCE_GROUPS`` of each test scenario's source): the
row's score on that group's scenarios, mean ± std over seeds, with its bootstrap interval.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from diffplan.evaluation.stats import Interval, bootstrap_mean, mean_std, mean_std_text
from diffplan.experiments.cells import TableDef
from diffplan.scenario.sources import SOURCE_GROUPS, group_of

if TYPE_CHECKING:
    from diffplan.experiments.runner import Outcome

#: the paper's metric columns, in its order
COLUMNS = (("drivable_area_compliance", "Drivable"), ("driving_direction_compliance", "Direct."),
           ("ego_is_comfortable", "Comf."), ("ego_progress_along_expert_route", "Prog."),
           ("no_ego_at_fault_collisions", "Coll."), ("speed_limit_compliance", "Lim."),
           ("time_to_collision_within_bound", "TTC"))
MODE_TITLE = {"nonreactive": "non-reactive (CLS-NR)", "reactive": "reactive (CLS-R)"}


@dataclass(frozen=True)
class RowValues:
    """One table row in one mode: the per-seed summaries in seed order (none for an ``absent`` row)."""

    variant: str
    label: str
    mode: str
    seeds: tuple[int | None, ...]
    summaries: tuple[dict[str, Any], ...]
    models: tuple[dict[str, Any] | None, ...]
    paper: tuple[float, float | None] | None
    absent: str = ""

    def values(self, key: str) -> list[float | None]:
        return [s.get(key) for s in self.summaries]

    def metric(self, name: str) -> list[float | None]:
        return [s["metrics"].get(name) for s in self.summaries]

    def to_dict(self, groups: bool = False) -> dict[str, Any]:
        """The row as JSON; ``groups`` adds its score per test group (the generalisation table)."""
        scores = [v for v in self.values("score") if v is not None]
        mean, std = mean_std(scores)
        ci = score_interval(self)
        return {"variant": self.variant, "label": self.label, "mode": self.mode, "seeds": list(self.seeds),
                "score": {"per_seed": self.values("score"), "mean": mean, "std": std,
                          "ci95": ci.as_dict() if ci is not None else None},
                "metrics": {m: self.metric(m) for m, _ in COLUMNS},
                "step_ms_p50": self.values("step_ms_p50"), "step_ms_mean": self.values("step_ms_mean"),
                "num_scenarios": self.values("num_scenarios"),
                "planner_failures": self.values("num_planner_failures"),
                "train_samples": [m.get("train_samples") if m else None for m in self.models],
                "paper": {"score": self.paper[0], "runtime_ms": self.paper[1]} if self.paper else None,
                "absent": self.absent or None,
                **({"test_groups": {g: _group_dict(self, g, n) for g, n in test_groups([self])}} if groups else {})}


def _group_dict(r: RowValues, group: str, n: int) -> dict[str, Any]:
    ci = group_interval(r, group)
    return {"scenarios": n, "per_seed": group_seed_scores(r, group), "ci95": None if ci is None else ci.as_dict()}


def collect(table: TableDef, outcomes: Sequence[Outcome], absent: Mapping[str, str] | None = None
            ) -> list[RowValues]:
    """The table's rows (paper order) per mode, from the outcomes of its cells; ``absent``: variant
    -> why this run could not compute the row (besides the rows the table has no planner for)."""
    out = []
    for mode in table.modes:
        for row in table.rows:
            mine = sorted((o for o in outcomes if o.cell.table == table.name and o.cell.variant == row.variant
                           and o.mode == mode), key=lambda o: -1 if o.cell.seed is None else o.cell.seed)
            out.append(RowValues(row.variant, row.label, mode, tuple(o.cell.seed for o in mine),
                                 tuple(o.summary for o in mine), tuple(o.model for o in mine), row.paper.get(mode),
                                 row.absent or (absent or {}).get(row.variant, "")))
    return out


def score_interval(r: RowValues) -> Interval | None:
    """The bootstrap interval over scenarios of each scenario's score averaged over the row's seeds,
    on the scenarios every seed ran (``runner.outcome_summary`` adds them to each summary); None
    when a summary holds none or the row has no summary."""
    per: list[dict[str, float]] = [s["scenario_scores"] for s in r.summaries
                                   if isinstance(s.get("scenario_scores"), dict)]
    if not per or len(per) < len(r.summaries):
        return None
    common = sorted(set.intersection(*(set(p) for p in per)))
    return bootstrap_mean([float(np.mean([p[i] for p in per])) for i in common]) if common else None


def _interval(r: RowValues) -> str:
    ci = score_interval(r)
    return "-" if ci is None else f"[{ci.low:.2f}, {ci.high:.2f}]"


def test_groups(rows: Sequence[RowValues]) -> list[tuple[str, int]]:
    """The test groups the rows' scenarios come from, with their scenario counts, in
    ``SOURCE_GROUPS`` order ("other" last); from the summaries' ``scenario_sources``."""
    sources: dict[str, str] = {}
    for r in rows:
        for s in r.summaries:
            sources.update(s.get("scenario_sources") or {})
    counts: dict[str, int] = {}
    for src in sources.values():
        counts[group_of(src)] = counts.get(group_of(src), 0) + 1
    order = [*SOURCE_GROUPS, "other"]
    return [(g, counts[g]) for g in order if g in counts]


def _group_members(r: RowValues, group: str) -> list[dict[str, float]]:
    """Per seed, the scores in [0, 1] by id of the row's test scenarios from ``group``."""
    out = []
    for s in r.summaries:
        scores, sources = s.get("scenario_scores") or {}, s.get("scenario_sources") or {}
        out.append({i: float(v) for i, v in scores.items() if group_of(sources.get(i, "")) == group})
    return out


def group_seed_scores(r: RowValues, group: str) -> list[float | None]:
    """The row's score on the test scenarios of ``group``, per seed (mean x 100; None where a seed
    has none of them)."""
    return [100.0 * float(np.mean(list(m.values()))) if m else None for m in _group_members(r, group)]


def group_interval(r: RowValues, group: str) -> Interval | None:
    """The bootstrap interval of the seeds' per-scenario mean over the scenarios of ``group``
    every seed ran (None when there is none)."""
    kept = _group_members(r, group)
    common = sorted(set.intersection(*(set(k) for k in kept))) if kept else []
    return bootstrap_mean([float(np.mean([k[i] for k in kept])) for i in common]) if common else None


def _group_cell(r: RowValues, group: str) -> str:
    text, ci = mean_std_text(group_seed_scores(r, group)), group_interval(r, group)
    return text if ci is None else f"{text} [{ci.low:.2f}, {ci.high:.2f}]"


def _paper(p: tuple[float, float | None] | None, runtime: bool = False) -> str:
    if p is None:
        return "-"
    if runtime:
        return "-" if p[1] is None else f"{p[1]:.0f}"
    return f"{p[0]:.2f}"


def _seeds(r: RowValues) -> str:
    return "-" if r.seeds == (None,) or r.absent else str(len(r.seeds))


def _label(r: RowValues) -> str:
    return f"{r.label} (absent: {r.absent})" if r.absent else r.label


def table_markdown(table: TableDef, rows: Sequence[RowValues]) -> str:
    """The table body(ies): one per mode for metric tables, one for the others."""
    parts = []
    for mode in table.modes:
        mine = [r for r in rows if r.mode == mode]
        if table.columns == "metrics":
            head = [table.label_header, "Description", "Score", "95 % CI", *(c for _, c in COLUMNS), "seeds",
                    "paper Score"]
            body = [[r.variant, _label(r), mean_std_text(r.values("score")), _interval(r),
                     *(mean_std_text(r.metric(m), 1) for m, _ in COLUMNS), _seeds(r), _paper(r.paper)] for r in mine]
        elif table.columns == "groups":
            groups = test_groups(mine)
            head = [table.label_header, "Description", *(f"test: {g} ({n})" for g, n in groups),
                    f"all ({sum(n for _, n in groups)})", "train samples", "seeds"]
            body = [[r.variant, _label(r), *(_group_cell(r, g) for g, _ in groups),
                     f"{mean_std_text(r.values('score'))} {_interval(r)}".removesuffix(" -"),
                     mean_std_text([m.get("train_samples") if m else None for m in r.models], 0), _seeds(r)]
                    for r in mine]
        elif table.columns == "runtime":
            head = [table.label_header, "Score", "Runtime (ms, mean per step)", "seeds", "paper Score",
                    "paper Runtime (ms)"]
            body = [[f"{r.label} (`{r.variant}`)", mean_std_text(r.values("score")),
                     mean_std_text(r.values("step_ms_mean"), 1), _seeds(r), _paper(r.paper),
                     _paper(r.paper, runtime=True)] for r in mine]
        else:
            head = [table.label_header, "Score", "train samples", "seeds", "paper Score"]
            body = [[r.label, mean_std_text(r.values("score")),
                     mean_std_text([m.get("train_samples") if m else None for m in r.models], 0),
                     _seeds(r), _paper(r.paper)] for r in mine]
        labels = 2 if table.columns in ("metrics", "groups") else 1
        align = ["---" if i < labels else "---:" for i in range(len(head))]
        lines = ["| " + " | ".join(head) + " |", "|" + "|".join(align) + "|"]
        lines += ["| " + " | ".join(cells) + " |" for cells in body]
        title = f"**{MODE_TITLE[mode]}**\n\n" if len(table.modes) > 1 else ""
        parts.append(title + "\n".join(lines))
    return "\n\n".join(parts)


def write_table(table: TableDef, outcomes: Sequence[Outcome], out: Path, info: dict[str, Any],
                absent: Mapping[str, str] | None = None) -> Path:
    """``OUT/<table>.md`` and ``OUT/<table>.json``; returns the markdown path (``absent`` as in
    ``collect``)."""
    rows = collect(table, outcomes, absent)
    n = sorted({int(s["num_scenarios"]) for r in rows for s in r.summaries})
    m = info["machine"]
    note = (f"Test scenarios per cell: {', '.join(map(str, n))}. Seeds: {info['seeds']} for trained rows "
            f"('-' = deterministic rule-based planner). Profile: {info['profile']}. "
            f"Machine: {m['cpu']}, {m['cores']} cores. ")
    if table.columns == "groups":
        note += ("Each test column: the score on the test scenarios from that source group, mean ± std over "
                 "seeds [95 % bootstrap CI over those scenarios]; not in the paper.")
    else:
        note += "Paper column: the paper's nuPlan Hard20 numbers (another benchmark; compare directions, not values)."

    md = f"## {table.title}\n\n{note}\n\n{table_markdown(table, rows)}\n"
    path = out / f"{table.name}.md"
    path.write_text(md)
    groups = table.columns == "groups"
    (out / f"{table.name}.json").write_text(json.dumps({"table": table.name, "title": table.title, **info,
                                                        "rows": [r.to_dict(groups) for r in rows]}, indent=1))
    return path
