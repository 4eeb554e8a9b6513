"""UrbanDriver as ``architecture`` urbandriver: shapes, the re-projection into a moved ego frame, the
differentiable rollout, the unrolled loss against the open-loop one, training, the closed loop through
``LearnedPlanner``, a checkpoint round trip and the config's refusals."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import pytest
import torch

from diffplan.errors import CheckpointError, DataError
from diffplan.features.batch import PlanningBatch
from diffplan.model.config import URBANDRIVER_OVERRIDES, URBANDRIVER_TINY_UNROLL, PlannerModelConfig, preset
from diffplan.model.losses import compute_losses
from diffplan.model.planner_model import PlannerModel, agent_pose, count_parameters
from diffplan.model.urbandriver import UrbanDriver, UrbanDriverOutput
from diffplan.model.urbandriver.frames import EGO_POINTS, advance_pose, expert_in_frame, scene_at, to_frame
from diffplan.model.urbandriver.network import (
    AGENT_BIKE,
    AGENT_CAR,
    AGENT_OTHER,
    AGENT_PEDESTRIAN,
    CROSSWALK,
    EGO,
    YAW_LIMIT,
    polyline_types,
    target_scale,
)
from diffplan.scenario.datatypes import DT, AgentType, LightState
from diffplan.training.checkpoint import check_weights_fit
from diffplan.training.module import TRAIN_PRESETS, PlannerModule, TrainConfig
from tests.model.synthetic import drive_after_round_trip, random_batch, seeded_model, train_steps

CFG = dataclasses.replace(preset("urbandriver-tiny"), dim=32, urbandriver_unroll=3)


def _model(cfg: PlannerModelConfig = CFG, seed: int = 0) -> PlannerModel:
    return seeded_model(cfg, seed)


def _batch(n: int = 3, seed: int = 0) -> PlanningBatch:
    return random_batch(CFG.features, n, seed)


def _open_loop_loss(plan: torch.Tensor, batch: PlanningBatch) -> torch.Tensor:
    """l5kit's VectorizedModel loss by hand: mean over (B, T, 3) of L1(x / s_x, y / s_y, θ) x availability."""
    scale = target_scale(plan.shape[1])
    pred = torch.cat([plan[..., 0:2] / scale, plan[..., 2:3]], dim=-1)
    gt = torch.cat([batch.ego_future[..., 0:2] / scale, batch.ego_future[..., 2:3]], dim=-1)
    return ((pred - gt).abs() * batch.ego_future_valid.unsqueeze(-1)).mean()


def test_shapes_one_plan_and_held_agents() -> None:
    model, batch = _model(), _batch()
    assert isinstance(model.urbandriver, UrbanDriver) and model.refinement is None and model.plantf is None
    assert not hasattr(model, "decoder")  # none of PLUTO's modules is built
    with torch.no_grad():
        out = model(batch)
    b, t, a = 3, CFG.features.future_steps, CFG.features.num_agents
    assert isinstance(out, UrbanDriverOutput) and out.target_rule == "winner"
    assert out.trajectories.shape == (b, 1, 1, t, 4) and out.scores.shape == (b, 1, 1)
    assert torch.equal(out.best, out.ref_free) and torch.equal(out.best, out.trajectories[:, 0, 0])
    assert out.best_index.tolist() == [0, 0, 0] and out.prediction.shape == (b, a, t, 3)
    held = agent_pose(batch.agent_history, batch.agent_valid)
    assert torch.equal(out.prediction, held.unsqueeze(2).expand(-1, -1, t, -1))
    assert out.rollout.shape == (b, 1, t, 3) and out.rollout_pose.shape == (b, 1, 3)  # evaluation: one call
    assert all(bool(torch.isfinite(getattr(out, f)).all()) for f in ("best", "rollout", "scene_tokens"))
    # speeds from the positions; heading changes within l5kit's 0.3 rad per step
    prev = torch.cat([torch.zeros(b, 1, 2), out.best[:, :-1, 0:2]], dim=1)
    assert torch.allclose(out.best[..., 3], torch.linalg.norm(out.best[..., 0:2] - prev, dim=-1) / DT)
    dyaw = torch.diff(torch.cat([torch.zeros(b, 1), out.best[..., 2]], dim=1), dim=1)
    assert float(dyaw.abs().max()) <= YAW_LIMIT
    model.train()
    out = model(batch)
    k = CFG.urbandriver_unroll + 1
    assert out.rollout.shape == (b, k, t, 3) and out.rollout_pose.shape == (b, k, 3)
    assert torch.allclose(out.rollout_weight, torch.tensor([1.0, 0.8, 0.64, 0.512]))
    assert bool(torch.isfinite(out.rollout).all()) and bool((out.rollout_pose[:, 1:] != 0).any())


