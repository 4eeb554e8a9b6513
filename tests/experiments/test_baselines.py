"""The baselines table (issue 18): the paper's rows in its order, PlanTF, PLUTO with and without its
post-processing, the AsyncDriver-style row, Diffusion Planner, UrbanDriver, the absent row with its
reason, and the score's bootstrap interval over scenarios."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from diffplan.evaluation.stats import bootstrap_mean
from diffplan.experiments.cells import ASYNCDRIVER_SCHEDULE, DIFFUSION_PERTURB_PROB, FULL, TABLES, Cell, table_cells
from diffplan.experiments.runner import Outcome, outcome_summary, summarize
from diffplan.experiments.tables import COLUMNS, collect, score_interval, write_table
from diffplan.model.config import URBANDRIVER_TINY_UNROLL, preset
from diffplan.model.planner_model import PlannerModel
from diffplan.model.semantics.encoder import FEATURE_DIM
from diffplan.model.semantics.scheduler import SCHEDULES
from diffplan.training.module import TRAIN_PRESETS, apply_overrides

# paper Tables I and II (paper.tex, tab:baselines and tab:reac_baselines): row order, NR and R scores
PAPER = [("IDM", 56.16, 62.26), ("GC-PGP", 47.02, 44.29), ("UrbanDriver", 51.67, 49.06),
         ("PDM-Closed", 64.18, 62.26), ("PlanTF", 72.56, 60.34), ("PLUTO w/o refine", 74.26, 60.91),
         ("AsyncDriver", 74.27, 64.89), ("Diffusion Planner", 75.47, 68.50), ("PLUTO", 80.82, 76.88),
         ("Ours", 83.63, 78.29)]
ABSENT = {"GC-PGP"}


def _cells(seeds: int = 1) -> dict[str, Cell]:
    return {c.variant: c for c in table_cells("baselines", seeds) if c.seed in (0, None)}


def test_the_papers_rows_in_its_order_with_its_numbers() -> None:
    rows = TABLES["baselines"].rows
    assert [r.variant for r in rows] == ["Log replay", *(v for v, _, _ in PAPER)]
    assert {r.variant: (r.paper["nonreactive"][0], r.paper["reactive"][0]) for r in rows if r.paper} == {
        v: (nr, r) for v, nr, r in PAPER}
    assert {r.variant for r in rows if r.absent} == ABSENT
    cells = table_cells("baselines", 3)
    assert not ABSENT & {c.variant for c in cells}
    learned = [c for c in cells if c.trained]
    assert {c.variant for c in learned} == {"PlanTF", "PLUTO w/o refine", "AsyncDriver", "Diffusion Planner", "PLUTO",
                                            "UrbanDriver", "Ours"}
    assert all(c.modes == ("nonreactive", "reactive") for c in cells)
    # 3 seeds each, and the M-variants' training budget (the profile's settings, the tiny preset)
    for variant in {c.variant for c in learned}:
        mine = [c for c in learned if c.variant == variant]
        assert [c.seed for c in mine] == [0, 1, 2] and all(c.preset == FULL.preset for c in mine)
        assert all(dict(c.train).items() >= dict(FULL.train).items() for c in mine)


def test_plantf_row_trains_plantfs_network_on_the_unaugmented_data() -> None:
    plantf, m0 = _cells()["PlanTF"], table_cells("components", 1)[0]
    assert m0.variant == "M0" and plantf.data == m0.data and plantf.llm is None and plantf.options == ()
    train = dict(plantf.train)
    assert (train["architecture"], train["ego_state_dropout"], train["perturb_prob"]) == ("plantf", 0.75, 0.5)
    model_cfg, train_cfg = apply_overrides(preset(plantf.preset), TRAIN_PRESETS[plantf.preset],
                                           plantf.training_overrides())
    assert model_cfg.architecture == "plantf" and not model_cfg.refine and model_cfg.semantic_dim == 0
    assert (model_cfg.dim, model_cfg.num_modes) == (preset("tiny").dim, preset("tiny").num_modes)
    assert train_cfg.perturb_prob == 0.5 and train_cfg.epochs == dict(FULL.train)["epochs"]
    assert PlannerModel(model_cfg).plantf is not None


def test_diffusion_planner_row_trains_its_network_on_the_unaugmented_data() -> None:
    diffusion, m0 = _cells()["Diffusion Planner"], table_cells("components", 1)[0]
    assert diffusion.data == m0.data and diffusion.llm is None and diffusion.options == ()
    train = dict(diffusion.train)
    assert (train["architecture"], train["num_modes"], train["perturb_prob"]) == ("diffusion", 1, 0.5)
    assert DIFFUSION_PERTURB_PROB == 0.5
    model_cfg, train_cfg = apply_overrides(preset(diffusion.preset), TRAIN_PRESETS[diffusion.preset],
                                           diffusion.training_overrides())
    assert model_cfg.architecture == "diffusion" and not model_cfg.refine and model_cfg.semantic_dim == 0
    tiny = preset("tiny")
    assert (model_cfg.dim, model_cfg.encoder_layers, model_cfg.decoder_layers) == (tiny.dim, tiny.encoder_layers,
                                                                                   tiny.decoder_layers)
    assert train_cfg.perturb_prob == 0.5 and train_cfg.epochs == dict(FULL.train)["epochs"]
    assert PlannerModel(model_cfg).diffusion is not None


def test_urbandriver_row_trains_the_tiny_presets_network_closed_loop() -> None:
    urban, m0 = _cells()["UrbanDriver"], table_cells("components", 1)[0]
    assert urban.data == m0.data and urban.llm is None and urban.options == ()
    train = dict(urban.train)
    assert (train["architecture"], train["num_modes"], train["urbandriver_unroll"]) == ("urbandriver", 1,
                                                                                       URBANDRIVER_TINY_UNROLL)
    assert "perturb_prob" not in train  # l5kit perturbs only its open-loop model's samples
    model_cfg, train_cfg = apply_overrides(preset(urban.preset), TRAIN_PRESETS[urban.preset],
                                           urban.training_overrides())
    assert model_cfg == preset("urbandriver-tiny") and model_cfg.urbandriver_unroll > 0
    assert train_cfg.perturb_prob == 0.0 and train_cfg.epochs == dict(FULL.train)["epochs"]
    assert PlannerModel(model_cfg).urbandriver is not None


def test_pluto_with_and_without_post_processing_share_one_model() -> None:
    cells = _cells()
    pluto, bare = cells["PLUTO"], cells["PLUTO w/o refine"]
    assert pluto.model_spec() == bare.model_spec()  # trained once
    assert dict(pluto.options) == {"post": "pdm"} and bare.options == ()
    assert bare.spec("reactive") == table_cells("components", 1)[0].spec("reactive")  # our M0's own result
    assert pluto.spec("reactive") != bare.spec("reactive")


def test_asyncdriver_is_m3_without_refinement_on_a_fixed_interval() -> None:
    cells = _cells()
    async_, ours = cells["AsyncDriver"], cells["Ours"]
    a, o = dict(async_.train), dict(ours.train)
    assert "refine" not in a and o["refine"] is True  # no refinement
    assert a["semantic_dim"] == FEATURE_DIM and a["semantic_gate"] is True and async_.llm == ours.llm  # LLM branch on
    schedule = SCHEDULES[dict(async_.options)["schedule"]]
    assert schedule.name == ASYNCDRIVER_SCHEDULE and schedule.mode == "fixed" and schedule.interval == 3
    assert dict(ours.options)["schedule"] == "adaptive"
    # the scheduler and the refinement are all that separate it from M3
    assert async_.data == ours.data
    assert {k for k in o.keys() | a.keys() if o.get(k) != a.get(k)} == {"refine", "refine_categories"}
    assert {k for k, v in dict(ours.options).items() if dict(async_.options).get(k) != v} == {"schedule"}


def _result(sid: str, score: float) -> dict[str, Any]:
    return {"scenario_id": sid, "score": score, "failure": "", "metrics": dict.fromkeys(m for m, _ in COLUMNS),
            "planner_ms_p50": 1.0, "planner_ms_p99": 2.0, "planner_ms_mean": 1.5, "steps": 10}


def test_absent_rows_and_the_bootstrap_interval_in_the_table(tmp_path: Path) -> None:
    # two seeds of PlanTF on three scenarios; averaged over the seeds: 0.75, 0.5, 0.5
    per_seed = [{"a": 1.0, "b": 0.5, "c": 0.25}, {"a": 0.5, "b": 0.5, "c": 0.75}]
    results = [[_result(k, v) for k, v in scores.items()] for scores in per_seed]
    summaries = [outcome_summary({"summary": summarize(r), "results": r}) for r in results]
    assert summaries[0]["scenario_scores"] == per_seed[0] and summaries[0]["score"] == pytest.approx(175 / 3)
    cells = [c for c in table_cells("baselines", 2) if c.variant == "PlanTF"]
    outcomes = [Outcome(c, m, f"k{c.seed}{m}", summaries[c.seed or 0], None, False) for c in cells for m in c.modes]
    rows = {(r.variant, r.mode): r for r in collect(TABLES["baselines"], outcomes)}
    ci = score_interval(rows[("PlanTF", "reactive")])
    assert ci == bootstrap_mean([0.75, 0.5, 0.5]) and ci is not None and ci.n == 3
    assert ci.mean == pytest.approx(175 / 3) and ci.low < ci.mean < ci.high
    assert score_interval(rows[("GC-PGP", "reactive")]) is None
    # a summary without per-scenario scores: no interval rather than one over some seeds
    old = {k: v for k, v in summaries[1].items() if k != "scenario_scores"}
    mixed = [Outcome(c, m, f"k{c.seed}{m}", old if c.seed else summaries[0], None, False)
             for c in cells for m in c.modes]
    assert score_interval(next(r for r in collect(TABLES["baselines"], mixed) if r.variant == "PlanTF")) is None
    md = write_table(TABLES["baselines"], outcomes, tmp_path,
                     {"profile": "test", "seeds": 2, "machine": {"cpu": "x", "cores": 2}}).read_text()
    line = next(ln for ln in md.splitlines() if ln.startswith("| PlanTF"))
    assert [c.strip() for c in line.split("|")[3:5]] == ["58.33 ± 0.00", f"[{ci.low:.2f}, {ci.high:.2f}]"]
    pgp = [ln for ln in md.splitlines() if ln.startswith("| GC-PGP")]
    assert len(pgp) == 2 and all("absent: not built: PGP" in ln for ln in pgp)
    assert [[c.strip() for c in ln.split("|")][-3:-1] for ln in pgp] == [["-", "47.02"], ["-", "44.29"]]
    assert all(ln.split("|")[3].strip() == "-" for ln in pgp)  # no score of ours
    for name in ("Diffusion Planner", "UrbanDriver"):  # real rows (no outcome in this test)
        real = [ln for ln in md.splitlines() if ln.startswith(f"| {name}")]
        assert len(real) == 2 and not any("absent" in ln for ln in real)
