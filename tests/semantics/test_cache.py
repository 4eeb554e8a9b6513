"""The F_sem cache: the LLM runs once per sample, the rows follow the dataset order, bad caches are
refused, and planner training (M3 / M3*) reads the cache without ever running the LLM; the gate
starts at zero. Also the ``diffplan llm`` commands."""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
import pytest
import torch
from lightning.pytorch.callbacks import Callback

from diffplan.cli import main
from diffplan.errors import DataError
from diffplan.features.batch import PlanningBatch, collate
from diffplan.features.dataset import CachedDataset
from diffplan.model.config import preset
from diffplan.model.planner_model import GatedCrossAttention, PlannerModel
from diffplan.model.semantics import cache as cache_module
from diffplan.model.semantics.cache import (
    SemanticBatch,
    SemanticDataset,
    build_semantic_cache,
    collate_semantic,
    read_semantic,
)
from diffplan.model.semantics.encoder import SemanticEncoder, training_instructions
from diffplan.model.semantics.run import load_run
from diffplan.training.checkpoint import load_weights
from diffplan.training.train import train
from tests.semantics.conftest import FEATURES

SMALL = {"dim": 32, "fourier_bands": 8, "num_modes": 4, "batch_size": 8, "semantic_dim": 128, "max_steps": 3,
         "checkpoint_every": 100}


