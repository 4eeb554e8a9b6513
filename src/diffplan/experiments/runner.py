"""``run_experiment``: every cell of a table, trained once, evaluated closed loop, stored, tabulated.

    OUT/artefacts/datasets/<key>/   feature caches (one per DataOptions; a hard-linked copy per LLM
                                    run holds that run's F_sem cache)
    OUT/artefacts/llm/<key>/        stage-1 LLM runs
    OUT/artefacts/models/<key>/     trained planners (``diffplan train`` run directories)
    OUT/benchmark/test_split.json   the test scenarios (the hard split of the validation recordings)
    OUT/results/                    one JSON per cell and mode (``store.ResultStore``)
    OUT/<table>.md, <table>.json    the table; OUT/<table>_*.png its plots

Artefacts are keyed like results (spec + data fingerprint + versions), so cells of any table that
need the same dataset, LLM or model share it, across tables and across runs in the same OUT. A
model run that was interrupted resumes from its last checkpoint. With ``workers > 1`` the LLM
runs, the planner trainings and the (cell, mode, scenario) evaluations run as tasks in local worker
processes (``evaluation.runner.parallel_map``; no network listener), or as Ray tasks on the cluster
at ``ray_address`` (an explicit option that opens Ray's listeners); results do not depend on the
worker count.
"""

from __future__ import annotations

import math
import os
import platform
import shutil
import time
import uuid
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from diffplan.errors import DataError, DiffplanError
from diffplan.evaluation.planners import PlannerSpec
from diffplan.evaluation.runner import ScenarioResult, evaluate_scenario, parallel_map, ray_cluster
from diffplan.evaluation.scenarios import round_robin, validation_scenarios
from diffplan.experiments.cells import FULL, QUICK, TABLES, Cell, DataOptions, LLMOptions, Profile, table_cells
from diffplan.experiments.store import Entry, ResultStore, digest, result_key, versions
from diffplan.metrics import CLS_METRICS
from diffplan.scenario.datatypes import Scenario
from diffplan.sim.simulator import PROTOCOL_VERSION, SimConfig

Log = Callable[[str], None]


# ----------------------------------------------------------------------------- the benchmark
@dataclass(frozen=True)
class Benchmark:
    """The test scenarios and what identifies them (``spec`` enters every key)."""

    scenarios: tuple[Scenario, ...]
    spec: dict[str, Any]
    split_note: str


def input_fingerprint(data: Sequence[Path]) -> list[dict[str, Any]]:
    """Paths, sizes and sha256 of every recording's files (as the dataset cache has them)."""
    from diffplan.features.batch import FeatureConfig
    from diffplan.features.dataset import dataset_options
    from diffplan.scenario.augmentation import AugmentConfig

    return list(dataset_options(list(data), AugmentConfig(), FeatureConfig(), None, 256)["inputs"])


# ----------------------------------------------------------------------------- artefacts
def _key(kind: str, spec: Any, inputs: list[dict[str, Any]]) -> str:
    return digest({"kind": kind, "spec": spec, "inputs": inputs, "versions": versions()})[:20]


@dataclass(frozen=True)
class ModelJob:
    key: str
    preset: str
    data_dir: str
    run_dir: str
    overrides: tuple[tuple[str, Any], ...]


@dataclass(frozen=True)
class LLMJob:
    key: str
    data_dir: str
    run_dir: str
    llm: LLMOptions


def _model_done(run: Path) -> bool:
    import json

    from diffplan.training.checkpoint import CONFIG_FILE, WEIGHTS_FILE

    cfg = run / CONFIG_FILE
    if not cfg.is_file() or not (run / WEIGHTS_FILE).is_file():
        return False
    try:
        return "result" in json.loads(cfg.read_text())
    except (OSError, ValueError):
        return False


def train_model(job: ModelJob) -> dict[str, Any]:
    """Train (or resume) one planner; returns what the results record about it."""
    import torch

    from diffplan.training.train import train

    run = Path(job.run_dir)
    if not _model_done(run):
        torch.manual_seed(0)
        train(job.preset, Path(job.data_dir), run, overrides=dict(job.overrides), resume=(run / "config.json").exists(),
              accelerator="cpu", progress=False)
    return model_info(run)


