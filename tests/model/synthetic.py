"""Physically sensible random ``PlanningFeatures`` for model tests (no feature builder needed).

The subject drives along +x on the rightmost of a few parallel straight lanes (3.5 m apart) at a
random speed with a random constant acceleration, possibly changing one lane to the left; agents
drive at constant velocity on the lanes; reference lines are the lane centres from x = 0 at 1 m.
Every mask is consistent with the padding (zeros where the mask is False).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from diffplan.features.batch import FeatureConfig, PlanningBatch, PlanningFeatures, collate
from diffplan.model.config import PlannerModelConfig
from diffplan.model.planner_model import PlannerModel
from diffplan.planning.learned import LearnedPlanner
from diffplan.scenario.datatypes import AgentType, LaneKind, LightState
from diffplan.sim.simulator import RunResult, SimConfig, run_scenario
from diffplan.training.checkpoint import load_weights, save_weights
from diffplan.training.module import PlannerModule
from tests.scenes import road_scenario

LANE_WIDTH = 3.5
DT = 0.1


def random_features(rng: np.random.Generator, cfg: FeatureConfig = FeatureConfig(), num_agents: int = 5,
                    num_lanes: int = 3, num_ref_lines: int = 2, lane_change: bool | None = None,
                    num_crosswalks: int = 1) -> PlanningFeatures:
    a_max, h, f = cfg.num_agents, cfg.history_steps, cfg.future_steps
    num_agents, num_lanes = min(num_agents, a_max), min(num_lanes, cfg.num_lanes)
    num_ref_lines = min(num_ref_lines, cfg.num_ref_lines, num_lanes)
    v0 = float(rng.uniform(2.0, 14.0))
    acc = float(rng.uniform(-1.0, 1.0))
    change = bool(rng.random() < 0.5) if lane_change is None else lane_change

    # subject: history and future along +x, optional smooth lane change to y = LANE_WIDTH
    t_hist = (np.arange(h) - (h - 1)) * DT
    x_hist = v0 * t_hist
    ego_history = np.zeros((h, 7), np.float32)
    ego_history[:, 0] = x_hist
    ego_history[:, 3] = v0
    ego_history[:, 5:7] = (4.8, 2.0)
    t_fut = np.arange(1, f + 1) * DT
    v_fut = np.maximum(v0 + acc * t_fut, 0.0)
    x_fut = np.concatenate([[0.0], np.cumsum(v_fut * DT)])[1:]
    y_fut = LANE_WIDTH * (0.5 - 0.5 * np.cos(np.pi * np.clip(t_fut / 5.0, 0, 1))) if change else np.zeros(f)
    heading_fut = np.arctan2(np.gradient(y_fut), np.gradient(x_fut) + 1e-6)
    ego_future = np.stack([x_fut, y_fut, heading_fut, v_fut], -1).astype(np.float32)

    # lanes: centre / left / right polylines of P points from x = -30 to 90
    lane_points = np.zeros((cfg.num_lanes, 3, cfg.lane_points, 2), np.float32)
    xs = np.linspace(-30.0, 90.0, cfg.lane_points)
    for k in range(num_lanes):
        for j, off in enumerate((0.0, LANE_WIDTH / 2, -LANE_WIDTH / 2)):
            lane_points[k, j, :, 0] = xs
            lane_points[k, j, :, 1] = k * LANE_WIDTH + off
    lane_valid = np.arange(cfg.num_lanes) < num_lanes

    # reference lines: lane centres from x = 0 at the feature spacing
    s = cfg.ref_points
    ref_points = np.zeros((cfg.num_ref_lines, s, 2), np.float32)
    ref_points[:num_ref_lines, :, 0] = np.arange(s) * cfg.ref_spacing
    ref_points[:num_ref_lines, :, 1] = (np.arange(num_ref_lines) * LANE_WIDTH)[:, None]
    ref_valid = np.arange(cfg.num_ref_lines) < num_ref_lines
    ref_point_valid = np.repeat(ref_valid[:, None], s, axis=1)

    # agents at constant velocity on random lanes
    agent_history = np.zeros((a_max, h, 7), np.float32)
    agent_future = np.zeros((a_max, f, 3), np.float32)
    agent_valid = np.zeros((a_max, h), bool)
    agent_future_valid = np.zeros((a_max, f), bool)
    agent_type = np.zeros(a_max, np.int64)
    for i in range(num_agents):
        lane = int(rng.integers(max(num_lanes, 1)))
        x0, va = float(rng.uniform(-25, 60)), float(rng.uniform(0.0, 15.0))
        first = int(rng.integers(0, h // 2))  # some agents appear during the history
        agent_history[i, :, 0] = x0 + va * t_hist
        agent_history[i, :, 1] = lane * LANE_WIDTH
        agent_history[i, :, 3] = va
        agent_history[i, :, 5:7] = (4.5, 1.9)
        agent_valid[i, first:] = True
        agent_history[i, :first] = 0.0
        agent_future[i, :, 0] = x0 + va * t_fut
        agent_future[i, :, 1] = lane * LANE_WIDTH
        agent_future_valid[i] = True
        agent_type[i] = int(AgentType.VEHICLE)

    crosswalk_points = np.zeros((cfg.num_crosswalks, cfg.crosswalk_points, 2), np.float32)
    crosswalk_valid = np.arange(cfg.num_crosswalks) < num_crosswalks
    for c in range(min(num_crosswalks, cfg.num_crosswalks)):
        u = np.linspace(0.0, 1.0, cfg.crosswalk_points, endpoint=False)
        # a 4 m x 12 m rectangle traced along its perimeter
        per = u * 32.0
        cx, cy = 50.0 + 10 * c, 3.0
        xy = np.where(per[:, None] < 4, np.stack([per, np.zeros_like(per)], -1),
                      np.where(per[:, None] < 16, np.stack([np.full_like(per, 4), per - 4], -1),
                               np.where(per[:, None] < 20, np.stack([20 - per, np.full_like(per, 12)], -1),
                                        np.stack([np.zeros_like(per), 32 - per], -1))))
        crosswalk_points[c] = xy + np.array([cx - 2, cy - 6])

    return PlanningFeatures(
        ego_state=np.array([0, 0, 0, v0, acc, 0, 0], np.float32), ego_size=np.array([4.8, 2.0], np.float32),
        ego_history=ego_history, ego_history_valid=np.ones(h, bool), agent_history=agent_history,
        agent_valid=agent_valid, agent_type=agent_type, agent_future=agent_future,
        agent_future_valid=agent_future_valid, lane_points=lane_points, lane_valid=lane_valid,
        lane_kind=np.full(cfg.num_lanes, int(LaneKind.VEHICLE), np.int64),
        lane_on_route=np.where(lane_valid, np.arange(cfg.num_lanes) == 0, False),
        lane_light=np.full(cfg.num_lanes, int(LightState.UNKNOWN), np.int64),
        lane_speed_limit=np.where(lane_valid, 15.0, 0.0).astype(np.float32), lane_has_speed_limit=lane_valid.copy(),
        crosswalk_points=crosswalk_points, crosswalk_valid=crosswalk_valid, ref_points=ref_points,
        ref_heading=np.zeros((cfg.num_ref_lines, s), np.float32),
        ref_speed_limit=np.where(ref_point_valid, 15.0, 0.0).astype(np.float32), ref_point_valid=ref_point_valid,
        ref_valid=ref_valid, ego_future=ego_future, ego_future_valid=np.ones(f, bool),
        light_ahead=np.array(int(LightState.UNKNOWN), np.int64), adjacent_lanes=np.array([num_lanes > 1, False]),
        lane_change_soon=np.array(change),
    ).validate(cfg)


def seeded_model(cfg: PlannerModelConfig, seed: int = 0) -> PlannerModel:
    """``PlannerModel(cfg)`` built after ``torch.manual_seed(seed)``, in eval mode."""
    torch.manual_seed(seed)
    return PlannerModel(cfg).eval()


def random_batch(cfg: FeatureConfig, n: int = 3, seed: int = 0) -> PlanningBatch:
    """``n`` ``random_features`` samples collated."""
    rng = np.random.default_rng(seed)
    return collate([random_features(rng, cfg) for _ in range(n)])


def drive_after_round_trip(model: PlannerModel, cfg: PlannerModelConfig, preset_name: str,
                           folder: Path) -> tuple[LearnedPlanner, RunResult]:
    """``model`` saved as a run in ``folder``, loaded back (its config and weights must be the same)
    and driven 2 s on a three-car road through ``LearnedPlanner``; the run must not fail."""
    path = save_weights(folder / "model.safetensors", model.state_dict(), cfg)
    (folder / "config.json").write_text(json.dumps({"preset": preset_name, "model": cfg.to_dict()}))
    weights, loaded = load_weights(folder)
    assert loaded == cfg and set(weights) == set(model.state_dict())
    planner = LearnedPlanner.from_checkpoint(str(path))
    assert all(torch.equal(planner.model.state_dict()[k], v) for k, v in model.state_dict().items())
    scenario = road_scenario([(0.0, 0.0, 0.0, 8.0), (30.0, 0.0, 0.0, 6.0), (5.0, 3.5, 0.0, 9.0)])
    result = run_scenario(scenario, planner, SimConfig(steps=20))
    assert result.failure == "" and len(result.log.timestamps) == 21
    assert np.isfinite(result.log.ego.x).all() and np.isfinite(result.planner_ms).all()
    return planner, result


def train_steps(module: PlannerModule, batch: PlanningBatch, steps: int, lr: float = 1e-3) -> None:
    """``steps`` AdamW steps of a ``PlannerModule`` on one ``batch`` (in training mode): the loop of the
    "losses fall over a few steps" tests."""
    opt = torch.optim.AdamW(module.parameters(), lr=lr)
    module.train()
    for _ in range(steps):
        loss = module.losses(batch)[1].total
        opt.zero_grad()
        loss.backward()
        opt.step()