def test_reprojection_into_a_moved_and_turned_ego_frame_by_hand() -> None:
    # a point at (3, 4) heading 0.5 seen from an ego at (1, 2) facing +y: 2 m ahead, 2 m to its right
    xy, heading = to_frame(torch.tensor([[3.0, 4.0]]), torch.tensor([0.5]), torch.tensor([[1.0, 2.0, math.pi / 2]]))
    assert heading is not None
    assert torch.allclose(xy, torch.tensor([[2.0, -2.0]]), atol=1e-6)
    assert torch.allclose(heading, torch.tensor([0.5 - math.pi / 2]))
    # the ego at (1, 2) facing +y moves 1 m forward and turns left by 90°: at (1, 3) facing -x
    moved = advance_pose(torch.tensor([[1.0, 2.0, math.pi / 2]]), torch.tensor([[1.0, 0.0, math.pi / 2]]))
    assert torch.allclose(moved, torch.tensor([[1.0, 3.0, math.pi]]), atol=1e-6)


def test_the_scene_of_a_later_call_is_the_logged_agents_and_the_driven_ego_in_its_frame() -> None:
    batch = _batch(n=2)
    driven = torch.tensor([[[1.0, 0.5, 0.1], [2.0, 1.0, 0.3]]]).expand(2, -1, -1)  # after calls 0 and 1
    scene = scene_at(batch, 2, driven)
    c, s = math.cos(0.3), math.sin(0.3)

    def by_hand(x: float, y: float) -> tuple[float, float]:  # into the frame at (2, 1) turned by 0.3
        return c * (x - 2.0) + s * (y - 1.0), -s * (x - 2.0) + c * (y - 1.0)

    # the ego: now at the origin, one step back where call 0 took it
    assert scene.ego.shape == (2, EGO_POINTS, 3) and bool(scene.ego_valid.all())
    assert torch.allclose(scene.ego[:, 0], torch.zeros(2, 3), atol=1e-6)
    assert torch.allclose(scene.ego[0, 1], torch.tensor([*by_hand(1.0, 0.5), 0.1 - 0.3]), atol=1e-6)
    # an agent: now where the log has it 2 steps later, one step back 1 step later, then its history
    i = int(batch.agent_valid[0, :, -1].nonzero()[0])
    logs = [batch.agent_future[0, i, 1], batch.agent_future[0, i, 0], batch.agent_history[0, i, -1]]
    for j, logged in enumerate(logs):
        x, y, th = (float(v) for v in logged[:3])
        assert torch.allclose(scene.agents[0, i, j], torch.tensor([*by_hand(x, y), th - 0.3]), atol=1e-5)
    # the map does not move, the frame does
    x, y = (float(v) for v in batch.lane_points[1, 0, 0, 3])
    assert torch.allclose(scene.lanes[1, 0, 3], torch.tensor(by_hand(x, y)), atol=1e-5)
    # the target: the expert's steps 3.. in frame 2; the last 2 steps lie beyond the log
    target, valid = expert_in_frame(batch, 2, driven[:, -1])
    x, y, th = (float(v) for v in batch.ego_future[0, 2, :3])
    assert torch.allclose(target[0, 0], torch.tensor([*by_hand(x, y), th - 0.3]), atol=1e-5)
    assert bool(valid[:, :-2].all()) and not bool(valid[:, -2:].any())
    # call 0 is the batch as it is
    first = scene_at(batch, 0, torch.zeros(2, 0, 3))
    assert torch.equal(first.agents[:, :, 0], batch.agent_history[:, :, -1, 0:3] * batch.agent_valid[:, :, -1:])


