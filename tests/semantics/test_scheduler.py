"""The complexity-aware scheduler: each factor on hand-made scenes with known values, Eqs. 7-9,
and LLM calls counted at the LLM over closed-loop runs for every schedule."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from diffplan.errors import DataError, DiffplanError
from diffplan.features.batch import PlanningBatch, PlanningFeatures, collate
from diffplan.model.config import preset
from diffplan.model.planner_model import PlannerModel
from diffplan.model.semantics import prompt as nav
from diffplan.model.semantics import scheduler as sch
from diffplan.model.semantics.encoder import SemanticEncoder
from diffplan.planning.learned import LearnedPlanner
from diffplan.scenario.datatypes import Lane, LaneMap, LightState
from diffplan.sim.simulator import SimConfig, run_scenario
from diffplan.training.checkpoint import save_weights
from tests.model.synthetic import random_features
from tests.scenes import road_scenario, straight_lanes
from tests.semantics.conftest import FEATURES

CFG = sch.ComplexityConfig()
EGO = (4.8, 2.0)  # random_features' subject size


def scene(agents: list[tuple[float, float, float, float, float]], ego_speed: float = 10.0,
          before: dict[int, tuple[float, float] | None] | None = None) -> PlanningFeatures:
    """Agents (x, y, heading, vx, vy) now, 4.5 x 2.0 m, constant over the history unless ``before``
    gives an agent's (vx, vy) 0.5 s ago (None: not observed then). The subject drives at
    ``ego_speed`` on straight reference lines along +x (random_features)."""
    base = random_features(np.random.default_rng(0), FEATURES, num_agents=0, lane_change=False)
    a, h = FEATURES.num_agents, FEATURES.history_steps
    hist = np.zeros((a, h, 7), np.float32)
    valid = np.zeros((a, h), bool)
    for i, (x, y, hd, vx, vy) in enumerate(agents):
        hist[i, :] = (x, y, hd, vx, vy, 4.5, 2.0)
        valid[i] = True
        if before and i in before:
            if before[i] is None:
                valid[i, :-1] = False
                hist[i, :-1] = 0.0
            else:
                hist[i, :-1, 3:5] = before[i]
    state = base.ego_state.copy()
    state[3] = ego_speed
    return dataclasses.replace(base, agent_history=hist, agent_valid=valid, ego_state=state,
                               ego_size=np.array(EGO, np.float32))


# ----------------------------------------------------------------------------- factors
def test_neighbours_count_within_30_m() -> None:
    f = scene([(10, 0, 0, 0, 0), (-20, 3.5, 0, 0, 0), (0, -25, 0, 0, 0), (21, 21, 0, 0, 0),  # 29.7 m
               (35, 0, 0, 0, 0), (25, 20, 0, 0, 0)])  # 35 m and 32 m are out
    assert sch.neighbour_factor(f) == pytest.approx(0.4)
    assert sch.neighbour_factor(scene([(1.0 * k, 50, 0, 0, 0) for k in range(8)])) == 0.0
    assert sch.neighbour_factor(scene([(3.0 * k + 6, 0, 0, 0, 0) for k in range(8)]),
                                dataclasses.replace(CFG, neighbour_norm=4.0)) == 1.0


def test_stopped_lead_gives_the_hand_computed_ttc_and_one_conflict() -> None:
    """Subject 4.8 m long at 10 m/s, a 4.5 m car stopped 30 m ahead: the boxes touch when the
    subject's centre reaches 30 - 2.25 - 2.4 = 25.35 m, i.e. at the first 0.1 s step after 2.535 s.
    A car alongside in the next lane (3.5 m, same speed) neither conflicts nor collides."""
    f = scene([(30, 0, 0, 0, 0), (0, 3.5, 0, 10, 0), (40, 3.5, math.pi, -10, 0)])
    assert sch.min_ttc_s(f) == pytest.approx(2.6)
    assert sch.ttc_factor(f) == pytest.approx(1.0 / (2.6 / 1.5 + 0.1))
    first = sch.first_overlap_s(f, 6.0, 0.5, 0.1)
    assert first[0] == pytest.approx(2.5)  # grown boxes: 30 - 2.75 - 2.9 = 24.35 m
    assert np.isinf(first[1:3]).all()
    assert sch.conflict_factor(f) == pytest.approx(1 / 3)


def test_crossing_and_standing_still() -> None:
    crossing = scene([(30, -30, math.pi / 2, 0, 10)])  # reaches the subject's path when the subject does
    assert 2.0 < sch.min_ttc_s(crossing) < 3.0 and sch.conflict_factor(crossing) == pytest.approx(1 / 3)
    still = scene([(30, 0, 0, 0, 0)], ego_speed=0.0)
    assert sch.ttc_factor(still) == 0.0 and sch.conflict_factor(still) == 0.0
    touching = scene([(4.0, 0, 0, 0, 0)], ego_speed=0.0)  # overlapping now
    assert sch.min_ttc_s(touching) == 0.0 and sch.ttc_factor(touching) == 1.0
    assert sch.ttc_factor(scene([])) == 0.0 and sch.conflict_factor(scene([])) == 0.0
    many = scene([(20 + 8 * k, 0, 0, 0, 0) for k in range(5)])
    assert sch.conflict_factor(many) == 1.0  # 5 conflicts, clipped at 3


def _line(lid: str, xy: np.ndarray, **kw: object) -> Lane:
    off = np.array([0.0, 1.75])
    return Lane(id=lid, centerline=xy, left_boundary=xy + off, right_boundary=xy - off, **kw)  # type: ignore[arg-type]


def _map(kind: str) -> LaneMap:
    """Lane A (x -60..8) then B (x 8..40) along y = 0; B is an intersection lane, a merge, a
    turning lane or an ordinary lane."""
    xa = np.stack([np.linspace(-60, 8, 30), np.zeros(30)], -1)
    xb = np.stack([np.linspace(8, 40, 30), np.zeros(30)], -1)
    if kind == "turning":
        ang = np.linspace(-np.pi / 2, -np.pi / 2 + 1.0, 30)
        xb = np.stack([8 + 32 * np.cos(ang), 32 + 32 * np.sin(ang)], -1)
    lanes = {"A": _line("A", xa, successors=("B",)),
             "B": _line("B", xb, predecessors=("A", "C") if kind == "merge" else ("A",),
                        is_intersection=kind == "intersection")}
    if kind == "merge":
        lanes["C"] = _line("C", np.stack([np.linspace(-60, 8, 30), np.full(30, -30.0)], -1), successors=("B",))
    return LaneMap(lanes=lanes)


@pytest.mark.parametrize("kind", ["intersection", "merge", "turning", "plain"])
def test_area_factor_now_or_10_m_ahead(kind: str) -> None:
    f = scene([])
    lane_map = _map(kind)
    expected = 0.0 if kind == "plain" else 1.0
    assert sch.area_factor(f, lane_map, np.array([0.0, 0.0, 0.0])) == expected  # B starts 8 m ahead
    assert sch.area_factor(f, lane_map, np.array([-30.0, 0.0, 0.0])) == 0.0  # 10 m ahead is still A
    assert sch.area_factor(f, lane_map, np.array([-30.0, 0.0, 0.0]), dataclasses.replace(
        CFG, area_lookahead_m=(0.0, 40.0))) == expected


def test_navigation_factor_turns_stops_changes_and_lane_changes() -> None:
    straight = [nav.Maneuver("go straight", 30.0)]
    turn = [nav.Maneuver("go straight", 12.0), nav.Maneuver("turn left", 18.0)]
    assert sch.navigation_factor(straight, None) == 0.0
    assert sch.navigation_factor(straight, ("go straight",)) == 0.0
    assert sch.navigation_factor(turn, None) == 1.0
    assert sch.navigation_factor([nav.Maneuver("stop", 0.0)], None) == 1.0
    assert sch.navigation_factor(straight, ("go straight", "turn right")) == 1.0  # the maneuver changed
    assert sch.navigation_factor(straight, None, lane_change=True) == 1.0
    lanes = straight_lanes()  # lane 0 at y = 0, lane 1 at y = 3.5
    route = ("L0_0", "L0_1", "L0_2", "L0_3")
    assert not sch.needs_lane_change(lanes, route, np.array([50.0, 0.0, 0.0]))
    assert sch.needs_lane_change(lanes, route, np.array([50.0, 3.5, 0.0]))
    assert not sch.needs_lane_change(lanes, (), np.array([50.0, 3.5, 0.0]))


def test_variation_of_agents_and_lights() -> None:
    # two agents within 30 m: one changed its velocity by 1 m/s in 0.5 s (half of 2 m/s), one did not
    f = scene([(10, 0, 0, 5, 0), (-10, 3.5, 0, 8, 0), (50, 0, 0, 0, 0)], before={0: (4.0, 0.0), 2: (9.0, 0.0)})
    assert sch.agent_variation(f) == pytest.approx(0.25)
    appeared = scene([(10, 0, 0, 5, 0), (-10, 3.5, 0, 8, 0)], before={0: None})
    assert sch.agent_variation(appeared) == pytest.approx(0.5)
    assert sch.agent_variation(scene([(10, 0, 0, 5, 0)], before={0: (0.0, 0.0)})) == 1.0  # clipped
    assert sch.agent_variation(scene([])) == 0.0
    green, red = LightState.GREEN, LightState.RED
    assert sch.light_variation({"a": red}, {"a": green}, {"a"}) == 1.0
    assert sch.light_variation({"a": red, "b": red}, {"a": green, "b": red}, {"b"}) == 0.0  # a is far
    assert sch.light_variation({}, {"a": green}, {"a"}) == 1.0  # green -> unknown is a change


# ----------------------------------------------------------------------------- Eqs. 7-8, the schedules
def test_complexity_is_the_weighted_sum_and_reuse_follows_the_thresholds() -> None:
    f = sch.Factors(neighbours=0.4, conflicts=1 / 3, ttc=0.5, area=1.0, navigation=0.0, variation=0.25)
    adaptive = sch.get_schedule("adaptive")
    assert adaptive.complexity(f) == pytest.approx((0.4 + 1 / 3 + 0.5 + 1.0 + 0.0 + 0.25) / 6)
    assert [adaptive.reuse_length(c) for c in (0.65, 0.6499, 0.35, 0.3499, 1.0, 0.0)] == [3, 9, 9, 29, 3, 29]
    low, high = sch.get_schedule("adaptive-low"), sch.get_schedule("adaptive-high")
    assert (low.tau_low, low.tau_high, high.tau_low, high.tau_high) == (0.25, 0.55, 0.45, 0.75)
    assert low.reuse_length(0.56) == 3 and high.reuse_length(0.74) == 9 and high.reuse_length(0.44) == 29
    no_ttc = sch.get_schedule("without-ttc")
    assert no_ttc.weights[sch.FACTORS.index("ttc")] == 0.0 and sum(no_ttc.weights) == pytest.approx(5 / 6)
    assert no_ttc.complexity(f) == pytest.approx(adaptive.complexity(f) - 0.5 / 6)
    names = set(sch.SCHEDULES)
    assert {"every-step", "fixed-3", "fixed-9", "fixed-29", "adaptive", "adaptive-low", "adaptive-high"} <= names
    assert {f"without-{x}" for x in sch.FACTORS} <= names
    assert [sch.get_schedule(n).interval for n in ("every-step", "fixed-3", "fixed-9", "fixed-29")] == [1, 3, 9, 29]
    with pytest.raises(DataError, match="unknown LLM schedule"):
        sch.get_schedule("sometimes")
    with pytest.raises(DataError):
        sch.Schedule("bad", "adaptive", tau_low=0.7, tau_high=0.3)


class _CountingFeatures:
    def __init__(self) -> None:
        self.calls: list[int] = []

    def __call__(self, batch: PlanningBatch, instructions: list[str]) -> torch.Tensor:
        self.calls.append(len(instructions))
        return torch.full((1, 128), float(len(self.calls)))


def _contexts(n: int) -> list[sch.StepContext]:
    f = scene([(30, 0, 0, 0, 0)])
    batch = collate([f])
    return [sch.StepContext(k, f, batch, LaneMap(lanes={}), (), np.zeros(3)) for k in range(n)]


@pytest.mark.parametrize(("name", "steps", "expected"), [("every-step", 10, 10), ("fixed-3", 10, 4),
                                                         ("fixed-9", 20, 3), ("fixed-29", 30, 2)])
def test_fixed_schedules_call_the_llm_every_k_steps_and_reuse_in_between(name: str, steps: int,
                                                                          expected: int) -> None:
    llm = _CountingFeatures()
    source = sch.ScheduledSemantics(llm, sch.get_schedule(name))
    steps_done = [source.step(ctx) for ctx in _contexts(steps)]
    outs = [s.feature for s in steps_done]
    assert len(llm.calls) == source.calls == expected == math.ceil(steps / source.schedule.interval)
    k = source.schedule.interval
    for t, out in enumerate(outs):
        assert out is outs[t - t % k]  # the very tensor of the last update (Eq. 9)
    assert [r.step for r in source.records if r.called] == list(range(0, steps, k))
    assert all(s.record is r for s, r in zip(steps_done, source.records, strict=True))  # each step's own record


def test_adaptive_reuse_follows_each_update_complexity() -> None:
    """C = 0.7, 0.5, 0.1 at the successive updates: K = 3, 9, 29, so the LLM runs at steps 0, 3,
    12 and 41 over 45 steps and never in between."""
    levels = iter([0.7, 0.5, 0.1, 0.1])

    class Fixed(sch.ScheduledSemantics):
        def factors(self, ctx: sch.StepContext, maneuvers: list[nav.Maneuver]) -> sch.Factors:
            c = next(levels)
            return sch.Factors(c, c, c, c, c, c)

    llm = _CountingFeatures()
    source = Fixed(llm, sch.get_schedule("adaptive"))
    for ctx in _contexts(45):
        source.step(ctx)
    called = [r for r in source.records if r.called]
    assert [r.step for r in called] == [0, 3, 12, 41] and [r.reuse for r in called] == [3, 9, 29, 29]
    assert len(llm.calls) == 4 and called[0].complexity == pytest.approx(0.7)
    assert called[0].instruction == "go straight in 30.0 meters."
    source.reset()
    assert source.calls == 0 and source.records == [] and source.clock.due(0)


# ----------------------------------------------------------------------------- closed loop
@pytest.fixture(scope="module")
def encoder(llm_run: Path) -> SemanticEncoder:
    from diffplan.model.semantics.run import load_run

    return load_run(llm_run).encoder


@pytest.fixture(scope="module")
def planner_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    cfg = dataclasses.replace(preset("tiny"), dim=32, fourier_bands=8, num_modes=4, semantic_dim=128, features=FEATURES)
    run = tmp_path_factory.mktemp("m3")
    torch.manual_seed(0)
    save_weights(run / "model.safetensors", PlannerModel(cfg).state_dict(), cfg)
    return run


@pytest.mark.parametrize("name", ["every-step", "fixed-3", "fixed-9", "fixed-29", "adaptive"])
def test_closed_loop_llm_calls_are_counted_at_the_llm(name: str, planner_run: Path, llm_run: Path,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    """30 closed-loop steps with the frozen LLM behind each schedule: the encoder's forward runs
    exactly at the update steps (0, K_0, K_0 + K_1, ...) and nowhere else."""
    forwards: list[int] = []
    original = SemanticEncoder.forward

    def counted(self: SemanticEncoder, batch: PlanningBatch, instructions: list[str]) -> object:
        forwards.append(len(instructions))
        return original(self, batch, instructions)

    monkeypatch.setattr(SemanticEncoder, "forward", counted)
    planner = LearnedPlanner.from_checkpoint(str(planner_run), llm=str(llm_run), schedule=name)
    assert planner.semantic is not None
    scenario = road_scenario([(0.0, 0.0, 0.0, 8.0), (30.0, 0.0, 0.0, 6.0), (5.0, 3.5, 0.0, 9.0)])
    result = run_scenario(scenario, planner, SimConfig(steps=30))
    assert result.failure == ""
    records = planner.semantic.records
    assert [r.step for r in records] == list(range(30))
    called = [r.step for r in records if r.called]
    expected, t = [], 0
    for r in (r for r in records if r.called):
        expected.append(t)
        t += r.reuse
    assert called == expected and called[0] == 0
    assert len(forwards) == len(called) == planner.semantic.calls and set(forwards) == {1}
    if name != "adaptive":
        assert len(called) == math.ceil(30 / sch.get_schedule(name).interval)
    else:
        assert all(r.factors is not None and 0.0 <= r.complexity <= 1.0 for r in records if r.called)
    assert len(planner.semantic_ms) == 30


def test_learned_planner_semantic_options(planner_run: Path, llm_run: Path, tmp_path: Path) -> None:
    with pytest.raises(DiffplanError, match="trained with LLM features"):
        LearnedPlanner.from_checkpoint(str(planner_run))
    assert LearnedPlanner.from_checkpoint(str(planner_run), llm="none").semantic is None
    with pytest.raises(DiffplanError, match="unknown LLM schedule"):
        LearnedPlanner.from_checkpoint(str(planner_run), llm=str(llm_run), schedule="often")
    with pytest.raises(DiffplanError, match="needs llm"):
        LearnedPlanner.from_checkpoint(str(planner_run), llm="none", schedule="fixed-3")
    other = dataclasses.replace(preset("tiny"), dim=32, fourier_bands=8, num_modes=4, semantic_dim=64,
                                features=FEATURES)
    save_weights(tmp_path / "model.safetensors", PlannerModel(other).state_dict(), other)
    with pytest.raises(DiffplanError, match="semantic_dim=64"):
        LearnedPlanner.from_checkpoint(str(tmp_path), llm=str(llm_run))
    planner = LearnedPlanner.from_checkpoint(str(planner_run), llm=str(llm_run))
    assert planner.semantic is not None and planner.semantic.schedule.name == "adaptive"
