"""``PlannerModelConfig``: every size and switch of the PLUTO-style planner, with its presets.

``tiny`` trains on two CPU cores in minutes; ``paper`` has PLUTO's sizes (SPEC §6); ``plantf-tiny``
and ``plantf`` are the PlanTF baseline (``architecture`` plantf) at those two scales, and
``diffusion-tiny`` / ``diffusion`` the Diffusion Planner baseline (``architecture`` diffusion) at
``tiny``'s and at its paper's sizes, ``urbandriver-tiny`` / ``urbandriver`` the UrbanDriver baseline
(``architecture`` urbandriver). The config round-trips through JSON (it is stored next to every
checkpoint) and nests the ``FeatureConfig`` the model was trained with, so a planner rebuilds
exactly the features its weights expect, and the ``LMConfig`` of the differentiable refinement (M2,
SPEC §7; ``refine_lm.<name>`` overrides).
"""

from __future__ import annotations

import json
import math
import typing
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any

from diffplan.errors import DataError
from diffplan.features.batch import FeatureConfig
from diffplan.model.optimizer.residuals import SPEED_FORMS
from diffplan.model.optimizer.solver import LMConfig

#: refine_categories: R0 all residual categories, R1 without efficiency, R2 without comfort,
#: R3 without safety (kinematics always stays; SPEC §10 residual ablations)
REFINE_ABLATIONS = ("R0", "R1", "R2", "R3")
#: refine_weight_context, the cost-weight network's input: "constant" = DIPP's constant 1 (learnt,
#: scene-independent weights), "ego" = the encoder's ego token (scene-dependent weights)
REFINE_CONTEXTS = ("constant", "ego")
#: architecture: "pluto" = the PLUTO-style planner (planner_model), "plantf" = PlanTF's plain
#: Transformer with one multi-modal planning head on the ego token (model.plantf), "diffusion" = Diffusion
#: Planner's DiT that denoises the ego's and the neighbours' futures jointly (model.diffusion_planner),
#: "urbandriver" = UrbanDriver's vectorised policy (PointNet subgraphs, one attention layer from the ego),
#: trained closed loop through a differentiable ego rollout (model.urbandriver); docs/baselines.md
ARCHITECTURES = ("pluto", "plantf", "diffusion", "urbandriver")
#: plan_heading: the planner's headings at inference, "model" (the network's) or "motion" (the
#: direction its positions move where the plan is fast: planning.learned.motion_headings)
PLAN_HEADINGS = ("model", "motion")
#: what makes a PlanTF of any size (planTF config/model/planTF.yaml: state_dropout 0.75); the
#: ``plantf*`` presets and the baselines table's PlanTF row apply it to a PLUTO-sized config.
#: PlanTF has no decoder layers: 1 is the least the field allows (the checkpoint loader's parameter
#: bound, training.checkpoint.min_parameters, does not count them for PlanTF)
PLANTF_OVERRIDES: dict[str, Any] = {"architecture": "plantf", "ego_state_dropout": 0.75, "decoder_layers": 1}
#: what makes a Diffusion Planner of any size: one plan per call (its sampler draws one sample, so one
#: mode). Its decoder_layers are DiT blocks (Diffusion-Planner train_predictor.py: decoder_depth 3)
DIFFUSION_OVERRIDES: dict[str, Any] = {"architecture": "diffusion", "num_modes": 1}
#: what makes an UrbanDriver of any size (l5kit planning/vectorized): one plan (one mode), 3 PointNet
#: subgraph layers (open_loop_model.py _subgraph_layers), a global-head MLP 4·D wide (global_graph.py
#: MultiheadAttentionGlobalHead), no dropout (examples/urban_driver/config.yaml global_head_dropout 0.0).
#: Its one global attention layer is not a decoder stack: decoder_layers 1, the least the field allows
URBANDRIVER_OVERRIDES: dict[str, Any] = {"architecture": "urbandriver", "num_modes": 1, "encoder_layers": 3,
                                         "decoder_layers": 1, "mlp_ratio": 4, "dropout": 0.0, "drop_path": 0.0}
