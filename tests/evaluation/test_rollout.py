"""Run records (``evaluation.rollout``): what a closed-loop run leaves for the board and for MCAP.

Checked against the simulator's own log and the planner's trajectories (not against the record's
own output), through a JSON round trip, against hostile files, and end to end through
``diffplan evaluate`` on real TAF-BW scenarios with ``--mcap`` read back by the ``mcap`` reader.
"""

from __future__ import annotations

import gzip
import json
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from diffplan.cli import main
from diffplan.errors import DataError
from diffplan.evaluation import rollout
from diffplan.evaluation.planners import PlannerSpec
from diffplan.evaluation.rollout import (
    CANDIDATE_STRIDE,
    MAX_CANDIDATES,
    MAX_PREDICTED,
    PLAN_STRIDE,
    PREDICTION_STRIDE,
    from_run,
)
from diffplan.evaluation.runner import evaluate, evaluate_scenario
from diffplan.sim.simulator import SimConfig
from tests.scenes import road_scenario
from tests.viz.mcap_read import read_mcap


@pytest.fixture(scope="module")
def pdm_run() -> tuple:
    scn = road_scenario([(0, 0, 0, 10.0), (40, 0, 0, 6.0), (30, 3.5, 0, 12.0)], steps=101)
    scn = replace(scn, id="road/with lead", metadata=replace(scn.metadata, scenario_type="following_lane_with_lead"))
    result, run = evaluate_scenario(scn, PlannerSpec("pdm-closed"), SimConfig())
    return result, run, from_run(run, result)


def test_the_record_is_the_runs_log_plans_and_candidates(pdm_run: tuple) -> None:
    result, run, rec = pdm_run
    log = run.log
    assert rec.scenario_id == "road/with lead" and rec.planner == log.planner and rec.score == result.score
    assert rec.num_steps == log.num_steps
    np.testing.assert_allclose(rec.ego[:, :2], log.ego.center(log.vehicle))
    np.testing.assert_allclose(rec.ego[:, 3], log.ego.speed)
    assert rec.ego_size == (log.vehicle.length, log.vehicle.width)
    # the two other vehicles, at every step they are observed, as the run saw them
    assert sorted(rec.agent_ids) == sorted(str(i) for i in log.agents.ids)
    row = list(log.agents.ids).index(rec.agent_ids[0])
    ok = log.agents.valid[row]
    np.testing.assert_allclose(rec.agents[0, ok, 0], log.agents.x[row, ok])
    assert np.isnan(rec.agents[0, ~ok]).all()
    # every executed step's plan: its box-centre path at every PLAN_STRIDE-th point
    assert len(rec.plans) == len(run.plans) == log.num_steps - 1
    d = log.vehicle.rear_axle_to_center
    p = run.plans[10].poses[PLAN_STRIDE - 1:: PLAN_STRIDE]
    np.testing.assert_allclose(rec.plans[10, : len(p)], np.column_stack([p[:, 0] + d * np.cos(p[:, 2]),
                                                                          p[:, 1] + d * np.sin(p[:, 2])]))
    # PDM-Closed's proposals, best first, at most MAX_CANDIDATES
    c = run.plans[10].candidates
    assert c is not None and rec.candidates.shape[1] == min(len(c), MAX_CANDIDATES)
    first = c[0, CANDIDATE_STRIDE - 1:: CANDIDATE_STRIDE]
    np.testing.assert_allclose(rec.candidates[10, 0, : len(first), 0], first[:, 0] + d * np.cos(first[:, 2]))


def test_pdm_candidates_are_its_proposals_best_first() -> None:
    from diffplan.evaluation.planners import build_planner
    from diffplan.sim.simulator import run_scenario

    scn = road_scenario([(0, 0, 0, 10.0), (40, 0, 0, 6.0)], steps=40)
    planner = build_planner(PlannerSpec("pdm-closed"), scn)
    run = run_scenario(scn, planner, SimConfig())
    step = planner.last_step
    order = np.argsort(-step.scores.total, kind="stable")
    np.testing.assert_array_equal(run.plans[-1].candidates[:, :, 0], step.rollouts.x[order])


