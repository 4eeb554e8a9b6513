"""An LLM run directory: how a trained semantic encoder is stored and rebuilt. Nothing is pickled.

    LLM_RUN/config.json              what builds the encoder (LLM preset, registered pretrained model
                                     or local checkpoint, with its checksums or file sizes; LLM
                                     config, scene-encoder config, prompt, feature width, tokenizer
                                     hash), the alignment settings and the metrics
    LLM_RUN/semantic.safetensors     the trained tensors: scene encoder, scene projection, adapter,
                                     alignment heads, and the LLM (all of it for a preset; only the
                                     LoRA adapter for a pretrained base)
    LLM_RUN/tokenizer.json           the project tokenizer the run used (preset runs)

A run is written into a temporary sibling directory and renamed into place. ``run_digest`` (sha256
of the weights file and of the model part of the config) names the frozen LLM wherever its output
is cached.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import uuid
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from torch import nn

from diffplan.errors import CheckpointError, DataError, DiffplanError
from diffplan.model.config import PlannerModelConfig
from diffplan.model.semantics.encoder import SemanticEncoder
from diffplan.model.semantics.llm import (
    LLMConfig,
    LoRASettings,
    build_llm,
    checkpoint_identity,
    load_pretrained,
    parse_dtype,
)
from diffplan.model.semantics.pretrained import REGISTRY, resolve
from diffplan.model.semantics.pretrained import identity as registered_identity
from diffplan.model.semantics.prompt import PromptConfig
from diffplan.model.semantics.tokenizer import PromptTokenizer

if TYPE_CHECKING:
    from diffplan.model.semantics.scheduler import ScheduledSemantics

RUN_FORMAT = "diffplan-llm-run/1"
CONFIG_FILE = "config.json"
WEIGHTS_FILE = "semantic.safetensors"
TOKENIZER_FILE = "tokenizer.json"
ENCODER_PREFIX, HEADS_PREFIX = "encoder.", "heads."


@dataclass(frozen=True)
class EncoderSpec:
    """Everything that builds a ``SemanticEncoder`` (before its trained weights are loaded).

    ``preset`` names the LLM config (random init, project tokenizer) unless ``pretrained`` names a
    registered pretrained model (``pretrained.REGISTRY``, e.g. ``smollm2``) or is the path of a
    local Hugging Face checkpoint (either loaded in ``dtype`` with LoRA)."""

    llm: LLMConfig
    scene: PlannerModelConfig
    prompt: PromptConfig = PromptConfig()
    feature_dim: int = 128
    preset: str = "small"
    pretrained: str | None = None
    dtype: str = "float16"
    lora: LoRASettings = LoRASettings()

    def to_dict(self) -> dict[str, Any]:
        return {"llm": self.llm.to_dict(), "scene": self.scene.to_dict(), "prompt": asdict(self.prompt),
                "feature_dim": self.feature_dim, "preset": self.preset, "pretrained": self.pretrained,
                "dtype": self.dtype, "lora": {**asdict(self.lora), "targets": list(self.lora.targets)}}

    @staticmethod
    def from_dict(data: dict[str, Any], source: str) -> EncoderSpec:
        try:
            lora = dict(data.get("lora", {}))
            targets = tuple(lora.pop("targets", LoRASettings().targets))
            return EncoderSpec(llm=LLMConfig.from_dict(data["llm"], source),
                               scene=PlannerModelConfig.from_dict(data["scene"], source),
                               prompt=PromptConfig(**data["prompt"]), feature_dim=int(data["feature_dim"]),
                               preset=str(data["preset"]), pretrained=data.get("pretrained"),
                               dtype=str(data.get("dtype", "float16")),
                               lora=LoRASettings(**lora, targets=targets))
        except (KeyError, TypeError, ValueError) as exc:
            raise CheckpointError(f"{source}: not an LLM run config ({exc})") from exc


def base_identity(pretrained: str) -> dict[str, Any]:
    """What a run records of its base model: a registered model's name and checksums, or a local
    checkpoint directory's path, config and file sizes."""
    if pretrained in REGISTRY:
        return registered_identity(pretrained, resolve(pretrained))
    return checkpoint_identity(Path(pretrained))


