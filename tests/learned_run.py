"""An untrained learned-planner RUN directory, laid out as training leaves it, with the tests' small
network (the tiny preset narrowed further so that a closed-loop step stays fast)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import torch

from diffplan.model.config import PlannerModelConfig, preset
from diffplan.model.planner_model import PlannerModel
from diffplan.training.checkpoint import save_weights

CFG = dataclasses.replace(preset("tiny"), dim=32, fourier_bands=8, num_modes=4)


def untrained_run(run: Path, cfg: PlannerModelConfig = CFG, seed: int = 0) -> Path:
    """``run``/model.safetensors and config.json of a model with seeded random weights."""
    run.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(seed)
    save_weights(run / "model.safetensors", PlannerModel(cfg).state_dict(), cfg)
    (run / "config.json").write_text(json.dumps({"preset": "tiny", "model": cfg.to_dict()}))
    return run
