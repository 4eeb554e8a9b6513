"""``diffplan data inspect | render | generate-sumo``."""

from __future__ import annotations

import argparse
from collections import Counter
from pathlib import Path

from rich.table import Table

from diffplan.errors import DataError
from diffplan.evaluation.report import wide_console
from diffplan.scenario.datatypes import AgentType, Scenario
from diffplan.scenario.extraction import SCENARIO_TYPES, count_types, extract_scenarios
from diffplan.scenario.loaders import find_recordings, get_loader


def _logs(path: Path, fmt: str | None) -> list[tuple[str, Scenario]]:
    return [(name, get_loader(name).load_recording(rec)) for name, rec in find_recordings(path, fmt)]


def inspect_cmd(args: argparse.Namespace) -> int:
    console = wide_console()
    logs = _logs(args.path, args.fmt)
    table = Table(title=f"diffplan data inspect {args.path}")
    for col in ("source", "recording", "steps", "duration s", "rate Hz", "vehicles", "peds", "cyclists",
                "static", "ego", "lanes", "lit lanes", "scenarios"):
        table.add_column(col, justify="right" if col not in ("source", "recording", "ego") else "left")
    all_scenarios: list[Scenario] = []
    for name, log in logs:
        counts = Counter(int(t) for t in log.tracks.types)
        dt = float(log.timestamps[1] - log.timestamps[0]) if log.num_steps > 1 else float("nan")
        scenarios = extract_scenarios(log)
        all_scenarios += scenarios
        table.add_row(name, log.metadata.recording, str(log.num_steps),
                      f"{log.timestamps[-1] - log.timestamps[0]:.1f}", f"{1 / dt:.0f}",
                      *(str(counts.get(int(t), 0)) for t in AgentType),
                      log.ego_id or "-", str(len(log.map.lanes)), str(len(log.traffic_lights.lane_ids)),
                      str(len(scenarios)))
    console.print(table)
    types = Table(title="closed-loop scenarios (2 s history + 15 s) per type")
    types.add_column("type")
    types.add_column("count", justify="right")
    for t, n in count_types(all_scenarios).items():
        types.add_row(t, str(n))
    types.add_row("[b]total[/b]", f"[b]{len(all_scenarios)}[/b]")
    console.print(types)
    return 0


def render_cmd(args: argparse.Namespace) -> int:
    from diffplan.viz.bev import render_scenario, save_figure

    logs = _logs(args.path, args.fmt)
    target: Scenario | None = None
    for _, log in logs:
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


def generate_sumo_cmd(args: argparse.Namespace) -> int:
    from diffplan.scenario import sumo_gen

    if args.list_networks:
        for name, desc in sumo_gen.list_networks():
            print(f"{name:20s} {desc}")
        return 0
    if args.output is None:
        raise DataError("-", "--output", None, "generate-sumo needs -o DIR")
    network = args.network or sumo_gen.DEFAULT_NETWORK
    out = sumo_gen.generate(network, args.output, minutes=args.minutes, seed=args.seed)
    print(f"wrote {out}")
    return 0


__all__ = ["SCENARIO_TYPES", "generate_sumo_cmd", "inspect_cmd", "render_cmd"]
