"""``diffplan experiment TABLE``: the paper's tables on the real-data benchmark (resumable)."""

from __future__ import annotations

import argparse


def experiment_cmd(args: argparse.Namespace) -> int:
    from diffplan.experiments.runner import run_experiment

    result = run_experiment(args.table, args.data, args.output, seeds=args.seeds if args.seeds is not None else
                            (1 if args.quick else 3), workers=args.workers, quick=args.quick,
                            max_scenarios=args.max_scenarios, ray_address=args.ray_address,
                            progress=not args.no_progress, steps=args.steps)
    print(result.markdown.read_text())
    plots = "".join(f"\nplot: {p}" for p in result.plots)
    print(f"table: {result.markdown}{plots}\n{result.computed} cell-modes computed, {result.reused} reused "
          f"from {result.out / 'results'} ({result.wall_s:.0f} s)")
    return 0
