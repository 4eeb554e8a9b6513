"""Losses of the planner (paper §III-E, PLUTO's trainer): target selection, L_plan, L_cls, L_pred.

Target selection: the expert endpoint (the last real future step) is projected onto every real
reference line; the target line r* is the one with the smallest lateral distance, the target mode
m* the arc-length bin of the projection (bin width = reference length / M). L_plan compares the
(r*, m*) trajectory, or what a refinement hook makes of it (τ* = refine(τ̂)), with the expert
τ_gt. Headings are compared as wrapped angle differences, so a refined (x, y, θ, v) trajectory and
a decoder output are treated alike.

A model whose output says ``target_rule`` "winner" (PlanTF: free modes, no reference lines) is
trained winner-takes-all instead: the target mode is the one whose positions are closest to the
expert's (summed over the real future steps), and there is no reference-free term (its
reference-free trajectory is its best mode).

A ``DiffusionOutput`` (Diffusion Planner) is trained by its denoising loss instead
(``denoising_losses``): the squared error of the denoised x̂_0 to the clean futures in the
normalised state space, the ego's as L_plan and the neighbours' as L_pred.

An ``UrbanDriverOutput`` is trained by its unrolled imitation loss (``unroll_losses``): l5kit's L1
on (x, y, θ) with x and y in units of the per-step target scale, every call of the rollout against
the expert in that call's frame, weighted by its discount.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from diffplan.features.batch import PlanningBatch
from diffplan.model.diffusion_planner import DiffusionOutput
from diffplan.model.planner_model import PlannerOutput
from diffplan.model.urbandriver.frames import expert_in_frame
from diffplan.model.urbandriver.network import target_scale
from diffplan.model.urbandriver.planner import UrbanDriverOutput
from diffplan.scenario.datatypes import DT


@dataclass(frozen=True, eq=False)
class Targets:
    """Per sample: target line (B,) and mode (B,); ``valid`` (B,) False when the sample has no real
    reference line or no real future step (its L_plan and L_cls are skipped); the endpoint's
    arc length ``s`` and signed lateral offset ``d`` (B,) on the target line (left positive)."""

    line: Tensor
    mode: Tensor
    valid: Tensor
    s: Tensor
    d: Tensor


@dataclass(frozen=True, eq=False)
class Refinement:
    """What a refinement hook returns: τ* (B, T, 4) and its auxiliary cost L_cost (scalar) if any."""

    trajectory: Tensor
    cost: Tensor | None = None


#: τ* = refine(τ̂): (target-query trajectory (B, T, 4), model output, batch) -> Refinement
RefineHook = Callable[[Tensor, PlannerOutput, PlanningBatch], Refinement]


@dataclass(frozen=True)
class LossWeights:
    """λ of L = λ_pred L_pred + λ_imi (L_plan + L_cls) + λ_ref_free L_ref_free + λ_cost L_cost (SPEC §8)
    + λ_velocity L_velocity (``velocity_loss``; not in the paper, 0 leaves it out; the Diffusion
    Planner's denoising loss has no such term and ignores it)."""

    pred: float = 1.0
    imi: float = 1.0
    ref_free: float = 1.0
    cost: float = 1e-2
    velocity: float = 0.0
    velocity_form: str = "absolute"  # velocity_loss's form: "absolute" (m/s) or "relative" (÷ expert speed)


@dataclass(frozen=True, eq=False)
class LossOutput:
    """``total`` is what the optimizer minimises; the terms are its unweighted parts (scalars)."""

    total: Tensor
    plan: Tensor
    cls: Tensor
    pred: Tensor
    ref_free: Tensor
    cost: Tensor
    targets: Targets
    velocity: Tensor | None = None  # computed only when its weight is not 0

    def scalars(self) -> dict[str, float]:
        names = ("total", "plan", "cls", "pred", "ref_free", "cost") + (("velocity",) if self.velocity is not None
                                                                        else ())
        return {name: float(getattr(self, name).detach()) for name in names}


def project_onto_lines(point: Tensor, lines: Tensor, valid: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Project points (B, 2) onto polylines (B, R, S, 2) whose real points (B, R, S) form a prefix.

    Returns arc length s (B, R), signed lateral offset d (B, R) (left of the line positive) and the
    Euclidean distance dist (B, R) to the nearest point of the line (inf for a line without real
    points). Beyond either end the distance is to the end point.
    """
    dist_pt = torch.linalg.norm(point[:, None, None, :] - lines, dim=-1).masked_fill(~valid, math.inf)
    dist_pt0 = dist_pt[..., 0] if lines.shape[2] else point.new_full(lines.shape[:2], math.inf)
    if lines.shape[2] < 2:  # no segments at all: the distance is to the first point
        return torch.zeros_like(dist_pt0), dist_pt0, dist_pt0
    a, b = lines[:, :, :-1], lines[:, :, 1:]  # (B, R, S-1, 2)
    seg_valid = valid[:, :, :-1] & valid[:, :, 1:]
    ab = b - a
    seg_len = torch.linalg.norm(ab, dim=-1) * seg_valid  # (B, R, S-1)
    start_s = torch.cumsum(seg_len, dim=-1) - seg_len  # arc length at each segment start
    ap = point[:, None, None, :] - a
    t = ((ap * ab).sum(-1) / seg_len.clamp(min=1e-9) ** 2).clamp(0.0, 1.0)
    foot = a + t.unsqueeze(-1) * ab
    dist_seg = torch.linalg.norm(point[:, None, None, :] - foot, dim=-1).masked_fill(~seg_valid, math.inf)
    # a line of a single real point has no segment: its distance is to that point (dist_pt0)
    best_seg = dist_seg.argmin(-1, keepdim=True)  # (B, R, 1)
    dist = torch.minimum(dist_seg.gather(-1, best_seg).squeeze(-1), dist_pt0)
    s = (start_s + t * seg_len).gather(-1, best_seg).squeeze(-1)
    cross = ab[..., 0] * ap[..., 1] - ab[..., 1] * ap[..., 0]
    side = torch.sign(cross.gather(-1, best_seg).squeeze(-1))
    use_seg = dist_seg.gather(-1, best_seg).squeeze(-1) <= dist_pt0
    s = torch.where(use_seg, s, torch.zeros_like(s))
    d = torch.where(use_seg, side * dist, dist)
    return s, d, dist


def select_targets(batch: PlanningBatch, num_modes: int, ref_length: float) -> Targets:
    """PLUTO target selection from the expert endpoint (see the module docstring)."""
    fut_valid = batch.ego_future_valid  # (B, T)
    steps = torch.arange(fut_valid.shape[1], device=fut_valid.device).expand_as(fut_valid)
    last = torch.where(fut_valid, steps, torch.zeros_like(steps)).amax(-1)  # (B,)
    endpoint = batch.ego_future[torch.arange(fut_valid.shape[0], device=last.device), last, 0:2]  # (B, 2)
    line_ok = batch.ref_valid & batch.ref_point_valid.any(-1)  # (B, R)
    b = fut_valid.shape[0]
    if line_ok.shape[1] == 0:
        zeros = torch.zeros(b, dtype=torch.long, device=last.device)
        return Targets(zeros, zeros, torch.zeros(b, dtype=torch.bool, device=last.device),
                       endpoint.new_zeros(b), endpoint.new_zeros(b))
    s, d, dist = project_onto_lines(endpoint, batch.ref_points, batch.ref_point_valid & line_ok.unsqueeze(-1))
    line = dist.masked_fill(~line_ok, math.inf).argmin(-1)  # (B,)
    rows = torch.arange(b, device=line.device)
    s_star = s[rows, line]
    mode = torch.floor(s_star / (ref_length / num_modes)).long().clamp(0, num_modes - 1)
    valid = line_ok.any(-1) & fut_valid.any(-1)
    return Targets(line=line, mode=mode, valid=valid, s=s_star, d=d[rows, line])


def winner_targets(out: PlannerOutput, batch: PlanningBatch) -> Targets:
    """PlanTF's target: on the single pseudo line (R = 1), the mode with the smallest summed
    distance to the expert over the real future steps (``s`` and ``d`` are 0: no line is projected on)."""
    traj = out.trajectories[:, 0]  # (B, M, T, 4)
    w = batch.ego_future_valid.to(traj.dtype)  # (B, T)
    dist = torch.linalg.norm(traj[..., 0:2] - batch.ego_future[:, None, :, 0:2], dim=-1)  # (B, M, T)
    mode = (dist * w[:, None]).sum(-1).argmin(-1)  # (B,)
    zeros = w.new_zeros(w.shape[0])
    return Targets(line=torch.zeros_like(mode), mode=mode, valid=batch.ego_future_valid.any(-1), s=zeros, d=zeros)


def trajectory_loss(traj: Tensor, target: Tensor, valid: Tensor) -> Tensor:
    """SmoothL1 over (x, y, wrapped θ, v) summed over channels, averaged over real steps.

    traj, target (..., T, 4); valid (..., T). 0 (with a gradient path) when nothing is real.
    """
    diff = traj - target
    dtheta = torch.remainder(diff[..., 2] + math.pi, 2 * math.pi) - math.pi
    diff = torch.cat([diff[..., 0:2], dtheta.unsqueeze(-1), diff[..., 3:4]], dim=-1)
    per_step = F.smooth_l1_loss(diff, torch.zeros_like(diff), reduction="none").sum(-1)
    w = valid.to(per_step.dtype)
    return (per_step * w).sum() / w.sum().clamp(min=1.0)


VELOCITY_FORMS = ("absolute", "relative")
RELATIVE_SPEED_FLOOR = 1.0  #: m/s: below this expert speed the relative form divides by this


def velocity_loss(traj: Tensor, target: Tensor, valid: Tensor, dt: float = DT, form: str = "absolute") -> Tensor:
    """SmoothL1 of the velocity the positions imply, (p_t − p_{t−1}) / dt with p_0 = 0 (the
    subject's current centre), against the expert's, summed over (x, y), averaged over the steps
    whose two ends are real.

    ``trajectory_loss`` weighs a position error of 0.1 m the same at every step, and in its
    quadratic range hardly at all; but a plan whose first points jitter by 0.1 m per 0.1 s tells
    nuPlan's tracker, which reads speed from the poses alone, ±1 m/s. At walking speed that
    swamps the plan: the ego creeps where the plan says to drive off. This term prices the
    jitter in m/s (``form="absolute"``), or, with ``form="relative"``, as a fraction of the
    expert's speed (floored at ``RELATIVE_SPEED_FLOOR``): the tracker's error from the same jitter
    scales as 1 / speed, so the relative form weighs it where it matters and lets motorway steps
    be. traj, target (..., T, ≥2); valid (..., T).
    """
    if form not in VELOCITY_FORMS:
        raise ValueError(f"velocity_loss form {form!r}: one of {', '.join(VELOCITY_FORMS)}")
    zero = traj.new_zeros((*traj.shape[:-2], 1, 2))
    step = torch.diff(torch.cat([zero, traj[..., 0:2]], dim=-2), dim=-2) / dt
    expert = torch.diff(torch.cat([zero, target[..., 0:2]], dim=-2), dim=-2) / dt
    if form == "relative":
        scale = torch.linalg.norm(expert, dim=-1, keepdim=True).clamp(min=RELATIVE_SPEED_FLOOR)
        step, expert = step / scale, expert / scale
    both = valid.clone()
    both[..., 1:] &= valid[..., :-1]
    per_step = F.smooth_l1_loss(step - expert, torch.zeros_like(step), reduction="none").sum(-1)
    w = both.to(per_step.dtype)
    return (per_step * w).sum() / w.sum().clamp(min=1.0)


def prediction_loss(pred: Tensor, batch: PlanningBatch) -> Tensor:
    """SmoothL1 over (x, y, wrapped θ) of the agent futures (B, A, T, 3), masked by validity."""
    target = batch.agent_future
    diff = pred - target
    dtheta = torch.remainder(diff[..., 2] + math.pi, 2 * math.pi) - math.pi
    diff = torch.cat([diff[..., 0:2], dtheta.unsqueeze(-1)], dim=-1)
    per_step = F.smooth_l1_loss(diff, torch.zeros_like(diff), reduction="none").sum(-1)
    w = (batch.agent_future_valid & batch.agent_valid.any(-1, keepdim=True)).to(per_step.dtype)
    return (per_step * w).sum() / w.sum().clamp(min=1.0)


def denoising_losses(out: DiffusionOutput, batch: PlanningBatch, weights: LossWeights = LossWeights()) -> LossOutput:
    """Diffusion Planner's x_start loss (Diffusion-Planner loss.py): per agent and real future
    step, the squared error of x̂_0 to x_0 summed over (x, y, cos θ, sin θ), normalised; L_plan
    is its mean over the ego's real steps, L_pred over the neighbours' (train_epoch.py: loss =
    neighbour loss + alpha_planning_loss · ego loss, alpha 1). No classification term."""
    err = (out.denoised - out.target).square().sum(-1)  # (B, P, T)
    w = out.target_valid.to(err.dtype)
    plan = (err[:, 0] * w[:, 0]).sum() / w[:, 0].sum().clamp(min=1.0)
    pred = (err[:, 1:] * w[:, 1:]).sum() / w[:, 1:].sum().clamp(min=1.0)
    zero = err.sum() * 0.0
    zeros = w.new_zeros(w.shape[0])
    targets = Targets(line=torch.zeros_like(out.best_index), mode=torch.zeros_like(out.best_index),
                      valid=batch.ego_future_valid.any(-1), s=zeros, d=zeros)
    total = weights.pred * pred + weights.imi * plan
    return LossOutput(total=total, plan=plan, cls=zero, pred=pred, ref_free=zero, cost=zero, targets=targets)


def unroll_losses(out: UrbanDriverOutput, batch: PlanningBatch, weights: LossWeights = LossWeights()) -> LossOutput:
    """UrbanDriver's imitation loss over its rollout (l5kit closed_loop_model.py / open_loop_model.py with
    criterion L1Loss, weights_scaling (1, 1, 1)): |plan - expert| per call k, step t and channel, x and y
    divided by the step's target scale (``target_scale``), θ as a wrapped difference in rad, times the
    step's validity and the call's weight; the mean over all B·(K + 1)·T·3 entries (l5kit's torch.mean,
    padding included). With one call (K = 0, or in evaluation) it is l5kit's open-loop loss; L_plan."""
    expert = [expert_in_frame(batch, k, out.rollout_pose[:, k]) for k in range(out.rollout.shape[1])]
    diff = out.rollout - torch.stack([g for g, _ in expert], dim=1)  # (B, K + 1, T, 3)
    scale = target_scale(diff.shape[2]).to(diff)
    dtheta = torch.remainder(diff[..., 2:3] + math.pi, 2 * math.pi) - math.pi
    err = torch.cat([diff[..., 0:2] / scale, dtheta], dim=-1).abs()
    valid = torch.stack([ok for _, ok in expert], dim=1)  # (B, K + 1, T)
    w = valid.to(err.dtype) * out.rollout_weight.to(err.dtype)[None, :, None]
    plan = (err * w.unsqueeze(-1)).mean()
    zero = plan * 0.0
    zeros = w.new_zeros(w.shape[0])
    targets = Targets(line=torch.zeros_like(out.best_index), mode=torch.zeros_like(out.best_index),
                      valid=batch.ego_future_valid.any(-1), s=zeros, d=zeros)
    return LossOutput(total=weights.imi * plan, plan=plan, cls=zero, pred=zero, ref_free=zero, cost=zero,
                      targets=targets)


def compute_losses(out: PlannerOutput, batch: PlanningBatch, num_modes: int, ref_length: float,
                   weights: LossWeights = LossWeights(), refine: RefineHook | None = None) -> LossOutput:
    """All planner losses for one batch (``batch`` already sanitised, as the model sees it)."""
    if isinstance(out, DiffusionOutput):  # no refinement (the config refuses refine for it)
        return denoising_losses(out, batch, weights)
    if isinstance(out, UrbanDriverOutput):  # nor here
        return unroll_losses(out, batch, weights)
    anchored = out.target_rule == "reference"
    targets = select_targets(batch, num_modes, ref_length) if anchored else winner_targets(out, batch)
    b = batch.batch_size
    rows = torch.arange(b, device=targets.line.device)
    fut_valid = batch.ego_future_valid
    zero = out.ref_free.sum() * 0.0  # keeps the graph when a term has no sample
    # the target query's trajectory (B, T, 4); the reference-free one where a sample has no line
    has_line = (batch.ref_valid & batch.ref_point_valid.any(-1)).any(-1) if anchored else targets.valid
    if out.trajectories.shape[1] > 0:
        chosen = out.trajectories[rows, targets.line, targets.mode]
        chosen = torch.where(has_line[:, None, None], chosen, out.ref_free)
    else:
        chosen = out.ref_free
    cost = zero
    if refine is not None:
        refined = refine(chosen, out, batch)
        chosen = refined.trajectory
        cost = refined.cost if refined.cost is not None else zero
    has = targets.valid
    plan = trajectory_loss(chosen[has], batch.ego_future[has], fut_valid[has]) if bool(has.any()) else zero
    if bool(has.any()):
        logits = out.scores.reshape(b, -1)[has]  # (B', R·M), padded lines at INVALID_SCORE
        label = (targets.line * num_modes + targets.mode)[has]
        cls = F.cross_entropy(logits, label)
    else:
        cls = zero
    ref_free = trajectory_loss(out.ref_free, batch.ego_future, fut_valid) if anchored else zero
    pred = prediction_loss(out.prediction, batch)
    total = weights.pred * pred + weights.imi * (plan + cls) + weights.ref_free * ref_free + weights.cost * cost
    velocity = None
    if weights.velocity != 0.0:  # on the trajectory L_plan scores (the executed one, refined or not)
        velocity = (velocity_loss(chosen[has], batch.ego_future[has], fut_valid[has], form=weights.velocity_form)
                    if bool(has.any()) else zero)
        total = total + weights.velocity * velocity
    return LossOutput(total=total, plan=plan, cls=cls, pred=pred, ref_free=ref_free, cost=cost, targets=targets,
                      velocity=velocity)
