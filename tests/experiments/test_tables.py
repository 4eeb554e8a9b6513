"""Table formatting: rows in the paper's order, the paper's side column, and the plots."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from diffplan.experiments.cells import TABLES, Cell, table_cells
from diffplan.experiments.plots import write_plots
from diffplan.experiments.runner import Outcome
from diffplan.experiments.tables import COLUMNS, write_table

MACHINE = {"cpu": "test cpu", "cores": 2, "python": "3"}


def summary(score: float, ms: float = 10.0) -> dict[str, Any]:
    return {"score": score, "num_scenarios": 4, "num_planner_failures": 0, "step_ms_p50": ms, "step_ms_p99": ms,
            "step_ms_mean": ms,
            "metrics": {m: score + 10 for m, _ in COLUMNS}}


def outcomes(cells: list[Cell], score: dict[tuple[str, int | None], float]) -> list[Outcome]:
    return [Outcome(c, m, f"k{i}", summary(score[(c.variant, c.seed)], 5.0 + (c.seed or 0)),
                    {"train_samples": 100}, False) for i, c in enumerate(cells) for m in c.modes]


def test_components_table_in_paper_layout(tmp_path: Path) -> None:
    cells = [c for c in table_cells("components", 3) if not c.variant.endswith("(SmolLM2)")]  # as if not installed
    order = ["M0", "M1", "M1+Opt", "M2", "M3*", "M3"]
    scores = {(c.variant, c.seed): 50.0 + 10 * order.index(c.variant) + 2 * (c.seed or 0) for c in cells}
    md = write_table(TABLES["components"], outcomes(cells, scores), tmp_path,
                     {"profile": "full", "seeds": 3, "machine": MACHINE}).read_text()
    assert md.index("non-reactive (CLS-NR)") < md.index("reactive (CLS-R)")
    assert "test cpu, 2 cores" in md
    md = md[md.index("reactive (CLS-R)"):]  # the paper's half
    lines = [ln for ln in md.splitlines() if ln.startswith("| M") and not ln.startswith("| Model")]
    assert [ln.split("|")[1].strip() for ln in lines] == [*order, "M3 (SmolLM2)"]
    assert [c.strip() for c in lines[-1].split("|")[3:5]] == ["-", "-"]  # a row without outcomes reads "-"
    m0 = [c.strip() for c in lines[0].split("|")[1:-1]]
    # seeds 0, 1, 2 -> 50, 52, 54: mean 52, sample std 2; metric columns +10; paper 60.43
    assert m0 == ["M0", "IL Planner", "52.00 ± 2.00", "-", *["62.0 ± 2.0"] * 7, "3", "60.43"]  # no scenario scores
    header = next(ln for ln in md.splitlines() if ln.startswith("| Model"))
    assert [h.strip() for h in header.split("|")[1:-1]] == ["Model", "Description", "Score", "95 % CI", "Drivable",
                                                           "Direct.", "Comf.", "Prog.", "Coll.", "Lim.", "TTC",
                                                           "seeds", "paper Score"]
    data = json.loads((tmp_path / "components.json").read_text())
    m3 = next(r for r in data["rows"] if r["variant"] == "M3" and r["mode"] == "reactive")
    assert m3["score"]["per_seed"] == [100.0, 102.0, 104.0] and m3["paper"]["score"] == 78.29
    ours = next(ln for ln in lines if ln.startswith("| M1+Opt"))
    assert ours.split("|")[-2].strip() == "-"  # no paper number


def test_baselines_have_one_table_per_mode_and_runtime_tables_have_ms(tmp_path: Path) -> None:
    cells = table_cells("baselines", 2)
    md = write_table(TABLES["baselines"], outcomes(cells, {(c.variant, c.seed): 40.0 for c in cells}), tmp_path,
                     {"profile": "quick", "seeds": 2, "machine": MACHINE}).read_text()
    assert md.index("non-reactive (CLS-NR)") < md.index("reactive (CLS-R)")
    idm = [ln for ln in md.splitlines() if ln.startswith("| IDM")]
    assert [ln.split("|")[3].strip() for ln in idm] == ["40.00", "40.00"]  # deterministic: no ± part
    assert [ln.split("|")[-3].strip() for ln in idm] == ["-", "-"]  # no seeds
    assert [ln.split("|")[-2].strip() for ln in idm] == ["56.16", "62.26"]
    sched = table_cells("schedules", 2)
    out = outcomes(sched, {(c.variant, c.seed): 70.0 for c in sched})
    md = write_table(TABLES["schedules"], out, tmp_path, {"profile": "quick", "seeds": 2, "machine": MACHINE})
    row = next(ln for ln in md.read_text().splitlines() if "`every-step`" in ln)
    assert [c.strip() for c in row.split("|")[2:-1]] == ["70.00 ± 0.00", "5.5 ± 0.7", "2", "80.46", "477"]
    pngs = write_plots(TABLES["schedules"], out, tmp_path)
    assert [p.name for p in pngs] == ["schedules_score_vs_runtime.png"]
    assert pngs[0].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    aug = table_cells("augmentation", 1)
    pngs = write_plots(TABLES["augmentation"], outcomes(aug, {(c.variant, c.seed): 60.0 for c in aug}), tmp_path)
    assert [p.name for p in pngs] == ["augmentation_score_vs_radius.png"] and pngs[0].stat().st_size > 1000


def test_the_generalization_table_breaks_scores_down_by_test_group(tmp_path: Path) -> None:
    """Hand-computed: two highD (motorway) and two SinD (urban) test scenarios, two seeds."""
    cells = [c for c in table_cells("generalization", 2) if c.variant in ("motorway", "PDM-Closed")]
    sources = {"a": "commonroad-highd", "b": "commonroad-highd", "c": "commonroad-sind", "d": "commonroad-sind"}
    scores = {("motorway", 0): {"a": 1.0, "b": 0.8, "c": 0.2, "d": 0.4},
              ("motorway", 1): {"a": 0.9, "b": 0.7, "c": 0.3, "d": 0.1},
              ("PDM-Closed", None): {"a": 0.5, "b": 0.5, "c": 1.0, "d": 1.0}}
    outs = []
    for c in cells:
        for m in c.modes:
            per = scores[(c.variant, c.seed)]
            s = summary(100 * sum(per.values()) / 4) | {"scenario_scores": per, "scenario_sources": sources}
            outs.append(Outcome(c, m, f"{c.variant}{c.seed}{m}", s, {"train_samples": 100}, False))
    md = write_table(TABLES["generalization"], outs, tmp_path, {"profile": "full", "seeds": 2, "machine": MACHINE})
    text = md.read_text()
    nr = text[text.index("non-reactive (CLS-NR)"):text.index("reactive (CLS-R)")]
    header = next(ln for ln in nr.splitlines() if ln.startswith("| Trained on"))
    assert [h.strip() for h in header.split("|")[1:-1]] == ["Trained on", "Description", "test: urban (2)",
                                                           "test: motorway (2)", "all (4)", "train samples", "seeds"]
    row = next(ln for ln in nr.splitlines() if ln.startswith("| motorway"))
    cols = [c.strip() for c in row.split("|")[1:-1]]
    # urban per seed: (0.2 + 0.4) / 2 = 30, (0.3 + 0.1) / 2 = 20; motorway 90, 80; all 60, 50. The
    # interval over two scenarios' seed means (urban 0.25, 0.25; motorway 0.95, 0.75) spans them
    assert cols[2:4] == ["25.00 ± 7.07 [25.00, 25.00]", "85.00 ± 7.07 [75.00, 95.00]"]
    assert cols[4].startswith("55.00 ± 7.07 [25.00, ")  # 4 scenario means 0.95, 0.75, 0.25, 0.25
    pdm = [c.strip() for c in next(ln for ln in nr.splitlines() if ln.startswith("| PDM-Closed")).split("|")[1:-1]]
    assert pdm[2:4] == ["100.00 [100.00, 100.00]", "50.00 [50.00, 50.00]"] and pdm[-1] == "-"
    data = json.loads((tmp_path / "generalization.json").read_text())
    mw = next(r for r in data["rows"] if r["variant"] == "motorway" and r["mode"] == "reactive")
    assert mw["test_groups"]["motorway"]["per_seed"] == pytest.approx([90.0, 80.0])
    assert mw["test_groups"]["urban"]["scenarios"] == 2
    (png,) = write_plots(TABLES["generalization"], outs, tmp_path)
    assert png.name == "generalization_heatmap.png" and png.stat().st_size > 10_000


def test_each_table_reports_its_claims_as_paired_comparisons(tmp_path: Path) -> None:
    """Hand-computed: M1 against M0 on four scenarios, two seeds each; M2 has no per-scenario scores."""
    from diffplan.evaluation.stats import paired_difference, seeds_and_scenarios_difference

    cells = [c for c in table_cells("components", 2) if c.variant in ("M0", "M1", "M2")]
    per = {("M0", 0): {"a": 0.2, "b": 0.4, "c": 0.6, "d": 0.8}, ("M0", 1): {"a": 0.4, "b": 0.4, "c": 0.6, "d": 0.6},
           ("M1", 0): {"a": 0.5, "b": 0.5, "c": 0.6, "d": 0.9}, ("M1", 1): {"a": 0.5, "b": 0.3, "c": 0.6, "d": 0.9}}
    outs = []
    for c in cells:
        for m in c.modes:
            scores = per.get((c.variant, c.seed))
            s = summary(50.0) | ({"scenario_scores": scores} if scores else {})
            outs.append(Outcome(c, m, f"{c.variant}{c.seed}{m}", s, {"train_samples": 100}, False))
    md = write_table(TABLES["components"], outs, tmp_path, {"profile": "full", "seeds": 2, "machine": MACHINE})
    text = md.read_text()
    r = text[text.index("Paired comparisons, reactive (CLS-R)"):]
    rows = [[c.strip() for c in ln.split("|")[1:-1]] for ln in r.splitlines() if ln.startswith("| M")]
    # only M1 - M0 can be answered: M2 has no per-scenario scores, the others no outcomes
    assert [row[:2] for row in rows] == [["M1", "M0"]]
    # seed means M1: a .5 b .4 c .6 d .9; M0: a .3 b .4 c .6 d .7 -> differences +20, 0, 0, +20: mean +10
    diff, over, bws, paper = rows[0][2:]
    assert diff.startswith("10.00 [") and bws == "2 / 0 / 2" and paper == "+5.17"  # 65.60 - 60.43
    m0 = [per[("M0", 0)], per[("M0", 1)]]
    m1 = [per[("M1", 0)], per[("M1", 1)]]
    assert over == str(seeds_and_scenarios_difference(m0, m1))
    nr = text[text.index("Paired comparisons, non-reactive"):text.index("**reactive (CLS-R)**")]
    (nr_row,) = [ln for ln in nr.splitlines() if ln.startswith("| M1 | M0")]
    assert nr_row.split("|")[-2].strip() == "-"  # the paper has no CLS-NR ablation
    data = json.loads((tmp_path / "components.json").read_text())
    c_nr, c_r = data["comparisons"]
    assert c_nr["mode"] == "nonreactive" and c_nr["paper_difference"] is None
    assert (c_r["b"], c_r["a"], c_r["mode"], c_r["better"], c_r["same"]) == ("M1", "M0", "reactive", 2, 2)
    expected = paired_difference({"a": .3, "b": .4, "c": .6, "d": .7}, {"a": .5, "b": .4, "c": .6, "d": .9})
    assert c_r["difference"]["low"] == pytest.approx(expected.difference.low)
    assert c_r["significant"] is expected.significant and c_r["paper_difference"] == pytest.approx(5.17)


def test_the_generalization_comparisons_are_per_test_group() -> None:
    from diffplan.experiments.tables import collect, table_comparisons

    cells = [c for c in table_cells("generalization", 1) if c.variant in ("all", "urban")]
    sources = {"a": "commonroad-highd", "c": "commonroad-sind", "d": "commonroad-sind"}
    per = {"all": {"a": 0.5, "c": 0.5, "d": 0.5}, "urban": {"a": 0.0, "c": 0.9, "d": 0.7}}
    outs = [Outcome(c, m, f"{c.variant}{m}", summary(50.0) | {"scenario_scores": per[c.variant],
                                                                "scenario_sources": sources}, {}, False)
            for c in cells for m in c.modes]
    found = table_comparisons(TABLES["generalization"], collect(TABLES["generalization"], outs))
    nr = {(c.b, c.a, c.group): c for c in found if c.mode == "nonreactive"}
    assert sorted(nr) == [("urban", "all", "all"), ("urban", "all", "motorway"), ("urban", "all", "urban")]
    assert nr[("urban", "all", "urban")].paired.difference.mean == pytest.approx(30.0)  # +40, +20
    assert nr[("urban", "all", "motorway")].paired.difference.mean == pytest.approx(-50.0)
    assert nr[("urban", "all", "all")].over_seeds is None  # one seed a side: nothing to resample over seeds


def test_every_comparison_names_rows_of_its_table() -> None:
    from diffplan.experiments.cells import Row, TableDef

    with pytest.raises(ValueError, match="must name two different rows"):
        TableDef("t", "T", ("reactive",), "score", (Row("A", "a"), Row("B", "b")), comparisons=(("A", "C"),))
    assert all(t.comparisons for t in TABLES.values())
