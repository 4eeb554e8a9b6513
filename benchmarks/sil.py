"""Software-in-the-loop benchmark: world, planner and LLM nodes as processes over Cyclone DDS, in real time.

    python benchmarks/sil.py [--quick] [--planner pdm-closed] [--checkpoint RUN] [--option K=V ...]
                             [--data DIR ...] [--out DIR] [--no-fault] [--no-reference]

Scenarios: SUMO's default data (generated into a temporary folder unless ``--data`` is given:
2 simulated minutes of the default network, 1 with ``--quick``), with
up to two scenarios each from the real data in ../shared/data (nuScenes mini, TAF-BW) when it is
there. The full run takes 10 SUMO scenarios of 15 s (plus the real ones); ``--quick`` takes 3 SUMO
scenarios of 4 s and finishes in under a minute. Scenarios are chosen round robin over scenario
types, in id order (skipping any whose ego box starts inside another agent's), so a run is
repeatable.

The references, side by side (skipped with ``--no-reference``): the same planner on the same
scenarios in the in-process closed loop of ``diffplan evaluate`` (reactive agents, the same
duration), judged by the same success rule (an episode with any contact counts as ended by it, as
the world node ends it); once at nuPlan's timing (the planner called every 0.1 s, its plan driving
at once) and once at the SIL's ("timed": ``diffplan.sim.timing.PlanSchedule``, the episode's own
record replayed: each plan made from the step the planner node read and driving from the step the
world node first drove it, shifted as the world shifts it; past the episode's last plan, its
planner rate and median latency), without processes or transport. Where the SIL agrees with the
first, what it misses is the planner's, not the deployment's; where it disagrees with the first but
agrees with the timed one, the deployment's timing is the cause, not the transport. The RESULT
line adds, per reference, the success rate, collision rate and score, how many verdicts agree and
the largest score difference (``reference_*``, ``success_agreement``, ``score_abs_diff_max``;
``timed_reference_*``, and ``timed_reference_latency_steps``: how many of the SIL's plans first drove
how many steps after the step they were planned from).

Then the LLM-kill fault run (skipped with ``--no-fault``): the learned planner and the LLM node
over 8 SUMO scenarios of 8 s (chosen the same way; enough driving for the LLM node to start twice
on a loaded machine even when the random planner collides early), with an LLM run of
the ``small`` preset and a tiny planner checkpoint with a semantic branch, both random weights made
into the temporary folder (so its driving figures mean nothing; it measures the deployment). The
LLM node runs the ``--schedule`` (default: adaptive) and gets SIGKILL after its second feature; the
launcher restarts it. ``llm_kill_recovered`` (see ``diffplan.deploy.sil``) says whether the planner
kept 5 Hz through the outage and took the restarted node's features; the RESULT line adds the
outage length, the planner rate in it and the fault run's own planner rate and deadline misses.

Prints the per-scenario and summary tables of ``diffplan.deploy.sil`` (success, collision and
traversal definitions are in its docstring) for both runs, then exactly one last line
``RESULT {json}``. Outputs (rollouts, logs, the animation, the random runs) go to ``--out`` or a
temporary folder, never the repository.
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
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from diffplan.deploy.config import DeployConfig, ScenarioLibrary
from diffplan.deploy.sil import LlmSpec, Outcome, SilReport, SilRun, outcome, run_sil
from diffplan.deploy.world_node import ego_collides
from diffplan.errors import DataError
from diffplan.evaluation.planners import PlannerSpec, build_planner, parse_options
from diffplan.evaluation.report import wide_console
from diffplan.evaluation.scenarios import load_scenarios
from diffplan.scenario.datatypes import DT, Scenario
from diffplan.sim.simulator import SimConfig, SimWorld, run_scenario
from diffplan.sim.timing import PlanSchedule, ReplanTiming, Timing

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("DIFFPLAN_DATA", str(REPO.parent / "shared" / "data")))
REAL = ("nuscenes-mini", "tafbw")
FAULT_SCENARIOS = 8  #: enough driving for the LLM node to start twice on a loaded machine, even if episodes end early
FAULT_SECONDS = 8.0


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


def closed_loop_reference(scenarios: Sequence[Scenario], planner: PlannerSpec, seconds: float,
                          timings: Mapping[str, Timing] | None = None) -> dict[str, Outcome | str]:
    """Scenario id -> its run in the in-process closed loop (``diffplan evaluate``'s, reactive,
    ``seconds`` long, at the scenario's timing in ``timings``, nuPlan's without one) judged by the
    SIL's success rule, or the reason it could not be scored."""
    steps = max(1, round(seconds / DT))
    out: dict[str, Outcome | str] = {}
    for scn in scenarios:
        timing = (timings or {}).get(scn.id, ReplanTiming())
        cfg = SimConfig(mode="reactive", steps=steps, timing=timing)
        built = build_planner(planner, scn)
        try:
            run = run_scenario(scn, built, cfg)
        finally:
            built.close()
        if run.failure:
            out[scn.id] = f"planner: {run.failure}"
            continue
        try:  # ended by its first contact, as the world node ends an episode
            out[scn.id] = outcome(run.log)
        except DataError as exc:
            out[scn.id] = f"not scorable: {exc.reason}"
    return out


