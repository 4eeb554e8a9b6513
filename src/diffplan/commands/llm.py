"""``diffplan llm train`` (stage 1, alignment) and ``diffplan llm cache`` (F_sem for stage 2)."""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

from diffplan.errors import DiffplanError
from diffplan.model.semantics.llm import LORA_TARGETS, LoRASettings, default_lora
from diffplan.model.semantics.pretrained import REGISTRY


def train_cmd(args: argparse.Namespace) -> int:
    from diffplan.model.semantics.alignment import AlignConfig, train_alignment

    if not (args.data / "manifest.json").is_file():
        raise DiffplanError(f"--data {args.data}: no feature cache here (build one with `diffplan dataset build`)")
    if args.llm is not None and args.llm not in REGISTRY and not Path(args.llm).is_dir():
        raise DiffplanError(f"--llm {args.llm}: no such local checkpoint directory, and not a registered pretrained "
                            f"model ({', '.join(REGISTRY)}); the hub is never contacted")
    overrides = {key: getattr(args, key) for key in ("epochs", "batch_size", "lr", "max_steps", "seed", "val_samples")
                 if getattr(args, key) is not None}
    result = train_alignment(args.data, args.output, preset=args.preset, pretrained=args.llm, dtype=args.llm_dtype,
                             cfg=AlignConfig.with_overrides(overrides), log=print, lora=lora_settings(args))
    print(f"trained {result.steps} steps ({result.epochs} epochs) in {result.seconds:.0f} s; "
          f"{result.trainable:,} of {result.parameters:,} parameters trainable")
    print(f"metrics: {json.dumps({k: round(v, 4) for k, v in sorted(result.metrics.items())})}")
    print(f"run: {result.run_dir}")
    return 0


def lora_settings(args: argparse.Namespace) -> LoRASettings | None:
    """LoRA from the command line over the base model's defaults; None when nothing is given."""
    given = {k: getattr(args, f"lora_{k}") for k in ("r", "alpha", "dropout", "targets")
             if getattr(args, f"lora_{k}") is not None}
    if not given:
        return None
    if args.llm is None:
        raise DiffplanError("--lora-*: LoRA needs a pretrained base (--llm); a preset trains all its weights")
    base = default_lora(args.llm)
    if "targets" in given:
        targets = tuple(t.strip() for t in str(given["targets"]).split(",") if t.strip())
        unknown = sorted(set(targets) - set(LORA_TARGETS))
        if not targets or unknown:
            raise DiffplanError(f"--lora-targets {given['targets']}: use LLaMA projections among "
                                f"{', '.join(LORA_TARGETS)}")
        given["targets"] = targets
    if given.get("r", 1) < 1 or given.get("alpha", 1) < 1 or not 0.0 <= given.get("dropout", 0.0) < 1.0:
        raise DiffplanError("--lora-r and --lora-alpha must be >= 1, --lora-dropout in [0, 1)")
    return replace(base, **given)


def cache_cmd(args: argparse.Namespace) -> int:
    from diffplan.model.semantics.cache import build_semantic_cache

    if not (args.data / "manifest.json").is_file():
        raise DiffplanError(f"--data {args.data}: no feature cache here (build one with `diffplan dataset build`)")
    if args.batch_size < 1:
        raise DiffplanError(f"--batch-size {args.batch_size}: must be >= 1")
    info = build_semantic_cache(args.data, args.llm, batch_size=args.batch_size, log=print)
    rows = ", ".join(f"{k} {v}" for k, v in info.rows.items())
    print(f"{'reused' if info.reused else 'wrote'} {info.path}: {rows} samples of {info.feature_dim}-d F_sem "
          f"(LLM {info.llm_digest[:12]}, {info.llm_calls} LLM calls)")
    return 0
