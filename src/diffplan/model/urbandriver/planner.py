"""UrbanDriver as a ``PlannerModel`` architecture: one call in evaluation, the closed-loop unroll in training.

Training (``urbandriver_unroll`` = K > 0, l5kit's VectorizedUnrollModel): call 0 plans from the batch's
scene; the ego moves to that plan's first step (0.1 s on), the agents to their logged poses of that
time, everything is re-projected into the new ego frame and the policy plans again; K times. Call k's
plan is imitated against the expert's future after k steps in frame k (``frames.expert_in_frame``),
with weight γ^(k - warm-up), 0 for the warm-up calls. The new pose is a differentiable function of the
plan, so the loss of call k reaches the parameters through every earlier call too (back-propagation
through time), unless ``urbandriver_detach`` (or the warm-up) cuts it. K = 0 is open-loop training
(l5kit's VectorizedModel). Evaluation, and the validation loss, is call 0 alone.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from diffplan.features.batch import PlanningBatch
from diffplan.model.config import PlannerModelConfig
from diffplan.model.planner_model import PlannerOutput, SceneEncoding, agent_pose, speeds_from_positions
from diffplan.model.urbandriver.frames import advance_pose, scene_at
from diffplan.model.urbandriver.network import UrbanDriverNet


@dataclass(frozen=True, eq=False, kw_only=True)
class UrbanDriverOutput(PlannerOutput):
    """A ``PlannerOutput`` (one mode: trajectories (B, 1, 1, T, 4), the plan as ``best`` and ``ref_free``;
    agents hold their latest pose in ``prediction``: UrbanDriver predicts none) plus the rollout the loss
    reads, K + 1 calls (1 in evaluation): ``rollout`` (B, K + 1, T, 3) each call's plan (x, y, θ) in its
    own frame, ``rollout_weight`` (K + 1,) the calls' loss weights and ``rollout_pose`` (B, K + 1, 3)
    the frame of each call in the batch's frame (the loss takes each call's expert target from it:
    ``frames.expert_in_frame``)."""

    rollout: Tensor
    rollout_weight: Tensor
    rollout_pose: Tensor


def call_weights(calls: int, warmup: int, discount: float) -> Tensor:
    """(calls,) l5kit's per-frame loss weights: 0 during the warm-up, then discount^(k - warmup)."""
    k = torch.arange(calls, dtype=torch.float64)
    return torch.where(k < warmup, torch.zeros_like(k), discount ** (k - warmup).clamp(min=0)).float()


class UrbanDriver(nn.Module):
    """The whole planner; ``encode`` and ``decode`` have ``PlannerModel``'s contracts."""

    def __init__(self, cfg: PlannerModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.net = UrbanDriverNet(cfg)

    def encode(self, batch: PlanningBatch) -> SceneEncoding:
        """Call 0's polyline tokens (B, N, D) ordered [ego, agents, lanes, crosswalks]; ``batch`` sanitised."""
        tokens, real = self.net.embed(scene_at(batch, 0, batch.ego_state.new_zeros(batch.batch_size, 0, 3)))
        return SceneEncoding(tokens=tokens, mask=real, num_agents=batch.agent_history.shape[1])

    def unroll(self, batch: PlanningBatch, first: Tensor, keys: Tensor) -> tuple[list[Tensor], Tensor]:
        """Plans (B, T, 3) of calls 0..K (``first`` is call 0's) and the poses (B, K + 1, 3) they were made at."""
        cfg = self.cfg
        plans, poses = [first], [first.new_zeros(first.shape[0], 3)]
        for k in range(1, cfg.urbandriver_unroll + 1):
            pose = advance_pose(poses[-1], plans[-1][:, 0])
            if cfg.urbandriver_detach or k <= cfg.urbandriver_warmup:  # l5kit: after a warm-up call, or always
                pose = pose.detach()
            poses.append(pose)
            plans.append(self.net(scene_at(batch, k, torch.stack(poses[1:], dim=1)), keys))
        return plans, torch.stack(poses, dim=1)

    def decode(self, batch: PlanningBatch, scene: SceneEncoding) -> UrbanDriverOutput:
        keys = self.net.keys(batch)
        first = self.net.plan(scene.tokens, scene.mask, keys)  # (B, T, 3)
        if self.training:
            plans, poses = self.unroll(batch, first, keys)
            weight = call_weights(len(plans), self.cfg.urbandriver_warmup, self.cfg.urbandriver_discount)
        else:
            plans, poses = [first], first.new_zeros(first.shape[0], 1, 3)
            weight = torch.ones(1)
        plan = torch.cat([first, speeds_from_positions(first[..., 0:2]).unsqueeze(-1)], dim=-1)  # (B, T, 4)
        b, t = plan.shape[:2]
        held = agent_pose(batch.agent_history, batch.agent_valid).unsqueeze(2).expand(-1, -1, t, -1)
        index = torch.zeros(b, dtype=torch.long, device=plan.device)
        return UrbanDriverOutput(trajectories=plan[:, None, None], scores=plan.new_zeros(b, 1, 1), ref_free=plan,
                                 prediction=held, best=plan, best_index=index, scene_tokens=scene.tokens,
                                 scene_mask=scene.mask, target_rule="winner", rollout=torch.stack(plans, dim=1),
                                 rollout_weight=weight.to(plan.device), rollout_pose=poses)
