"""Trajectory refinement: ours (banded LM) vs Theseus 0.2.3's LevenbergMarquardt, side by side.

Usage: OPENBLAS_NUM_THREADS=1 python benchmarks/trajopt.py [--quick] [--threads N]

Both solve the same real-data problems (Argoverse 2 sample, tests/model/optimizer_scenes.py)
with the paper's LM options and unrolled backward; the Theseus objective is the independent
reference of tests/model/test_theseus_agreement.py (AutoDiffCostFunctions, dense Cholesky).
Timings are float32, median of a few repeats after one warm-up, on one machine in one run, as
wall-clock and as process CPU time (the latter is robust to other jobs on a shared machine):
"fwd" is the forward pass with autograd recording, "fwd+bwd" adds the backward of a loss on
the solution (both timed within the same calls); ``b1_refine_ms`` is our batch-1 inference
refinement (no autograd: the float64 fast path of ``optimizer/fast.py``, numba kernels),
``b1_refine_torch_ms`` the same refinement on the torch path. Our linear solve on the CPU
(``linear_solver="auto"``) is the numba banded Cholesky that advances all scenes together
(``optimizer/band_kernels.py``); the inference table also times LAPACK's banded Cholesky and the
torch block-banded and dense solves. BLAS runs on one thread (``OPENBLAS_NUM_THREADS`` defaults to 1
here, set before numpy loads). Solution and
gradient differences are measured in float64 (in float32 the late LM steps are too badly
conditioned, ~1e9, to compare trajectories to better than centimetres). The full run times
Theseus at batch 1 and 128; ``--quick`` (under a minute) only at batch 4 with one repeat (the
b128 speed-up keys then hold the speed-up at batch 4, see ``speedup_batch``). The last line is ``RESULT {json}``.
"""

from __future__ import annotations

import os

# one BLAS thread (LAPACK's banded solve is sequential anyway); must be set before numpy loads
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import dataclasses
import json
import statistics
import sys
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from tests.model.optimizer_scenes import build_scenes  # noqa: E402

from diffplan.model.optimizer import (  # noqa: E402
    GROUP_NAMES,
    CostWeights,
    LMConfig,
    RefinementProblem,
    TrajectoryRefiner,
)

with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    from tests.model.test_theseus_agreement import (
        build_theseus_layer,
        loss_on,
        random_weights,
        theseus_solve,
    )

ALL_ON = (True,) * len(GROUP_NAMES)


def subset(problem: RefinementProblem, n: int) -> RefinementProblem:
    return dataclasses.replace(problem, **{f.name: getattr(problem, f.name)[:n] for f in dataclasses.fields(problem)
                                           if isinstance(getattr(problem, f.name), torch.Tensor)})


def median_ms(fn: Callable[[], Any], repeats: int) -> tuple[float, float]:
    """Median (wall, process CPU) milliseconds of ``repeats`` calls after one warm-up."""
    fn()
    wall, cpu = [], []
    for _ in range(repeats):
        start, start_cpu = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - start)
        cpu.append(time.process_time() - start_cpu)
    return 1000.0 * statistics.median(wall), 1000.0 * statistics.median(cpu)


Times = tuple[float, float, float, float]  # fwd wall, fwd CPU, fwd+bwd wall, fwd+bwd CPU (ms)


def fwd_bwd_ms(forward: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], problem: RefinementProblem,
               expert: torch.Tensor, weights: torch.Tensor, repeats: int) -> Times:
    """Medians over ``repeats`` calls after one warm-up of the forward pass (autograd recording)
    and of forward + backward of a loss on the solution, both timed within the same call."""
    samples: list[Times] = []
    for _ in range(repeats + 1):
        init = problem.init.clone().requires_grad_(True)
        w = weights.clone().requires_grad_(True)
        start, start_cpu = time.perf_counter(), time.process_time()
        solution = forward(init, w)
        mid, mid_cpu = time.perf_counter(), time.process_time()
        loss_on(solution, expert).backward()
        end, end_cpu = time.perf_counter(), time.process_time()
        samples.append((mid - start, mid_cpu - start_cpu, end - start, end_cpu - start_cpu))
    return tuple(1000.0 * statistics.median(s[k] for s in samples[1:]) for k in range(4))  # type: ignore[return-value]


def ours_forward(problem: RefinementProblem, lm: LMConfig) -> Callable[[torch.Tensor, torch.Tensor], torch.Tensor]:
    refiner = TrajectoryRefiner(lm_config=lm)
    return lambda init, w: refiner(problem.with_init(init), CostWeights(w, ALL_ON)).trajectory