#: the unroll of the tiny preset and of the baselines table's row (l5kit's 11 costs 12 policy calls a step;
#: 2 costs 3)
URBANDRIVER_TINY_UNROLL = 2
_NESTED = ("features", "refine_lm")
#: [low, high] of every number of PlannerModelConfig. The highs are far beyond PLUTO's sizes (D 128,
#: 4 + 4 layers, 12 modes) yet keep a model within a few GB: a checkpoint's config is bounded before
#: a module is built from it (dim=4096 in a 2 MB file would otherwise allocate > 4 GB first).
SIZE_BOUNDS: dict[str, tuple[float, float]] = {
    "dim": (1, 2048), "encoder_layers": (1, 48), "decoder_layers": (1, 48), "heads": (1, 64),
    "num_modes": (1, 256), "mlp_ratio": (1, 16), "drop_path": (0.0, 1.0), "dropout": (0.0, 1.0),
    "fourier_bands": (1, 1024), "ego_state_dropout": (0.0, 1.0), "agent_types": (1, 64), "lane_kinds": (1, 64),
    "light_states": (1, 64), "position_scale": (1e-6, 1e6), "speed_scale": (1e-6, 1e6), "semantic_dim": (0, 16384),
    "refine_grad_bound": (0.0, 1e6), "refine_hold_heading_below": (0.0, 1e3),
    "diffusion_steps": (2, 100), "diffusion_neighbors": (0, 1024), "diffusion_seed": (0, 2**31 - 1),
    "urbandriver_unroll": (0, 399), "urbandriver_warmup": (0, 399), "urbandriver_discount": (0.0, 1.0),
}
_KIND_NAMES = {bool: "true or false", str: "a string", int: "an integer", float: "a finite number"}


