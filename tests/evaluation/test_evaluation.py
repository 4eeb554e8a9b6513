"""The evaluator end to end on hand-built scenarios: scores, failures, summary, splits, worker processes."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import psutil
import pytest

from diffplan.errors import DataError
from diffplan.evaluation.planners import PlannerSpec
from diffplan.evaluation.report import summary
from diffplan.evaluation.runner import ScenarioResult, evaluate, evaluate_grid, parallel_map
from diffplan.evaluation.split import hard_split, read_split, write_split
from diffplan.sim.simulator import SimConfig
from tests.scenes import road_scenario


def scenarios() -> list:
    base = road_scenario([(0, 0, 0, 10.0), (60, 0, 0, 10.0)])
    crash = road_scenario([(0, 0, 0, 10.0), (70, 0, 0, 0.0)])  # the log drives into a stopped car
    return [replace(base, id="free", metadata=replace(base.metadata, scenario_type="nominal")),
            replace(crash, id="crash", metadata=replace(crash.metadata, scenario_type="following_lane_with_lead"))]


def test_log_replay_scores_and_zeroes_the_logged_collision() -> None:
    res = evaluate(scenarios(), PlannerSpec("log-replay"), SimConfig(), progress=False)
    by = {r.scenario_id: r for r in res}
    assert by["free"].score > 0.9
    assert by["crash"].score == 0.0
    assert "no_ego_at_fault_collisions" in by["crash"].failure


def test_idm_avoids_the_stopped_car_that_the_log_hits() -> None:
    res = evaluate(scenarios(), PlannerSpec("idm"), SimConfig(), progress=False)
    assert {r.scenario_id: r.metrics["no_ego_at_fault_collisions"] for r in res}["crash"] == 1.0


def test_a_broken_scenario_fails_alone_and_the_grid_equals_separate_runs() -> None:
    good = scenarios()
    x = good[0].tracks.x.copy()
    x[good[0].ego_index, 100] = np.nan  # the expert's future, at a valid step
    bad = replace(good[0], id="bad", tracks=replace(good[0].tracks, x=x))
    runs = [(PlannerSpec("idm"), SimConfig()), (PlannerSpec("log-replay"), SimConfig(mode="reactive"))]
    grid = evaluate_grid([bad, *good], runs, progress=False)
    for row in grid:
        assert row[0].scenario_id == "bad" and row[0].score == 0.0 and "non-finite x" in row[0].failure
    for (spec, cfg), row in zip(runs, grid):
        assert [(r.scenario_id, r.score, r.metrics) for r in row[1:]] == [
            (r.scenario_id, r.score, r.metrics) for r in evaluate(good, spec, cfg, progress=False)]


def test_summary_has_the_documented_keys() -> None:
    res = evaluate(scenarios()[:1], PlannerSpec("idm"), SimConfig(), progress=False)
    s = summary(res, "idm", "nonreactive", ["x"])
    assert {"score", "score_ci95", "num_scenarios", "metrics", "per_scenario", "per_type", "per_source"} <= set(s)
    lo, hi = s["score_ci95"]
    assert lo == hi == s["score"]  # one scenario: no spread to resample
    two = summary(evaluate(scenarios(), PlannerSpec("log-replay"), SimConfig(), progress=False), "lr", "nonreactive",
                  ["x"])
    assert two["failures_per_source"]["synthetic"]["no_ego_at_fault_collisions"] == 1  # the log hits the car
    scores = [100 * r["score"] for r in two["per_scenario"]]
    assert min(scores) <= two["score_ci95"][0] <= two["score"] <= two["score_ci95"][1] <= max(scores)
    row = s["per_scenario"][0]
    assert {"id", "type", "score", "failure", "metrics"} <= set(row)
    json.dumps(s)  # serialisable


def test_hard_split_keeps_the_lowest_per_type_and_round_trips(tmp_path: Path) -> None:
    rs = [ScenarioResult(f"s{i}", "a" if i < 3 else "b", "x", score, {}, "") for i, score in
          enumerate([0.9, 0.1, 0.5, 0.3, 0.2])]
    ids = hard_split(rs, per_type=2)
    assert ids == ["s1", "s2", "s3", "s4"]
    p = write_split(tmp_path / "split.json", ids, "rule", ["data"])
    assert read_split(p) == ids
    (tmp_path / "bad.json").write_text('{"scenario_ids": [1]}')
    with pytest.raises(DataError, match="scenario_ids"):
        read_split(tmp_path / "bad.json")


def _pool_workers() -> list[psutil.Process]:
    """Processes forked by multiprocessing's forkserver (which, like its resource tracker, is a
    child of this process that lives as long as it does)."""
    me = os.getpid()
    return [p for p in psutil.Process().children(recursive=True) if p.ppid() != me]


@pytest.mark.slow
def test_worker_processes_give_the_serial_results_and_leave_nothing_behind() -> None:
    scns = scenarios()
    serial = evaluate(scns, PlannerSpec("idm"), SimConfig(), progress=False)
    home_ray = Path.home() / ".ray"
    had_home_ray = home_ray.exists()
    workers_seen: list[int] = []
    parallel = evaluate(scns, PlannerSpec("idm"), SimConfig(), workers=2, progress=False,
                        on_result=lambda _: workers_seen.append(len(_pool_workers())))
    assert [r.scenario_id for r in parallel] == [s.id for s in scns]
    assert [r.score for r in serial] == [r.score for r in parallel]
    assert [r.metrics for r in serial] == [r.metrics for r in parallel]
    assert workers_seen[0] == 2  # the scenarios really ran in two worker processes
    assert _pool_workers() == []
    assert home_ray.exists() == had_home_ray  # no Ray was started


def _threads(_: int) -> tuple[int, int]:
    """torch's intra-op threads, and the threads of the process after a BLAS product."""
    import torch

    np.ones((300, 300)) @ np.ones((300, 300))
    return int(torch.get_num_threads()), int(Path("/proc/self/status").read_text().split("Threads:")[1].split()[0])