def theseus_forward(problem: RefinementProblem, lm: LMConfig) -> Callable[[torch.Tensor, torch.Tensor], torch.Tensor]:
    layer, aux = build_theseus_layer(problem, lm)
    return lambda init, w: theseus_solve(layer, aux, init, w, lm)


def inference_ms(problem: RefinementProblem, weights: torch.Tensor, lm: LMConfig, repeats: int,
                 fast_path: bool = True) -> tuple[float, float]:
    refiner = TrajectoryRefiner(lm_config=lm, fast_path=fast_path)
    cw = CostWeights(weights, ALL_ON)

    def run() -> None:
        with torch.no_grad():
            refiner(problem, cw)

    return median_ms(run, repeats)


def agreement(problem: RefinementProblem, expert: torch.Tensor, weights: torch.Tensor,
              lm: LMConfig) -> tuple[float, float]:
    """(max |solution diff|, max relative gradient diff) in float64."""
    p64, e64, w64 = problem.to(torch.float64), expert.double(), weights.double()
    outs = []
    for solver in ("ours", "theseus"):
        init = p64.init.clone().requires_grad_(True)
        w = w64.clone().requires_grad_(True)
        if solver == "ours":
            solution = TrajectoryRefiner(lm_config=lm)(p64.with_init(init), CostWeights(w, ALL_ON)).trajectory
        else:
            layer, aux = build_theseus_layer(p64, lm)
            solution = theseus_solve(layer, aux, init, w, lm)
        loss_on(solution, e64).backward()
        assert init.grad is not None and w.grad is not None
        outs.append((solution.detach(), init.grad, w.grad))
    (s_o, gi_o, gw_o), (s_t, gi_t, gw_t) = outs
    rel = max(float((gi_o - gi_t).abs().max() / gi_t.abs().max()), float((gw_o - gw_t).abs().max() / gw_t.abs().max()))
    return float((s_o - s_t).abs().max()), rel


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="under a minute: one repeat, batch 4 only")
    parser.add_argument("--threads", type=int, default=torch.get_num_threads(), help="torch intra-op threads")
    default_data = Path(os.environ.get("DIFFPLAN_DATA", REPO.parent / "shared" / "data"))
    parser.add_argument("--data", type=Path, default=default_data, help="the shared data folder")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    repeats = 1 if args.quick else 5
    th_repeats = 1 if args.quick else 3
    big, th_big = (4, 4) if args.quick else (128, 128)

    scenes = build_scenes(args.data, current_steps=(10, 15, 20, 25, 29), seeds=tuple(range(26)), dtype=torch.float32)
    problem, expert = subset(scenes.problem, big), scenes.expert[:big]
    weights = random_weights(big, seed=0, dtype=torch.float32)
    lm = LMConfig()
    rows: list[tuple[str, int, tuple[float, float], tuple[float, float]]] = []
    raw: dict[str, float] = {}

    # our linear solver per batch size: where is the dense Cholesky faster?
    print(f"threads={args.threads}  problems: {big} real scenes (AV2 sample, 5 current steps x noise seeds), "
          f"T=80, P={problem.ref_xy.shape[1]}, N={problem.num_agents}")
    print(f"OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS')}")
    print("\nour inference time by linear solver, wall / CPU ms (no autograd; torch path, also at B=1)")
    for b in (1, 4) if args.quick else (1, 4, 16, 128):
        p, w = subset(problem, b), weights[:b]
        nan = (float("nan"), float("nan"))
        times = {solver: inference_ms(p, w, dataclasses.replace(lm, linear_solver=solver), repeats, fast_path=False)
                 if solver != "dense" or b <= 16 else nan for solver in ("lanes", "lapack", "banded", "dense")}
        print(f"  B={b:4d}  " + "   ".join(f"{k} {v[0]:8.1f} / {v[1]:8.1f}" for k, v in times.items()))
        for solver, (wall, _) in times.items():
            raw[f"ours_b{b}_infer_{solver}_ms"] = wall
    one, w1 = subset(problem, 1), weights[:1]
    raw["b1_refine_ms"], raw["b1_refine_cpu_ms"] = inference_ms(one, w1, lm, repeats * 10)
    raw["b1_refine_torch_ms"], raw["b1_refine_torch_cpu_ms"] = inference_ms(one, w1, lm, repeats * 2, fast_path=False)

    for b in sorted({1, th_big, big} - ({1} if args.quick else set())):
        p, e, w = subset(problem, b), expert[:b], weights[:b]
        for name, forward, reps in (("ours", ours_forward, repeats), ("theseus", theseus_forward, th_repeats)):
            if name == "theseus" and b not in (1, th_big):
                continue
            timed = fwd_bwd_ms(forward(p, lm), p, e, w, reps)
            fwd, fwd_bwd = (timed[0], timed[1]), (timed[2], timed[3])
            rows.append((name, b, fwd, fwd_bwd))
            raw[f"{name}_b{b}_fwd_ms"], raw[f"{name}_b{b}_fwd_cpu_ms"] = fwd
            raw[f"{name}_b{b}_fwd_bwd_ms"], raw[f"{name}_b{b}_fwd_bwd_cpu_ms"] = fwd_bwd
            print(f"  timed {name} B={b}: fwd {fwd[0]:.1f} ms, fwd+bwd {fwd_bwd[0]:.1f} ms", flush=True)

    diff_batch = 4 if args.quick else 32
    sol_diff, grad_diff = agreement(subset(problem, diff_batch), expert[:diff_batch], weights[:diff_batch], lm)

    print("\n| solver  | batch | fwd wall (ms) | fwd+bwd wall (ms) | fwd CPU (ms) | fwd+bwd CPU (ms) |")
    print("|---------|------:|--------------:|------------------:|-------------:|-----------------:|")
    for name, b, fwd, fwd_bwd in rows:
        print(f"| {name:7s} | {b:5d} | {fwd[0]:13.1f} | {fwd_bwd[0]:17.1f} | {fwd[1]:12.1f} | {fwd_bwd[1]:16.1f} |")
    speed_fwd = raw[f"theseus_b{th_big}_fwd_ms"] / raw[f"ours_b{th_big}_fwd_ms"]
    speed_fb = raw[f"theseus_b{th_big}_fwd_bwd_ms"] / raw[f"ours_b{th_big}_fwd_bwd_ms"]
    speed_fwd_cpu = raw[f"theseus_b{th_big}_fwd_cpu_ms"] / raw[f"ours_b{th_big}_fwd_cpu_ms"]
    speed_fb_cpu = raw[f"theseus_b{th_big}_fwd_bwd_cpu_ms"] / raw[f"ours_b{th_big}_fwd_bwd_cpu_ms"]
    print(f"\nspeed-up vs Theseus at B={th_big}: fwd {speed_fwd:.1f}x, fwd+bwd {speed_fb:.1f}x (wall); "
          f"fwd {speed_fwd_cpu:.1f}x, fwd+bwd {speed_fb_cpu:.1f}x (CPU time)")
    if "theseus_b1_fwd_ms" in raw:
        print(f"speed-up vs Theseus at B=1: fwd {raw['theseus_b1_fwd_ms'] / raw['ours_b1_fwd_ms']:.1f}x, "
              f"fwd+bwd {raw['theseus_b1_fwd_bwd_ms'] / raw['ours_b1_fwd_bwd_ms']:.1f}x")
    print(f"batch-1 refinement (inference): fast path {raw['b1_refine_ms']:.2f} ms wall, "
          f"{raw['b1_refine_cpu_ms']:.2f} ms CPU; torch path {raw['b1_refine_torch_ms']:.1f} ms wall, "
          f"{raw['b1_refine_torch_cpu_ms']:.1f} ms CPU")
    print(f"agreement (float64, B={diff_batch}): max |solution diff| {sol_diff:.2e} m, "
          f"max relative gradient diff {grad_diff:.2e}")
    result = {
        "speedup_vs_theseus_b128_fwd_bwd": round(speed_fb, 2),
        "speedup_vs_theseus_b128_fwd": round(speed_fwd, 2),
        "speedup_vs_theseus_b128_fwd_bwd_cpu": round(speed_fb_cpu, 2),
        "speedup_vs_theseus_b128_fwd_cpu": round(speed_fwd_cpu, 2),
        "speedup_batch": th_big,
        "max_abs_solution_diff": sol_diff,
        "max_rel_grad_diff": grad_diff,
        "agreement_batch": diff_batch,
        "threads": args.threads,
        "quick": args.quick,
        "openblas_threads": os.environ.get("OPENBLAS_NUM_THREADS"),
        **{k: round(v, 2) for k, v in raw.items()},
    }
    print("RESULT " + json.dumps(result))


if __name__ == "__main__":
    main()
