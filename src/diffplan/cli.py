"""The ``diffplan`` command line: a thin layer of argument parsing over the library."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from diffplan.errors import DiffplanError


def _data_parser(sub: argparse._SubParsersAction) -> None:
    data = sub.add_parser("data", help="inspect, render and generate driving data")
    dsub = data.add_subparsers(dest="data_cmd", required=True)
    fmt_help = "override source detection (tafbw, nuscenes, av2-forecasting, av2-sensor, sumo)"

    p = dsub.add_parser("inspect", help="summarise a dataset root, recording or file")
    p.add_argument("path", type=Path)
    p.add_argument("--format", dest="fmt", help=fmt_help)
    p.set_defaults(func="diffplan.commands.data:inspect_cmd")

    p = dsub.add_parser("render", help="bird's-eye view of a scenario (or of a whole log) as PNG")
    p.add_argument("path", type=Path)
    p.add_argument("--scenario", required=True, help="scenario id from `data inspect --list`, or a recording name")
    p.add_argument("-o", "--output", type=Path, required=True)
    p.add_argument("--step", type=int, default=None, help="time step to draw (default: the current step)")
    p.add_argument("--format", dest="fmt", help=fmt_help)
    p.set_defaults(func="diffplan.commands.data:render_cmd")

    p = dsub.add_parser("generate-sumo", help="generate the embedded default data with Eclipse SUMO")
    p.add_argument("-o", "--output", type=Path, help="output folder (required unless --list-networks)")
    p.add_argument("--network", default=None, help="network name (see --list-networks)")
    p.add_argument("--minutes", type=float, default=2.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--list-networks", action="store_true")
    p.set_defaults(func="diffplan.commands.data:generate_sumo_cmd")


def _evaluate_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("evaluate", help="closed-loop evaluation with nuPlan's metrics and score")
    p.add_argument("--planner", required=True, help="log-replay, idm, pdm-closed, learned, remote")
    p.add_argument("--data", type=Path, nargs="+", required=True, help="dataset roots, recordings or files")
    p.add_argument("--mode", choices=("nonreactive", "reactive"), default="nonreactive")
    p.add_argument("--split", type=Path, help="a split file (e.g. from `diffplan split hard`)")
    p.add_argument("--workers", type=int, default=1, help="> 1 runs scenarios in parallel on a local Ray")
    p.add_argument("--ray-address", default=None, help="join an existing Ray cluster instead")
    p.add_argument("--checkpoint", default=None, help="run directory or checkpoint of a learned planner")
    p.add_argument("--option", action="append", help="planner option KEY=VALUE (repeatable)")
    p.add_argument("--controller", choices=("lqr", "perfect"), default="lqr")
    p.add_argument("--types", nargs="+", help="only these scenario types")
    p.add_argument("--max-scenarios", type=int, default=0)
    p.add_argument("--animate", type=int, default=3, help="write rollout GIFs of the N worst scenarios")
    p.add_argument("--animate-ids", nargs="+", help="also animate these scenario ids")
    p.add_argument("--format", dest="fmt")
    p.add_argument("-o", "--output", type=Path, required=True)
    p.set_defaults(func="diffplan.commands.evaluate:evaluate_cmd")

    s = sub.add_parser("split", help="benchmark splits").add_subparsers(dest="split_cmd", required=True)
    p = s.add_parser("hard", help="our Hard20: the lowest PDM-Closed scores per scenario type")
    p.add_argument("--data", type=Path, nargs="+", required=True)
    p.add_argument("--per-type", type=int, default=20)
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--format", dest="fmt")
    p.add_argument("-o", "--output", type=Path, required=True)
    p.set_defaults(func="diffplan.commands.evaluate:split_cmd")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="diffplan", description=__doc__)
    parser.add_argument("--debug", action="store_true", help="show tracebacks for input errors")
    sub = parser.add_subparsers(dest="command", required=True)
    _data_parser(sub)
    _evaluate_parser(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    module_name, func_name = args.func.split(":")
    import importlib

    func = getattr(importlib.import_module(module_name), func_name)
    try:
        return int(func(args) or 0)
    except DiffplanError as exc:
        if args.debug:
            raise
        print(f"diffplan: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("diffplan: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