def test_worker_processes_run_one_thread_each_and_raise_a_failed_task() -> None:
    # in a fresh interpreter: the forkserver is started once per process, by whichever pool comes first
    code = ("from diffplan.evaluation.runner import parallel_map\n"
            "from tests.evaluation.test_evaluation import _threads\n"
            "print(sorted(parallel_map(_threads, [(0,), (1,)], workers=2)))")
    root = Path(__file__).resolve().parents[2]
    out = subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True, text=True, timeout=300)
    assert out.stdout.strip().splitlines()[-1:] == ["[(0, (1, 1)), (1, (1, 1))]"], out.stderr[-2000:]
    with pytest.raises(ValueError, match="'not a number'"):
        list(parallel_map(int, [("1",), ("not a number",), ("3",)], workers=2))


def test_cli_reports_bad_input_in_one_line(tmp_path: Path) -> None:
    out = subprocess.run([sys.executable, "-m", "diffplan.cli", "evaluate", "--planner", "idm", "--data",
                          str(tmp_path / "missing"), "-o", str(tmp_path / "o")], capture_output=True, text=True)
    assert out.returncode == 2
    assert "Traceback" not in out.stderr
    assert str(tmp_path / "missing") in out.stderr and len(out.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "o").exists()


def test_skip_bad_recordings_when_asked(tmp_path: Path) -> None:
    from diffplan.evaluation.scenarios import load_scenarios
    from tests.features.hand_scenes import log_of, straight, tracks, write_sumo_recording

    for name in ("good", "bad"):
        write_sumo_recording(log_of(tracks([straight(0, 0, 8.0)])), tmp_path, name)
    (tmp_path / "bad" / "sumo_log.npz").write_bytes(b"PK\x03\x04 not a zip")
    with pytest.raises(DataError, match="bad"):
        load_scenarios([tmp_path], progress=False)
    skipped: list[str] = []
    load_scenarios([tmp_path], progress=False, skipped=skipped)
    assert len(skipped) == 1 and "bad" in skipped[0] and "\n" not in skipped[0]


def test_per_source_limit_spreads_over_sources_and_types() -> None:
    from diffplan.evaluation.scenarios import per_source

    base = scenarios()
    many = [replace(base[i % 2], id=f"{src}-{i}", metadata=replace(base[i % 2].metadata, source=src))
            for src in ("a", "b") for i in range(5)]
    picked = per_source(many, 3)
    assert [s.metadata.source for s in picked] == ["a"] * 3 + ["b"] * 3
    assert {s.metadata.scenario_type for s in picked[:3]} == {"nominal", "following_lane_with_lead"}


def test_max_scenarios_spreads_over_recordings_and_types() -> None:
    """``evaluate --max-scenarios`` takes scenarios from each recording in turn (a SUMO test set
    sorted by id would otherwise give the first network's only), each recording's over its types."""
    from diffplan.evaluation.scenarios import by_recording, spread

    base = scenarios()
    many = [replace(base[i % 2], id=f"{rec}-{i}", metadata=replace(base[i % 2].metadata, source="sumo", recording=rec))
            for rec in ("braunschweig_s1000", "cross_s1000", "grid-1001_s1000") for i in range(4)]
    picked = spread(many, 5, key=by_recording)
    assert [s.metadata.recording for s in picked] == ["braunschweig_s1000", "cross_s1000", "grid-1001_s1000",
                                                       "braunschweig_s1000", "cross_s1000"]
    assert {s.metadata.scenario_type for s in picked[::3]} == {"nominal", "following_lane_with_lead"}
    assert [s.metadata.source for s in spread(many, 5)] == ["sumo"] * 5  # by source: one group
    one_each = spread(many, 3, key=by_recording)  # every recording starts at the first type ...
    assert {s.metadata.scenario_type for s in one_each} == {picked[0].metadata.scenario_type}
    staggered = spread(many, 3, key=by_recording, stagger=True)  # ... unless staggered
    assert [s.metadata.scenario_type for s in staggered][:2] == sorted({s.metadata.scenario_type for s in many})
    assert [s.id for s in spread(many, 3)] == [s.id for s in spread(many, 3, key=lambda s: s.metadata.source)]
