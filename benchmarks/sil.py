"""Software-in-the-loop benchmark: world and planner nodes as processes over Cyclone DDS, in real time.

    python benchmarks/sil.py [--quick] [--planner pdm-closed] [--data DIR ...] [--out DIR]

Scenarios: SUMO's default data (generated into a temporary folder unless ``--data`` is given:
2 simulated minutes of the default network, 1 with ``--quick``), with
up to two scenarios each from the real data in ../shared/data (nuScenes mini, TAF-BW) when it is
there. The full run takes 10 SUMO scenarios of 15 s (plus the real ones); ``--quick`` takes 3 SUMO
scenarios of 4 s and finishes in under a minute. Scenarios are chosen round robin over scenario
types, in id order (skipping any whose ego box starts inside another agent's), so a run is
repeatable.

Prints the per-scenario and summary tables of ``diffplan.deploy.sil`` (success, collision and
traversal definitions are in its docstring), then exactly one last line ``RESULT {json}``.
``llm_kill_recovered`` is null: the LLM node does not exist yet (issue #7).
Outputs (rollouts, logs, the animation) go to ``--out`` or a temporary folder, never the repository.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import secrets
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

from diffplan.deploy.config import DeployConfig, ScenarioLibrary
from diffplan.deploy.sil import SilRun, run_sil
from diffplan.deploy.world_node import ego_collides
from diffplan.evaluation.planners import PlannerSpec
from diffplan.evaluation.report import wide_console
from diffplan.evaluation.scenarios import load_scenarios
from diffplan.scenario.datatypes import Scenario
from diffplan.sim.simulator import SimConfig, SimWorld

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("DIFFPLAN_DATA", str(REPO.parent / "shared" / "data")))
REAL = ("nuscenes-mini", "tafbw")


def round_robin(scenarios: Sequence[Scenario], n: int) -> list[Scenario]:
    """``n`` scenarios that start clear, one scenario type after another, each type in id order."""
    by_type: dict[str, list[Scenario]] = {}
    for s in sorted(scenarios, key=lambda s: s.id):
        by_type.setdefault(s.metadata.scenario_type, []).append(s)
    out: list[Scenario] = []
    while len(out) < n and any(by_type.values()):
        for t in sorted(by_type):
            while by_type[t] and len(out) < n:
                s = by_type[t].pop(0)
                if clear_at_start(s):
                    out.append(s)
                    break
    return out


def clear_at_start(scn: Scenario) -> bool:
    """Whether the ego box (nuPlan's Pacifica, put on the logged vehicle) touches nobody at t = 0: a
    scenario whose ego starts inside another box would end at the first world step."""
    world = SimWorld(scn, SimConfig(mode="nonreactive"))  # the logged agents at t = 0; cheap to build
    state = world.initial_state()
    return ego_collides(state, world.observe(state), world) is None


def sumo_data(given: Sequence[Path], tmp: Path, minutes: float) -> list[Path]:
    if given:
        return list(given)
    from diffplan.scenario import sumo_gen

    return [sumo_gen.generate(sumo_gen.DEFAULT_NETWORK, tmp / "sumo", minutes=minutes, seed=0)]


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="3 SUMO scenarios of 4 s (under a minute)")
    p.add_argument("--planner", default="pdm-closed")
    p.add_argument("--data", type=Path, nargs="*", default=[], help="SUMO data (default: generate it)")
    p.add_argument("--no-real", action="store_true", help="SUMO data only")
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args(argv)
    console = wide_console()
    tmp = Path(tempfile.mkdtemp(prefix="diffplan-sil-bench-"))
    out = args.out or tmp / "run"
    t0 = time.perf_counter()
    paths = sumo_data(args.data, tmp, minutes=1.0 if args.quick else 2.0)
    chosen = round_robin(load_scenarios(paths, progress=False), 3 if args.quick else 10)
    library = ScenarioLibrary()
    if not args.quick and not args.no_real:
        for name in REAL:
            if (SHARED / name).is_dir():
                real = load_scenarios([SHARED / name], progress=False)
                chosen += round_robin(real, 2)
                paths.append(SHARED / name)
    data = tuple(str(x) for x in paths)
    library.add(data, None, chosen)  # already loaded here: scored without loading again
    seconds = 4.0 if args.quick else 15.0
    cfg = DeployConfig(namespace=f"bench_{secrets.token_hex(4)}")
    run = SilRun(data=data, scenario_ids=tuple(s.id for s in chosen), planner=PlannerSpec(args.planner), out_dir=out,
                 seconds=seconds, deploy=cfg)
    console.print(f"SIL benchmark: {len(chosen)} scenarios x {seconds:g} s, planner {args.planner}, "
                  f"{platform.machine()} {os.cpu_count()} cores, load {os.getloadavg()[0]:.1f}; output {out}")
    report = run_sil(run, library=library, console=console)
    s = report.summary
    keys = ("success_rate", "collision_rate", "at_fault_collision_rate", "mean_traversal_s", "planner_hz",
            "deadline_misses", "planner_ticks", "latency_ms_p50", "latency_ms_p90", "latency_ms_p99", "latency_ms_max",
            "planner_compute_ms_p50", "realtime_factor", "late_world_ticks", "score", "num_scenarios",
            "llm_kill_recovered")
    result = {k: s[k] for k in keys} | {"planner": args.planner, "seconds_per_scenario": seconds,
                                        "launch_failure": s["launch_failure"],
                                        "wall_s": round(time.perf_counter() - t0, 1)}
    console.print(f"llm_kill_recovered: null (the LLM node is absent until issue #7); outputs in {out}")
    sys.stdout.flush()
    print("RESULT " + json.dumps(result))
    return 0 if report.launch.ok else 1


if __name__ == "__main__":
    sys.exit(main())
