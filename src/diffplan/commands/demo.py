"""``diffplan demo``: the whole system on the embedded default, in one command (< 10 min here).

1. generate SUMO traffic on shipped networks (or use ``--data``),
2. build the feature cache with interaction-aware augmentation, every vehicle a subject,
3. train the tiny planner briefly: by default fine-tune the planner shipped with the package
   (``pretrained:sumo-tiny``, trained on SUMO traffic of 34 networks, none of the demo's
   recordings) on the demo's training recordings with the ``standard`` profile's closed-loop
   recipe, or (``--init scratch``) train the tiny preset from random weights,
4. evaluate it closed loop (non-reactive and reactive), raw and with PLUTO's post-processing
   (``post=pdm``, the paper's "PLUTO" row), next to IDM and PDM-Closed on scenarios cut from the
   validation recordings,
5. print the score table and write ``report.md``, ``summary.json``, a rollout GIF and the evaluation
   board (``board/index.html``, over ``runs/<planner>-<mode>/``) to ``-o``.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import time
from pathlib import Path
from typing import Any

from rich.console import Console

from diffplan.board.build import build_board
from diffplan.evaluation import rollout
from diffplan.evaluation.planners import PlannerSpec
from diffplan.evaluation.report import SHORT, metric_means, score_interval, summary, wide_console, write_summary
from diffplan.evaluation.runner import ScenarioResult, evaluate_grid, evaluate_scenario
from diffplan.evaluation.scenarios import round_robin, validation_scenarios
from diffplan.evaluation.stats import paired_difference
from diffplan.metrics import CLS_METRICS
from diffplan.scenario.datatypes import DT
from diffplan.sim.simulator import SimConfig

#: the embedded default: two seeds of a real network with traffic lights and one synthetic junction;
#: the dataset split (per source, by recording name) sends ingolstadt_s1 to validation
DEFAULT_SUMO = (("cross", 0), ("ingolstadt", 0), ("ingolstadt", 1))
#: the learned planner's rows: raw ("PLUTO w/o refine.") and with PLUTO's post-processing ("PLUTO")
LEARNED_ROWS = (("learned", ()), ("learned+post", (("post", "pdm"),)))
#: the shipped planner ``--init pretrained`` fine-tunes (``diffplan.training.pretrained``)
PRETRAINED = "pretrained:sumo-tiny"
#: default training epochs per ``--init``
DEFAULT_EPOCHS = {"pretrained": 2, "scratch": 5}
#: the cache's subject rule (``AugmentConfig.subjects``) in the report
SUBJECT_TEXT = {"all": "every vehicle a subject", "designated": "the designated ego as subject"}


def training_setup(init: str, epochs: int) -> tuple[str, dict[str, Any]]:
    """The demo's training preset and settings. Fine-tuning the shipped planner keeps the network it
    was trained as and its recipe (the ``standard`` preset: ego-state dropout 0.75, headings from
    motion, state perturbation on half the samples, every start sample 4 times, the relative
    velocity-consistency loss), at a fifth of the learning rate with a short warm-up, as the M2/M1
    fine-tunes of ``docs/results.md`` do. From random weights it is the tiny preset (its network's
    own headings: headings from motion crash a few-minute model) with the state perturbation and the
    repeated start samples, as the demo trained before it shipped a planner (docs/results.md)."""
    if init == "pretrained":
        return "standard", {"epochs": epochs, "init_from": PRETRAINED, "lr": 2e-4,
                            "warmup_epochs": min(0.05, float(epochs))}
    if init == "scratch":
        return "tiny", {"epochs": epochs, "batch_size": 32, "warmup_epochs": min(1.0, float(epochs)),
                        "perturb_prob": 0.5, "start_repeats": 4}
    raise ValueError(f"init must be pretrained or scratch, not {init!r}")


def _stage(console: Console, text: str) -> float:
    console.rule(f"[b]{text}")
    return time.perf_counter()


def _generate_one(job: tuple[str, Path, float, int]) -> Path:
    from diffplan.scenario import sumo_gen

    network, out, minutes, seed = job
    return sumo_gen.generate(network, out, minutes=minutes, seed=seed)


def _generate(out: Path, minutes: float, console: Console, workers: int) -> list[Path]:
    """The default recordings, SUMO running in ``workers`` processes (libsumo runs one simulation
    per process); each recording is deterministic for its seed, so the order does not matter."""
    jobs = []
    for network, seed in DEFAULT_SUMO:
        target = out / f"{network}_s{seed}"
        if (target / "sumo_log.npz").exists():
            console.print(f"reusing {target}")
        else:
            jobs.append((network, out, minutes, seed))
    if workers > 1 and len(jobs) > 1:
        from diffplan.evaluation.runner import forkserver_context
        from diffplan.parallel import worker_init

        # the evaluation's server (one BLAS thread, its module preloaded), started here first
        with forkserver_context().Pool(min(workers, len(jobs)), initializer=worker_init) as pool:
            for path in pool.imap_unordered(_generate_one, jobs):
                console.print(f"generated {path}")
    else:
        for job in jobs:
            console.print(f"generated {_generate_one(job)}")
    return [out]


def _table_rows(results: dict[tuple[str, str], list[ScenarioResult]]) -> list[dict[str, Any]]:
    rows = []
    for (planner, mode), res in results.items():
        means = metric_means(res)
        iv = score_interval(res)
        rows.append({"planner": planner, "mode": mode, "score": iv.mean, "ci95": [iv.low, iv.high],
                     "num_scenarios": len(res), **{m: 100 * means[m] for m in CLS_METRICS}})
    return rows


def _paired_rows(results: dict[tuple[str, str], list[ScenarioResult]],
                 planners: tuple[str, ...] = ("learned",)) -> list[dict[str, Any]]:
    """Each of ``planners`` against every baseline of its mode on the same scenarios (B − A, paired
    bootstrap; the planners are not paired with each other): with a handful of scenarios the
    interval says how little a difference means."""
    rows = []
    for planner in planners:
        for (other, mode), res in results.items():
            mine = results.get((planner, mode))
            if other in planners or mine is None:
                continue
            cmp = paired_difference({r.scenario_id: r.score for r in res}, {r.scenario_id: r.score for r in mine})
            d = cmp.difference
            rows.append({"a": other, "b": planner, "mode": mode, "difference": d.mean, "ci95": [d.low, d.high],
                         "better": cmp.better, "worse": cmp.worse, "same": cmp.same,
                         "significant": cmp.significant})
    return rows


def _ci_text(ci: list[float]) -> str:
    return f"[{ci[0]:.1f}, {ci[1]:.1f}]"


def _markdown(rows: list[dict[str, Any]], paired: list[dict[str, Any]], info: dict[str, Any]) -> str:
    head = "| planner | mode | Score | 95 % CI | " + " | ".join(SHORT[m] for m in CLS_METRICS) + " |"
    sep = "|---|---|---:|---:|" + "---:|" * len(CLS_METRICS)
    lines = [f"| {r['planner']} | {r['mode']} | {r['score']:.2f} | {_ci_text(r['ci95'])} | "
             + " | ".join(f"{r[m]:.1f}" for m in CLS_METRICS) + " |" for r in rows]
    pair_lines = ["| A → B | mode | B − A | 95 % CI | better / worse / same |", "|---|---|---:|---:|---:|"]
    pair_lines += [f"| {p['a']} → {p['b']} | {p['mode']} | {p['difference']:+.2f} | {_ci_text(p['ci95'])} | "
                   f"{p['better']} / {p['worse']} / {p['same']} |" for p in paired]
    body = "\n".join([head, sep, *lines, "", "Paired differences on the same scenarios (bootstrap over scenarios):",
                      "", *pair_lines])
    return (f"# diffplan demo\n\n{info['data_note']}\n\n"
            f"- feature cache: {info['num_samples']} samples ({info['augment']} augmentation, "
            f"{SUBJECT_TEXT.get(info['subjects'], info['subjects'])}, one sample per "
            f"{info['sample_every_s']:g} s), train/val split by recording: {info['split']}\n"
            f"- planner: {info['preset']} preset, {info['init_text']}, {info['epochs']} epochs, "
            f"run in `{info['run']}`; `learned+post` is the "
            "same model with PLUTO's post-processing (`--option post=pdm`: its candidates rolled out and "
            "scored by the PDM-Closed scorer)\n"
            f"- closed loop: {info['num_scenarios']} scenarios of the validation recordings, 15 s each, "
            "nuPlan metrics (score = mean CLS x 100 with its 95 % percentile-bootstrap interval over the "
            "scenarios; metric columns are mean scores x 100)\n"
            f"- wall time: {info['wall_s']:.0f} s\n\n{body}\n\n"
            f"Rollout animation: `{info['animation']}`\n")


def demo_cmd(args: argparse.Namespace) -> int:
    console = wide_console()
    out: Path = args.output
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    if args.data:
        data = list(args.data)
        data_note = "Data: " + ", ".join(str(p) for p in data)
    else:
        _stage(console, "1/5 generating SUMO traffic (the embedded default)")
        data = _generate(out / "data", args.minutes, console, args.workers)
        data_note = ("Data: SUMO traffic generated on the networks " +
                     ", ".join(f"{n} (seed {s})" for n, s in DEFAULT_SUMO) + f", {args.minutes:g} min each.")
    _stage(console, "2/5 building the feature cache (interaction-aware augmentation)")
    from diffplan.features.dataset import build_dataset

    # as the standard profile's cache: every vehicle a subject (SUMO logs them all), one sample per
    # 2 s; on the default traffic twice the designated-ego samples at 1 s, and more kinds of drive
    manifest = build_dataset(data, out / "dataset", augment="interaction", radius=50.0, subjects="all",
                             sample_every=20, log=lambda s: console.print(s), workers=args.workers)
    console.print(f"{manifest.num_samples} samples; per split {manifest.per_split}")
    epochs = DEFAULT_EPOCHS[args.init] if args.epochs is None else args.epochs
    if args.init == "pretrained":
        from diffplan.training import pretrained

        shipped = pretrained.load(PRETRAINED.removeprefix(pretrained.PREFIX))
        init_text = f"fine-tuned from `{PRETRAINED}` ({shipped.provenance.get('summary', 'shipped weights')})"
        _stage(console, f"3/5 fine-tuning the shipped planner {PRETRAINED} on the demo's traffic")
    else:
        init_text = "trained from random weights"
        _stage(console, "3/5 training the tiny planner from random weights")
    from diffplan.training.train import train

    run = out / "model"
    # trained aside and moved into place once finished: a rerun replaces the last demo's model, an
    # interrupted one leaves it as it was
    fresh = out / f".model-{os.getpid()}"
    shutil.rmtree(fresh, ignore_errors=True)
    try:
        preset, overrides = training_setup(args.init, epochs)
        train(preset, out / "dataset", fresh, overrides=overrides, progress=not args.no_progress)
        if run.exists():
            console.print(f"replacing the previous demo model in {run}")
            shutil.rmtree(run)
        fresh.rename(run)
    finally:
        shutil.rmtree(fresh, ignore_errors=True)
    _stage(console, "4/5 closed-loop evaluation: learned planner (raw, post-processed) vs IDM vs PDM-Closed")
    scenarios = round_robin(validation_scenarios(data, out / "dataset"), args.max_scenarios)
    console.print(f"{len(scenarios)} scenarios: " + ", ".join(sorted({s.metadata.scenario_type for s in scenarios})))
    labelled = [(label, PlannerSpec("learned", str(run), options)) for label, options in LEARNED_ROWS]
    labelled += [("idm", PlannerSpec("idm")), ("pdm-closed", PlannerSpec("pdm-closed"))]
    runs = [(label, spec, SimConfig(mode=mode)) for mode in ("nonreactive", "reactive") for label, spec in labelled]
    folders = [out / "runs" / f"{label}-{'NR' if cfg.mode == 'nonreactive' else 'R'}" for label, _, cfg in runs]
    for f in folders:  # records of an earlier demo here would mix in
        shutil.rmtree(f, ignore_errors=True)

    def record(k: int, rec: rollout.Rollout) -> None:
        rollout.write(rec, folders[k] / "rollouts" / f"{rollout.safe_name(rec.scenario_id)}.json.gz")

    grid = evaluate_grid(scenarios, [(spec, cfg) for _, spec, cfg in runs], workers=args.workers, on_rollout=record)
    results: dict[tuple[str, str], list[ScenarioResult]] = {
        (label, str(cfg.mode)): row for (label, _, cfg), row in zip(runs, grid)}
    for (_, spec, cfg), row, folder in zip(runs, grid, folders, strict=True):
        write_summary(folder / "summary.json", summary(row, spec.name, str(cfg.mode), [str(d) for d in data]))
    board = build_board(folders, out / "board")
    _stage(console, "5/5 report")
    rows = _table_rows(results)
    from rich.table import Table

    table = Table(title="diffplan demo: closed-loop scores (nuPlan metrics)")
    for col in ("planner", "mode", "Score", "95 % CI", *(SHORT[m] for m in CLS_METRICS)):
        table.add_column(col, justify="left" if col in ("planner", "mode") else "right")
    for r in rows:
        table.add_row(r["planner"], r["mode"], f"{r['score']:.2f}", _ci_text(r["ci95"]),
                      *(f"{r[m]:.1f}" for m in CLS_METRICS))
    console.print(table)
    paired = _paired_rows(results, tuple(label for label, _ in LEARNED_ROWS))
    pairs = Table(title="learned planner against the baselines, paired on the same scenarios (B − A)")
    for col in ("A → B", "mode", "B − A", "95 % CI", "better / worse / same"):
        pairs.add_column(col, justify="left" if col in ("A → B", "mode") else "right")
    for p in paired:
        pairs.add_row(f"{p['a']} → {p['b']}", p["mode"], f"{p['difference']:+.2f}", _ci_text(p["ci95"]),
                      f"{p['better']} / {p['worse']} / {p['same']}")
    console.print(pairs)
    from diffplan.viz.animate import animate_log

    learned = results[("learned", "reactive")]
    shown = max(learned, key=lambda r: (r.score, r.scenario_id))
    scn = next(s for s in scenarios if s.id == shown.scenario_id)
    _, run_result = evaluate_scenario(scn, labelled[0][1], SimConfig(mode="reactive"))
    gif = animate_log(run_result.log, out / "rollout.gif", title=f"learned planner, {scn.id}", plans=run_result.plans)
    aug = manifest.options["augmentation"]
    info = {"data_note": data_note, "num_samples": manifest.num_samples, "augment": aug["mode"],
            "subjects": aug["subjects"], "sample_every_s": aug["sample_every"] * DT, "split": manifest.split,
            "init": args.init, "preset": preset, "init_text": init_text, "epochs": epochs, "run": str(run),
            "num_scenarios": len(scenarios),
            "wall_s": time.perf_counter() - t_start, "animation": str(gif)}
    (out / "report.md").write_text(_markdown(rows, paired, info))
    (out / "summary.json").write_text(json.dumps({"rows": rows, "paired": paired, **{k: v for k, v in info.items()
                                                                   if k != "data_note"}}, indent=2, default=str))
    console.print(f"report: {out / 'report.md'}  animation: {gif}  board: {board.out / 'index.html'}  "
                  f"({info['wall_s']:.0f} s)")
    return 0