@pytest.fixture()
def forwards(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """Every SemanticEncoder forward anywhere in this process, by batch size."""
    calls: list[int] = []
    original = SemanticEncoder.forward

    def counted(self: SemanticEncoder, batch: PlanningBatch, instructions: list[str]) -> Any:
        calls.append(batch.batch_size)
        return original(self, batch, instructions)

    monkeypatch.setattr(SemanticEncoder, "forward", counted)
    return calls


@pytest.fixture(scope="module")
def cached(sumo_cache: Path, llm_run: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A private copy of the dataset with its F_sem cache (tests below corrupt copies of it)."""
    data = tmp_path_factory.mktemp("cached") / "ds"
    shutil.copytree(sumo_cache, data)
    build_semantic_cache(data, llm_run, batch_size=8)
    return data


def test_the_llm_runs_once_per_sample_and_rows_follow_the_dataset(sumo_cache: Path, llm_run: Path, tmp_path: Path,
                                                                 forwards: list[int],
                                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    data = tmp_path / "ds"
    shutil.copytree(sumo_cache, data)
    lines: list[str] = []
    monkeypatch.setattr(cache_module, "PROGRESS_EVERY_S", 0.0)  # a progress line after every batch
    info = build_semantic_cache(data, llm_run, batch_size=8, log=lines.append)
    sizes = {s: len(CachedDataset(data, s)) for s in ("train", "val")}
    assert info.rows == sizes and not info.reused
    assert f"train: 8 of {sizes['train']} samples" in lines[0] and "ms per sample" in lines[0]
    assert f"val: {sizes['val']} samples" == lines[-1]
    assert sum(forwards) == sizes["train"] + sizes["val"]  # every sample exactly once
    assert len(forwards) == info.llm_calls == sum(math.ceil(n / 8) for n in sizes.values())
    enc = load_run(llm_run).encoder
    for split in ("train", "val"):
        rows = read_semantic(data, split)
        ds = CachedDataset(data, split)
        for i in (0, len(ds) - 1):
            one = collate([ds[i]])
            np.testing.assert_allclose(rows[i], enc.features(one, training_instructions(one))[0].numpy(), atol=1e-5)
    forwards.clear()
    again = build_semantic_cache(data, llm_run, batch_size=8)
    assert again.reused and again.llm_calls == 0 and forwards == []
    manifest = json.loads((data / "semantic" / "manifest.json").read_text())
    assert manifest["llm_digest"] == info.llm_digest and manifest["feature_dim"] == 128


def test_corrupted_or_stale_caches_are_refused(cached: Path, tmp_path: Path, llm_run: Path) -> None:
    bad = tmp_path / "ds"
    shutil.copytree(cached, bad)
    npy = bad / "semantic" / "val.npy"
    data = bytearray(npy.read_bytes())
    data[-3] ^= 0xFF
    npy.write_bytes(bytes(data))
    with pytest.raises(DataError, match="corrupted"):
        read_semantic(bad, "val")
    assert not build_semantic_cache(bad, llm_run, batch_size=8).reused  # recomputed, not reused
    read_semantic(bad, "val")
    manifest = bad / "semantic" / "manifest.json"
    meta = json.loads(manifest.read_text())
    manifest.write_text(json.dumps({**meta, "dataset_index_sha256": "0" * 64}))
    with pytest.raises(DataError, match="stale"):
        read_semantic(bad, "train")
    shutil.rmtree(bad / "semantic")
    with pytest.raises(DataError, match="llm cache"):
        SemanticDataset(CachedDataset(bad, "train"))


def test_semantic_dataset_pairs_samples_with_their_rows(cached: Path) -> None:
    ds = SemanticDataset(CachedDataset(cached, "train"))
    rows = read_semantic(cached, "train")
    feats, vec = ds[2]
    np.testing.assert_array_equal(vec, rows[2])
    assert np.array_equal(feats.ego_future, CachedDataset(cached, "train")[2].ego_future)
    batch = collate_semantic([ds[0], ds[1]])
    assert isinstance(batch, SemanticBatch) and batch.semantic.shape == (2, 1, 128) and batch.batch_size == 2


class _Capture(Callback):
    def __init__(self) -> None:
        self.batches: list[Any] = []

    def on_train_batch_start(self, trainer: L.Trainer, module: L.LightningModule, batch: Any, batch_idx: int) -> None:
        self.batches.append(batch)


@pytest.mark.parametrize("gated", [True, False])
def test_planner_training_reads_the_cache_and_never_runs_the_llm(cached: Path, tmp_path: Path, gated: bool,
                                                                 forwards: list[int]) -> None:
    capture = _Capture()
    result = train("tiny", cached, tmp_path / "m3", {**SMALL, "semantic_gate": gated}, progress=False,
                   callbacks=[capture])
    assert result.global_step == 3 and forwards == []  # the LLM never ran
    rows = read_semantic(cached, "train")
    assert capture.batches and all(isinstance(b, SemanticBatch) for b in capture.batches)
    for b in capture.batches:
        vecs = b.semantic[:, 0].numpy()
        assert all(np.any(np.all(rows == v, axis=1)) for v in vecs)  # each one is a cached row
    weights, cfg = load_weights(result.run_dir)
    assert cfg.semantic_dim == 128 and cfg.semantic_gate == gated
    gates = [v for k, v in weights.items() if k.endswith("semantic.gate")]
    if gated:  # trained away from its zero start: gradients reach it through the cached features
        assert len(gates) == cfg.decoder_layers and all(float(g.abs().max()) > 0 for g in gates)
    else:
        assert gates == []


def test_the_gate_is_zero_at_initialisation_so_m3_starts_as_m2(cached: Path) -> None:
    cfg = dataclasses.replace(preset("tiny"), dim=32, fourier_bands=8, num_modes=4, semantic_dim=128,
                              features=FEATURES)
    torch.manual_seed(0)
    model = PlannerModel(cfg).eval()
    gates = [m.gate for m in model.modules() if isinstance(m, GatedCrossAttention)]
    assert len(gates) == cfg.decoder_layers and all(g is not None and torch.equal(g, torch.zeros(1)) for g in gates)
    ds = SemanticDataset(CachedDataset(cached, "train"))
    batch = collate_semantic([ds[i] for i in range(4)])
    with torch.no_grad():
        with_sem = model(batch.batch, batch.semantic)
        without = model(batch.batch)
    assert torch.equal(with_sem.trajectories, without.trajectories) and torch.equal(with_sem.scores, without.scores)
    star = PlannerModel(dataclasses.replace(cfg, semantic_gate=False)).eval()
    branches = [m for m in star.modules() if isinstance(m, GatedCrossAttention)]
    assert len(branches) == cfg.decoder_layers and all(m.gate is None for m in branches)
    with torch.no_grad():
        assert not torch.equal(star(batch.batch, batch.semantic).scores, star(batch.batch).scores)


def test_llm_commands(cached: Path, llm_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["llm", "cache", "--data", str(cached), "--llm", str(llm_run)]) == 0
    assert "reused" in capsys.readouterr().out
    assert main(["llm", "cache", "--data", str(tmp_path), "--llm", str(llm_run)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("diffplan: error:") and "no feature cache" in err and "\n" not in err
    assert main(["llm", "cache", "--data", str(cached), "--llm", str(tmp_path)]) == 2
    assert "not an LLM run directory" in capsys.readouterr().err
    no_such = str(tmp_path / "no")
    assert main(["llm", "train", "--data", str(cached), "-o", str(tmp_path / "run"), "--llm", no_such]) == 2
    assert "no such local checkpoint" in capsys.readouterr().err and not (tmp_path / "run").exists()
    out = tmp_path / "small"
    assert main(["llm", "train", "--data", str(cached), "-o", str(out), "--max-steps", "1", "--batch-size", "4"]) == 0
    assert "trained 1 steps" in capsys.readouterr().out
    record = json.loads((out / "config.json").read_text())
    assert record["model"]["preset"] == "small" and record["model"]["llm"]["hidden_size"] == 256
    assert main(["llm", "train", "--data", str(cached), "-o", str(out), "--max-steps", "1"]) == 2
    assert "not empty" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["small"]  # nothing half-written
