"""``diffplan data inspect | render | generate-sumo``."""

from __future__ import annotations

import argparse
import re
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

from rich.markup import escape
from rich.table import Table
from tqdm import tqdm

from diffplan.errors import DataError
from diffplan.evaluation.report import wide_console
from diffplan.scenario.datatypes import AgentType, Scenario
from diffplan.scenario.extraction import SCENARIO_TYPES, count_types, extract_scenarios
from diffplan.scenario.loaders import find_recordings, get_loader

if TYPE_CHECKING:
    from diffplan.scenario.sumo_corpus import Job, Outcome


def _logs(path: Path, fmt: str | None, skip_bad: bool = False,
          skipped: list[str] | None = None) -> Iterator[tuple[str, Scenario]]:
    """(format, log) for every recording under ``path``, loaded one at a time (a dataset root may
    hold more logs than fit in memory). With ``skip_bad``, a recording that does not load is left
    out and its one-line error appended to ``skipped``."""
    recordings = find_recordings(path, fmt)
    for name, rec in tqdm(recordings, desc="loading", unit="rec", disable=len(recordings) < 3, leave=False):
        try:
            log = get_loader(name).load_recording(rec)
        except DataError as exc:
            if not skip_bad:
                raise
            if skipped is not None:
                skipped.append(str(exc))
            continue
        yield name, log


_CONTROL = re.compile(r"[\x00-\x1f\x7f-\x9f]")


def printable(text: str) -> str:
    """Text from a file, safe to print in a rich table: C0/C1 control characters (ESC included, which
    would drive the terminal) shown as ``\\xNN`` escapes, rich markup escaped."""
    return escape(_CONTROL.sub(lambda m: f"\\x{ord(m.group()):02x}", text))


def inspect_cmd(args: argparse.Namespace) -> int:
    console = wide_console()
    skipped: list[str] = []
    logs = _logs(args.path, args.fmt, args.skip_bad, skipped)
    table = Table(title=f"diffplan data inspect {args.path}")
    for col in ("source", "log", "steps", "duration s", "rate Hz", "vehicles", "peds", "cyclists",
                "static", "ego", "lanes", "lit lanes", "scenarios"):
        table.add_column(col, justify="right" if col not in ("source", "log", "ego") else "left")
    all_scenarios: list[Scenario] = []
    for _, log in logs:
        counts = Counter(int(t) for t in log.tracks.types)
        dt = float(log.timestamps[1] - log.timestamps[0]) if log.num_steps > 1 else float("nan")
        scenarios = extract_scenarios(log)
        all_scenarios += scenarios
        table.add_row(printable(log.metadata.source), printable(log.id), str(log.num_steps),
                      f"{log.timestamps[-1] - log.timestamps[0]:.1f}", f"{1 / dt:.0f}",
                      *(str(counts.get(int(t), 0)) for t in AgentType),
                      printable(log.ego_id or "-"), str(len(log.map.lanes)), str(len(log.traffic_lights.lane_ids)),
                      str(len(scenarios)))
    console.print(table)
    types = Table(title="closed-loop scenarios (2 s history + 15 s) per type")
    types.add_column("type")
    types.add_column("count", justify="right")
    for t, n in count_types(all_scenarios).items():
        types.add_row(t, str(n))
    types.add_row("[b]total[/b]", f"[b]{len(all_scenarios)}[/b]")
    console.print(types)
    for why in skipped:
        console.print(f"[yellow]skipped[/yellow] {printable(why)}")
    return 0


def render_cmd(args: argparse.Namespace) -> int:
    from diffplan.viz.bev import render_scenario, save_figure

    target: Scenario | None = None
    for _, log in _logs(args.path, args.fmt, args.skip_bad):
        if args.scenario in (log.id, log.metadata.recording):
            target = log
            break
        for scn in extract_scenarios(log):
            if scn.id == args.scenario:
                target = scn
                break
        if target is not None:
            break
    if target is None:
        raise DataError(args.path, "--scenario", args.scenario,
                        "no such scenario or recording (list them with `diffplan data inspect`)")
    step = target.current_step if args.step is None else args.step
    if not 0 <= step < target.num_steps:
        raise DataError(args.path, "--step", step, f"outside [0, {target.num_steps})")
    save_figure(render_scenario(target, step), args.output)
    print(f"wrote {args.output}")
    return 0


