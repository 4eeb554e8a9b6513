"""Shared fixtures of the semantics tests: a tiny LLaMA config, a small SUMO feature cache and an
LLM run aligned on it (built once per session; every run here is seconds on two CPU cores)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from diffplan.features.batch import FeatureConfig
from diffplan.model.semantics.llm import LLMConfig

# a shared two-core machine: one intra-op thread avoids oversubscription stalls
torch.set_num_threads(1)

TINY_LLM = LLMConfig(hidden_size=32, intermediate_size=64, num_layers=1, num_heads=2, num_kv_heads=2, vocab_size=600)
FEATURES = FeatureConfig(num_agents=8, num_lanes=16, num_ref_lines=3, num_crosswalks=2)


@pytest.fixture(scope="session")
def sumo_cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two short SUMO recordings (one goes to val) in a feature cache."""
    from diffplan.features.dataset import build_dataset
    from diffplan.scenario import sumo_gen

    logs = tmp_path_factory.mktemp("sumo")
    for seed in (0, 1):
        sumo_gen.generate("cross", logs / f"cross_s{seed}", minutes=0.6, seed=seed)
    out = tmp_path_factory.mktemp("cache") / "ds"
    manifest = build_dataset([logs], out, augment="none", sample_every=10, cfg=FEATURES)
    assert manifest.per_split["train"] >= 8 and manifest.per_split["val"] >= 8
    return out


@pytest.fixture(scope="session")
def llm_run(sumo_cache: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    from diffplan.model.semantics.alignment import AlignConfig, train_alignment

    out = tmp_path_factory.mktemp("llm") / "run"
    result = train_alignment(sumo_cache, out, cfg=AlignConfig(epochs=1, batch_size=8), llm_config=TINY_LLM)
    assert result.steps >= 1
    return out
