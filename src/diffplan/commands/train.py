"""``diffplan train``: the planner on a feature cache, into a run directory."""

from __future__ import annotations

import argparse
import json
from typing import Any

from diffplan.errors import DiffplanError


def parse_settings(pairs: list[str]) -> dict[str, Any]:
    """``key=value`` pairs; values are read as JSON (numbers, true/false) and otherwise kept as text."""
    out: dict[str, Any] = {}
    for pair in pairs:
        if "=" not in pair:
            raise DiffplanError(f"--set expects KEY=VALUE, got {pair!r}")
        key, text = pair.split("=", 1)
        lowered = text.strip().lower()
        if lowered in ("true", "false"):
            out[key.strip()] = lowered == "true"
            continue
        try:
            out[key.strip()] = json.loads(text)
        except json.JSONDecodeError:
            out[key.strip()] = text
    return out


def train_cmd(args: argparse.Namespace) -> int:
    from diffplan.training.train import train

    overrides = parse_settings(args.set or [])
    for flag, key in (("epochs", "epochs"), ("batch_size", "batch_size"), ("lr", "lr"), ("seed", "seed"),
                      ("max_steps", "max_steps"), ("checkpoint_every", "checkpoint_every")):
        value = getattr(args, flag)
        if value is not None:
            overrides[key] = value
    if not args.data.exists():
        raise DiffplanError(f"--data {args.data}: no such feature cache (build one with `diffplan dataset build`)")
    if args.threads < 0:
        raise DiffplanError(f"--threads {args.threads}: must be 0 (torch's default) or a number of threads")
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    result = train(args.preset, args.data, args.output, overrides, resume=args.resume, devices=args.devices,
                   accelerator=args.accelerator, progress=not args.no_progress)
    if not result.is_global_zero:  # DDP: one report, from rank 0
        return 0
    shown = {k: round(v, 4) for k, v in sorted(result.metrics.items()) if not k.endswith("_step")}
    print(f"trained {result.global_step} steps ({result.epochs_done} epochs)"
          + (f", resumed from {result.resumed_from}" if result.resumed_from else ""))
    print(f"metrics: {json.dumps(shown)}")
    print(f"weights: {result.weights}")
    print(f"config:  {result.run_dir / 'config.json'}")
    return 0
