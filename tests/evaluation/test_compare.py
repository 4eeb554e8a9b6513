"""``diffplan compare``: the paired comparison of two evaluation runs, checked by hand and against a
bootstrap written out here with NumPy, and its refusals of runs that cannot be compared."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from diffplan.cli import main
from diffplan.errors import DataError, DiffplanError
from diffplan.evaluation.compare import compare, read_run


def _write(path: Path, planner: str, scores: dict[str, float], mode: str = "nonreactive") -> Path:
    path.mkdir(parents=True, exist_ok=True)
    rows = [{"id": k, "type": "following_lane_without_lead", "source": "test", "score": v} for k, v in scores.items()]
    (path / "summary.json").write_text(json.dumps({"planner": planner, "mode": mode, "per_scenario": rows}))
    return path


A = {"s1": 1.0, "s2": 0.5, "s3": 0.0, "s4": 0.8, "s5": 0.9}
B = {"s1": 1.0, "s2": 0.9, "s3": 0.6, "s4": 0.7, "s6": 0.2}  # s5 only in A, s6 only in B


def test_difference_is_the_paired_mean_on_common_scenarios(tmp_path: Path) -> None:
    ref = read_run(_write(tmp_path / "a", "idm", A))
    other = read_run(_write(tmp_path / "b", "pdm-closed", B) / "summary.json")  # a folder or its file
    rows = compare([ref, other])
    pc = rows[1].paired
    assert pc is not None
    # by hand over s1..s4: (0 + 0.4 + 0.6 - 0.1) / 4 = 0.225
    assert pc.difference.mean == pytest.approx(22.5) and pc.difference.n == 4
    assert (pc.better, pc.worse, pc.same) == (2, 1, 1)
    assert pc.only_a == ("s5",) and pc.only_b == ("s6",)
    assert rows[1].common.mean == pytest.approx(80.0) and rows[1].reference.mean == pytest.approx(57.5)
    assert rows[0].common.mean == pytest.approx(64.0) and rows[0].common.n == 5
    # the interval is the percentile bootstrap of the per-scenario differences, resampled with seed 0
    diff = np.array([0.0, 0.4, 0.6, -0.1]) * 100
    means = diff[np.random.default_rng(0).integers(0, 4, size=(10_000, 4))].mean(axis=1)
    assert (pc.difference.low, pc.difference.high) == pytest.approx(tuple(np.quantile(means, [0.025, 0.975])))


def test_different_modes_or_nothing_in_common_are_refused(tmp_path: Path) -> None:
    ref = read_run(_write(tmp_path / "a", "idm", A))
    reactive = read_run(_write(tmp_path / "r", "idm", A, mode="reactive"))
    with pytest.raises(DataError, match=r"mode='reactive'.*not comparable"):
        compare([ref, reactive])
    assert compare([ref, reactive], allow_mixed_modes=True)[1].paired is not None
    with pytest.raises(DataError, match="no scenario in common"):
        compare([ref, read_run(_write(tmp_path / "c", "pdm-closed", {"x": 1.0}))])
    with pytest.raises(DiffplanError, match="at least one more"):
        compare([ref])


@pytest.mark.parametrize(("content", "match"), [
    (None, "no summary.json"),
    ("{not json", "not a JSON summary"),
    ('["a list"]', "a summary is a JSON object"),
    ('{"planner": "idm", "mode": "nonreactive"}', "per_scenario"),
    ('{"planner": "idm", "mode": "nonreactive", "per_scenario": [{"id": "s", "score": 1.5}]}',
     r"per_scenario\[0\].score=1.5"),
    ('{"planner": "idm", "mode": "nonreactive", "per_scenario": [{"id": "s", "score": NaN}]}', "score=nan"),
    ('{"planner": "idm", "mode": "nonreactive", "per_scenario": [{"id": "s", "score": 1}, {"id": "s", "score": 0}]}',
     "listed twice"),
    ('{"planner": 3, "mode": "nonreactive", "per_scenario": []}', "planner=3"),
])
def test_broken_summaries_name_file_field_and_value(tmp_path: Path, content: str | None, match: str) -> None:
    run = tmp_path / "run"
    run.mkdir()
    if content is not None:
        (run / "summary.json").write_text(content)
    with pytest.raises(DataError, match=match) as err:
        read_run(run)
    assert str(run / "summary.json") in str(err.value)


def test_cli_prints_the_table_and_writes_json(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    a, b = _write(tmp_path / "a", "idm", A), _write(tmp_path / "b", "pdm-closed", B)
    out = tmp_path / "cmp.json"
    assert main(["compare", str(a), str(b), "--labels", "IDM", "PDM", "-o", str(out)]) == 0
    text = capsys.readouterr().out
    assert "22.50" in text and "2 / 1 / 1" in text and "PDM" in text
    saved = json.loads(out.read_text())
    assert saved["reference"]["planner"] == "IDM" and saved["comparisons"][0]["num_common"] == 4
    assert saved["comparisons"][0]["difference"]["mean"] == pytest.approx(22.5)
    assert main(["compare", str(a), str(tmp_path / "missing")]) == 2  # one line, no traceback
    assert "no summary.json" in capsys.readouterr().err


def test_a_run_s_interval_is_the_one_evaluate_printed(tmp_path: Path) -> None:
    from diffplan.evaluation.stats import bootstrap_mean

    ordered = {"z": 0.1, "a": 1.0, "m": 0.4, "b": 0.0, "q": 0.9, "c": 0.7}  # not in id order
    ref = read_run(_write(tmp_path / "a", "idm", ordered))
    other = read_run(_write(tmp_path / "b", "pdm-closed", dict(reversed(list(ordered.items())))))
    rows = compare([ref, other])
    printed = bootstrap_mean(list(ordered.values()))  # what the summary's score_ci95 holds
    assert rows[0].common == printed and rows[1].reference == printed
    assert rows[1].common == bootstrap_mean(list(reversed(list(ordered.values()))))


def test_a_seed_group_is_scored_per_scenario_by_its_mean_and_shows_its_spread(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from diffplan.evaluation.compare import read_seeds

    ref = _write(tmp_path / "idm", "idm", {"s1": 0.5, "s2": 0.5, "s3": 0.5})
    seeds = [_write(tmp_path / f"s{i}", "learned", sc) for i, sc in enumerate(
        [{"s1": 1.0, "s2": 0.0, "s3": 0.5}, {"s1": 0.6, "s2": 0.2, "s3": 0.7}, {"s1": 0.8, "s2": 0.4, "s3": 0.3}])]
    group = read_seeds(seeds)
    # per scenario the mean over the seeds: s1 0.8, s2 0.2, s3 0.5; per seed 50, 50, 50
    assert group.scores == pytest.approx({"s1": 0.8, "s2": 0.2, "s3": 0.5})
    assert group.seed_scores == pytest.approx((50.0, 50.0, 50.0)) and group.seeds_text == "50.00 ± 0.00 (n=3)"
    pc = compare([read_run(ref), group])[1].paired
    assert pc is not None and pc.difference.mean == pytest.approx(0.0) and (pc.better, pc.worse) == (1, 1)
    assert read_seeds([seeds[0]]).seed_scores == ()  # one path: a plain run
    out = tmp_path / "cmp.json"
    assert main(["compare", str(ref), ",".join(map(str, seeds)), "-o", str(out)]) == 0
    assert "50.00 ± 0.00" in capsys.readouterr().out
    assert json.loads(out.read_text())["comparisons"][0]["seed_scores"] == pytest.approx([50.0, 50.0, 50.0])


def test_a_seed_group_must_share_planner_mode_and_scenarios(tmp_path: Path) -> None:
    from diffplan.evaluation.compare import read_seeds

    a = _write(tmp_path / "a", "learned", A)
    with pytest.raises(DataError, match=r"mode='reactive'.*share it"):
        read_seeds([a, _write(tmp_path / "r", "learned", A, mode="reactive")])
    with pytest.raises(DataError, match="planner='idm'"):
        read_seeds([a, _write(tmp_path / "i", "idm", A)])
    with pytest.raises(DataError, match=r"same scenarios.*missing \['s5'\], extra \['s6'\]"):
        read_seeds([a, _write(tmp_path / "b", "learned", {**{k: v for k, v in A.items() if k != "s5"}, "s6": 0.1})])


def test_seed_groups_are_also_compared_over_seeds_and_scenarios(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from diffplan.evaluation.compare import read_seeds
    from diffplan.evaluation.stats import seeds_and_scenarios_difference

    rng = np.random.default_rng(2)
    base = rng.uniform(0.2, 0.8, 60)
    ids = [f"s{i}" for i in range(60)]

    def group(name: str, gain: float) -> list[Path]:  # seed i adds offset i to every scenario
        return [_write(tmp_path / f"{name}{i}", "learned", dict(zip(ids, map(float, base + o + gain))))
                for i, o in enumerate((-0.1, 0.0, 0.1))]

    m1, m2 = group("m1-", 0.0), group("m2-", 0.02)
    pdm = _write(tmp_path / "pdm", "pdm-closed", dict(zip(ids, map(float, base))))
    rows = compare([read_seeds(m1), read_seeds(m2), read_run(pdm)], paired_seeds=True)
    assert rows[1].paired is not None and rows[1].paired.significant  # seed-averaged: +2 on every scenario
    over = rows[1].over_seeds
    assert over is not None and over.excludes_zero and over.low == pytest.approx(2.0)  # paired: +2 on each seed
    assert over == seeds_and_scenarios_difference(read_seeds(m1).runs, read_seeds(m2).runs, paired_seeds=True)
    # a single run against a group: its seeds alone are resampled, unpaired
    assert rows[2].over_seeds == seeds_and_scenarios_difference(read_seeds(m1).runs, (read_run(pdm).scores,))
    unpaired = compare([read_seeds(m1), read_seeds(m2)])[1].over_seeds
    assert unpaired is not None and not unpaired.excludes_zero  # the seeds' 10-point spread swamps +2
    assert compare([read_run(pdm), read_run(m1[0])])[1].over_seeds is None  # no seeds: no second interval

    out = tmp_path / "cmp.json"
    g1, g2 = ",".join(map(str, m1)), ",".join(map(str, m2))
    assert main(["compare", g1, g2, "--paired-seeds", "--labels", "M1", "M2", "-o", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "beyond the seeds' spread" in printed  # the footnote of the starred intervals
    c = json.loads(out.read_text())
    assert c["comparisons"][0]["significant_over_seeds"] is True
    assert c["comparisons"][0]["difference_over_seeds"]["low"] == pytest.approx(over.low)
    assert "paired seed by seed" in c["ci_method_over_seeds"]
    # seed groups of different sizes cannot be paired: one line naming the run and the counts
    assert main(["compare", g1, ",".join(map(str, m2[:2])), "--paired-seeds"]) == 2
    assert "seeds" in capsys.readouterr().err
    with pytest.raises(DataError, match=r"has 3 seed\(s\)"):
        compare([read_seeds(m1), read_seeds(m2[:2])], paired_seeds=True)