def build_encoder(spec: EncoderSpec, tokenizer: PromptTokenizer | None = None) -> SemanticEncoder:
    """The untrained encoder a spec describes."""
    if spec.pretrained is not None:
        llm, tok = load_pretrained(resolve(spec.pretrained), parse_dtype(spec.dtype), spec.lora)
    else:
        tok = tokenizer or PromptTokenizer.load()
        llm = build_llm(spec.llm, tok)
    return SemanticEncoder(llm, tok, spec.scene, spec.prompt, spec.feature_dim)


def saved_tensors(encoder: SemanticEncoder, heads: nn.Module | None, pretrained: bool) -> dict[str, torch.Tensor]:
    """The tensors a run stores: every parameter once (tied ones once), except a local
    checkpoint's frozen base weights (only its LoRA weights)."""
    out: dict[str, torch.Tensor] = {}
    unique = {name for name, _ in encoder.named_parameters()}
    every = {name for name, _ in encoder.named_parameters(remove_duplicate=False)}
    for name, t in encoder.state_dict().items():
        if (name in every and name not in unique) or (pretrained and name.startswith("llm.") and "lora_" not in name):
            continue  # a tied copy (the LM head), or a frozen base weight of the local checkpoint
        out[ENCODER_PREFIX + name] = t.detach().cpu().contiguous().clone()
    if heads is not None:
        out.update({HEADS_PREFIX + k: v.detach().cpu().contiguous().clone() for k, v in heads.state_dict().items()})
    return out


def _digest(weights: Path, spec: dict[str, Any]) -> str:
    h = hashlib.sha256()
    with weights.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    h.update(json.dumps(spec, sort_keys=True).encode())
    return h.hexdigest()


def save_run(out_dir: Path, encoder: SemanticEncoder, heads: nn.Module, spec: EncoderSpec,
             extra: dict[str, Any]) -> Path:
    """Write the run atomically; refuses to overwrite an existing non-empty directory."""
    out = Path(out_dir)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise DataError(out, "-o", str(out), "exists and is not empty; choose another run directory")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.tmp-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    try:
        save_file(saved_tensors(encoder, heads, spec.pretrained is not None), str(tmp / WEIGHTS_FILE),
                  metadata={"format": RUN_FORMAT})
        if encoder.tokenizer.json is not None:
            (tmp / TOKENIZER_FILE).write_text(encoder.tokenizer.json)
        model = spec.to_dict()
        if spec.pretrained is not None:
            model["checkpoint"] = base_identity(spec.pretrained)
        model["tokenizer_sha256"] = encoder.tokenizer.digest()
        record = {"format": RUN_FORMAT, "model": model, **extra,
                  "digest": _digest(tmp / WEIGHTS_FILE, model)}
        (tmp / CONFIG_FILE).write_text(json.dumps(record, indent=2, sort_keys=True))
        if out.exists():
            out.rmdir()
        os.replace(tmp, out)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return out


@dataclass(frozen=True, eq=False)
class LoadedRun:
    encoder: SemanticEncoder
    heads: dict[str, torch.Tensor]  # the alignment heads' tensors (rebuild with alignment.AlignmentHeads)
    spec: EncoderSpec
    record: dict[str, Any]
    digest: str
    path: Path


