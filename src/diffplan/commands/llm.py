"""``diffplan llm train`` (stage 1, alignment) and ``diffplan llm cache`` (F_sem for stage 2)."""

from __future__ import annotations

import argparse
import json

from diffplan.errors import DiffplanError


def train_cmd(args: argparse.Namespace) -> int:
    from diffplan.model.semantics.alignment import AlignConfig, train_alignment

    if not (args.data / "manifest.json").is_file():
        raise DiffplanError(f"--data {args.data}: no feature cache here (build one with `diffplan dataset build`)")
    if args.llm is not None and not args.llm.is_dir():
        raise DiffplanError(f"--llm {args.llm}: no such local checkpoint directory (the hub is never contacted)")
    overrides = {key: getattr(args, key) for key in ("epochs", "batch_size", "lr", "max_steps", "seed")
                 if getattr(args, key) is not None}
    result = train_alignment(args.data, args.output, preset=args.preset,
                             pretrained=str(args.llm) if args.llm is not None else None, dtype=args.llm_dtype,
                             cfg=AlignConfig.with_overrides(overrides), log=print)
    print(f"trained {result.steps} steps ({result.epochs} epochs) in {result.seconds:.0f} s; "
          f"{result.trainable:,} of {result.parameters:,} parameters trainable")
    print(f"metrics: {json.dumps({k: round(v, 4) for k, v in sorted(result.metrics.items())})}")
    print(f"run: {result.run_dir}")
    return 0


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
