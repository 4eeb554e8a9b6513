"""Every planner on degenerate scenes (no map at all, agents whose unobserved steps are NaN, an agent
with a NaN at an observed step): each scenario ends with a finite score or a named failure, and the
evaluation goes on with the others."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from diffplan.evaluation.planners import PlannerSpec
from diffplan.evaluation.runner import evaluate
from diffplan.scenario.datatypes import LaneMap, Scenario
from diffplan.sim.simulator import SimConfig
from tests.learned_run import untrained_run
from tests.scenes import road_scenario


@pytest.fixture(scope="module")
def learned_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return untrained_run(tmp_path_factory.mktemp("run"))


def degenerate_scenes() -> list[Scenario]:
    base = road_scenario([(0, 0, 0, 8.0), (40, 0, 0, 8.0), (20, -3.5, 0, 9.0)])
    no_map = replace(base, id="no-map", map=LaneMap(lanes={}), route=())
    # agent 2 is seen only from 1 s to 3 s; its other steps hold NaN, as a loader may leave them
    t = base.tracks
    valid = t.valid.copy()
    valid[2, :10] = False
    valid[2, 30:] = False
    fields = {name: getattr(t, name).copy() for name in ("x", "y", "heading", "vx", "vy")}
    for a in fields.values():
        a[2, ~valid[2]] = np.nan
    unseen_nan = replace(base, id="unseen-nan", tracks=replace(t, valid=valid, **fields))
    broken_x = t.x.copy()
    broken_x[1, 25] = np.nan  # an observed step: the scenario is invalid
    observed_nan = replace(base, id="observed-nan", tracks=replace(t, x=broken_x))
    return [no_map, unseen_nan, observed_nan, replace(base, id="plain")]


@pytest.mark.parametrize("name", ["log-replay", "idm", "pdm-closed", "learned"])
def test_every_planner_scores_or_names_the_failure_and_the_evaluation_goes_on(name: str, learned_run: Path) -> None:
    spec = PlannerSpec(name, str(learned_run) if name == "learned" else None,
                       (("threads", "1"),) if name == "learned" else ())
    results = {r.scenario_id: r for r in evaluate(degenerate_scenes(), spec, SimConfig(steps=30), progress=False)}
    assert set(results) == {"no-map", "unseen-nan", "observed-nan", "plain"}
    for r in results.values():
        assert math.isfinite(r.score) and 0.0 <= r.score <= 1.0, (r.scenario_id, r.score)
        if r.score == 0.0:
            assert r.failure, f"{r.scenario_id}: a zero without a reason"
    bad = results["observed-nan"]
    assert bad.score == 0.0 and bad.failure.startswith("scenario: invalid") and "non-finite x" in bad.failure
    # NaN at unobserved steps is data, not an error: the planner ran and was scored
    assert not results["unseen-nan"].failure.startswith(("planner:", "scenario:", "metrics:"))
    assert not results["plain"].failure.startswith(("planner:", "scenario:", "metrics:"))
    # without a map nothing follows a route: a route-following planner fails by name, not by traceback
    if name in ("idm", "pdm-closed"):
        assert results["no-map"].failure.startswith("planner:") and "route" in results["no-map"].failure