def test_round_trip_keeps_everything_to_the_centimetre(pdm_run: tuple, tmp_path: Path) -> None:
    _, _, rec = pdm_run
    path = rollout.write(rec, tmp_path / f"{rollout.safe_name(rec.scenario_id)}.json.gz")
    assert path.name == "road_with_lead.json.gz"
    back = rollout.read(path)
    for name in ("times", "ego", "expert", "agents", "plans", "candidates", "agent_size", "predictions"):
        a, b = getattr(rec, name), getattr(back, name)
        assert a.shape == b.shape, name
        coarse = name in ("candidates", "predictions")  # rounded to 0.1 m; the rest to 0.01 m, angles 0.001 rad
        np.testing.assert_allclose(b, a, atol=0.051 if coarse else 0.006, err_msg=name)
        assert (np.isnan(a) == np.isnan(b)).all(), name
    assert back.agent_ids == rec.agent_ids and (back.agent_types == rec.agent_types).all()
    assert (back.lights == rec.lights).all() and back.lights.shape == rec.lights.shape
    assert back.prediction_types.shape == rec.prediction_types.shape
    assert len(back.map.centerlines) == len(rec.map.centerlines) > 0
    assert (back.scenario_id, back.score, back.failure) == (rec.scenario_id, rec.score, rec.failure)


def _doc(rec: rollout.Rollout) -> dict:
    return rollout.as_dict(rec)


def _write_doc(path: Path, doc: object) -> Path:
    with gzip.open(path, "wt") as f:
        json.dump(doc, f)
    return path


@pytest.mark.parametrize(("edit", "field"), [
    (lambda d: d.update(format="diffplan.rollout/0"), "format"),
    (lambda d: d.pop("ego"), "ego"),
    (lambda d: d.update(ego=d["ego"][:-1]), "ego"),
    (lambda d: d["ego"][3].__setitem__(0, None), "ego"),
    (lambda d: d.update(times=list(reversed(d["times"]))), "times"),
    (lambda d: d.update(agent_types=[99] * len(d["agent_types"])), "agent_types"),
    (lambda d: d.update(agents="lots"), "agents"),
    (lambda d: d.update(plans=d["plans"] * 3), "plans"),
    (lambda d: d.update(candidates=[[]]), "candidates"),
    (lambda d: d["map"].update(drivable=[[[0, 0], [1]]]), "map.drivable[0]"),
    (lambda d: d.update(lights=[[7]] * len(d["times"])), "lights"),
    (lambda d: d.update(lights=[[0]] * len(d["times"])), "lights"),  # a light but no stop line
    (lambda d: d.update(prediction_types=[[5]] * len(d["plans"])), "prediction_types"),
    (lambda d: d.update(semantic=[[0, 0.5, 0, 1.0, 2.0]]), "semantic"),  # a reuse interval of 0
    (lambda d: d.update(semantic=[[4, 0.5, 3, 1.0, 2.0], [2, 0.5, 3, 1.0, 2.0]]), "semantic"),  # steps go back
    (lambda d: d.update(semantic=[[0, None, 3, 1.0, 2.0]]), "semantic"),
    (lambda d: d.update(score="high"), "score"),
    (lambda d: d.update(scenario_id=["x"]), "scenario_id"),
])
def test_a_damaged_record_names_the_field(pdm_run: tuple, tmp_path: Path, edit, field: str) -> None:
    doc = _doc(pdm_run[2])
    edit(doc)
    path = _write_doc(tmp_path / "bad.json.gz", doc)
    with pytest.raises(DataError) as err:
        rollout.read(path)
    assert err.value.field == field and str(path) in str(err.value)


def test_foreign_and_hostile_files_are_one_data_error(tmp_path: Path) -> None:
    (tmp_path / "plain.json.gz").write_bytes(b"not gzip at all")
    with pytest.raises(DataError, match="not a readable gzip"):
        rollout.read(tmp_path / "plain.json.gz")
    with pytest.raises(DataError, match="not JSON"):
        rollout.read(_raw(tmp_path, b"\x80\x04cos\nsystem\n"))  # a pickle is not read as one
    with pytest.raises(DataError, match="not JSON"):  # nested far beyond what JSON parsing allows
        rollout.read(_raw(tmp_path, b"[" * 200_000 + b"]" * 200_000))
    with pytest.raises(DataError, match="not a JSON object"):
        rollout.read(_raw(tmp_path, b"[1, 2]"))
    bomb = tmp_path / "bomb.json.gz"
    with gzip.open(bomb, "wb") as f:  # 70 MB of spaces, 70 kB on disk
        for _ in range(70):
            f.write(b" " * (1 << 20))
    with pytest.raises(DataError, match="more than"):
        rollout.read(bomb)


def _raw(tmp_path: Path, data: bytes) -> Path:
    path = tmp_path / "raw.json.gz"
    with gzip.open(path, "wb") as f:
        f.write(data)
    return path


