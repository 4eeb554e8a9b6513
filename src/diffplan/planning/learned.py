"""``LearnedPlanner``: the trained PLUTO-style model in the closed loop.

Every step: simulation-entry features (the same builder as training) -> model (eval,
inference mode) -> the highest-score candidate (the reference-free trajectory when there is no
reference line) -> from the subject frame (box centre at now) to the world -> rear-axle poses
(80, 3) and speeds. Weights come from safetensors and the config from JSON; nothing is unpickled.

With the model config's ``refine`` on (M2), or the option ``refine=true``, the best candidate is
refined by the differentiable LM optimizer against the predicted agents (SPEC §7); the step keeps
the unrefined candidate when the solve is not finite or raises the cost, and ``refine_stats``
counts calls and such fallbacks (``refine=false`` plans without the refinement).

With the option ``post=pdm`` (default ``post=none``) the executed plan is chosen by PLUTO's
rule-based post-processing (``diffplan.planning.post_pdm``): the top candidates, the reference-free
one and the refined one are simulated and scored with PDM-Closed's scorer, the best by rule score +
0.3 × learned probability is driven, and PDM's emergency brake may replace it; ``last_post`` keeps
the step's decision.

Headings (option ``heading``, default the checkpoint's ``plan_heading``: ``motion`` for the
``standard`` profile, ``model`` otherwise): ``heading=motion`` turns a plan's headings to the
direction in which its positions move above 10 m/s, keeps the model's below 5 m/s and blends in
between (``motion_headings``). The tracker steers by the headings, and an under-trained model's
positions and headings can disagree: on B's three seeds it is +8.00 CLS-NR, on E's +7.27, on the
demo's 5-epoch model it crashes every scenario (docs/results.md, "Headings from motion", "Recipe E
over three seeds").

With a semantic source (M3 / M3*: options ``llm=LLM_RUN`` and ``schedule=NAME``) the model also
gets F_sem from the frozen LLM behind the complexity-aware scheduler: the LLM runs inside the step
only when the schedule calls it, otherwise the last (possibly stale) feature is reused, exactly as
in deployment; its time is part of the step the simulator measures.

In deployment the LLM may run in its own process instead (``diffplan.deploy.llm_node``): the planner
node hands each step's newest feature to ``set_semantic_feature``. From the first remote feature on
the remote one is used instead of the in-process source, and None (no feature, or one too old)
runs the model without the semantic token (the semantic branch is skipped, as for a model without
one). A planner trained without semantics (``semantic_dim`` = 0) ignores remote features.
"""

from __future__ import annotations

import math
import time
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from numpy.typing import NDArray

from diffplan.errors import CheckpointError, DiffplanError
from diffplan.features.batch import PlanningBatch, collate
from diffplan.geometry import wrap_angle
from diffplan.model.config import PLAN_HEADINGS, PlannerModelConfig
from diffplan.model.optimizer.from_batch import BatchRefiner, RefineStats
from diffplan.model.optimizer.residuals import SPEED_FORMS
from diffplan.model.planner_model import PlannerModel, PlannerOutput, sanitize_batch
from diffplan.planning.interface import (
    AgentPredictions,
    Planner,
    PlannerInitialization,
    PlannerInput,
    SemanticUpdate,
    Trajectory,
)
from diffplan.sim.datatypes import VehicleParameters

if TYPE_CHECKING:
    from diffplan.model.semantics.scheduler import ScheduledSemantics, StepRecord
    from diffplan.planning.post_pdm import PDMPostProcessor, PostStep

POST_CHOICES = ("none", "pdm")  #: values of the ``post`` option
HEADING_CHOICES = PLAN_HEADINGS  #: values of the ``heading`` option
#: centre displacement per step (m) over which the headings blend from the model's to the motion's: 5 to 10 m/s
MOTION_BLEND_M = (0.5, 1.0)