@dataclass(frozen=True)
class Reference:
    """One in-process run of the SIL's scenarios: its table label, RESULT key prefix and outcomes."""

    label: str
    prefix: str
    outcomes: dict[str, Outcome | str]


def compare_reference(report: SilReport, references: Sequence[Reference], console: Console) -> dict[str, object]:
    """The side-by-side table and each reference's RESULT figures."""
    table = Table(title="SIL against the in-process closed loop (same planner, scenarios and duration)")
    table.add_column("scenario")
    table.add_column("SIL score", justify="right")
    table.add_column("SIL ok", justify="right")
    table.add_column("SIL prog.", justify="right")
    for ref in references:
        for col in ("score", "ok", "prog."):
            table.add_column(f"{ref.label} {col}", justify="right")
        table.add_column(f"{ref.label} zeroed by")
    for e in report.episodes:
        row = [e.scenario_id, f"{e.score:.2f}", "yes" if e.success else "no", f"{e.progress_ratio:.2f}"]
        for ref in references:
            r = ref.outcomes.get(e.scenario_id, "not run")
            row += ([f"{r.score:.2f}", "yes" if r.success else "no", f"{r.progress_ratio:.2f}",
                     r.failure.split(":")[0]] if isinstance(r, Outcome) else ["-", "-", "-", r])
        table.add_row(*row)
    console.print(table)
    result: dict[str, object] = {}
    for ref in references:
        got = [(e, ref.outcomes.get(e.scenario_id)) for e in report.episodes]
        scored = [(e, r) for e, r in got if isinstance(r, Outcome)]
        n = len(scored)
        result |= {
            f"{ref.prefix}_success_rate": sum(r.success for _, r in scored) / n if n else None,
            f"{ref.prefix}_collision_rate": sum(r.collided for _, r in scored) / n if n else None,
            f"{ref.prefix}_score": 100.0 * sum(r.score for _, r in scored) / n if n else None,
            f"{ref.prefix}_scored": n,
            f"{ref.prefix}_success_agreement": sum(e.success == r.success for e, r in scored),
            f"{ref.prefix}_score_abs_diff_max": max((abs(e.score - r.score) for e, r in scored), default=None),
        }
    return result


def sil_timings(cfg: DeployConfig, report: SilReport, console: Console) -> dict[str, Timing]:
    """Scenario id -> the in-process timing of its SIL episode: the world node's record of each plan
    (the step it was made from, the step it first drove) replayed, and past the last recorded plan
    the planner and world rates with the episode's median plan latency. The planner's 5 Hz ticks
    fall at a phase of the world's 10 Hz ones that differs from episode to episode and drifts
    within one, so one plan drives from its own step (about 95 ms) and another one step later."""
    out: dict[str, Timing] = {}
    for e in report.episodes:
        latency_s = float(np.median(e.latency_ms)) / 1e3 if e.latency_ms else 0.0
        then = ReplanTiming.of_deployment(cfg.world_hz, cfg.planner_hz, latency_s)
        try:
            out[e.scenario_id] = PlanSchedule.from_record(e.plan_steps, then)
        except ValueError as exc:  # e.g. an episode that ended before its first plan drove
            console.print(f"{e.scenario_id}: no usable plan record ({exc}); timed at {then.describe()}")
            out[e.scenario_id] = then
    return out


