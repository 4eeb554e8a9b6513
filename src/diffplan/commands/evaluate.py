"""``diffplan evaluate`` and ``diffplan split hard``."""

from __future__ import annotations

import argparse
from collections import Counter
from pathlib import Path

from diffplan.errors import DiffplanError
from diffplan.evaluation import rollout
from diffplan.evaluation.planners import PlannerSpec, parse_options
from diffplan.evaluation.report import print_tables, summary, wide_console, write_summary
from diffplan.evaluation.rollout import Rollout
from diffplan.evaluation.runner import evaluate, evaluate_scenario
from diffplan.evaluation.scenarios import by_recording, load_scenarios, per_source, spread
from diffplan.evaluation.split import hard_split, read_split, split_data, write_split
from diffplan.sim.simulator import SimConfig
from diffplan.sim.timing import ReplanTiming


def evaluate_cmd(args: argparse.Namespace) -> int:
    console = wide_console()
    ids = read_split(args.split) if args.split else None
    if not args.data:
        if not args.split:
            raise DiffplanError("evaluate: give --data (dataset roots, recordings or files) or --split")
        args.data = split_data(args.split)
    skipped: list[str] | None = [] if args.skip_bad else None
    scenarios = load_scenarios(args.data, args.fmt, ids=ids, skipped=skipped)
    for why in skipped or []:
        console.print(f"skipped {why}", markup=False, highlight=False)
    if args.types:
        scenarios = [s for s in scenarios if s.metadata.scenario_type in set(args.types)]
    if args.max_per_source:
        scenarios = per_source(scenarios, args.max_per_source)
    if args.max_scenarios:  # spread over recordings and types, not the first ones (one network's, of one type)
        scenarios = spread(scenarios, args.max_scenarios, key=by_recording, stagger=True)
    if not scenarios:
        raise DiffplanError("no closed-loop scenarios to evaluate (check --data, --split and --types)")
    spec = PlannerSpec(args.planner, args.checkpoint, parse_options(args.option or []))
    try:
        timing = ReplanTiming(args.replan_every, args.plan_latency)
    except ValueError as exc:
        raise DiffplanError(f"evaluate: --replan-every / --plan-latency: {exc}") from None
    cfg = SimConfig(mode=args.mode, controller=args.controller, timing=timing)
    out: Path = args.output
    records = Recorder(out / "rollouts" if args.rollouts else None, args.mcap)
    results = evaluate(scenarios, spec, cfg, workers=args.workers, ray_address=args.ray_address,
                       on_rollout=records if records.active else None)
    data = summary(results, args.planner, args.mode, [str(p) for p in args.data], timing)
    write_summary(out / "summary.json", data)
    lo, hi = data["score_ci95"]
    at = "" if timing.is_default else f", {timing.describe()}"
    print_tables(results, f"{args.planner} ({args.mode}{at}): score {data['score']:.2f} "
                          f"(95 % CI {lo:.2f}-{hi:.2f}) on {len(results)} scenarios", console)
    chosen = list(args.animate_ids or [])
    if args.animate:
        worst = sorted(results, key=lambda r: (r.score, r.scenario_id))[: args.animate]
        chosen += [r.scenario_id for r in worst if r.scenario_id not in chosen]
    by_id = {s.id: s for s in scenarios}
    if chosen:
        from diffplan.viz.animate import animate_log

        for sid in chosen:
            if sid not in by_id:
                raise DiffplanError(f"--animate-ids: unknown scenario {sid!r}")
            result, run = evaluate_scenario(by_id[sid], spec, cfg)  # deterministic: same run again
            p = animate_log(run.log, out / "animations" / f"{sid}.gif", plans=run.plans,
                            title=f"{sid} score {result.score:.2f}")
            console.print(f"animation: {p}")
    console.print(f"summary: {out / 'summary.json'}")
    if records.rollouts is not None:
        console.print(f"rollouts: {records.rollouts} ({records.count} runs)")
    if records.mcap is not None:
        console.print(f"MCAP: {records.mcap} ({records.count} files)")
    if args.board:
        from diffplan.board.build import build_board

        board = build_board([out], out / "board")
        for why in board.warnings:
            console.print(f"left out of the board: {why}", markup=False, highlight=False)
        console.print(f"board: {board.out / 'index.html'}")
    return 0


class Recorder:
    """Writes each finished run's record (``evaluation.rollout``) into ``rollouts`` and, with
    ``mcap``, as ``<mcap>/<scenario>.mcap`` for Foxglove, as the runs finish."""

    def __init__(self, rollouts: Path | None, mcap: Path | None) -> None:
        self.rollouts, self.mcap, self.count = rollouts, mcap, 0
        if rollouts is not None and rollouts.is_dir():  # records of an earlier run here would mix in
            for old in rollouts.glob("*.json.gz"):
                old.unlink()

    @property
    def active(self) -> bool:
        return self.rollouts is not None or self.mcap is not None

    def __call__(self, record: Rollout) -> None:
        name = rollout.safe_name(record.scenario_id)
        if self.rollouts is not None:
            rollout.write(record, self.rollouts / f"{name}.json.gz")
        if self.mcap is not None:
            from diffplan.viz.mcap_rollout import write_rollout_mcap

            write_rollout_mcap(record, self.mcap / f"{name}.mcap")
        self.count += 1