def read_record(run_dir: Path | str) -> dict[str, Any]:
    run = Path(run_dir)
    cfg = run / CONFIG_FILE
    if not cfg.is_file() or not (run / WEIGHTS_FILE).is_file():
        raise CheckpointError(f"{run}: not an LLM run directory (needs {CONFIG_FILE} and {WEIGHTS_FILE}; "
                              "train one with `diffplan llm train`)")
    try:
        record = json.loads(cfg.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CheckpointError(f"{cfg}: corrupted run config ({exc})") from exc
    if not isinstance(record, dict) or record.get("format") != RUN_FORMAT or "model" not in record:
        raise CheckpointError(f"{cfg}: not a {RUN_FORMAT} run config")
    return record


def load_run(run_dir: Path | str, device: str = "cpu") -> LoadedRun:
    """The trained encoder of a run, frozen (eval mode, no gradients). Checks the weights' digest,
    the tokenizer's hash and, for a local checkpoint, that it is the one the run was trained on."""
    run = Path(run_dir)
    record = read_record(run)
    model = record["model"]
    spec = EncoderSpec.from_dict(model, str(run / CONFIG_FILE))
    digest = _digest(run / WEIGHTS_FILE, model)
    if digest != record.get("digest"):
        raise CheckpointError(f"{run / WEIGHTS_FILE}: checksum mismatch, the run is corrupted or was altered")
    tokenizer = None
    if spec.pretrained is None:
        tokenizer = PromptTokenizer.load(run / TOKENIZER_FILE)
    elif spec.pretrained in REGISTRY:
        try:
            now = base_identity(spec.pretrained)
        except DataError as exc:
            raise CheckpointError(f"{run}: its base model {spec.pretrained} is not available ({exc})") from exc
        if now != model.get("checkpoint"):
            raise CheckpointError(f"{run}: the base model {spec.pretrained} differs from the one it was trained on "
                                  f"(now {now}, trained on {model.get('checkpoint')})")
    else:
        path = Path(spec.pretrained)
        if not (path / "config.json").is_file():
            raise CheckpointError(f"{run}: its base checkpoint {path} is missing")
        if checkpoint_identity(path)["files"] != model["checkpoint"]["files"]:
            raise CheckpointError(f"{run}: the base checkpoint {path} changed since training (its files differ)")
    encoder = build_encoder(spec, tokenizer)
    if encoder.tokenizer.digest() != model.get("tokenizer_sha256"):
        raise CheckpointError(f"{run}: the tokenizer differs from the one the run was trained with")
    try:
        tensors = load_file(str(run / WEIGHTS_FILE))
    except (SafetensorError, OSError, ValueError) as exc:
        raise CheckpointError(f"{run / WEIGHTS_FILE}: unreadable ({exc})") from exc
    enc_state = {k.removeprefix(ENCODER_PREFIX): v for k, v in tensors.items() if k.startswith(ENCODER_PREFIX)}
    expected = saved_tensors(encoder, None, spec.pretrained is not None)
    wanted = {k.removeprefix(ENCODER_PREFIX) for k in expected}
    if set(enc_state) != wanted:
        diff = sorted(set(enc_state) ^ wanted)[:3]
        raise CheckpointError(f"{run}: the weights do not match the run config (e.g. {diff})")
    try:
        encoder.load_state_dict(enc_state, strict=False)
    except RuntimeError as exc:
        raise CheckpointError(f"{run}: the weights do not match the run config ({exc})"[:600]) from exc
    heads = {k.removeprefix(HEADS_PREFIX): v for k, v in tensors.items() if k.startswith(HEADS_PREFIX)}
    return LoadedRun(encoder=encoder.to(device).freeze(), heads=heads, spec=spec, record=record, digest=digest,
                     path=run)


def run_digest(run_dir: Path | str) -> str:
    """The digest recorded in a run's config (verified against the weights)."""
    run = Path(run_dir)
    record = read_record(run)
    digest = _digest(run / WEIGHTS_FILE, record["model"])
    if digest != record.get("digest"):
        raise CheckpointError(f"{run / WEIGHTS_FILE}: checksum mismatch, the run is corrupted or was altered")
    return digest


def scheduled_source(run_dir: Path | str, schedule: str, planner_cfg: PlannerModelConfig,
                     device: str = "cpu") -> ScheduledSemantics:
    """The frozen encoder of an LLM run behind a named schedule, for a planner with ``planner_cfg``
    (its F_sem width and feature config must be the run's)."""
    from diffplan.model.semantics.scheduler import ScheduledSemantics, get_schedule

    chosen = get_schedule(schedule)
    run = load_run(run_dir, device)
    enc = run.encoder
    if enc.feature_dim != planner_cfg.semantic_dim:
        raise DiffplanError(f"{run_dir}: the LLM gives {enc.feature_dim}-d features, the planner expects "
                            f"semantic_dim={planner_cfg.semantic_dim}")
    if enc.features_config != planner_cfg.features:
        raise DiffplanError(f"{run_dir}: the LLM's scene encoder was trained on another feature config than the "
                            "planner's; train both on the same dataset cache")
    return ScheduledSemantics(enc.features, chosen)
