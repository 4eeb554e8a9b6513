"""UrbanDriver's scene as l5kit vectorises it, in the frame of wherever the ego has been driven.

Poses are (x, y, θ) in the batch's frame (the subject's box centre at t = 0, x along its heading),
"frame k" is the ego's frame after k policy calls. Shapes: B batch, A agents, H history steps, T future
steps, L lanes, P lane points, C crosswalks, Q crosswalk points, E = ``EGO_POINTS``,
W = ``AGENT_POINTS``. Polylines of poses are newest first (l5kit orders [t, t-1, ...]).

At call k the agents stand where the log has them k steps (k · 0.1 s) after the batch's time (the
batch holds their futures), the ego where the policy's own first steps took it, and the map does
not move; everything is re-projected into frame k, as in l5kit's ``VectorizedUnrollModel.forward``
(``transform_points`` with ``ts_from_t0``).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from diffplan.features.batch import PlanningBatch

EGO_POINTS = 2  #: the ego's polyline: now and one step back (config.yaml history_num_frames_ego 1)
AGENT_POINTS = 4  #: an agent's polyline: now and three steps back (history_num_frames_agents 3)


def to_frame(xy: Tensor, heading: Tensor | None, pose: Tensor) -> tuple[Tensor, Tensor | None]:
    """Points (B, ..., 2) and headings (B, ...) of the batch's frame -> the frame whose origin is
    ``pose`` (B, 3): p' = R(-θ)(p - (x, y)), θ' = θ_p - θ."""
    shape = (pose.shape[0],) + (1,) * (xy.dim() - 2)
    x0, y0, th = (pose[:, i].reshape(shape) for i in range(3))
    c, s = th.cos(), th.sin()
    dx, dy = xy[..., 0] - x0, xy[..., 1] - y0
    out = torch.stack([c * dx + s * dy, -s * dx + c * dy], dim=-1)
    return out, (heading - th if heading is not None else None)


def advance_pose(pose: Tensor, step: Tensor) -> Tensor:
    """The ego's pose (B, 3) in the batch's frame after moving by ``step`` (B, 3), a pose given in
    the ego's own frame (the policy's first planned step): l5kit's update_transformation_matrices."""
    c, s = pose[:, 2].cos(), pose[:, 2].sin()
    x = pose[:, 0] + c * step[:, 0] - s * step[:, 1]
    y = pose[:, 1] + s * step[:, 0] + c * step[:, 1]
    return torch.stack([x, y, pose[:, 2] + step[:, 2]], dim=-1)


@dataclass(frozen=True, eq=False)
class PolylineScene:
    """One policy input in one frame: ego (B, E, 3) and agents (B, A, W, 3) x, y, θ newest first with
    their masks (B, E), (B, A, W), agent_type (B, A); lane centrelines (B, L, P, 2), lane_valid,
    lane_light, lane_on_route (B, L); crosswalks (B, C, Q, 2), crosswalk_valid (B, C). Padding is zeros."""

    ego: Tensor
    ego_valid: Tensor
    agents: Tensor
    agent_valid: Tensor
    agent_type: Tensor
    lanes: Tensor
    lane_valid: Tensor
    lane_light: Tensor
    lane_on_route: Tensor
    crosswalks: Tensor
    crosswalk_valid: Tensor


def _window(track: Tensor, valid: Tensor, end: int, width: int) -> tuple[Tensor, Tensor]:
    """The ``width`` entries of ``track`` (..., N, 3) before index ``end``, newest first, padded with
    invalid zeros where the track starts later."""
    start = max(0, end - width)
    seg, ok = track[..., start:end, :].flip(-2), valid[..., start:end].flip(-1)
    missing = width - seg.shape[-2]
    if missing:
        seg = torch.cat([seg, seg.new_zeros(*seg.shape[:-2], missing, 3)], dim=-2)
        ok = torch.cat([ok, ok.new_zeros(*ok.shape[:-1], missing)], dim=-1)
    return seg, ok


def _project(poses: Tensor, valid: Tensor, pose: Tensor) -> Tensor:
    xy, heading = to_frame(poses[..., 0:2], poses[..., 2], pose)
    assert heading is not None
    return torch.cat([xy, heading.unsqueeze(-1)], dim=-1) * valid.unsqueeze(-1).to(poses.dtype)


def scene_at(batch: PlanningBatch, k: int, driven: Tensor) -> PolylineScene:
    """The scene of call ``k`` in frame k. ``driven`` (B, k, 3): the ego's poses after calls 0..k-1 in
    the batch's frame (its last row is frame k's origin; call 0 has none and is the batch's frame)."""
    b = batch.batch_size
    pose = driven[:, -1] if k else batch.ego_state.new_zeros(b, 3)
    h = batch.agent_history.shape[2]
    ego_track = torch.cat([batch.ego_history[..., 0:3], driven], dim=1)  # (B, H + k, 3)
    ego_ok = torch.cat([batch.ego_history_valid, batch.ego_history_valid.new_ones(b, k)], dim=1)
    ego, ego_valid = _window(ego_track, ego_ok, h + k, EGO_POINTS)
    agent_track = torch.cat([batch.agent_history[..., 0:3], batch.agent_future], dim=2)  # (B, A, H + T, 3)
    agent_ok = torch.cat([batch.agent_valid, batch.agent_future_valid], dim=2)
    agents, agent_valid = _window(agent_track, agent_ok, h + k, AGENT_POINTS)
    lanes = to_frame(batch.lane_points[:, :, 0], None, pose)[0] * batch.lane_valid[..., None, None]
    crosswalks = to_frame(batch.crosswalk_points, None, pose)[0] * batch.crosswalk_valid[..., None, None]
    return PolylineScene(ego=_project(ego, ego_valid, pose), ego_valid=ego_valid,
                         agents=_project(agents, agent_valid, pose), agent_valid=agent_valid,
                         agent_type=batch.agent_type, lanes=lanes, lane_valid=batch.lane_valid,
                         lane_light=batch.lane_light, lane_on_route=batch.lane_on_route, crosswalks=crosswalks,
                         crosswalk_valid=batch.crosswalk_valid)


def expert_in_frame(batch: PlanningBatch, k: int, pose: Tensor) -> tuple[Tensor, Tensor]:
    """Call k's imitation target: the expert's poses (B, T, 3) after the ego's k driven steps, i.e. the
    batch's future steps k + 1 .. T, in the frame of ``pose`` (B, 3), and where they are real (B, T);
    the last k steps lie beyond the log (invalid zeros)."""
    fut, ok = batch.ego_future[:, k:, 0:3], batch.ego_future_valid[:, k:]
    target = _project(fut, ok, pose)
    if k:
        target = torch.cat([target, target.new_zeros(target.shape[0], k, 3)], dim=1)
        ok = torch.cat([ok, ok.new_zeros(ok.shape[0], k)], dim=1)
    return target, ok
