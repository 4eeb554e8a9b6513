"""Stage 1, alignment pretraining (Eq. 13, AsyncDriver's alignment-assistance heads).

Five small heads, each Linear(·, 256) → ELU → Dropout(0.1) → Linear, read the last-token state
through the feature adapter: f_sem → adapter (Eq. 6, shared by all heads, no non-linearity
between it and each head's first layer) → F_sem → head. So the heads act on f_sem with a rank-128
first layer, and the adapter that produces the cached F_sem is trained here too (with a frozen,
cached F_sem nothing would train it later; the planner's own ``sem_proj`` adapts it in stage 2).

Labels, all from the data (``PlanningBatch``):

- motion: the subject's speed and acceleration now (ego_state v, a); L1;
- decision: AsyncDriver's rule on the expert future: d = v_now · a(+0.5 s) (velocity vectors in the
  subject frame, a by a central difference of the future velocity vectors at 0.4 s and 0.6 s);
  d > 0.1 accelerate, d < −0.1 decelerate, else keep; CE (ignored where the future is missing);
- light: ``light_ahead`` GREEN / YELLOW / RED / UNKNOWN; CE;
- adjacent: ``adjacent_lanes`` left / right lane exists; BCE;
- lane change: ``lane_change_soon`` (within 5 s); BCE.

L_align = L1 + CE + CE + BCE + BCE. ``train_alignment`` is a plain loop (AdamW, linear warm-up then
cosine) over a ``CachedDataset`` that writes an LLM run directory (``run``).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from diffplan.errors import DataError
from diffplan.features.batch import PlanningBatch
from diffplan.model.semantics.encoder import FEATURE_DIM, SemanticEncoder, scene_config, training_instructions
from diffplan.model.semantics.llm import (
    LLMConfig,
    LoRASettings,
    config_of,
    count_parameters,
    default_lora,
    llm_preset,
)
from diffplan.model.semantics.pretrained import REGISTRY, resolve
from diffplan.model.semantics.run import EncoderSpec, build_encoder, save_run

ACCELERATE, KEEP, DECELERATE = 0, 1, 2
DECISION_STEP = 5  #: a at +0.5 s (future index 4 is t = 0.5 s)
DECISION_THRESHOLD = 0.1  #: m²/s³ on v_now · a
HEAD_HIDDEN = 256
IGNORE = -100
PROGRESS_EVERY_S = 60.0  #: a progress line at most this often between epochs
DT = 0.1


def _head(d_in: int, d_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d_in, HEAD_HIDDEN), nn.ELU(), nn.Dropout(0.1), nn.Linear(HEAD_HIDDEN, d_out))


@dataclass(frozen=True, eq=False)
class AlignmentOutput:
    """motion (B, 2) v, a; decision (B, 3), light (B, 4), adjacent (B, 2), lane_change (B,) logits."""

    motion: Tensor
    decision: Tensor
    light: Tensor
    adjacent: Tensor
    lane_change: Tensor


@dataclass(frozen=True, eq=False)
class AlignmentLabels:
    """motion (B, 2) float; decision (B,) long, IGNORE where unknown; light (B,) long; adjacent
    (B, 2) float; lane_change (B,) float."""

    motion: Tensor
    decision: Tensor
    light: Tensor
    adjacent: Tensor
    lane_change: Tensor


class AlignmentHeads(nn.Module):
    def __init__(self, feature_dim: int = FEATURE_DIM) -> None:
        super().__init__()
        self.motion = _head(feature_dim, 2)
        self.decision = _head(feature_dim, 3)
        self.light = _head(feature_dim, 4)
        self.adjacent = _head(feature_dim, 2)
        self.lane_change = _head(feature_dim, 1)

    def forward(self, feature: Tensor) -> AlignmentOutput:
        return AlignmentOutput(motion=self.motion(feature), decision=self.decision(feature),
                               light=self.light(feature), adjacent=self.adjacent(feature),
                               lane_change=self.lane_change(feature).squeeze(-1))


def decision_labels(batch: PlanningBatch) -> Tensor:
    """(B,) accelerate / keep / decelerate from v_now · a(+0.5 s); IGNORE without the future."""
    fut, valid = batch.ego_future, batch.ego_future_valid
    k = DECISION_STEP - 1
    vel = fut[..., 3:4] * torch.stack([fut[..., 2].cos(), fut[..., 2].sin()], dim=-1)  # (B, F, 2)
    accel = (vel[:, k + 1] - vel[:, k - 1]) / (2 * DT)  # (B, 2)
    dot = (batch.ego_history[:, -1, 3:5] * accel).sum(-1)
    label = torch.where(dot > DECISION_THRESHOLD, ACCELERATE, torch.where(dot < -DECISION_THRESHOLD, DECELERATE, KEEP))
    known = valid[:, k - 1] & valid[:, k + 1] & batch.ego_history_valid[:, -1]
    return torch.where(known, label, torch.full_like(label, IGNORE))


def alignment_labels(batch: PlanningBatch) -> AlignmentLabels:
    return AlignmentLabels(motion=batch.ego_state[:, 3:5].float(), decision=decision_labels(batch),
                           light=batch.light_ahead.long(), adjacent=batch.adjacent_lanes.float(),
                           lane_change=batch.lane_change_soon.float())


def alignment_loss(out: AlignmentOutput, labels: AlignmentLabels) -> dict[str, Tensor]:
    """Eq. 13 term by term, and ``total``."""
    known = labels.decision != IGNORE
    decision = (F.cross_entropy(out.decision[known], labels.decision[known]) if bool(known.any())
                else out.decision.sum() * 0.0)
    terms = {"motion": F.l1_loss(out.motion, labels.motion),
             "decision": decision,
             "light": F.cross_entropy(out.light, labels.light),
             "adjacent": F.binary_cross_entropy_with_logits(out.adjacent, labels.adjacent),
             "lane_change": F.binary_cross_entropy_with_logits(out.lane_change, labels.lane_change)}
    terms["total"] = sum(terms.values(), torch.zeros((), device=out.motion.device))
    return terms


def alignment_accuracy(out: AlignmentOutput, labels: AlignmentLabels) -> dict[str, tuple[float, int]]:
    """(sum of correct, count) per classification head, and the summed absolute motion error."""
    out = AlignmentOutput(*(t.detach() for t in (out.motion, out.decision, out.light, out.adjacent, out.lane_change)))
    known = labels.decision != IGNORE
    return {
        "decision_acc": (float((out.decision.argmax(-1) == labels.decision)[known].sum()), int(known.sum())),
        "light_acc": (float((out.light.argmax(-1) == labels.light).sum()), len(labels.light)),
        "adjacent_acc": (float(((out.adjacent > 0) == (labels.adjacent > 0.5)).sum()), labels.adjacent.numel()),
        "lane_change_acc": (float(((out.lane_change > 0) == (labels.lane_change > 0.5)).sum()),
                            len(labels.lane_change)),
        "motion_l1": (float((out.motion - labels.motion).abs().sum()), labels.motion.numel()),
    }


@dataclass(frozen=True)
class AlignConfig:
    epochs: int = 3
    batch_size: int = 16
    lr: float = 5e-4
    weight_decay: float = 0.01
    warmup_fraction: float = 0.1
    min_lr_ratio: float = 0.05
    grad_clip: float = 1.0
    seed: int = 0
    max_steps: int = -1  # -1: all epochs
    val_samples: int = -1  # -1: the whole val split; else this many, evenly spaced (a big LLM's epoch end)

    def __post_init__(self) -> None:
        ok = {"epochs": self.epochs >= 1, "batch_size": self.batch_size >= 1, "lr": self.lr > 0,
              "warmup_fraction": 0 <= self.warmup_fraction < 1, "grad_clip": self.grad_clip > 0,
              "min_lr_ratio": 0 <= self.min_lr_ratio <= 1,
              "val_samples": self.val_samples == -1 or self.val_samples >= 1}
        for name, good in ok.items():
            if not good:
                raise DataError("AlignConfig", name, getattr(self, name), "out of range")

    @staticmethod
    def with_overrides(overrides: dict[str, Any]) -> AlignConfig:
        known = {f.name for f in fields(AlignConfig)}
        bad = sorted(set(overrides) - known)
        if bad:
            raise DataError("llm train", bad[0], overrides[bad[0]],
                            f"unknown setting; known: {', '.join(sorted(known))}")
        return AlignConfig(**overrides)


@dataclass(frozen=True)
class AlignResult:
    run_dir: Path
    steps: int
    epochs: int
    seconds: float
    metrics: dict[str, float]
    history: list[dict[str, float]]
    parameters: int
    trainable: int


class _Mean:
    def __init__(self) -> None:
        self.sums: dict[str, float] = {}
        self.counts: dict[str, int] = {}

    def add(self, name: str, total: float, count: int) -> None:
        self.sums[name] = self.sums.get(name, 0.0) + total
        self.counts[name] = self.counts.get(name, 0) + count

    def result(self, prefix: str) -> dict[str, float]:
        return {f"{prefix}/{k}": self.sums[k] / self.counts[k] for k in self.sums if self.counts[k]}


def parameter_groups(model: nn.Module, weight_decay: float) -> list[dict[str, Any]]:
    """AdamW groups over the trainable parameters, each once (the LM head is tied to the embedding
    table): decay on Linear weight matrices only, as in planner training."""
    decay: list[nn.Parameter] = []
    no_decay: list[nn.Parameter] = []
    seen: set[int] = set()
    for mod in model.modules():
        for name, p in mod.named_parameters(recurse=False):
            if not p.requires_grad or id(p) in seen:
                continue
            seen.add(id(p))
            (decay if isinstance(mod, nn.Linear) and name == "weight" else no_decay).append(p)
    return [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}]


def alignment_step(encoder: SemanticEncoder, heads: AlignmentHeads, batch: PlanningBatch) -> tuple[
        dict[str, Tensor], AlignmentOutput, AlignmentLabels]:
    """Forward one batch with its training-time instructions: loss terms, head outputs, labels."""
    out = heads(encoder(batch, training_instructions(batch)).feature)
    labels = alignment_labels(batch)
    return alignment_loss(out, labels), out, labels


def evaluate_alignment(encoder: SemanticEncoder, heads: AlignmentHeads, loader: Any) -> dict[str, float]:
    encoder.eval()
    heads.eval()
    mean = _Mean()
    with torch.no_grad():
        for batch in loader:
            terms, out, labels = alignment_step(encoder, heads, batch)
            for k, v in terms.items():
                mean.add(k, float(v.detach()) * batch.batch_size, batch.batch_size)
            for k, (s, n) in alignment_accuracy(out, labels).items():
                mean.add(k, s, n)
    encoder.train()
    heads.train()
    return mean.result("val")


def train_alignment(data_dir: Path | str, out_dir: Path | str, preset: str = "small", pretrained: str | None = None,
                    dtype: str | None = None, cfg: AlignConfig = AlignConfig(), llm_config: LLMConfig | None = None,
                    log: Callable[[str], None] | None = None, lora: LoRASettings | None = None) -> AlignResult:
    """Stage 1 on a feature cache's train split (val split for the metrics); writes ``out_dir``.

    ``preset`` picks the LLM config (random weights, all trained) unless ``pretrained`` names a
    registered pretrained model (``smollm2``) or a local checkpoint directory (LoRA with ``lora``;
    by default a registered model's targets, or AsyncDriver's seven projections for a directory;
    ``dtype`` by default the registered model's, float16 for a directory); ``llm_config``
    overrides the preset's sizes."""
    from torch.utils.data import DataLoader, Subset

    from diffplan.features.batch import collate
    from diffplan.features.dataset import CachedDataset, make_loader
    from diffplan.training.module import WarmupCosine

    run_dir = Path(out_dir)
    if run_dir.exists() and (not run_dir.is_dir() or any(run_dir.iterdir())):
        raise DataError(run_dir, "-o", str(run_dir), "exists and is not empty; choose another run directory")
    train_set, val_set = CachedDataset(data_dir, "train"), CachedDataset(data_dir, "val")
    if len(train_set) == 0:
        raise DataError(data_dir, "split", "train", "no training samples")
    entry = REGISTRY.get(pretrained) if pretrained is not None else None
    if lora is None:
        lora = default_lora(pretrained)
    spec = EncoderSpec(llm=llm_config or llm_preset(preset), scene=scene_config(train_set.cfg),
                       preset=preset if pretrained is None else "pretrained", pretrained=pretrained,
                       dtype=dtype or (entry.dtype if entry is not None else "float16"), lora=lora)
    if pretrained is not None:
        resolve(pretrained, log=log)  # a registered model is converted once, before the clock starts
    torch.manual_seed(cfg.seed)
    encoder = build_encoder(spec)
    if pretrained is not None:  # record the checkpoint's own sizes, not a preset's
        spec = replace(spec, llm=config_of(encoder.llm))
    heads = AlignmentHeads(spec.feature_dim)
    both = nn.ModuleList([encoder, heads])
    opt = torch.optim.AdamW(parameter_groups(both, cfg.weight_decay), lr=cfg.lr)
    loader = make_loader(train_set, batch_size=cfg.batch_size, shuffle=True, seed=cfg.seed)
    val_loader: Any = None
    if len(val_set):
        picked: Any = val_set
        if 0 < cfg.val_samples < len(val_set):
            picked = Subset(val_set, np.linspace(0, len(val_set) - 1, cfg.val_samples).round().astype(int).tolist())
        val_loader = DataLoader(picked, batch_size=cfg.batch_size, shuffle=False, collate_fn=collate)
    total = cfg.epochs * len(loader) if cfg.max_steps < 0 else min(cfg.max_steps, cfg.epochs * len(loader))
    sched = torch.optim.lr_scheduler.LambdaLR(opt, WarmupCosine(round(total * cfg.warmup_fraction), total,
                                                                cfg.min_lr_ratio))
    trainable = [p for p in both.parameters() if p.requires_grad]
    history: list[dict[str, float]] = []
    step, t0, epoch = 0, time.perf_counter(), 0
    shown_at = t0
    encoder.train()
    heads.train()
    for epoch in range(1, cfg.epochs + 1):
        mean = _Mean()
        for batch in loader:
            terms, out, labels = alignment_step(encoder, heads, batch)
            opt.zero_grad(set_to_none=True)
            terms["total"].backward()
            torch.nn.utils.clip_grad_norm_(trainable, cfg.grad_clip)
            opt.step()
            sched.step()
            step += 1
            if log is not None and time.perf_counter() - shown_at >= PROGRESS_EVERY_S:
                shown_at = time.perf_counter()
                log(f"step {step}/{total}, loss {float(terms['total'].detach()):.4g}, "
                    f"{(shown_at - t0) / step:.2f} s/step")
            for k, v in terms.items():
                mean.add(k, float(v.detach()) * batch.batch_size, batch.batch_size)
            for k, (s, n) in alignment_accuracy(out, labels).items():
                mean.add(k, s, n)
            if step >= total:
                break
        record = {"epoch": float(epoch), "step": float(step), **mean.result("train")}
        if val_loader is not None:
            record.update(evaluate_alignment(encoder, heads, val_loader))
        history.append(record)
        if log is not None:
            shown = ", ".join(f"{k}={v:.4g}" for k, v in record.items() if k.endswith(("total", "_acc", "motion_l1")))
            log(f"epoch {epoch}: step {step}, {shown}")
        if step >= total:
            break
    seconds = time.perf_counter() - t0
    metrics = {k: v for k, v in history[-1].items() if not math.isnan(v)} if history else {}
    extra = {"align": asdict(cfg), "data": str(Path(data_dir).resolve()),
             "dataset_index_sha256": train_set.manifest.data["index_sha256"], "history": history,
             "result": {"steps": step, "epochs": epoch, "seconds": round(seconds, 2), "metrics": metrics}}
    save_run(run_dir, encoder, heads, spec, extra)
    return AlignResult(run_dir=run_dir, steps=step, epochs=epoch, seconds=seconds, metrics=metrics, history=history,
                       parameters=count_parameters(both), trainable=count_parameters(both, trainable_only=True))
