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

Below each mode's table come the paired comparisons the table tests (``TableDef.comparisons``):
per pair B − A, the paired bootstrap over the scenarios both rows ran (each row's per-scenario
score averaged over its seeds), better / worse / same, and the two-level bootstrap over seeds and
scenarios (``stats.seeds_and_scenarios_difference``) that says whether the difference holds
beyond the seeds' spread. The rows' seeds are trained independently, so they are not paired. The
generalisation table compares on every test group and on all of them.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from diffplan.evaluation.stats import (
    Interval,
    PairedComparison,
    bootstrap_mean,
    mean_std,
    mean_std_text,
    paired_difference,
    seeds_and_scenarios_difference,
)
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


@dataclass(frozen=True)
class RowComparison:
    """B − A for two rows of one mode on the scenarios (of ``group``, or all) that every seed of both
    ran: the seed-averaged paired comparison and, when a side has several seeds, the interval over
    seeds and scenarios."""

    b: str
    a: str
    mode: str
    group: str
    paired: PairedComparison
    over_seeds: Interval | None
    paper: float | None  # the paper's B − A in this mode, where it reports both rows

    def to_dict(self) -> dict[str, Any]:
        pc = self.paired
        return {"b": self.b, "a": self.a, "mode": self.mode, "test_group": self.group,
                "difference": pc.difference.as_dict(), "significant": pc.significant,
                "better": pc.better, "worse": pc.worse, "same": pc.same,
                "difference_over_seeds": None if self.over_seeds is None else self.over_seeds.as_dict(),
                "significant_over_seeds": None if self.over_seeds is None else self.over_seeds.excludes_zero,
                "paper_difference": self.paper}


def _seed_scores(r: RowValues, group: str) -> list[dict[str, float]] | None:
    """Per seed, the row's scores in [0, 1] by scenario id (of ``group``; "all": every one); None when
    a summary holds no per-scenario scores."""
    if not r.summaries or any(not isinstance(s.get("scenario_scores"), dict) for s in r.summaries):
        return None
    if group == "all":
        return [{i: float(v) for i, v in s["scenario_scores"].items()} for s in r.summaries]
    return _group_members(r, group)


def compare_rows(b: RowValues, a: RowValues, group: str = "all") -> RowComparison | None:
    """B − A on the scenarios every seed of both rows ran; None when a row has no per-scenario
    scores or the two share no scenario."""
    sb, sa = _seed_scores(b, group), _seed_scores(a, group)
    if not sb or not sa:
        return None
    common = set.intersection(*(set(m) for m in (*sa, *sb)))
    if not common:
        return None
    mean_b = {i: float(np.mean([m[i] for m in sb])) for i in common}
    mean_a = {i: float(np.mean([m[i] for m in sa])) for i in common}
    over = seeds_and_scenarios_difference(sa, sb) if len(sa) > 1 or len(sb) > 1 else None
    paper = b.paper[0] - a.paper[0] if b.paper and a.paper else None
    return RowComparison(b.variant, a.variant, b.mode, group, paired_difference(mean_a, mean_b), over, paper)


def table_comparisons(table: TableDef, rows: Sequence[RowValues]) -> list[RowComparison]:
    """The table's comparisons that its outcomes can answer, per mode (and per test group of the
    generalisation table, then over all of them)."""
    by = {(r.variant, r.mode): r for r in rows}
    out = []
    for mode in table.modes:
        groups = [g for g, _ in test_groups([r for r in rows if r.mode == mode])] if table.columns == "groups" else []
        for b, a in table.comparisons:
            rb, ra = by.get((b, mode)), by.get((a, mode))
            if rb is None or ra is None or rb.absent or ra.absent:
                continue
            for g in (*groups, "all"):
                c = compare_rows(rb, ra, g)
                if c is not None:
                    out.append(c)
    return out


def _comparisons_markdown(comparisons: Sequence[RowComparison], groups: bool) -> str:
    head = ["B", "A", *(("test group",) if groups else ()), "B − A [95 % CI]", "over seeds and scenarios [95 % CI]",
            "better / worse / same", "paper B − A"]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join("---" if i < 2 + groups else "---:"
                                                         for i in range(len(head))) + "|"]
    for c in comparisons:
        d, o = c.paired.difference, c.over_seeds
        diff = f"**{d}**" if c.paired.significant else str(d)
        over = "-" if o is None else (f"**{o}**" if o.excludes_zero else str(o))
        lines.append("| " + " | ".join([c.b, c.a, *((c.group,) if groups else ()), diff, over,
                                        f"{c.paired.better} / {c.paired.worse} / {c.paired.same}",
                                        "-" if c.paper is None else f"{c.paper:+.2f}"]) + " |")
    return "\n".join(lines)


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


def table_markdown(table: TableDef, rows: Sequence[RowValues],
                   comparisons: Sequence[RowComparison] = ()) -> str:
    """The table body(ies): one per mode for metric tables, one for the others; each mode's
    ``comparisons`` below its table."""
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
        mine_cmp = [c for c in comparisons if c.mode == mode]
        if mine_cmp:
            parts.append(f"Paired comparisons, {MODE_TITLE[mode]} (bold: the 95 % interval excludes 0):\n\n"
                         + _comparisons_markdown(mine_cmp, table.columns == "groups"))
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

    comparisons = table_comparisons(table, rows)
    if comparisons:
        note += (" Paired comparisons: B − A per scenario (seeds averaged), 95 % bootstrap CI over the "
                 "scenarios both rows ran, and over seeds and scenarios (two-level bootstrap, seeds unpaired).")
    md = f"## {table.title}\n\n{note}\n\n{table_markdown(table, rows, comparisons)}\n"
    path = out / f"{table.name}.md"
    path.write_text(md)
    groups = table.columns == "groups"
    (out / f"{table.name}.json").write_text(json.dumps({"table": table.name, "title": table.title, **info,
                                                        "rows": [r.to_dict(groups) for r in rows],
                                                        "comparisons": [c.to_dict() for c in comparisons]}, indent=1))
    return path