@dataclass(frozen=True)
class PlannerModelConfig:
    dim: int = 128  # D, width of every token
    encoder_layers: int = 4
    decoder_layers: int = 4
    heads: int = 4
    num_modes: int = 12  # M, learnable longitudinal queries
    mlp_ratio: int = 4
    drop_path: float = 0.2  # stochastic depth, linearly increasing over the encoder layers
    dropout: float = 0.1
    fourier_bands: int = 64  # frequencies per input of the Fourier positional embedding
    ego_state_dropout: float = 0.75  # train-time prob. of hiding the ego's kinematic state (PlanTF/PLUTO)
    agent_types: int = 4  # AgentType codes
    lane_kinds: int = 4  # LaneKind codes
    light_states: int = 4  # LightState codes
    position_scale: float = 10.0  # metres per unit of the position heads' raw output
    speed_scale: float = 5.0  # m/s per unit of the speed head's raw output
    semantic_dim: int = 0  # D_sem of the LLM feature F_sem; 0 = no semantic branch (its modules are absent)
    semantic_gate: bool = True  # Eq. 10 gate g^l (False = M3*: plain addition)
    semantic_gate_per_head: bool = False  # one gate per head instead of one per layer
    refine: bool = False  # M2: refine the selected trajectory by the differentiable LM optimizer (SPEC §7)
    refine_categories: str = "R0"  # REFINE_ABLATIONS
    refine_weight_context: str = "constant"  # REFINE_CONTEXTS
    # bound on the gradient the unrolled solve sends into a scene's initial trajectory, in units of
    # the largest gradient L_plan itself could send (see optimizer.from_batch.bound_solver_gradient);
    # 0 = unbounded
    refine_grad_bound: float = 1.0
    # the refinement's residual forms (optimizer.residuals.ResidualConfig, docs/refinement_backward.md):
    # the speed residual's form (SPEED_FORMS) and the heading-hold speed in m/s (0 = the paper's residuals)
    refine_speed_form: str = "paper"
    refine_hold_heading_below: float = 0.0
    architecture: str = "pluto"  # ARCHITECTURES
    # the planner's headings at inference, unless its ``heading`` option says otherwise (PLAN_HEADINGS,
    # planning.learned.motion_headings): ``model``, the ones the network predicts, or ``motion``, the
    # ones its positions imply where the plan is fast; no weight depends on it
    plan_heading: str = "model"
    # architecture diffusion only (model.diffusion_planner): DPM-Solver++ steps at inference (Diffusion
    # Planner: 10), how many of the nearest agents are denoised with the ego (10; at most
    # features.num_agents), and the seed of the sampler's initial noise (the same noise every call, so a
    # planner step is a deterministic function of its features)
    diffusion_steps: int = 10
    diffusion_neighbors: int = 10
    diffusion_seed: int = 0
    # architecture urbandriver only (model.urbandriver, l5kit VectorizedUnrollModel): policy calls after the
    # first in a training step, each from where the previous call's first step moved the ego (0 = open-loop
    # training, l5kit's VectorizedModel; 11 = examples/urban_driver/config.yaml's future_num_frames 12), how
    # many leading calls only drive (no loss, no gradient: warmup_num_frames), the discount γ^(k - warm-up)
    # of call k's loss (discount_factor 0.8), and whether the gradient is cut between calls (detach_unroll;
    # false = back-propagation through time, the paper's UrbanDriver)
    urbandriver_unroll: int = 11
    urbandriver_warmup: int = 0
    urbandriver_discount: float = 0.8
    urbandriver_detach: bool = False
    features: FeatureConfig = field(default_factory=FeatureConfig)
    refine_lm: LMConfig = field(default_factory=LMConfig)

    def __post_init__(self) -> None:
        """Types first, then ranges (``heads`` before ``dim % heads``), then the LM config: a config read
        from a checkpoint sizes every module, so a corrupted one must fail here, before anything is built."""
        for f in fields(self):
            if f.name in _NESTED:
                continue
            value = getattr(self, f.name)
            kind = _HINTS[f.name]
            ok = (isinstance(value, bool) if kind is bool else isinstance(value, str) if kind is str
                  else isinstance(value, int) and not isinstance(value, bool) if kind is int
                  else isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value))
            if not ok:
                raise DataError("PlannerModelConfig", f.name, value, f"must be {_KIND_NAMES[kind]}")
        for name, (lo, hi) in SIZE_BOUNDS.items():
            if not lo <= getattr(self, name) <= hi:
                raise DataError("PlannerModelConfig", name, getattr(self, name), f"must be in [{lo:g}, {hi:g}]")
        if self.dim % self.heads:
            raise DataError("PlannerModelConfig", "dim", self.dim, f"must be a multiple of heads={self.heads}")
        rates = {"drop_path": self.drop_path < 1.0, "dropout": self.dropout < 1.0}
        for name, ok in rates.items():
            if not ok:
                raise DataError("PlannerModelConfig", name, getattr(self, name), "a rate must be in [0, 1)")
        choices = {"refine_categories": REFINE_ABLATIONS, "refine_weight_context": REFINE_CONTEXTS,
                   "refine_speed_form": SPEED_FORMS, "architecture": ARCHITECTURES, "plan_heading": PLAN_HEADINGS}
        for name, known in choices.items():
            if getattr(self, name) not in known:
                raise DataError("PlannerModelConfig", name, getattr(self, name), f"must be one of {', '.join(known)}")
        # PlanTF and Diffusion Planner have no reference-line queries to refine and no decoder for the
        # semantic branch
        if self.architecture != "pluto" and (self.refine or self.semantic_dim):
            name = "refine" if self.refine else "semantic_dim"
            raise DataError("PlannerModelConfig", name, getattr(self, name), f"architecture {self.architecture} has "
                            "no refinement and no semantic branch (refine=false, semantic_dim=0)")
        if not isinstance(self.features, FeatureConfig) or not isinstance(self.refine_lm, LMConfig):
            raise DataError("PlannerModelConfig", "features", type(self.features).__name__,
                            "features and refine_lm must be a FeatureConfig and an LMConfig")
        lm = self.refine_lm
        for f in fields(lm):
            value = getattr(lm, f.name)
            if isinstance(value, float) and not math.isfinite(value):
                raise DataError("PlannerModelConfig", f"refine_lm.{f.name}", value, "must be finite")
        lm_checks = {"max_iterations": 1 <= lm.max_iterations <= 1000, "step_size": lm.step_size > 0,
                     "damping": lm.damping > 0, "abs_err_tolerance": lm.abs_err_tolerance >= 0,
                     "rel_err_tolerance": lm.rel_err_tolerance >= 0, "damping_eps": lm.damping_eps >= 0,
                     "up_damping_ratio": lm.up_damping_ratio > 1, "down_damping_ratio": lm.down_damping_ratio > 1,
                     "max_all_reject_attempts": 1 <= lm.max_all_reject_attempts <= 1000,
                     "dense_max_batch": 0 <= lm.dense_max_batch <= 1 << 20,
                     "steps_per_block": 2 <= lm.steps_per_block <= 10_000}
        for name, ok in lm_checks.items():
            if not ok:
                raise DataError("PlannerModelConfig", f"refine_lm.{name}", getattr(lm, name), "out of range")
        if self.architecture == "diffusion":
            self._check_diffusion()
        if self.architecture == "urbandriver":
            self._check_urbandriver()

    def _check_diffusion(self) -> None:
        """What a Diffusion Planner needs of the shared fields: one mode (one sample per call) and no
        more denoised neighbours than the features hold."""
        if self.num_modes != 1:
            raise DataError("PlannerModelConfig", "num_modes", self.num_modes,
                            "architecture diffusion draws one plan per call: num_modes must be 1")
        if self.diffusion_neighbors > self.features.num_agents:
            raise DataError("PlannerModelConfig", "diffusion_neighbors", self.diffusion_neighbors,
                            f"must be at most features.num_agents={self.features.num_agents}")

    def _check_urbandriver(self) -> None:
        """What an UrbanDriver needs: one mode (one plan per call), an unroll that stays within the expert's
        future (call k is supervised by the expert's steps k + 1 .. T) and a loss on at least one call."""
        if self.num_modes != 1:
            raise DataError("PlannerModelConfig", "num_modes", self.num_modes,
                            "architecture urbandriver plans one trajectory per call: num_modes must be 1")
        if self.urbandriver_unroll >= self.features.future_steps:
            raise DataError("PlannerModelConfig", "urbandriver_unroll", self.urbandriver_unroll,
                            f"must be below features.future_steps={self.features.future_steps}")
        if self.urbandriver_warmup > self.urbandriver_unroll:
            raise DataError("PlannerModelConfig", "urbandriver_warmup", self.urbandriver_warmup,
                            f"must be at most urbandriver_unroll={self.urbandriver_unroll} "
                            "(a later call must have a loss)")

    @property
    def ref_length(self) -> float:
        """Arc length covered by a reference line (S points at the feature spacing)."""
        return self.features.ref_points * self.features.ref_spacing

    @property
    def mode_bin(self) -> float:
        """Arc-length width of one longitudinal mode (PLUTO: 120 m / 12 = 10 m)."""
        return self.ref_length / self.num_modes

    @property
    def head_dim(self) -> int:
        return self.dim // self.heads

    def with_overrides(self, overrides: dict[str, Any], source: str = "overrides") -> PlannerModelConfig:
        """A copy with some fields replaced (``features.<name>`` and ``refine_lm.<name>`` reach the
        nested configs)."""
        merged = self.to_dict()
        for key, value in overrides.items():
            scope, _, name = key.partition(".")
            if name and scope in _NESTED:
                merged[scope][name] = value
            else:
                merged[key] = value
        return PlannerModelConfig.from_dict(merged, source)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @staticmethod
    def from_dict(data: dict[str, Any], source: str = "config") -> PlannerModelConfig:
        """Strict: unknown keys and wrongly typed values raise ``DataError`` naming ``source``."""
        if not isinstance(data, dict):
            raise DataError(source, "<root>", type(data).__name__, "a model config must be a JSON object")
        kwargs = _typed_fields(PlannerModelConfig, {k: v for k, v in data.items() if k not in _NESTED}, source)
        for name, cls in (("features", FeatureConfig), ("refine_lm", LMConfig)):
            nested = data.get(name, {})
            if not isinstance(nested, dict):
                raise DataError(source, name, nested, "must be a JSON object")
            kwargs[name] = cls(**_typed_fields(cls, nested, source, prefix=f"{name}."))
        return PlannerModelConfig(**kwargs)

    @staticmethod
    def from_json(text: str, source: str = "config") -> PlannerModelConfig:
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise DataError(source, "<json>", text[:40], f"not valid JSON: {exc}") from exc
        return PlannerModelConfig.from_dict(data, source)


