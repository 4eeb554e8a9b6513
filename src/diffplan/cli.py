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
    p.add_argument("-o", "--output", type=Path, required=True)
    p.add_argument("--network", default=None, help="network name (see --list-networks)")
    p.add_argument("--minutes", type=float, default=2.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--list-networks", action="store_true")
    p.set_defaults(func="diffplan.commands.data:generate_sumo_cmd")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="diffplan", description=__doc__)
    parser.add_argument("--debug", action="store_true", help="show tracebacks for input errors")
    sub = parser.add_subparsers(dest="command", required=True)
    _data_parser(sub)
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
