"""``diffplan sil``: world, planner (with ``--llm`` also LLM) nodes over Cyclone DDS, then a report."""

from __future__ import annotations

import argparse
import time
from dataclasses import replace
from pathlib import Path

from diffplan.errors import DiffplanError
from diffplan.evaluation.planners import PLANNERS, PlannerSpec, parse_options
from diffplan.evaluation.report import wide_console


def sil_cmd(args: argparse.Namespace) -> int:
    from diffplan.deploy.config import DeployConfig
    from diffplan.deploy.sil import LlmSpec, SilRun, run_sil, unique_namespace

    if args.seconds <= 0:
        raise DiffplanError(f"--seconds must be positive, got {args.seconds}")
    if args.planner not in PLANNERS:
        raise DiffplanError(f"unknown planner {args.planner!r}; known: {', '.join(PLANNERS)}")
    if args.schedule is not None and args.llm is None:
        raise DiffplanError("--schedule needs --llm LLM_RUN")
    deploy = DeployConfig(domain_id=args.domain, namespace=args.namespace or "")
    if args.namespace is None:
        deploy = unique_namespace(deploy)
    out = args.output or Path(f"sil-{time.strftime('%Y%m%d-%H%M%S')}")
    run = SilRun(data=tuple(str(Path(p).resolve()) for p in args.data), scenario_ids=tuple(args.scenario),
                 planner=PlannerSpec(args.planner, args.checkpoint, parse_options(args.option or [])), out_dir=out,
                 fmt=args.fmt, seconds=args.seconds, deploy=deploy, respawn_planner=not args.no_respawn,
                 animate=args.animate, record=args.record,
                 llm=LlmSpec(str(Path(args.llm).resolve()), args.schedule or "adaptive", respawn=not args.no_respawn)
                 if args.llm else None)
    console = wide_console()
    console.print(f"SIL: {len(run.scenario_ids)} scenario(s), planner {run.planner.name}"
                  f"{f', LLM node ({run.llm.schedule})' if run.llm else ''}, "
                  f"topics rt/{deploy.namespace + '/' if deploy.namespace else ''}diffplan/..., output {out}")
    report = run_sil(replace(run, out_dir=Path(out)), console=console)
    console.print(f"summary: {out / 'summary.json'}  report: {out / 'report.txt'}  logs: {out / 'logs'}")
    for path in report.recordings:
        console.print(f"recording: {path} (open it in Foxglove)")
    if report.launch.failure:
        console.print(f"[red]launch failed: {report.launch.failure}[/red]")
        return 1
    return 0