def _typed_fields(cls: type, data: dict[str, Any], source: str, prefix: str = "") -> dict[str, Any]:
    """Check keys against the dataclass fields and coerce ints/floats/bools to their declared type
    (strings and ``Literal`` choices are checked, not coerced)."""
    hints = typing.get_type_hints(cls)
    declared = {f.name: f for f in fields(cls) if f.name not in _NESTED}
    out: dict[str, Any] = {}
    for key, value in data.items():
        if key not in declared:
            raise DataError(source, prefix + key, value, f"unknown field; known: {', '.join(sorted(declared))}")
        hint = hints[key]
        if hint is str or typing.get_origin(hint) is typing.Literal:
            if not isinstance(value, str):
                raise DataError(source, prefix + key, value, "must be a string")
            choices = typing.get_args(hint)
            if choices and value not in choices:
                raise DataError(source, prefix + key, value, f"must be one of {', '.join(choices)}")
            out[key] = value
            continue
        kind = {int: int, float: float, bool: bool}[hint]
        if kind is bool and not isinstance(value, bool):
            raise DataError(source, prefix + key, value, "must be true or false")
        if kind is int and (isinstance(value, bool) or not isinstance(value, int)):
            raise DataError(source, prefix + key, value, "must be an integer")
        if kind is float and (isinstance(value, bool) or not isinstance(value, int | float)):
            raise DataError(source, prefix + key, value, "must be a number")
        if kind is float and isinstance(value, int) and abs(value) > 1e300:
            raise DataError(source, prefix + key, value, "must be a finite number")
        out[key] = kind(value)
    return out