def random_models(folder: Path) -> tuple[Path, Path]:
    """An LLM run (``small`` preset) and a tiny learned-planner checkpoint with a semantic branch
    (ungated, so that F_sem changes the plan), random weights, saved the way training saves them."""
    import dataclasses

    import torch

    from diffplan.features.batch import FeatureConfig
    from diffplan.model.config import preset
    from diffplan.model.planner_model import PlannerModel
    from diffplan.model.semantics.alignment import AlignmentHeads
    from diffplan.model.semantics.encoder import scene_config
    from diffplan.model.semantics.llm import llm_preset
    from diffplan.model.semantics.run import EncoderSpec, build_encoder, save_run
    from diffplan.training.checkpoint import save_weights

    torch.manual_seed(0)
    features = FeatureConfig()
    spec = EncoderSpec(llm=llm_preset("small"), scene=scene_config(features))
    run = save_run(folder / "llm-run", build_encoder(spec), AlignmentHeads(), spec, {"note": "random weights"})
    cfg = dataclasses.replace(preset("tiny"), semantic_dim=128, semantic_gate=False, features=features)
    save_weights(folder / "planner" / "model.safetensors", PlannerModel(cfg).state_dict(), cfg)
    return run, folder / "planner"


def fault_run(data: tuple[str, ...], ids: tuple[str, ...], tmp: Path, out: Path, schedule: str,
              library: ScenarioLibrary, console: Console) -> SilReport:
    llm, planner = random_models(tmp / "models")
    run = SilRun(data=data, scenario_ids=ids, planner=PlannerSpec("learned", str(planner)), out_dir=out,
                 seconds=FAULT_SECONDS, deploy=DeployConfig(namespace=f"bench_{secrets.token_hex(4)}"), animation=False,
                 llm=LlmSpec(str(llm), schedule), kill_llm_after=2)
    return run_sil(run, library=library, console=console)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="3 SUMO scenarios of 4 s (under a minute)")
    p.add_argument("--planner", default="pdm-closed")
    p.add_argument("--checkpoint", default=None, help="run directory of a learned planner")
    p.add_argument("--option", action="append", default=[], help="planner option KEY=VALUE (repeatable)")
    p.add_argument("--data", type=Path, nargs="*", default=[], help="SUMO data (default: generate it)")
    p.add_argument("--no-real", action="store_true", help="SUMO data only")
    p.add_argument("--out", type=Path, default=None)
    p.add_argument("--no-fault", action="store_true", help="skip the LLM-kill fault run")
    p.add_argument("--schedule", default="adaptive", help="the LLM node's schedule in the fault run")
    p.add_argument("--no-reference", action="store_true", help="skip the in-process closed-loop reference")
    args = p.parse_args(argv)
    console = wide_console()
    tmp = Path(tempfile.mkdtemp(prefix="diffplan-sil-bench-"))
    out = args.out or tmp / "run"
    t0 = time.perf_counter()
    paths = sumo_data(args.data, tmp, minutes=1.0 if args.quick else 2.0)
    sumo = load_scenarios(paths, progress=False)
    chosen = round_robin(sumo, 3 if args.quick else 10)
    faulted = round_robin(sumo, FAULT_SCENARIOS)
    library = ScenarioLibrary()
    if not args.quick and not args.no_real:
        for name in REAL:
            if (SHARED / name).is_dir():
                real = load_scenarios([SHARED / name], progress=False)
                chosen += round_robin(real, 2)
                paths.append(SHARED / name)
    data = tuple(str(x) for x in paths)
    library.add(data, None, chosen + faulted)  # already loaded here: scored without loading again
    seconds = 4.0 if args.quick else 15.0
    cfg = DeployConfig(namespace=f"bench_{secrets.token_hex(4)}")
    spec = PlannerSpec(args.planner, args.checkpoint, parse_options(args.option))
    label = "".join(f" {x}" for x in ([args.checkpoint] if args.checkpoint else []) + args.option)
    run = SilRun(data=data, scenario_ids=tuple(s.id for s in chosen), planner=spec, out_dir=out,
                 seconds=seconds, deploy=cfg)
    console.print(f"SIL benchmark: {len(chosen)} scenarios x {seconds:g} s, planner {args.planner}{label}, "
                  f"{platform.machine()} {os.cpu_count()} cores, load {os.getloadavg()[0]:.1f}; output {out}")
    report = run_sil(run, library=library, console=console)
    reference: dict[str, object] = {}
    if not args.no_reference:
        timed = sil_timings(cfg, report, console)
        steps = Counter(d for t in timed.values() if isinstance(t, PlanSchedule) for d in t.delays())
        console.print("References: the same scenarios in the in-process closed loop, at nuPlan's timing and at the "
                      "SIL's (each episode's plans made and driven at the steps the world node recorded; plans "
                      "driving after their input step: "
                      + ", ".join(f"{n} x {k} step(s)" for k, n in sorted(steps.items())) + ")")
        refs = [Reference("ref.", "reference", closed_loop_reference(chosen, spec, seconds)),
                Reference("timed", "timed_reference", closed_loop_reference(chosen, spec, seconds, timed))]
        reference = compare_reference(report, refs, console)
        # the first reference's agreement keys keep their names of before the timed one
        reference["success_agreement"] = reference.pop("reference_success_agreement")
        reference["score_abs_diff_max"] = reference.pop("reference_score_abs_diff_max")
        reference["timed_reference_latency_steps"] = {str(k): n for k, n in sorted(steps.items())}
    fault: SilReport | None = None
    if not args.no_fault:
        ids = tuple(s.id for s in faulted)
        console.print(f"LLM-kill fault run: learned planner (random) + LLM node ({args.schedule}), {len(ids)} "
                      f"scenarios x {FAULT_SECONDS:g} s, SIGKILL after the second feature")
        fault = fault_run(data, ids, tmp, out.parent / f"{out.name}-llm-fault", args.schedule, library, console)
    s = report.summary
    keys = ("success_rate", "collision_rate", "at_fault_collision_rate", "mean_traversal_s", "planner_hz",
            "deadline_misses", "planner_ticks", "latency_ms_p50", "latency_ms_p90", "latency_ms_p99", "latency_ms_max",
            "planner_compute_ms_p50", "realtime_factor", "late_world_ticks", "score", "num_scenarios")
    result = {k: s[k] for k in keys} | {"planner": args.planner, "checkpoint": args.checkpoint,
                                        "planner_options": dict(spec.options), "seconds_per_scenario": seconds,
                                        "launch_failure": s["launch_failure"], "llm_kill_recovered": None}
    result |= reference
    ok = report.launch.ok
    if fault is not None:
        f = fault.summary
        r = f.get("llm_fault", {})
        result |= {"llm_kill_recovered": f["llm_kill_recovered"], "llm_outage_s": r.get("outage_s"),
                   "llm_outage_planner_hz": r.get("outage_planner_hz"), "llm_restarts": f["llm_restarts"],
                   "llm_updates": f["llm_updates"], "llm_ms_p50": f["llm_ms_p50"], "fault_planner_hz": f["planner_hz"],
                   "fault_deadline_misses": f["deadline_misses"], "fault_launch_failure": f["launch_failure"]}
        ok = ok and fault.launch.ok
        console.print(f"llm_kill_recovered: {f['llm_kill_recovered']} ({json.dumps(r)}); outputs in {fault.out_dir}")
    result["wall_s"] = round(time.perf_counter() - t0, 1)
    console.print(f"outputs in {out}")
    sys.stdout.flush()
    print("RESULT " + json.dumps(result))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
