"""Planner benchmark: every learned preset side by side (PLUTO-style tiny and paper, PlanTF,
Diffusion Planner and UrbanDriver at tiny and paper size): parameters, training throughput, training
time to a budget, closed-loop step latency (Diffusion Planner's: its DPM-Solver++ sampling,
``diffusion_steps`` + 1 DiT calls per step; UrbanDriver's training step: its closed-loop unroll,
``urbandriver_unroll`` + 1 policy calls).

    python benchmarks/planner.py [--quick] [--run RUN_DIR] [--budget-samples N]

On a SUMO scenario generated on the fly (the embedded default data): training samples/s
(forward + losses + backward + AdamW step on real features, batch 16), the hours the standard
budget's samples would take at that rate (a projection, not a measured run), the learned planner's
step latency in the closed loop at batch 1 (simulation-entry features + model + conversion; no
optimizer, no LLM), p50/p99, and parameter counts. Untrained weights unless ``--run`` gives a
trained tiny run (latency does not depend on the weights' values except through subnormals, which
the planner flushes). Prints a table, then one line ``RESULT {json}`` (keys ``<preset>_...`` with
``-`` written ``_``).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from numpy.typing import NDArray

from diffplan.evaluation.scenarios import load_scenarios
from diffplan.features.batch import collate
from diffplan.features.builder import features_from_scenario
from diffplan.model.config import preset
from diffplan.model.losses import compute_losses
from diffplan.model.planner_model import PlannerModel, count_parameters
from diffplan.planning.learned import LearnedPlanner
from diffplan.scenario import sumo_gen
from diffplan.scenario.datatypes import Scenario
from diffplan.sim.simulator import SimConfig, run_scenario
from diffplan.training.module import parameter_groups

#: the learned planner presets, in the order they are reported
PRESET_NAMES = ("tiny", "paper", "plantf-tiny", "plantf", "diffusion-tiny", "diffusion", "urbandriver-tiny",
                "urbandriver")
#: the standard training budget in samples seen: 5 epochs of the full real training split's 38,065
#: samples (training.module.TRAIN_PRESETS["standard"])
STANDARD_BUDGET_SAMPLES = 5 * 38_065


def _key(name: str) -> str:
    """A preset name as a RESULT key prefix."""
    return name.replace("-", "_")


def busiest_scenario(root: Path, minutes: float) -> Scenario:
    sumo_gen.generate("ingolstadt", root / "ingolstadt_s0", minutes=minutes, seed=0)
    scenarios = load_scenarios([root], progress=False)
    if not scenarios:
        raise SystemExit("the generated SUMO log yielded no closed-loop scenario")
    return max(scenarios, key=lambda s: (int(s.tracks.valid[:, s.current_step].sum()), s.id))


def train_throughput(name: str, scenario: Scenario, batch_size: int, steps: int) -> float:
    cfg = preset(name)
    assert scenario.ego_id is not None
    c = scenario.current_step
    feats = [features_from_scenario(scenario, scenario.ego_id, c + k, scenario.route, cfg.features)
             for k in range(batch_size)]
    batch = collate(feats)
    torch.manual_seed(0)
    model = PlannerModel(cfg).train()
    opt = torch.optim.AdamW(parameter_groups(model, 1e-4), lr=1e-3)

    def step() -> None:
        loss = compute_losses(model(batch), batch, cfg.num_modes, cfg.ref_length).total
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 5.0)
        opt.step()

    step()  # warm-up (allocator, kernels)
    t0 = time.perf_counter()
    for _ in range(steps):
        step()
    return batch_size * steps / (time.perf_counter() - t0)


def closed_loop_ms(planner: LearnedPlanner, scenario: Scenario, steps: int) -> NDArray[np.float64]:
    """(steps, 3) per planner call: total, features and model ms (the first 3 calls, which pay
    one-off costs such as the per-map cache, are dropped)."""
    planner.timings.clear()
    result = run_scenario(scenario, planner, SimConfig(steps=steps + 3))
    if result.failure:
        raise SystemExit(f"closed loop failed: {result.failure}")
    return np.concatenate([result.planner_ms[3:, None], np.asarray(planner.timings[3:])], axis=1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="fewer steps (< 1 minute)")
    ap.add_argument("--run", type=Path, help="a trained tiny RUN directory for the tiny latency")
    ap.add_argument("--budget-samples", type=int, default=STANDARD_BUDGET_SAMPLES,
                    help="training samples of the budget the projected training time is for")
    args = ap.parse_args()
    train_steps, loop_steps, rounds = (2, 10, 2) if args.quick else (8, 50, 3)
    threads = torch.get_num_threads()
    with tempfile.TemporaryDirectory() as tmp:
        scenario = busiest_scenario(Path(tmp), minutes=0.5 if args.quick else 1.0)
    agents = int(scenario.tracks.valid[:, scenario.current_step].sum()) - 1
    rows: list[tuple[str, str, str]] = []
    result: dict[str, float | int | str] = {"scenario": scenario.id, "agents_now": agents, "torch_threads": threads}
    result["budget_samples"] = args.budget_samples
    models = {}
    for name in PRESET_NAMES:
        torch.manual_seed(0)
        models[name] = PlannerModel(preset(name))
        result[f"{_key(name)}_params"] = count_parameters(models[name])
        rows.append((name, "parameters", f"{result[f'{_key(name)}_params']:,}"))
    for name in PRESET_NAMES:
        torch.set_num_threads(threads)
        sps = train_throughput(name, scenario, 16, train_steps)
        hours = args.budget_samples / sps / 3600
        result[f"{_key(name)}_train_samples_per_s"] = round(sps, 2)
        result[f"{_key(name)}_budget_train_h"] = round(hours, 2)
        rows.append((name, f"training samples/s (batch 16, {train_steps} steps, {threads} threads)", f"{sps:.1f}"))
        rows.append((name, f"  projected training time for {args.budget_samples:,} samples (h)", f"{hours:.2f}"))
    if args.run is not None:
        models["tiny"] = LearnedPlanner.from_checkpoint(str(args.run)).model
    # latency: the configurations take turns, so a load change on the shared machine hits them alike
    configs = [(name, 1) for name in PRESET_NAMES] + ([("tiny", threads)] if threads > 1 else [])
    samples: dict[tuple[str, int], list[NDArray[np.float64]]] = {c: [] for c in configs}
    for _ in range(rounds):
        for name, n_threads in configs:
            planner = LearnedPlanner(models[name], threads=n_threads)
            samples[(name, n_threads)].append(closed_loop_ms(planner, scenario, loop_steps))
    torch.set_num_threads(threads)
    for (name, n_threads), parts in samples.items():
        ms = np.concatenate(parts)
        key = f"{_key(name)}_step" if n_threads == 1 else f"{_key(name)}_step_{n_threads}threads"
        p50, p99 = np.percentile(ms[:, 0], 50), np.percentile(ms[:, 0], 99)
        feat, model = np.median(ms[:, 1]), np.median(ms[:, 2])
        result.update({f"{key}_p50_ms": round(float(p50), 2), f"{key}_p99_ms": round(float(p99), 2),
                       f"{key}_features_p50_ms": round(float(feat), 2), f"{key}_model_p50_ms": round(float(model), 2)})
        rows.append((name, f"planner step p50 / p99 ms ({len(ms)} steps, {n_threads} thread(s))",
                     f"{p50:.1f} / {p99:.1f}"))
        rows.append((name, "  features p50 / model p50 ms", f"{feat:.1f} / {model:.1f}"))
    result["train_samples_per_s"] = result["tiny_train_samples_per_s"]

    print(f"scenario {scenario.id}: {agents} other agents now; CPU, {threads} torch threads available; "
          "the planner's default is 1 thread")
    width = max(len(r[1]) for r in rows)
    for preset_name, what, value in rows:
        print(f"  {preset_name:16s} {what:{width}s}  {value}")
    print(f"\n  {'preset':16s} {'parameters':>10s} {'train samples/s':>15s} {'budget h':>8s}  step p50 / p99 ms")
    for name in PRESET_NAMES:
        k = _key(name)
        p50, p99 = result[f"{k}_step_p50_ms"], result[f"{k}_step_p99_ms"]
        print(f"  {name:16s} {result[f'{k}_params']:>10,} {result[f'{k}_train_samples_per_s']:>15.1f} "
              f"{result[f'{k}_budget_train_h']:>8.2f}  {p50:.1f} / {p99:.1f}")
    print("RESULT " + json.dumps(result, sort_keys=True))


if __name__ == "__main__":
    main()