def model_info(run: Path) -> dict[str, Any]:
    import json

    from diffplan.features.dataset import open_manifest
    from diffplan.training.checkpoint import CONFIG_FILE

    record = json.loads((run / CONFIG_FILE).read_text())
    result = record.get("result", {})
    per_split = open_manifest(record["data"], verify=False).per_split if record.get("data") else {}
    return {"run": str(run), "global_step": result.get("global_step"), "epochs": record["train"]["epochs"],
            "train_samples": per_split.get("train"), "val_samples": per_split.get("val"),
            "metrics": {k: v for k, v in result.get("metrics", {}).items() if k.startswith("val/")}}


def train_llm(job: LLMJob) -> str:
    """Align one LLM (stage 1) unless a verified run is already there; the run directory."""
    from diffplan.model.semantics.alignment import AlignConfig, train_alignment
    from diffplan.model.semantics.run import run_digest

    run = Path(job.run_dir)
    if run.exists():
        try:
            run_digest(run)
            return str(run)
        except (DiffplanError, OSError, KeyError, ValueError):
            shutil.rmtree(run)  # a broken or foreign run: train it again
    opts = job.llm
    train_alignment(job.data_dir, run, preset=opts.preset, pretrained=opts.pretrained,
                    cfg=AlignConfig(epochs=opts.epochs, batch_size=opts.batch_size, max_steps=opts.max_steps,
                                    seed=opts.seed, val_samples=opts.val_samples))
    return str(run)


def _linked_copy(src: Path, dst: Path) -> None:
    """A copy of a dataset cache made of hard links (a copy where linking is refused), renamed into place."""
    if dst.exists():
        return
    tmp = dst.parent / f".{dst.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}"

    def link(a: str, b: str) -> None:
        try:
            os.link(a, b)
        except OSError:
            shutil.copy2(a, b)

    try:
        shutil.copytree(src, tmp, copy_function=link, ignore=shutil.ignore_patterns("semantic", ".*"))
        os.replace(tmp, dst)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


# ----------------------------------------------------------------------------- parallel map
class Pool:
    """Runs a function over jobs with a bar (``parallel_map``): in this process, in ``workers``
    local processes, or as Ray tasks (one CPU each) on a joined cluster ``ray``."""

    def __init__(self, workers: int = 1, ray: Any | None = None, progress: bool = True) -> None:
        self.workers, self.ray, self.progress = workers, ray, progress

    def map(self, fn: Callable[..., Any], jobs: Sequence[tuple[Any, ...]], desc: str,
            on_done: Callable[[int, Any], None] | None = None) -> list[Any]:
        out: list[Any] = [None] * len(jobs)
        with tqdm(total=len(jobs), desc=desc, disable=not self.progress or not jobs, unit="job") as bar:
            for i, result in parallel_map(fn, jobs, self.workers, self.ray):
                out[i] = result
                if on_done:
                    on_done(i, result)
                bar.update(1)
        return out


# ----------------------------------------------------------------------------- evaluation
def _clean(v: Any) -> Any:
    return None if isinstance(v, float) and not math.isfinite(v) else v


def result_dict(r: ScenarioResult) -> dict[str, Any]:
    d = asdict(r)
    d["metrics"] = {k: _clean(v) for k, v in r.metrics.items()}
    return {k: _clean(v) for k, v in d.items()}