def board_cmd(args: argparse.Namespace) -> int:
    from diffplan.board.build import build_board

    board = build_board(args.runs, args.output)
    for why in board.warnings:
        print(f"left out of the board: {why}")
    print(f"board of {board.runs} runs on {board.scenarios} scenarios ({board.rollouts} rollouts drawn): "
          f"{board.out / 'index.html'}")
    return 0


def split_cmd(args: argparse.Namespace) -> int:
    scenarios = load_scenarios(args.data, args.fmt)
    if not scenarios:
        raise DiffplanError("no closed-loop scenarios in the data")
    results = evaluate(scenarios, PlannerSpec("pdm-closed"), SimConfig(mode="nonreactive"), workers=args.workers)
    ids = hard_split(results, args.per_type)
    rule = (f"per scenario type, the {args.per_type} scenarios with the lowest PDM-Closed non-reactive score "
            "(ties by id)")
    write_split(args.output, ids, rule, [str(p) for p in args.data])
    print(f"wrote {args.output}: {len(ids)} of {len(scenarios)} scenarios")
    return 0


def test_split_cmd(args: argparse.Namespace) -> int:
    from diffplan.evaluation.scenarios import validation_recordings, validation_scenarios

    scenarios = validation_scenarios([], args.dataset)
    held = {s.id for s in spread(scenarios, args.exclude_selection)} if args.exclude_selection else set()
    pool = [s for s in scenarios if s.id not in held]
    chosen = spread(pool, args.max_scenarios) if args.max_scenarios else pool
    if not chosen:
        raise DiffplanError(f"{args.dataset}: no validation scenario left after excluding {len(held)}")
    paths = [str(p) for _, p in validation_recordings(args.dataset)]
    rule = (f"closed-loop scenarios of the validation recordings of {args.dataset}"
            + (f", without the {len(held)} of closed-loop model selection" if held else "")
            + (f", at most {args.max_scenarios} spread over sources and types" if args.max_scenarios else ""))
    write_split(args.output, sorted(s.id for s in chosen), rule, paths)
    counts = Counter(s.metadata.source for s in chosen)
    print(f"wrote {args.output}: {len(chosen)} of {len(scenarios)} validation scenarios "
          f"({', '.join(f'{k} {v}' for k, v in sorted(counts.items()))})")
    print("evaluate with: --split", args.output, "--data", " ".join(paths) if paths else "<the dataset roots>")
    return 0


def compare_cmd(args: argparse.Namespace) -> int:
    from rich.table import Table

    from diffplan.evaluation.compare import Row, as_dict, compare, read_seeds

    runs = [read_seeds(group.split(",")) for group in args.runs]
    labels = list(args.labels or [])
    if labels and len(labels) != len(runs):
        raise DiffplanError(f"--labels: {len(labels)} labels for {len(runs)} runs")
    if labels:
        from dataclasses import replace

        runs = [replace(r, label=label) for r, label in zip(runs, labels, strict=True)]
    rows = compare(runs, allow_mixed_modes=args.allow_mixed_modes, paired_seeds=args.paired_seeds)
    ref = rows[0]
    console = wide_console()
    table = Table(title=f"paired against {ref.run.name} ({ref.run.mode}, {ref.common.n} scenarios): "
                        "B - A per scenario, 95 % paired bootstrap CI")
    seeded = any(r.run.seed_scores for r in rows)
    over = "over seeds" + (" (paired)" if args.paired_seeds else "") + " and scenarios [95 % CI]"
    for col in ("planner", "mode", "n common", "score [95 % CI]", *(("seeds: mean ± std",) if seeded else ()),
                "reference on them", "difference [95 % CI]", *((over,) if seeded else ()), "better / worse / same", ""):
        table.add_column(col, justify="left" if col in ("planner", "mode", "") else "right")

    def seeds(row: Row) -> tuple[str, ...]:
        return (row.run.seeds_text,) if seeded else ()

    def over_seeds(row: Row) -> tuple[str, ...]:
        if not seeded:
            return ()
        i = row.over_seeds
        return ("-",) if i is None else (f"{i}" + (" *" if i.excludes_zero else ""),)

    table.add_row(ref.run.name, ref.run.mode, str(ref.common.n), str(ref.common), *seeds(ref), "-", "-",
                  *over_seeds(ref), "-", "reference")
    for row in rows[1:]:
        assert row.paired is not None
        pc = row.paired
        verdict = ("better" if pc.difference.low > 0 else "worse") if pc.significant else "no significant difference"
        table.add_row(row.run.name, row.run.mode, str(pc.difference.n), str(row.common), *seeds(row),
                      str(row.reference), str(pc.difference), *over_seeds(row), f"{pc.better} / {pc.worse} / {pc.same}",
                      verdict)
        if pc.only_a or pc.only_b:
            console.print(f"{row.run.name}: {len(pc.only_a)} scenarios only in the reference, {len(pc.only_b)} only "
                          "in this run (left out of the comparison)", markup=False, highlight=False)
    console.print(table)
    if seeded:
        console.print("* the interval over seeds and scenarios excludes 0: the difference holds beyond the seeds' "
                      "spread", markup=False, highlight=False)
    if args.output:
        from diffplan.evaluation.report import write_summary

        write_summary(args.output, as_dict(rows, paired_seeds=args.paired_seeds))
        console.print(f"comparison: {args.output}")
    return 0