def subject_to_world(traj: NDArray[np.floating], origin: NDArray[np.floating],
                     vehicle: VehicleParameters) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Box-centre (x, y, θ, v) (..., T, 4) in the subject frame at ``origin`` = (x_c, y_c, θ_c) ->
    world rear-axle poses (..., T, 3) and speeds (..., T) (negative speeds clipped to 0: no reversing)."""
    t = np.asarray(traj, dtype=np.float64)
    x0, y0, th0 = (float(v) for v in origin)
    c, s = np.cos(th0), np.sin(th0)
    cx = x0 + c * t[..., 0] - s * t[..., 1]
    cy = y0 + s * t[..., 0] + c * t[..., 1]
    heading = wrap_angle(t[..., 2] + th0)
    d = vehicle.rear_axle_to_center
    poses = np.stack([cx - d * np.cos(heading), cy - d * np.sin(heading), heading], axis=-1)
    return poses, np.maximum(t[..., 3], 0.0)


def motion_headings(traj: NDArray[np.floating], blend: tuple[float, float] = MOTION_BLEND_M) -> NDArray[np.float64]:
    """Box-centre plans (..., T, 4) (x, y, θ, v at t = dt ... T dt in the subject frame, whose
    origin is the box centre now) with each θ turned to the direction in which the plan's
    positions move where the plan is fast: fully where the centre moves at least ``blend[1]`` per
    step, not at all below ``blend[0]``, linearly in between. The direction of motion: central
    differences, the origin as the point before the first, a second-order one-sided difference
    at the last point.

    The model regresses positions and headings separately, and an under-trained one lets them
    disagree: on a motorway its positions return to the lane while its headings keep pointing
    0.3° off it. The tracker (nuPlan's LQR, started at the ego's own pose) steers by the
    headings' curvature alone, so the ego drifts out of the lane. At low speed the positions'
    jitter (0.27 m between a traced plan's 0.5 s and 1 s points) swamps a step of a few
    decimetres, and there the model's
    headings are the better ones (taking the motion's at 1 m/s and above drove 8 of 8 SinD
    scenarios off the road). The centre's direction of motion is ahead of a no-slip heading by
    the slip angle asin(d·κ) on a curve (0.06 rad at a 25 m radius); the curvature it gives the
    tracker is the same on a steady arc."""
    t = np.array(traj, dtype=np.float64)
    centre = np.concatenate([np.zeros((*t.shape[:-2], 1, 2)), t[..., :2]], axis=-2)  # (..., T+1, 2), row 0: now
    d = np.empty_like(t[..., :2])  # (..., T, 2) the direction of motion at plan steps 1..T
    d[..., :-1, :] = centre[..., 2:, :] - centre[..., :-2, :]
    d[..., -1, :] = 1.5 * centre[..., -1, :] - 2.0 * centre[..., -2, :] + 0.5 * centre[..., -3, :]
    step = np.linalg.norm(np.diff(centre, axis=-2), axis=-1)  # (..., T) distance into each point
    step = np.minimum(step, np.concatenate([step[..., 1:], step[..., -1:]], axis=-1))
    weight = np.clip((step - blend[0]) / (blend[1] - blend[0]), 0.0, 1.0)
    turn = wrap_angle(np.arctan2(d[..., 1], d[..., 0]) - t[..., 2])
    t[..., 2] = wrap_angle(t[..., 2] + weight * turn)
    return t


def _semantic_update(record: StepRecord, feature: torch.Tensor) -> SemanticUpdate | None:
    """The step's LLM update (None when the scheduler reused the last feature)."""
    if not record.called:
        return None
    complexity = record.complexity if math.isfinite(record.complexity) else 0.0  # fixed schedules: 0, as in SIL
    return SemanticUpdate(complexity=float(complexity), reuse_frames=int(record.reuse), llm_ms=float(record.llm_ms),
                          norm=float(torch.linalg.vector_norm(feature.detach().float()).item()))


def _option(options: dict[str, Any], key: str, kind: type, default: Any) -> Any:
    if key not in options:
        return default
    value = options.pop(key)
    try:
        return kind(value)
    except (TypeError, ValueError) as exc:
        raise DiffplanError(f"learned planner option {key}={value!r} is not a {kind.__name__}") from exc


#: how many of the model's queries a step's trajectory carries as ``candidates`` (for recording)
RECORDED_CANDIDATES = 6


class LearnedPlanner(Planner):
    name = "learned"

    def __init__(self, model: PlannerModel, device: str = "cpu", threads: int = 1,
                 semantic: ScheduledSemantics | None = None, refine: bool | None = None,
                 post: str = "none", heading: str | None = None) -> None:
        """``refine``: None follows the model config, True forces the refinement (with the model's
        weight network, or an untrained one if the model has none), False turns it off. ``post``:
        ``none`` drives the model's best candidate, ``pdm`` PLUTO's post-processed choice.
        ``heading``: ``model`` the headings the model predicts, ``motion`` the ones the plan's
        positions imply where it is fast (``motion_headings``), for the driven plan and every post
        candidate; None (default) the model config's ``plan_heading``."""
        self.post = _choice("post", post, POST_CHOICES)
        if heading is None:
            heading = getattr(getattr(model, "cfg", None), "plan_heading", "model")
        self.heading = _choice("heading", heading, HEADING_CHOICES)
        self.model = model.to(device).eval()
        self.refinement = _refinement(model, refine)
        if self.refinement is not None:
            self.refinement.to(device).eval()
        self.refine_ms: list[float] = []  # the refinement's time per step (empty without it)
        self.semantic = semantic
        self.semantic_ms: list[float] = []  # F_sem per step: the LLM's time when it is called, else ~0
        self.post_ms: list[float] = []  # the post-processing's time per step (empty without it)
        self._post_pdm: PDMPostProcessor | None = None
        self.last_post: PostStep | None = None  # the last post-processed decision (None: none made)
        self.cfg: PlannerModelConfig = model.cfg
        self.device = device
        if threads > 0:
            torch.set_num_threads(threads)
        # trained weights produce subnormal activations that make CPU kernels several times slower
        torch.set_flush_denormal(True)
        self._init: PlannerInitialization | None = None
        self.last_output: PlannerOutput | None = None
        self.last_batch: PlanningBatch | None = None  # the features of the last step (with last_output)
        self.timings: list[tuple[float, float]] = []  # (features ms, model ms) per step
        self._remote = False  # whether F_sem comes from set_semantic_feature (an LLM node)
        self._remote_feature: torch.Tensor | None = None  # (1, 1, D) or None: the no-feature path
        self.remote_feature_age_s: float | None = None  # the age of the remote feature given last

    @staticmethod
    def from_checkpoint(path: str, **options: Any) -> LearnedPlanner:
        """``path``: a RUN directory, a ``.safetensors`` weights file or a ``*.ckpt`` training
        checkpoint. Options: ``device`` (cpu), ``threads`` (torch intra-op threads, default 1: at
        batch 1 a second thread barely helps and stalls whenever the core is shared; 0 keeps the
        process setting), ``llm`` (an LLM run directory from ``diffplan llm train``, required by a
        planner trained with semantic features; ``none`` runs it without them) and ``schedule``
        (the LLM schedule, default ``adaptive``; see ``diffplan.model.semantics.scheduler``),
        ``refine`` (auto, true, false), ``refine_speed_form`` (the refinement's speed residual at
        inference, overriding the model config's: paper, one_sided or route, see
        ``diffplan.model.optimizer.residuals.ResidualConfig``) and ``post`` (none, or pdm: PLUTO's
        rule-based choice among the candidates, see ``diffplan.planning.post_pdm``) and ``heading``
        (model: the model's own; motion: the ones the plan's positions imply where it is fast, see
        ``motion_headings``; default the model config's ``plan_heading``)."""
        from diffplan.training.checkpoint import load_weights

        opts = dict(options)
        device = _device(_option(opts, "device", str, "cpu"))
        threads = _option(opts, "threads", int, 1)
        llm = _option(opts, "llm", str, None)
        schedule = _option(opts, "schedule", str, None)
        refine = _switch(_option(opts, "refine", str, "auto"))
        post = _choice("post", _option(opts, "post", str, "none"), POST_CHOICES)
        heading = _option(opts, "heading", str, None)
        speed_form = _option(opts, "refine_speed_form", str, None)
        hold = _option(opts, "refine_hold_heading_below", float, None)
        if opts:
            raise DiffplanError(f"unknown learned planner options: {', '.join(sorted(opts))} (known: device, threads, "
                                "llm, schedule, refine, refine_speed_form, refine_hold_heading_below, post, heading)")
        weights, cfg = load_weights(Path(path))
        if hold is not None:  # the low-speed heading hold (m/s) of the refinement; no weight depends on it
            cfg = cfg.with_overrides({"refine_hold_heading_below": hold}, "--option")
        if speed_form is not None:  # no weight depends on the residual's form
            if speed_form not in SPEED_FORMS:
                raise DiffplanError(f"learned planner option refine_speed_form={speed_form!r}: "
                                    f"one of {', '.join(SPEED_FORMS)}")
            cfg = replace(cfg, refine_speed_form=speed_form)
        model = PlannerModel(cfg)
        try:
            model.load_state_dict(weights, strict=True)
        except RuntimeError as exc:
            raise CheckpointError(f"{path}: the weights do not match the model config ({exc})"[:600]) from exc
        semantic = None
        if llm is None and cfg.semantic_dim > 0:
            raise DiffplanError(f"{path}: the planner was trained with LLM features (semantic_dim={cfg.semantic_dim}); "
                                "pass --option llm=LLM_RUN (or llm=none to run it without them)")
        if llm is None or llm.lower() == "none":
            if schedule is not None:
                raise DiffplanError("learned planner option schedule= needs llm=LLM_RUN")
        else:
            from diffplan.model.semantics.run import scheduled_source

            semantic = scheduled_source(llm, schedule or "adaptive", cfg, device)
        return LearnedPlanner(model, device=device, threads=threads, semantic=semantic, refine=refine, post=post,
                              heading=heading)

    def initialize(self, init: PlannerInitialization) -> None:
        self._init = init
        self._remote, self._remote_feature, self.remote_feature_age_s = False, None, None
        self._post_pdm, self.last_post = None, None
        if self.post == "pdm":
            from diffplan.planning.post_pdm import PDMPostProcessor

            self._post_pdm = PDMPostProcessor(init)
        if self.semantic is not None:
            self.semantic.reset()

    def set_semantic_feature(self, feature: NDArray[np.float32] | None, age_s: float | None) -> None:
        """F_sem (D,) computed elsewhere, ``age_s`` seconds old, for the next step; None: no usable
        feature (the step then runs without the semantic token). A feature whose width is not the
        model's ``semantic_dim`` makes the next step raise (a misconfigured deployment)."""
        if feature is not None:
            vec = np.asarray(feature, dtype=np.float32).reshape(-1)
            self._remote_feature = torch.from_numpy(vec.copy()).to(self.device)[None, None]
            self._remote = True
        else:
            self._remote_feature = None
        self.remote_feature_age_s = age_s

    def compute_trajectory(self, inp: PlannerInput) -> Trajectory:
        from diffplan.features.builder import features_from_sim

        if self._init is None:
            raise DiffplanError("LearnedPlanner.initialize() must be called before compute_trajectory()")
        t0 = time.perf_counter()
        feats = features_from_sim(self._init, inp, self.cfg.features)
        batch = collate([feats]).to(self.device)
        t1 = time.perf_counter()
        e = inp.ego_now
        centre = e.center(self._init.vehicle)[0]
        origin = np.array([centre[0], centre[1], float(e.heading[0])])
        semantic, update = None, None
        if self._remote:
            semantic = self._remote_feature
        elif self.semantic is not None:
            from diffplan.model.semantics.scheduler import StepContext

            ctx = StepContext(inp.iteration, feats, batch, self._init.map, self._init.route, origin, inp.traffic_lights)
            step = self.semantic.step(ctx)
            semantic = step.feature[:, None]  # (1, 1, D): one semantic token
            update = _semantic_update(step.record, semantic)
        t2 = time.perf_counter()
        with torch.inference_mode():
            out = self.model(batch, semantic)
        t3 = time.perf_counter()
        self.timings.append(((t1 - t0) * 1e3, (t3 - t2) * 1e3))
        self.semantic_ms.append((t2 - t1) * 1e3)
        self.last_output, self.last_batch = out, batch
        plan = out.best
        refined = None
        if self.refinement is not None:
            plan = refined = self._refine(batch, out)
            self.refine_ms.append((time.perf_counter() - t3) * 1e3)
        candidates, predictions = self._candidates(out, origin), self._predictions(out, batch, origin)
        if self._post_pdm is not None:
            chosen = self._post_process(inp, out, refined, origin)
            if chosen is not None:
                return replace(chosen, candidates=candidates, predictions=predictions, semantic=update)
        poses, speeds = subject_to_world(self._headed(plan[0].cpu().numpy()), origin, self._init.vehicle)
        return Trajectory(poses=poses, speeds=speeds, candidates=candidates, predictions=predictions, semantic=update)

    @staticmethod
    def _predictions(out: PlannerOutput, batch: PlanningBatch, origin: NDArray[np.float64]) -> AgentPredictions:
        """The prediction head's futures of the agents observed now, as world box-centre x, y."""
        now = batch.agent_valid[0, :, -1].cpu().numpy()
        sub = out.prediction[0].detach().cpu().double().numpy()[now]  # (A, T, 3) subject frame
        x0, y0, th0 = (float(v) for v in origin)
        c, s = np.cos(th0), np.sin(th0)
        xy = np.stack([x0 + c * sub[..., 0] - s * sub[..., 1], y0 + s * sub[..., 0] + c * sub[..., 1]], axis=-1)
        return AgentPredictions(xy, batch.agent_type[0].cpu().numpy()[now].astype(np.int64))

    def _candidates(self, out: PlannerOutput, origin: NDArray[np.float64]) -> NDArray[np.float64]:
        """World rear-axle poses (C, T, 3) of the RECORDED_CANDIDATES highest-score queries and the
        reference-free trajectory: what a step's ``Trajectory.candidates`` shows of the model."""
        from diffplan.planning.post_pdm import top_candidates

        assert self._init is not None
        t = out.ref_free.shape[1]
        logits = out.scores[0].reshape(-1).detach().cpu().double().numpy()
        index, _ = top_candidates(logits, RECORDED_CANDIDATES, 0.0)
        queries = out.trajectories[0].reshape(-1, t, 4)[torch.as_tensor(index[:-1], device=out.ref_free.device)]
        plans = torch.cat([queries, out.ref_free[0:1]]).detach().cpu().double().numpy()
        return subject_to_world(plans, origin, self._init.vehicle)[0]

    def _headed(self, plans: NDArray[np.floating]) -> NDArray[np.floating]:
        """Subject-frame plans (..., T, 4) with the headings the ``heading`` option asks for."""
        return plans if self.heading == "model" else motion_headings(plans)

    def _post_process(self, inp: PlannerInput, out: PlannerOutput, refined: torch.Tensor | None,
                      origin: NDArray[np.float64]) -> Trajectory | None:
        """PLUTO's post-processed choice (None: not possible this step, drive the model's best)."""
        from diffplan.planning.post_pdm import Candidates, candidate_plans

        assert self._post_pdm is not None and self._init is not None
        t0 = time.perf_counter()
        plans, index, prob = candidate_plans(out, refined, self._post_pdm.cfg)
        poses, speeds = subject_to_world(self._headed(plans), origin, self._init.vehicle)
        self.last_post = self._post_pdm.select(inp, Candidates(poses, speeds, prob, index))
        self.post_ms.append((time.perf_counter() - t0) * 1e3)
        return None if self.last_post is None else self.last_post.trajectory

    def _refine(self, batch: PlanningBatch, out: PlannerOutput) -> torch.Tensor:
        """The best candidate refined on the reference line it was decoded from (B, T, 4)."""
        assert self.refinement is not None
        line = torch.where(out.best_index >= 0, out.best_index // self.cfg.num_modes, -1)
        with torch.inference_mode():
            result = self.refinement(sanitize_batch(batch), out, out.best, line)
        return result.trajectory

    @property
    def refine_stats(self) -> RefineStats | None:
        """Refinement calls and fallbacks to the unrefined candidate so far (None without refinement)."""
        return self.refinement.stats if self.refinement is not None else None


def _device(text: str) -> str:
    """The ``device`` option, checked against the devices this machine has (a one-line error, not a
    torch traceback at the first tensor moved there)."""
    try:
        dev = torch.device(text.strip())
    except (RuntimeError, ValueError):
        raise DiffplanError(f"learned planner option device={text!r} is not a device (cpu, cuda[:N], mps)") from None
    if dev.type == "cuda":
        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if count == 0:
            raise DiffplanError(f"learned planner option device={text!r}: this machine has no CUDA device")
        if dev.index is not None and dev.index >= count:
            raise DiffplanError(f"learned planner option device={text!r}: this machine has {count} CUDA device(s) "
                                f"(cuda:0..cuda:{count - 1})")
    elif dev.type == "mps":
        if not torch.backends.mps.is_available():
            raise DiffplanError(f"learned planner option device={text!r}: MPS is not available on this machine")
    elif dev.type != "cpu":
        raise DiffplanError(f"learned planner option device={text!r}: only cpu, cuda[:N] and mps are supported")
    return str(dev)


def _switch(text: str) -> bool | None:
    """The ``refine`` option: auto (the model config's setting), true or false."""
    value = text.strip().lower()
    if value == "auto":
        return None
    if value in ("true", "on", "1", "yes"):
        return True
    if value in ("false", "off", "0", "no"):
        return False
    raise DiffplanError(f"learned planner option refine={text!r} must be auto, true or false")


def _choice(key: str, text: str, choices: tuple[str, ...]) -> str:
    """A planner option that takes one of ``choices`` (case and spaces ignored)."""
    value = str(text).strip().lower()
    if value not in choices:
        raise DiffplanError(f"learned planner option {key}={text!r} must be one of {', '.join(choices)}")
    return value


def _refinement(model: PlannerModel, refine: bool | None) -> BatchRefiner | None:
    if refine is False or (refine is None and model.refinement is None):
        return None
    if model.cfg.architecture != "pluto":  # the refinement works on a query's reference line
        raise DiffplanError(f"--option refine=true: a {model.cfg.architecture} planner has no reference-line "
                            "queries to refine")
    return model.refinement if model.refinement is not None else BatchRefiner.for_config(model.cfg)
