"""The demo's report: scores with their intervals, and the learned planner paired with each baseline."""

from __future__ import annotations

import pytest

from diffplan.commands.demo import PRETRAINED, _markdown, _paired_rows, _table_rows, training_setup
from diffplan.evaluation.runner import ScenarioResult
from diffplan.metrics import CLS_METRICS
from diffplan.training import pretrained
from diffplan.training.module import TRAIN_PRESETS


def _result(sid: str, value: float) -> ScenarioResult:
    return ScenarioResult(scenario_id=sid, scenario_type="t", source="sumo", score=value,
                          metrics={m: 1.0 for m in CLS_METRICS}, failure="")


def _results() -> dict[tuple[str, str], list[ScenarioResult]]:
    learned = [_result("a", 1.0), _result("b", 0.5), _result("c", 0.0)]
    idm = [_result("c", 0.0), _result("b", 0.25), _result("a", 0.5)]  # another order: paired by id
    return {("learned", "reactive"): learned, ("idm", "reactive"): idm, ("idm", "nonreactive"): idm}


def test_rows_carry_the_score_interval() -> None:
    rows = {(r["planner"], r["mode"]): r for r in _table_rows(_results())}
    learned = rows[("learned", "reactive")]
    assert learned["score"] == pytest.approx(50.0)
    low, high = learned["ci95"]
    assert 0.0 <= low < 50.0 < high <= 100.0


def test_paired_rows_compare_on_the_same_scenarios_and_mode() -> None:
    paired = _paired_rows(_results())
    # learned has no non-reactive run: only the reactive pair exists
    assert [(p["a"], p["b"], p["mode"]) for p in paired] == [("idm", "learned", "reactive")]
    p = paired[0]
    # per scenario B − A: a +50, b +25, c 0 -> mean 25
    assert p["difference"] == pytest.approx(25.0)
    assert (p["better"], p["worse"], p["same"]) == (2, 0, 1)
    assert p["ci95"][0] >= 0.0 and p["ci95"][1] <= 50.0


def test_markdown_shows_intervals_and_pairs() -> None:
    results = _results()
    info = {"data_note": "Data: x", "num_samples": 3, "augment": "interaction", "subjects": "designated",
            "sample_every_s": 2.0, "split": {}, "preset": "tiny", "init_text": "trained from random weights",
            "epochs": 1, "run": "r", "num_scenarios": 3, "wall_s": 1.0, "animation": "g.gif"}
    text = _markdown(_table_rows(results), _paired_rows(results), info)
    assert "3 samples (interaction augmentation, the designated ego as subject, one sample per 2 s)" in text
    assert "tiny preset, trained from random weights, 1 epochs" in text
    assert "95 % CI" in text
    assert "| idm → learned | reactive | +25.00 |" in text


def test_each_learned_row_is_paired_with_the_baselines_not_with_the_other() -> None:
    results = _results()
    results[("learned+post", "reactive")] = [_result("a", 1.0), _result("b", 1.0), _result("c", 1.0)]
    paired = _paired_rows(results, ("learned", "learned+post"))
    assert [(p["a"], p["b"]) for p in paired] == [("idm", "learned"), ("idm", "learned+post")]
    # per scenario B − A: a +50, b +75, c +100 -> mean 75
    assert paired[1]["difference"] == pytest.approx(75.0)
    assert (paired[1]["better"], paired[1]["worse"], paired[1]["same"]) == (3, 0, 0)


def test_fine_tuning_keeps_the_shipped_networks_recipe_and_only_it_starts_from_the_shipped_weights() -> None:
    from diffplan.training.train import resolve_configs

    (tuned_preset, tuned), (scratch_preset, scratch) = training_setup("pretrained", 2), training_setup("scratch", 5)
    (tm, tt), (sm, st) = resolve_configs(tuned_preset, tuned, None), resolve_configs(scratch_preset, scratch, None)
    shipped = pretrained.load("sumo-tiny").provenance
    assert shipped["commands"][-1].startswith(f"diffplan train --preset {tuned_preset} ")
    for k in ("batch_size", "perturb_prob", "start_repeats", "loss_velocity", "loss_velocity_form"):
        assert getattr(tt, k) == getattr(TRAIN_PRESETS["standard"], k), k
    assert (tm.ego_state_dropout, tm.plan_heading) == (0.75, "motion")
    # from scratch: the tiny preset's dropout and the network's own headings, both kept from before
    assert (sm.ego_state_dropout, sm.plan_heading) == (0.5, "model")
    assert (st.perturb_prob, st.start_repeats) == (0.5, 4)
    assert tt.init_from == PRETRAINED and st.init_from == ""
    assert (tt.epochs, st.epochs) == (2, 5)
    assert tt.lr < st.lr
    assert tt.warmup_epochs < st.warmup_epochs == 1.0
    with pytest.raises(ValueError, match="pretrained or scratch"):
        training_setup("imagenet", 1)