def test_a_polyline_kind_at_its_own_length_encodes_as_padded_to_the_longest() -> None:
    model = _model()
    assert model.urbandriver is not None
    net = model.urbandriver.net
    torch.manual_seed(1)
    x, ok = torch.randn(2, 5, 4, 3), torch.rand(2, 5, 4) > 0.3
    short = net.subgraph(net.input_embed(x) + net.pos[:4], ok)
    padded = net.subgraph(net.input_embed(torch.nn.functional.pad(x, (0, 0, 0, 16))) + net.pos[:20],
                          torch.nn.functional.pad(ok, (0, 16)))
    assert torch.allclose(short, padded, atol=1e-6) and bool((short[~ok.any(-1)] == 0).all())


def test_polyline_types_by_hand() -> None:
    """ego, then agents by class (an unknown class as 'other'), lanes by light (unknown light and an
    out-of-range code as the unknown-light type), then crosswalks."""
    batch = _batch(1)
    na, nl, nc = batch.agent_type.shape[1], batch.lane_light.shape[1], batch.crosswalk_valid.shape[1]
    agents = torch.full((1, na), int(AgentType.VEHICLE))
    agents[0, :5] = torch.tensor([int(AgentType.VEHICLE), int(AgentType.PEDESTRIAN), int(AgentType.CYCLIST),
                                  int(AgentType.STATIC), 17])
    lanes = torch.full((1, nl), int(LightState.GREEN))
    lanes[0, :5] = torch.tensor([int(LightState.GREEN), int(LightState.YELLOW), int(LightState.RED),
                                 int(LightState.UNKNOWN), -1])
    types = polyline_types(dataclasses.replace(batch, agent_type=agents.to(batch.agent_type.dtype),
                                               lane_light=lanes.to(batch.lane_light.dtype)))
    assert types.shape == (1, 1 + na + nl + nc)
    assert types[0, 0] == EGO
    assert types[0, 1:6].tolist() == [AGENT_CAR, AGENT_PEDESTRIAN, AGENT_BIKE, AGENT_OTHER, AGENT_OTHER]
    assert types[0, 1 + na:6 + na].tolist() == [8, 7, 6, 5, 5]
    assert (types[0, 1 + na + nl:] == CROSSWALK).all()