_HINTS: dict[str, type] = {k: v for k, v in typing.get_type_hints(PlannerModelConfig).items() if k not in _NESTED}

PRESETS: dict[str, PlannerModelConfig] = {
    # small enough to train on two CPU cores in minutes and to plan in a few ms per step
    "tiny": PlannerModelConfig(dim=64, encoder_layers=2, decoder_layers=2, heads=4, num_modes=6, mlp_ratio=2,
                               drop_path=0.0, dropout=0.0, fourier_bands=16, ego_state_dropout=0.5),
    # PLUTO's config/model/pluto_model.yaml sizes
    "paper": PlannerModelConfig(),
}
# the ``standard`` training profile trains the tiny network (the profile is a training budget) with
# PlanTF's / PLUTO's ego-state dropout 0.75 (the tiny preset's 0.5 suits its few-minute runs), and its
# planner takes its headings from the motion of its positions where it is fast: on the three seeds of
# B and of E that holds the lane where the model's own headings drift out of it, and on the demo's
# few-minute model it crashes (docs/results.md, "Recipe E over three seeds", "Headings from motion")
PRESETS["standard"] = replace(PRESETS["tiny"], ego_state_dropout=0.75, plan_heading="motion")
# PlanTF sized like ``tiny`` (trains on two CPU cores) and with PlanTF's own sizes (planTF.yaml: dim 128,
# 4 encoder layers, 8 heads, 6 modes, drop-path 0.2, no dropout)
PRESETS["plantf-tiny"] = PRESETS["tiny"].with_overrides(PLANTF_OVERRIDES, "PRESETS[plantf-tiny]")
PRESETS["plantf"] = PRESETS["paper"].with_overrides({**PLANTF_OVERRIDES, "heads": 8, "num_modes": 6, "dropout": 0.0},
                                                    "PRESETS[plantf]")
# Diffusion Planner sized like ``tiny`` and with its own sizes (Diffusion-Planner train_predictor.py:
# hidden_dim 192, num_heads 6, encoder_depth 3, decoder_depth 3, encoder/decoder drop-path rate 0.1;
# the DiT's mlp_ratio 4)
PRESETS["diffusion-tiny"] = PRESETS["tiny"].with_overrides(DIFFUSION_OVERRIDES, "PRESETS[diffusion-tiny]")
PRESETS["diffusion"] = PRESETS["paper"].with_overrides(
    {**DIFFUSION_OVERRIDES, "dim": 192, "heads": 6, "encoder_layers": 3, "decoder_layers": 3, "drop_path": 0.1,
     "dropout": 0.1}, "PRESETS[diffusion]")
# UrbanDriver at ``tiny``'s width, unrolled URBANDRIVER_TINY_UNROLL calls after the first so a training step
# stays near PlanTF-tiny's cost on two CPU cores (3 policy calls: 0.4-0.7x its samples/s, docs/baselines.md),
# and at l5kit's sizes (open_loop_model.py: _d_local = _d_global = 256; global_graph.py: nhead 8;
# config.yaml: 12 unrolled frames, no warm-up)
PRESETS["urbandriver-tiny"] = PRESETS["tiny"].with_overrides(
    {**URBANDRIVER_OVERRIDES, "urbandriver_unroll": URBANDRIVER_TINY_UNROLL}, "PRESETS[urbandriver-tiny]")
PRESETS["urbandriver"] = PRESETS["paper"].with_overrides({**URBANDRIVER_OVERRIDES, "dim": 256, "heads": 8},
                                                         "PRESETS[urbandriver]")


def preset(name: str) -> PlannerModelConfig:
    if name not in PRESETS:
        raise DataError("--preset", "preset", name, f"unknown preset; known: {', '.join(PRESETS)}")
    return replace(PRESETS[name])