def summarize(results: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Score (mean CLS x 100), metric means x 100 (planner failures count 0), step times: the mean
    over scenarios of their median and p99, and the mean over every planning step of the run."""
    n = len(results)
    failed = [r["failure"].startswith("planner:") for r in results]
    metrics = {}
    for m in CLS_METRICS:
        vals = [0.0 if f else r["metrics"].get(m) for r, f in zip(results, failed, strict=True)]
        kept = [v for v in vals if v is not None]
        metrics[m] = 100.0 * float(np.mean(kept)) if kept else None
    p50 = [r["planner_ms_p50"] for r in results if r["planner_ms_p50"] is not None]
    p99 = [r["planner_ms_p99"] for r in results if r["planner_ms_p99"] is not None]
    timed = [(r["planner_ms_mean"], r["steps"]) for r in results if r.get("planner_ms_mean") is not None and r["steps"]]
    steps = sum(n for _, n in timed)
    return {"score": 100.0 * float(np.mean([r["score"] for r in results])) if n else None, "num_scenarios": n,
            "num_planner_failures": int(sum(failed)), "metrics": metrics,
            "step_ms_p50": float(np.mean(p50)) if p50 else None, "step_ms_p99": float(np.mean(p99)) if p99 else None,
            "step_ms_mean": float(sum(m * n for m, n in timed) / steps) if steps else None}


def outcome_summary(payload: dict[str, Any]) -> dict[str, Any]:
    """A stored result's summary plus each scenario's score in [0, 1] by id (``scenario_scores``,
    for the tables' bootstrap interval over scenarios) and its source (``scenario_sources``, for
    the generalisation table's test groups), read from its per-scenario results, so that results
    stored before these existed get them too."""
    results = payload["results"]
    return {**payload["summary"], "scenario_scores": {r["scenario_id"]: float(r["score"]) for r in results},
            "scenario_sources": {r["scenario_id"]: str(r.get("source", "")) for r in results}}


def evaluate_one(scenario: Scenario, spec: PlannerSpec, mode: str, steps: int) -> dict[str, Any]:
    import torch

    torch.set_num_threads(1)
    cfg = SimConfig(mode=mode, steps=steps)  # type: ignore[arg-type]
    return result_dict(evaluate_scenario(scenario, spec, cfg)[0])


@dataclass(frozen=True)
class EvalJob:
    key: str
    cell: Cell
    mode: str
    planner: PlannerSpec
    model: dict[str, Any] | None


@dataclass(frozen=True)
class Outcome:
    """One cell in one mode: where it came from and its summary."""

    cell: Cell
    mode: str
    key: str
    summary: dict[str, Any]
    model: dict[str, Any] | None
    reused: bool


@dataclass(frozen=True)
class ExperimentResult:
    name: str
    out: Path
    markdown: Path
    plots: tuple[Path, ...]
    outcomes: tuple[Outcome, ...]
    computed: int
    reused: int
    wall_s: float


# ----------------------------------------------------------------------------- the run
class _Run:
    def __init__(self, out: Path, data: Sequence[Path], profile: Profile, pool: Pool, log: Log) -> None:
        self.out, self.data, self.profile, self.pool, self.log = out, list(data), profile, pool, log
        self.inputs = input_fingerprint(self.data)
        self.art = out / "artefacts"
        self._datasets: dict[DataOptions, tuple[Path, dict[str, Any]]] = {}

    def dataset(self, opts: DataOptions) -> Path:
        """The feature cache of ``opts``, built (or checked for reuse) once per run."""
        return self._dataset(opts)[0]

    def _dataset(self, opts: DataOptions) -> tuple[Path, dict[str, Any]]:
        """(cache path, its manifest document); checking a cache for reuse hashes every input file,
        so it is done once per ``DataOptions``."""
        from diffplan.features.dataset import build_dataset

        if opts not in self._datasets:
            path = self.art / "datasets" / _key("dataset", asdict(opts), self.inputs)
            m = build_dataset(self.data, path, augment=opts.augment, radius=opts.radius, seed=opts.seed,
                              sample_every=opts.sample_every, log=self.log)
            if m.per_split.get("train", 0) == 0:
                raise DataError(path, "per_split.train", 0, "the data gives no training samples")
            self._datasets[opts] = (path, m.data)
        return self._datasets[opts]

    def benchmark(self) -> Benchmark:
        import json

        base = self.dataset(DataOptions(sample_every=self.profile.sample_every))
        cand, uncovered = self._covered(validation_scenarios(self.data, base))  # the test candidates
        by_type: dict[str, int] = {}
        for s in cand:
            by_type[s.metadata.scenario_type] = by_type.get(s.metadata.scenario_type, 0) + 1
        n = self.profile.per_type
        if max(by_type.values()) <= n:
            chosen, how = cand, f"every type has <= {n} scenarios, so the hard split keeps all {len(cand)}"
        else:
            chosen = self._hard(cand, n)
            how = f"{len(chosen)} of {len(cand)}: the {n} lowest PDM-Closed non-reactive scores per type"
        if self.profile.max_scenarios and len(chosen) > self.profile.max_scenarios:
            chosen = round_robin(chosen, self.profile.max_scenarios)
            how += f"; limited to {len(chosen)} (round-robin over types)"
        ids = sorted(s.id for s in chosen)
        sim = json.loads(json.dumps(asdict(SimConfig(steps=self.profile.sim_steps)), default=str))
        del sim["timing"]  # experiments always run at nuPlan's timing; results stored before it keep their keys
        spec = {"inputs": self.inputs, "scenario_ids": ids, "sim": sim | {"mode": None}, "protocol": PROTOCOL_VERSION}
        path = self.out / "benchmark" / "test_split.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps({"rule": how, "candidates": len(cand), "per_type_candidates": by_type,
                                    "dropped_expert_off_map": uncovered,
                                    "scenario_ids": ids, "types": {s.id: s.metadata.scenario_type for s in chosen}},
                                   indent=1))
        return Benchmark(tuple(sorted(chosen, key=lambda s: s.id)), spec, how)

    def _stored_results(self, cand: Sequence[Scenario], planner: str, purpose: str,
                        desc: str) -> list[ScenarioResult]:
        """Non-reactive results of ``planner`` on ``cand``, computed once and stored like any result."""
        spec = {"planner": planner, "mode": "nonreactive", "purpose": purpose}
        bench = {"inputs": self.inputs, "scenario_ids": [s.id for s in cand], "sim_steps": self.profile.sim_steps}
        store = ResultStore(self.out / "results", warn=self.log)
        key = result_key(spec, bench)
        entry = store.get(key)
        if entry is None:
            args = [(s, PlannerSpec(planner), "nonreactive", self.profile.sim_steps) for s in cand]
            rows = self.pool.map(evaluate_one, args, desc)
            store.put(key, spec, [purpose], {"results": rows, "summary": summarize(rows)})
            entry = store.get(key)
        assert entry is not None
        untimed = dict.fromkeys(("planner_ms_p50", "planner_ms_p99", "planner_ms_mean"), float("nan"))
        return [ScenarioResult(**{**r, **untimed}) for r in entry.payload["results"]]

    def _covered(self, cand: list[Scenario]) -> tuple[list[Scenario], dict[str, str]]:
        """The candidates on which the *tracked* log replay stays on the map (drivable-area
        compliance 1), and the dropped ones with the reason. Extraction checks the logged box
        (``ExtractionConfig.max_off_map_m``); the LQR that tracks the log can leave the area by a
        few centimetres more on a lane change at the edge, and then the expert itself scores 0:
        such a scenario measures the map, not the planner."""
        if not cand:
            return cand, {}
        results = self._stored_results(cand, "log-replay", "expert coverage", "expert coverage (log replay NR)")
        off = {r.scenario_id: r.reasons.get("drivable_area_compliance", "left the drivable area")
               for r in results if r.metrics.get("drivable_area_compliance") != 1.0}
        return [s for s in cand if s.id not in off], off

    def _hard(self, cand: list[Scenario], n: int) -> list[Scenario]:
        """The hard split (lowest PDM-Closed NR score per type), its scores stored like any result."""
        from diffplan.evaluation.split import hard_split

        results = self._stored_results(cand, "pdm-closed", "hard split candidates", "hard split (PDM-Closed NR)")
        keep = set(hard_split(results, n))
        return [s for s in cand if s.id in keep]

    def models(self, cells: Sequence[Cell]) -> dict[str, tuple[dict[str, Any], str | None]]:
        """Every model the cells need, trained once: model-spec key -> (model info, LLM run or None)."""
        llm_jobs: dict[str, LLMJob] = {}
        model_jobs: dict[str, tuple[ModelJob, str | None]] = {}
        for c in cells:
            assert c.data is not None and c.model_spec() is not None
            data_dir, llm_run = self.dataset(c.data), None
            if c.llm is not None:
                lkey = _key("llm", {"data": asdict(c.data), "llm": asdict(c.llm)}, self.inputs)
                llm_run = str(self.art / "llm" / lkey)
                llm_jobs.setdefault(lkey, LLMJob(lkey, str(data_dir), llm_run, c.llm))
                data_dir = self.art / "datasets" / f"{data_dir.name}-llm-{lkey}"
            mkey = _key("model", c.model_spec(), self.inputs)
            model_jobs.setdefault(mkey, (ModelJob(mkey, c.preset, str(data_dir), str(self.art / "models" / mkey),
                                                  tuple(sorted(c.training_overrides().items()))), llm_run))
        (self.art / "llm").mkdir(parents=True, exist_ok=True)
        (self.art / "models").mkdir(parents=True, exist_ok=True)
        llms = list(llm_jobs.values())
        self.pool.map(train_llm, [(j,) for j in llms], "LLM alignment (stage 1)")
        for j in llms:  # F_sem of every sample, in a linked copy of the dataset per LLM run
            from diffplan.model.semantics.cache import build_semantic_cache

            sem = self.art / "datasets" / f"{Path(j.data_dir).name}-llm-{j.key}"
            _linked_copy(Path(j.data_dir), sem)
            build_semantic_cache(sem, j.run_dir, log=self.log)
        jobs = list(model_jobs.items())
        infos = self.pool.map(train_model, [(job,) for _, (job, _) in jobs], "training planners")
        return {k: (info, llm) for (k, (_, llm)), info in zip(jobs, infos, strict=True)}

    def unavailable(self, cells: Sequence[Cell]) -> dict[str, str]:
        """variant -> why it cannot run: the cells trained on source groups (``train_sources``) of
        which the data holds no training sample (e.g. ``motorway`` on SUMO data alone)."""
        from diffplan.scenario.sources import expand, parse_names

        out: dict[str, str] = {}
        for c in cells:
            names = parse_names(str(dict(c.train).get("train_sources", "")))
            if not names or c.variant in out or c.data is None:
                continue
            train = self._dataset(c.data)[1].get("per_split_source", {}).get("train", {})
            wanted = expand(names)
            if not any(train.get(s, 0) for s in wanted):
                out[c.variant] = f"the data holds no training samples from {', '.join(sorted(wanted))}"
        return out

    def run(self, cells: Sequence[Cell]) -> tuple[list[Outcome], int]:
        bench = self.benchmark()
        self.log(f"test split: {bench.split_note}")
        store = ResultStore(self.out / "results", warn=self.log)
        pairs = [(c, m, result_key(c.spec(m), bench.spec)) for c in cells for m in c.modes]
        entries: dict[str, Entry | None] = {k: store.get(k) for _, _, k in pairs}
        todo_cells = list({digest(c.model_spec()): c for c, _, k in pairs if entries[k] is None and c.trained}
                          .values())
        models = self.models(todo_cells) if todo_cells else {}
        jobs: dict[str, EvalJob] = {}
        for c, m, k in pairs:
            if entries[k] is not None or k in jobs:
                continue
            info, llm = models[_key("model", c.model_spec(), self.inputs)] if c.trained else (None, None)
            options = dict(c.options) | ({"llm": llm} if llm else {})
            spec = PlannerSpec(c.planner, info["run"] if info else None, tuple(sorted(options.items())))
            jobs[k] = EvalJob(k, c, m, spec, info)
        computed = self._evaluate(list(jobs.values()), bench, store)
        outcomes = []
        for c, m, k in pairs:
            entry = store.get(k)
            if entry is None:
                raise DiffplanError(f"result {k[:12]} of {c.table}/{c.variant} ({m}) is missing after the run")
            outcomes.append(Outcome(c, m, k, outcome_summary(entry.payload), entry.payload.get("model"), k not in jobs))
        return outcomes, computed

    def _evaluate(self, jobs: list[EvalJob], bench: Benchmark, store: ResultStore) -> int:
        """Every (job, scenario) as one task; a job is stored as soon as all its scenarios are done."""
        scenarios = bench.scenarios
        if self.pool.ray is not None:  # one object per scenario, shared by every task
            refs: Sequence[Any] = [self.pool.ray.put(s) for s in scenarios]
        else:
            refs = scenarios
        tasks = [(j, i) for j in range(len(jobs)) for i in range(len(scenarios))]
        rows: dict[int, dict[int, dict[str, Any]]] = {j: {} for j in range(len(jobs))}
        started = {j: time.perf_counter() for j in range(len(jobs))}

        def done(t: int, row: dict[str, Any]) -> None:
            j, i = tasks[t]
            rows[j][i] = row
            if len(rows[j]) == len(scenarios):
                job = jobs[j]
                res = [rows[j][k] for k in range(len(scenarios))]
                payload = {"results": res, "summary": summarize(res), "model": job.model,
                           "planner": {"name": job.planner.name, "options": dict(job.planner.options)},
                           "labels": {"table": job.cell.table, "variant": job.cell.variant, "seed": job.cell.seed},
                           "machine": machine(), "wall_s": time.perf_counter() - started[j]}
                store.put(job.key, job.cell.spec(job.mode), [f"{job.cell.table}/{job.cell.variant}"], payload)

        args = [(refs[i], jobs[j].planner, jobs[j].mode, self.profile.sim_steps) for j, i in tasks]
        desc = f"closed loop ({len(jobs)} cell-modes x {len(scenarios)} scenarios)"
        self.pool.map(evaluate_one, args, desc, on_done=done)
        return len(jobs)


def machine() -> dict[str, Any]:
    """CPU model and core count of this machine (for the results' provenance)."""
    model = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cpu": model, "cores": os.cpu_count(), "python": platform.python_version()}


def profile_for(quick: bool, max_scenarios: int | None = None, steps: int | None = None) -> Profile:
    base = QUICK if quick else FULL
    base = base if max_scenarios is None else replace(base, max_scenarios=max_scenarios)
    return base if steps is None else replace(base, steps=steps)


def run_experiment(name: str, data: Sequence[Path | str], out: Path | str, seeds: int = 3, workers: int = 1,
                   quick: bool = False, max_scenarios: int | None = None, ray_address: str | None = None,
                   progress: bool = True, log: Log = print, profile: Profile | None = None,
                   steps: int | None = None) -> ExperimentResult:
    """Compute (or reuse) every cell of table ``name`` and write its markdown table and plots;
    ``steps`` trains every row for that many optimizer steps (``Profile.steps``)."""
    from diffplan.experiments import plots, tables

    t0 = time.perf_counter()
    if name not in TABLES:
        raise DiffplanError(f"unknown experiment {name!r}; known: {', '.join(TABLES)}")
    if workers < 1:
        raise DiffplanError(f"--workers {workers}: at least 1")
    if max_scenarios is not None and max_scenarios < 0:
        raise DiffplanError(f"--max-scenarios {max_scenarios}: 0 (all) or more")
    paths = [Path(p) for p in data]
    missing = [p for p in paths if not p.exists()]
    if missing:
        raise DataError(missing[0], "--data", str(missing[0]), "does not exist")
    prof = profile or profile_for(quick, max_scenarios, steps)
    cells = table_cells(name, seeds, prof)
    root = Path(out)
    root.mkdir(parents=True, exist_ok=True)
    with ray_cluster(ray_address) as ray:
        run = _Run(root, paths, prof, Pool(workers, ray, progress), log)
        absent = run.unavailable(cells)
        for variant, why in absent.items():
            log(f"{name}/{variant}: absent, {why}")
        outcomes, computed = run.run([c for c in cells if c.variant not in absent])
    info = {"profile": prof.name + (f", {prof.steps} steps per row" if prof.steps else ""), "seeds": seeds,
            "machine": machine(), "data": [str(p) for p in paths]}
    md = tables.write_table(TABLES[name], outcomes, root, info, absent)
    pngs = plots.write_plots(TABLES[name], outcomes, root, absent)
    reused = sum(o.reused for o in outcomes)
    return ExperimentResult(name, root, md, tuple(pngs), tuple(outcomes), computed, reused, time.perf_counter() - t0)