def _sumo_jobs(args: argparse.Namespace) -> tuple[list[Job], str | None]:
    """The jobs the arguments ask for, and the benchmark they make up (if one was named)."""
    from diffplan.scenario import sumo_corpus, sumo_gen

    if args.benchmark is not None:
        given = [flag for flag, v in (("--network", args.network), ("--seed", args.seed), ("--seeds", args.seeds),
                                      ("--minutes", args.minutes)) if v is not None]
        if given:
            raise DataError("-", given[0], getattr(args, given[0].lstrip("-")),
                            f"--benchmark {args.benchmark} fixes networks, seeds and minutes")
        return sumo_corpus.BENCHMARKS[args.benchmark].jobs(), args.benchmark
    if args.seed is not None and args.seeds is not None:
        raise DataError("-", "--seed", args.seed, "give --seed or --seeds, not both")
    seeds = sumo_corpus.parse_seeds(args.seeds if args.seeds is not None else [args.seed or 0])
    networks = sumo_corpus.parse_networks(args.network or [sumo_gen.DEFAULT_NETWORK])
    return sumo_corpus.make_jobs(networks, seeds, 2.0 if args.minutes is None else args.minutes), None


def _summary(outcomes: list[Outcome], wall_s: float) -> Table:
    """Per network: recordings complete / asked, newly generated, agents, lights, logged minutes and
    the generation speed (wall seconds of one process per simulated minute, warm-up included)."""
    table = Table(title=f"SUMO recordings ({wall_s:.0f} s wall)")
    cols = ("network", "recordings", "new", "agents", "vehicles", "peds", "lights", "lit lanes", "minutes",
            "teleports", "s / sim min")
    for col in cols:
        table.add_column(col, justify="left" if col == "network" else "right")
    by_net: dict[str, list[Outcome]] = {}
    for o in outcomes:
        by_net.setdefault(o.job.network, []).append(o)

    def row(name: str, group: list[Outcome], lights: str) -> list[str]:
        ok = [o for o in group if o.error is None]
        total = lambda key: sum(int(o.info.get(key, 0)) for o in ok)  # noqa: E731
        new = [o for o in ok if not o.skipped]
        simulated = sum(o.job.minutes + o.job.warmup_s / 60.0 for o in new)
        speed = f"{sum(o.wall_s for o in new) / simulated:.2f}" if simulated else "-"
        return [name, f"{len(ok)}/{len(group)}", str(len(new)), str(total("agents")),
                str(total("agents") - total("pedestrians")), str(total("pedestrians")), lights,
                str(total("light_lanes")), f"{sum(o.job.minutes for o in ok):g}", str(total("teleports")), speed]

    for name, group in by_net.items():
        lights = sorted({int(o.info["traffic_lights"]) for o in group if "traffic_lights" in o.info})
        table.add_row(*row(name, group, "/".join(map(str, lights)) or "-"))
    table.add_row(*(f"[b]{c}[/b]" for c in row("total", list(outcomes), "")))
    return table


def generate_sumo_cmd(args: argparse.Namespace) -> int:
    import json
    import time

    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from diffplan.scenario import sumo_corpus, sumo_gen

    if args.list_networks:
        for name, desc in sumo_gen.list_networks() + sumo_gen.list_generated():
            print(f"{name:20s} {desc}")
        for bench in sumo_corpus.BENCHMARKS.values():
            print(f"--benchmark {bench.name:8s} {len(bench.networks)} networks x {len(bench.seeds)} seeds x "
                  f"{bench.minutes:g} min: {bench.description}")
        return 0
    if args.output is None:
        raise DataError("-", "--output", None, "generate-sumo needs -o DIR")
    jobs, benchmark = _sumo_jobs(args)
    out: Path = args.output
    out.mkdir(parents=True, exist_ok=True)
    if benchmark is not None:
        bench = sumo_corpus.BENCHMARKS[benchmark]
        (out / "benchmark.json").write_text(json.dumps(
            {"benchmark": bench.name, "description": bench.description, "networks": list(bench.networks),
             "seeds": list(bench.seeds), "minutes": bench.minutes, "warmup_s": bench.warmup_s,
             "recordings": [j.name for j in jobs], "rule": f"seeds and generated layouts >= "
             f"{sumo_corpus.TEST_BASE} are test data, all else training data"}, indent=2) + "\n")
    console = wide_console()
    t0 = time.perf_counter()
    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  TextColumn("{task.fields[last]}"), console=console, disable=args.no_progress) as bar:
        task = bar.add_task("generating", total=len(jobs), last="")

        def advance(o: Outcome) -> None:
            state = "failed" if o.error else "complete, kept" if o.skipped else f"{o.wall_s:.1f} s"
            bar.update(task, advance=1, last=f"{o.job.name} ({state})")

        outcomes = sumo_corpus.run_jobs(jobs, out, workers=args.workers, on_done=advance)
    console.print(_summary(outcomes, time.perf_counter() - t0))
    new = sum(not o.skipped and o.error is None for o in outcomes)
    print(f"{len(outcomes)} recordings in {out} ({new} generated, {sum(o.skipped for o in outcomes)} already complete)")
    sumo_corpus.raise_failures(outcomes)
    return 0


__all__ = ["SCENARIO_TYPES", "generate_sumo_cmd", "inspect_cmd", "render_cmd"]