def test_evaluate_records_every_run_and_writes_mcap_and_the_board(data_root: Path, tmp_path: Path) -> None:
    out, mcap = tmp_path / "eval", tmp_path / "mcap"
    assert main(["evaluate", "--data", str(data_root / "tafbw"), "--max-scenarios", "2", "--planner", "idm",
                 "--animate", "0", "--mcap", str(mcap), "--board", "-o", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    for row in summary["per_scenario"]:
        rec = rollout.read(out / "rollouts" / f"{rollout.safe_name(row['id'])}.json.gz")
        assert (rec.scenario_id, rec.score, rec.planner, rec.mode) == (row["id"], row["score"], "idm", "nonreactive")
        assert rec.num_steps == row["steps"] + 1 and len(rec.plans) == row["steps"]
        f = read_mcap(mcap / f"{rollout.safe_name(row['id'])}.mcap")
        assert f.metadata["diffplan"]["scenario_id"] == row["id"]
        poses = f.topics["/ego/pose"]
        assert len(poses) == f.message_counts["/ego/pose"] == rec.num_steps
        assert [m.log_time for m in poses] == [round(t * 1e9) for t in rec.times]
        assert poses[0].schema == "foxglove.PoseInFrame"
        assert poses[-1].message.pose.position.x == pytest.approx(rec.ego[-1, 0], abs=1e-3)  # the file: mm
        assert len(f.topics["/planner/plan"]) == rec.num_steps - 1
        assert len(f.topics["/agents"]) == rec.num_steps and f.topics["/agents"][0].schema == "foxglove.SceneUpdate"
        assert len(f.topics["/map"]) == 1
    assert (out / "board" / "index.html").is_file()
    assert len(list((out / "board" / "scenarios").glob("*.html"))) == len(summary["per_scenario"])


def test_no_rollouts_when_asked_and_the_evaluation_is_the_same(tmp_path: Path) -> None:
    scenarios = [road_scenario([(0, 0, 0, 10.0)], steps=40)]
    seen: list[rollout.Rollout] = []
    with_records = evaluate(scenarios, PlannerSpec("idm"), SimConfig(), progress=False, on_rollout=seen.append)
    plain = evaluate(scenarios, PlannerSpec("idm"), SimConfig(), progress=False)
    assert [r.score for r in with_records] == [r.score for r in plain] and len(seen) == 1


def test_the_learned_planners_predictions_and_the_stop_lines_are_recorded(data_root: Path) -> None:
    """A real signalised TAF-BW scenario with an (untrained) learned planner: each step's predicted
    agent futures as the planner returned them, and a stop line across each signalled lane's entry."""
    import torch

    from diffplan.evaluation.scenarios import load_scenarios
    from diffplan.model.config import preset
    from diffplan.model.planner_model import PlannerModel
    from diffplan.planning.learned import LearnedPlanner
    from diffplan.sim.simulator import run_scenario

    scn = next(s for s in load_scenarios([data_root / "tafbw"], progress=False) if s.traffic_lights.lane_ids)
    torch.manual_seed(0)
    planner = LearnedPlanner(PlannerModel(preset("tiny")))
    run = run_scenario(scn, planner, SimConfig(steps=20))
    assert run.failure == ""
    rec = from_run(run, SimpleNamespace(score=0.5, failure=""))  # from_run reads a result's score and failure
    last = run.plans[-1].predictions
    assert last is not None and len(last.xy) > 0
    n = min(len(last.types), MAX_PREDICTED)
    assert (rec.prediction_types[-1, :n] == last.types[:n]).all()
    np.testing.assert_allclose(rec.predictions[-1, :n], last.xy[:n, PREDICTION_STRIDE - 1:: PREDICTION_STRIDE])
    lit = [lid for lid in scn.traffic_lights.lane_ids if lid in scn.map.lanes]
    entries = {tuple(np.round(scn.map.lanes[lid].left_boundary[0, :2], 6)) for lid in lit}
    assert rec.map.stop_lines and all(tuple(np.round(s[0], 6)) in entries for s in rec.map.stop_lines)
    k = 5
    want = [int(scn.traffic_lights.state_at(lid, scn.current_step + k)) for lid in lit
            if tuple(np.round(scn.map.lanes[lid].left_boundary[0, :2], 6))
            in {tuple(np.round(s[0], 6)) for s in rec.map.stop_lines}]
    assert sorted(rec.lights[k].tolist()) == sorted(want)


@pytest.mark.parametrize("schedule", ["fixed-3", "adaptive"])
def test_an_m3_runs_llm_updates_are_recorded_and_written_as_mcap_series(schedule: str, tmp_path: Path,
                                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    """M3 (a tiny planner with the ``small`` LLM, random weights) through ``evaluate``: one record row
    per LLM call, at the steps where the encoder really ran (counted at the encoder itself), and
    the ``/llm/feature`` and ``/scheduler/complexity`` series and the predictions in the MCAP file."""
    import dataclasses

    import torch

    from diffplan.features.batch import FeatureConfig
    from diffplan.model.config import preset
    from diffplan.model.planner_model import PlannerModel
    from diffplan.model.semantics.alignment import AlignmentHeads
    from diffplan.model.semantics.encoder import SemanticEncoder, scene_config
    from diffplan.model.semantics.llm import llm_preset
    from diffplan.model.semantics.run import EncoderSpec, build_encoder, save_run
    from diffplan.training.checkpoint import save_weights
    from diffplan.viz.mcap_rollout import write_rollout_mcap

    features = FeatureConfig(num_agents=8, num_lanes=16, num_ref_lines=3, num_crosswalks=2)
    torch.manual_seed(0)
    spec = EncoderSpec(llm=llm_preset("small"), scene=scene_config(features))
    llm_run = save_run(tmp_path / "llm", build_encoder(spec), AlignmentHeads(), spec, {"note": "random weights"})
    cfg = dataclasses.replace(preset("tiny"), dim=32, fourier_bands=8, num_modes=4, semantic_dim=128,
                              semantic_gate=False, features=features)
    save_weights(tmp_path / "m3" / "model.safetensors", PlannerModel(cfg).state_dict(), cfg)

    steps = 20
    calls: list[int] = []  # the simulation step at each LLM forward
    original = SemanticEncoder.features

    def counted(self: SemanticEncoder, *args: object, **kwargs: object) -> torch.Tensor:
        calls.append(len(seen_plans))
        return original(self, *args, **kwargs)

    seen_plans: list[object] = []
    monkeypatch.setattr(SemanticEncoder, "features", counted)
    from diffplan.planning.learned import LearnedPlanner
    plan = LearnedPlanner.compute_trajectory

    def tracked(self: LearnedPlanner, inp: object) -> object:
        out = plan(self, inp)  # type: ignore[arg-type]
        seen_plans.append(out)
        return out

    monkeypatch.setattr(LearnedPlanner, "compute_trajectory", tracked)
    records: list[rollout.Rollout] = []
    spec_ = PlannerSpec("learned", str(tmp_path / "m3"), (("llm", str(llm_run)), ("schedule", schedule)))
    (result,) = evaluate([road_scenario([(0, 0, 0, 8.0), (30, 0, 0, 6.0)], steps=steps + 41)], spec_,
                         SimConfig(steps=steps), progress=False, on_rollout=records.append)
    (rec,) = records
    assert calls and calls[0] == 0 and rec.semantic.shape == (len(calls), len(rollout.SEMANTIC_COLUMNS))
    assert rec.semantic[:, 0].tolist() == calls
    if schedule == "fixed-3":
        assert calls == list(range(0, len(rec.plans), 3))
        assert (rec.semantic[:, 1] == 0).all() and (rec.semantic[:, 2] == 3).all()
    else:  # the next call comes after the reuse interval the scheduler chose at the last one
        assert (np.diff(rec.semantic[:, 0]) == rec.semantic[:-1, 2]).all()
        assert np.isfinite(rec.semantic[:, 1]).all() and (rec.semantic[:, 1] >= 0).all()
    assert (rec.semantic[:, 3] > 0).all() and (rec.semantic[:, 4] > 0).all()
    back = rollout.read(rollout.write(rec, tmp_path / "rec.json.gz"))
    np.testing.assert_allclose(back.semantic, rec.semantic, atol=5e-4)

    f = read_mcap(write_rollout_mcap(back, tmp_path / "m3.mcap"))
    feats, cplx = f.topics["/llm/feature"], f.topics["/scheduler/complexity"]
    assert len(feats) == len(cplx) == len(calls)
    assert [m.log_time for m in feats] == [round(rec.times[k] * 1e9) for k in calls]
    assert [m.message["call"] for m in feats] == list(range(1, len(calls) + 1))
    assert [m.message["iteration"] for m in feats] == calls
    assert [m.message["reuse_frames"] for m in cplx] == rec.semantic[:, 2].tolist()
    preds = f.topics["/planner/predictions"]
    assert len(preds) == len(rec.plans) and preds[0].schema == "foxglove.SceneUpdate"
    drawn = preds[-1].message.entities[0].lines
    assert 0 < len(drawn) <= rec.predictions.shape[1]
    first = back.predictions[-1, 0][np.isfinite(back.predictions[-1, 0]).all(axis=-1)]  # the record: 10 cm
    assert (drawn[0].points[0].x, drawn[0].points[0].y) == pytest.approx(tuple(first[0]), abs=1e-6)
    assert result.score == rec.score