def test_the_pose_update_and_the_reprojection_have_the_jacobians_of_their_formulas() -> None:
    torch.manual_seed(0)
    pose = torch.randn(2, 3, dtype=torch.float64, requires_grad=True)
    step = torch.randn(2, 3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(advance_pose, (pose, step), eps=1e-6, atol=1e-7)
    points = torch.randn(2, 4, 2, dtype=torch.float64, requires_grad=True)
    heading = torch.randn(2, 4, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda p, h, q: to_frame(p, h, q), (points, heading, pose), eps=1e-6, atol=1e-7)


def _first_plan_gradient(detach: bool, warmup: int = 0) -> torch.Tensor | None:
    """d(loss of the last call) / d(call 0's plan), through the unroll."""
    model = _model(dataclasses.replace(CFG, urbandriver_detach=detach, urbandriver_warmup=warmup)).train()
    ud, batch = model.urbandriver, _batch(n=2)
    assert ud is not None
    keys = ud.net.keys(batch)
    scene = ud.encode(batch)
    first = ud.net.plan(scene.tokens, scene.mask, keys).detach().requires_grad_()
    plans, poses = ud.unroll(batch, first, keys)
    target, valid = expert_in_frame(batch, len(plans) - 1, poses[:, -1])
    ((plans[-1] - target).abs() * valid.unsqueeze(-1)).sum().backward()
    return first.grad


def test_the_rollout_is_differentiable_unless_detached() -> None:
    grad = _first_plan_gradient(detach=False)
    assert grad is not None and float(grad[:, 0].abs().sum()) > 0  # through the pose it moved the ego to
    assert float(grad[:, 1:].abs().sum()) == 0  # only the first step drives
    for detached in (_first_plan_gradient(detach=True), _first_plan_gradient(detach=False, warmup=1)):
        assert detached is None or float(detached.abs().sum()) == 0
    # and the parameters get a gradient from every call
    model = _model().train()
    out = model(_batch())
    assert out.rollout.requires_grad and bool(out.rollout_pose[:, 1:].requires_grad)


def test_with_no_unroll_the_loss_is_the_open_loop_loss() -> None:
    batch = _batch(n=4)
    open_loop = _model(dataclasses.replace(CFG, urbandriver_unroll=0)).train()
    out = open_loop(batch)
    assert out.rollout.shape[1] == 1 and torch.equal(out.rollout[:, 0], out.best[..., 0:3])
    loss = compute_losses(out, batch, 1, CFG.ref_length)
    terms = loss.scalars()
    assert terms["total"] == pytest.approx(float(_open_loop_loss(out.best.detach(), batch)), rel=1e-6)
    assert terms["total"] == terms["plan"] and terms["pred"] == terms["cls"] == 0.0
    # unrolled with discount 0, only call 0 counts, averaged over the 4 calls (l5kit's mean over frames)
    unrolled = _model(dataclasses.replace(CFG, urbandriver_discount=0.0)).train()
    unrolled.load_state_dict(open_loop.state_dict())
    out3 = unrolled(batch)
    assert torch.allclose(out3.rollout[:, 0], out.rollout[:, 0])
    loss3 = compute_losses(out3, batch, 1, CFG.ref_length)
    assert loss3.scalars()["total"] * 4 == pytest.approx(terms["total"], rel=1e-5)
    # in evaluation (the validation loss) a closed-loop model scores its first call open loop
    unrolled.eval()
    with torch.no_grad():
        val = compute_losses(unrolled(batch), batch, 1, CFG.ref_length)
    assert float(val.total) == pytest.approx(terms["total"], rel=1e-5)


def test_losses_fall_over_a_few_closed_loop_steps_through_the_training_module() -> None:
    torch.manual_seed(0)
    module = PlannerModule(CFG.to_dict(), TrainConfig().to_dict())
    batch = _batch(n=4)
    module.train()
    first = float(module.losses(batch)[1].total.detach())
    train_steps(module, batch, 25)
    assert float(module.losses(batch)[1].total.detach()) < 0.7 * first


def test_drives_a_closed_loop_scenario_and_survives_a_checkpoint_round_trip(tmp_path: Path) -> None:
    planner, _ = drive_after_round_trip(_model(seed=3), CFG, "urbandriver-tiny", tmp_path)
    assert planner.model.cfg.architecture == "urbandriver"
    out = planner.last_output
    assert isinstance(out, UrbanDriverOutput) and out.best.shape == (1, 80, 4) and bool(torch.isfinite(out.best).all())


def test_config_presets_and_refusals() -> None:
    tiny, ud = preset("tiny"), preset("urbandriver-tiny")
    assert ud == tiny.with_overrides({**URBANDRIVER_OVERRIDES, "urbandriver_unroll": URBANDRIVER_TINY_UNROLL})
    assert (ud.dim, ud.encoder_layers, ud.num_modes, ud.urbandriver_unroll, ud.urbandriver_detach) == (64, 3, 1, 2,
                                                                                                       False)
    paper = preset("urbandriver")
    assert (paper.dim, paper.heads, paper.mlp_ratio, paper.urbandriver_unroll, paper.urbandriver_discount) == (
        256, 8, 4, 11, 0.8)
    # the checkpoint loader's size bound admits the real weights and refuses a config larger than them
    for cfg in (ud, paper):
        check_weights_fit(cfg, count_parameters(PlannerModel(cfg)), "urbandriver")
    with pytest.raises(CheckpointError, match="declares at least"):
        check_weights_fit(paper.with_overrides({"encoder_layers": 12}), count_parameters(PlannerModel(paper)), "u")
    refusals = {"num_modes": 6, "urbandriver_unroll": 80, "urbandriver_discount": 1.5, "refine": True,
                "semantic_dim": 16}
    for name, value in refusals.items():
        with pytest.raises(DataError, match=name):
            ud.with_overrides({name: value})
    with pytest.raises(DataError, match="urbandriver_warmup"):
        ud.with_overrides({"urbandriver_warmup": 4})
    with pytest.raises(DataError, match="urbandriver_detach"):
        ud.with_overrides({"urbandriver_detach": 1})
    assert ud.with_overrides({"urbandriver_unroll": 0}).urbandriver_unroll == 0  # open-loop training
    assert TRAIN_PRESETS["urbandriver-tiny"] == TRAIN_PRESETS["tiny"]
    assert TRAIN_PRESETS["urbandriver"] == TRAIN_PRESETS["paper"]
