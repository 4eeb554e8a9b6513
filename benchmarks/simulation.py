"""Closed-loop simulation benchmark: log replay, IDM and PDM-Closed side by side on the same scenarios.

    python benchmarks/simulation.py [--quick] [--data PATH ...]

Measures simulated seconds per wall second on one core for each planner (non-reactive and
reactive), the planning time per step of IDM and PDM-Closed side by side on the same scenarios
(p50/p99; tuplan_garage reports ~91 ms for PDM-Closed on its hardware, our target is < 30 ms p50
here), and the scaling of ``evaluate`` with ``--workers``.
Scenarios: SUMO traffic generated into a temporary folder (the embedded default), plus
``../shared/data`` when present. The last line is ``RESULT {json}``.
"""

from __future__ import annotations

import os

# one core per process: BLAS threads would otherwise compete with the simulator loop
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from rich.console import Console  # noqa: E402
from rich.table import Table  # noqa: E402

from diffplan.evaluation.planners import PlannerSpec, build_planner  # noqa: E402
from diffplan.evaluation.runner import evaluate  # noqa: E402
from diffplan.evaluation.scenarios import load_scenarios  # noqa: E402
from diffplan.planning.interface import Planner, PlannerInput, Trajectory  # noqa: E402
from diffplan.scenario import sumo_gen  # noqa: E402
from diffplan.sim.datatypes import Mode  # noqa: E402
from diffplan.sim.simulator import SimConfig, run_scenario  # noqa: E402

DEFAULT_DATA = Path(os.environ.get("DIFFPLAN_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
PLANNERS = ("log-replay", "idm", "pdm-closed")
PDM_TARGET_P50_MS = 30.0


def with_cpu_clock(planner: Planner, out: list[float]) -> Planner:
    """The planner with its ``compute_trajectory`` also timed in process CPU time (ms, into
    ``out``): on a shared machine the wall-clock step time mostly measures the other jobs."""
    compute = planner.compute_trajectory

    def timed(inp: PlannerInput) -> Trajectory:
        t = time.process_time()
        try:
            return compute(inp)
        finally:
            out.append((time.process_time() - t) * 1e3)

    planner.compute_trajectory = timed  # type: ignore[method-assign]
    return planner


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true", help="few scenarios, no worker scaling (< 1 minute)")
    ap.add_argument("--data", type=Path, nargs="*", default=None, help="extra data (default: ../shared/data)")
    args = ap.parse_args()
    console = Console(width=140)
    with tempfile.TemporaryDirectory(prefix="diffplan-bench-") as tmp:
        sumo = sumo_gen.generate(sumo_gen.DEFAULT_NETWORK, Path(tmp), minutes=1.0 if args.quick else 2.0, seed=0)
        paths = [sumo]
        extra = args.data if args.data is not None else ([DEFAULT_DATA] if DEFAULT_DATA.is_dir() else [])
        paths += extra
        scenarios = load_scenarios(paths, progress=False)
    n = 3 if args.quick else 12
    rng = np.random.default_rng(0)
    picked = [scenarios[i] for i in sorted(rng.choice(len(scenarios), size=min(n, len(scenarios)), replace=False))]
    table = Table(title=f"closed loop on {len(picked)} scenarios (one core, 15 s each)")
    for col in ("planner", "mode", "sim s / wall s", "step p50 ms", "step p99 ms", "step cpu p50 ms", "failures"):
        table.add_column(col, justify="left" if col in ("planner", "mode") else "right")
    result: dict[str, object] = {"num_scenarios": len(picked)}
    modes: tuple[Mode, ...] = ("nonreactive",) if args.quick else ("nonreactive", "reactive")
    for name in PLANNERS:
        for mode in modes:
            sim_s, wall, steps, failures = 0.0, 0.0, [], 0
            cpu: list[float] = []
            for scn in picked:
                planner = with_cpu_clock(build_planner(PlannerSpec(name), scn), cpu)
                t = time.perf_counter()
                run = run_scenario(scn, planner, SimConfig(mode=mode))
                wall += time.perf_counter() - t
                sim_s += float(run.log.timestamps[-1])
                steps += list(run.planner_ms)
                failures += bool(run.failure)
            ratio = sim_s / wall
            p50, p99 = float(np.percentile(steps, 50)), float(np.percentile(steps, 99))
            cpu50 = float(np.percentile(cpu, 50))
            table.add_row(name, mode, f"{ratio:.2f}", f"{p50:.1f}", f"{p99:.1f}", f"{cpu50:.1f}", str(failures))
            key = name.replace("-", "_")
            result[f"{key}_{mode}_sim_s_per_wall_s"] = round(ratio, 3)
            if mode == "nonreactive":
                result[f"{key}_sim_s_per_wall_s"] = round(ratio, 3)
            if name in ("idm", "pdm-closed") and mode == "nonreactive":
                result[f"{key}_step_p50_ms"] = round(p50, 2)
                result[f"{key}_step_p99_ms"] = round(p99, 2)
                result[f"{key}_step_cpu_p50_ms"] = round(cpu50, 2)
    console.print(table)
    pdm, idm = result["pdm_closed_step_p50_ms"], result["idm_step_p50_ms"]
    assert isinstance(pdm, float) and isinstance(idm, float)
    result["pdm_closed_over_idm_step_p50"] = round(pdm / idm, 2)
    pdm_cpu, idm_cpu = result["pdm_closed_step_cpu_p50_ms"], result["idm_step_cpu_p50_ms"]
    console.print(f"planner step p50 (non-reactive, same scenarios): PDM-Closed {pdm:.1f} ms vs IDM {idm:.1f} ms "
                  f"({pdm / idm:.1f}x); CPU time {pdm_cpu} ms vs {idm_cpu} ms; target PDM-Closed < "
                  f"{PDM_TARGET_P50_MS:.0f} ms: {'met' if pdm < PDM_TARGET_P50_MS else 'NOT met'} "
                  f"(load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores)")
    if not args.quick:
        scale = Table(title="evaluate --workers scaling (PDM-Closed, non-reactive, same scenarios)")
        scale.add_column("workers", justify="right")
        scale.add_column("wall s", justify="right")
        scale.add_column("speed-up", justify="right")
        walls = {}
        for w in (1, 2):
            t = time.perf_counter()
            res = evaluate(picked, PlannerSpec("pdm-closed"), SimConfig(), workers=w, progress=False)
            walls[w] = time.perf_counter() - t
            result[f"pdm_closed_workers{w}_scores"] = [round(r.score, 4) for r in res]
        for w, s in walls.items():
            scale.add_row(str(w), f"{s:.1f}", f"{walls[1] / s:.2f}")
        result["workers2_speedup"] = round(walls[1] / walls[2], 3)
        same = result["pdm_closed_workers1_scores"] == result["pdm_closed_workers2_scores"]
        result["workers_identical_results"] = same
        console.print(scale)
    print("RESULT " + json.dumps(result))


if __name__ == "__main__":
    main()
