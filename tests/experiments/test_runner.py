"""End to end on generated SUMO traffic: a tiny ``baselines`` run (rule-based rows, PlanTF, PLUTO
with and without post-processing, AsyncDriver-style and M3 with their LLM stage, Diffusion
Planner, UrbanDriver), then resume:
finished cells are skipped, a corrupted result is recomputed, and a recomputation in worker
processes gives the same per-scenario results."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest

from diffplan.cli import main
from diffplan.experiments.cells import QUICK, LLMOptions
from diffplan.experiments.runner import run_experiment
from diffplan.experiments.store import ResultStore

# two recordings (the dataset's rule sends the second to validation = the test scenarios),
# one 3 s scenario, one epoch, a four-step LLM alignment
PROFILE = replace(QUICK, name="test", max_scenarios=1, sim_steps=30,
                  llm=LLMOptions(epochs=1, batch_size=8, max_steps=2),
                  train=(("epochs", 1), ("batch_size", 16), ("warmup_epochs", 0.0), ("dim", 32), ("num_modes", 4),
                         ("fourier_bands", 8)))


@pytest.fixture(scope="module")
def sumo(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from diffplan.scenario import sumo_gen

    logs = tmp_path_factory.mktemp("sumo")
    for seed in (0, 1):
        sumo_gen.generate("cross", logs, minutes=0.6, seed=seed)
    return logs


def test_baselines_end_to_end_and_resume(sumo: Path, tmp_path: Path) -> None:
    out = tmp_path / "exp"
    lines: list[str] = []
    first = run_experiment("baselines", [sumo], out, seeds=1, progress=False, log=lines.append, profile=PROFILE)
    assert first.computed == 20 and first.reused == 0  # 10 rows with a planner x 2 modes
    split = json.loads((out / "benchmark" / "test_split.json").read_text())
    assert len(split["scenario_ids"]) == 1 and all(i.startswith("cross_s1") for i in split["scenario_ids"])
    rows = json.loads((out / "baselines.json").read_text())["rows"]
    assert [(r["variant"], r["mode"]) for r in rows][:11] == [(v, "nonreactive") for v in (
        "Log replay", "IDM", "GC-PGP", "UrbanDriver", "PDM-Closed", "PlanTF", "PLUTO w/o refine", "AsyncDriver",
        "Diffusion Planner", "PLUTO", "Ours")]
    by = {(r["variant"], r["mode"]): r for r in rows}
    # log replay in non-reactive mode drives the expert's own future: nothing can be at fault
    assert by[("Log replay", "nonreactive")]["metrics"]["no_ego_at_fault_collisions"] == [100.0]
    assert all(r["num_scenarios"] == [1] and 0.0 <= r["score"]["mean"] <= 100.0 for r in rows if not r["absent"])
    assert {r["variant"] for r in rows if r["absent"]} == {"GC-PGP"}
    assert by[("Ours", "reactive")]["train_samples"][0] > 0
    ci = by[("PlanTF", "reactive")]["score"]["ci95"]  # over the one test scenario: a point
    assert ci["n"] == 1 and ci["low"] == ci["high"] == pytest.approx(by[("PlanTF", "reactive")]["score"]["mean"])
    # the learned rows ran the trained models: M3 with its semantic branch and LLM run
    store = ResultStore(out / "results")
    ours = next(o for o in first.outcomes if o.cell.variant == "Ours")
    entry = store.get(ours.key)
    assert entry is not None and "llm" in entry.payload["planner"]["options"]
    assert entry.payload["planner"]["options"]["schedule"] == "adaptive"
    md = first.markdown.read_text()
    assert "| IDM | rule-based |" in md and "56.16" in md

    again = run_experiment("baselines", [sumo], out, seeds=1, progress=False, log=lines.append, profile=PROFILE)
    assert again.computed == 0 and again.reused == 20
    assert [o.summary for o in again.outcomes] == [o.summary for o in first.outcomes]

    # both IDM results corrupted: two evaluation tasks, run in two worker processes
    paths = [store.path(o.key) for o in first.outcomes if o.cell.variant == "IDM"]
    before = [json.loads(p.read_text())["payload"]["results"] for p in paths]
    for p in paths:
        p.write_text(p.read_text()[:100])
    third = run_experiment("baselines", [sumo], out, seeds=1, workers=2, progress=False, log=lines.append,
                           profile=PROFILE)
    assert third.computed == 2 and third.reused == 18
    assert any("unreadable" in ln for ln in lines)
    after = [json.loads(p.read_text())["payload"]["results"] for p in paths]
    strip = ("planner_ms_p50", "planner_ms_p99", "planner_ms_mean")  # timings differ, outcomes must not
    assert [[{k: v for k, v in r.items() if k not in strip} for r in rows] for rows in after] == [
        [{k: v for k, v in r.items() if k not in strip} for r in rows] for rows in before]


def test_cli_rejects_bad_requests(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["experiment", "components", "--data", str(tmp_path / "none"), "-o", str(tmp_path / "o")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert main(["experiment", "components", "--data", str(tmp_path), "-o", str(tmp_path / "o"),
                 "--seeds", "0"]) == 2
    assert "at least one seed" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["experiment", "hard20", "--data", str(tmp_path), "-o", str(tmp_path / "o")])
    assert not (tmp_path / "o").exists()


def test_the_benchmark_drops_candidates_where_the_tracked_expert_leaves_the_map(tmp_path: Path,
                                                                              monkeypatch: pytest.MonkeyPatch) -> None:
    """The coverage rule is applied to the tracked log replay: a candidate on which it fails
    drivable-area compliance is no test scenario, and the split file says why."""
    from diffplan.evaluation.runner import ScenarioResult
    from diffplan.experiments.runner import Pool, _Run
    from tests.evaluation.test_evaluation import scenarios

    cand = scenarios()

    def bare_run(out: Path) -> _Run:  # a run over no input files (the candidates are given)
        run = _Run.__new__(_Run)
        run.out, run.data, run.profile, run.pool, run.log = out, [], PROFILE, Pool(progress=False), print
        run.inputs, run.art = [], out / "artefacts"
        return run

    run = bare_run(tmp_path)

    def fake(cand, planner, purpose, desc):  # type: ignore[no-untyped-def]
        assert planner == "log-replay"
        return [ScenarioResult(s.id, "", "", 0.0 if s.id == "crash" else 1.0,
                               {"drivable_area_compliance": 0.0 if s.id == "crash" else 1.0}, "",
                               {"drivable_area_compliance": "corner 0.34 m off"} if s.id == "crash" else {})
                for s in cand]

    monkeypatch.setattr(run, "_stored_results", fake)
    kept, dropped = run._covered(cand)
    assert [s.id for s in kept] == ["free"] and dropped == {"crash": "corner 0.34 m off"}
    # and for real: the tracked replay of both hand scenes stays on the road
    kept, dropped = bare_run(tmp_path / "real")._covered(cand)
    assert [s.id for s in kept] == [s.id for s in cand] and dropped == {}


def test_generalization_end_to_end_rows_without_training_data_are_absent(sumo: Path, tmp_path: Path) -> None:
    """On SUMO data alone: M1 on every source and on the ``sumo`` group train (on the same samples,
    as two models, each for the step budget of 3), PDM-Closed is the reference, and the groups the
    data has no training sample of are absent with that reason, in the log, the table and its JSON;
    the heat map is written."""
    out = tmp_path / "exp"
    lines: list[str] = []
    res = run_experiment("generalization", [sumo], out, seeds=1, progress=False, log=lines.append,
                         profile=replace(PROFILE, steps=3))
    assert res.computed == 6  # all, sumo, PDM-Closed x 2 modes
    rows = {(r["variant"], r["mode"]): r for r in json.loads((out / "generalization.json").read_text())["rows"]}
    for group, sources in (("urban", "commonroad-sind, tafbw"), ("motorway", "commonroad-exid, commonroad-highd")):
        assert rows[(group, "reactive")]["absent"] == f"the data holds no training samples from {sources}"
        assert any(ln.startswith(f"generalization/{group}: absent") for ln in lines)
    assert rows[("sumo", "nonreactive")]["train_samples"] == rows[("all", "nonreactive")]["train_samples"]
    assert sorted((o.cell.variant, o.model["global_step"]) for o in res.outcomes if o.model) == [
        ("all", 3), ("all", 3), ("sumo", 3), ("sumo", 3)]  # one model per row, both modes: the budget exactly
    trained = [o for o in res.outcomes if o.cell.variant == "sumo"]
    assert trained and json.loads((Path(trained[0].model["run"]) / "config.json").read_text())["train"][
        "train_sources"] == "sumo"
    assert set(rows[("sumo", "reactive")]["test_groups"]) == {"sumo"}
    md = res.markdown.read_text()
    assert "| test: sumo (1) |" in md and "absent: the data holds no training samples from nuscenes" not in md
    assert "absent: the data holds no training samples from av2-forecasting, av2-sensor, nuscenes, waymo" in md
    assert [p.name for p in res.plots] == ["generalization_heatmap.png"]
    assert "Profile: test, 3 steps per row." in md
