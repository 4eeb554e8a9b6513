"""Stage 1: labels by hand, the loss decreasing on a tiny batch, the run directory round trip."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from diffplan.errors import CheckpointError, DataError
from diffplan.features.batch import PlanningFeatures, collate
from diffplan.model.semantics.alignment import (
    ACCELERATE,
    DECELERATE,
    IGNORE,
    KEEP,
    AlignConfig,
    AlignmentHeads,
    alignment_labels,
    alignment_loss,
    alignment_step,
    decision_labels,
    parameter_groups,
)
from diffplan.model.semantics.encoder import SemanticEncoder, scene_config, training_instructions
from diffplan.model.semantics.llm import build_llm
from diffplan.model.semantics.run import EncoderSpec, load_run, read_record, run_digest, save_run
from diffplan.model.semantics.tokenizer import PromptTokenizer
from tests.model.synthetic import random_features
from tests.semantics.conftest import FEATURES, TINY_LLM


def _with_speed_profile(speed: np.ndarray, v_now: float = 5.0, valid: np.ndarray | None = None) -> PlanningFeatures:
    base = random_features(np.random.default_rng(0), FEATURES, lane_change=False)
    x = np.cumsum(speed * 0.1)
    fut = np.stack([x, np.zeros(80), np.zeros(80), speed], -1).astype(np.float32)
    hist = base.ego_history.copy()
    hist[-1, 3:5] = (v_now, 0.0)
    return dataclasses.replace(base, ego_future=fut, ego_history=hist,
                               ego_future_valid=np.ones(80, bool) if valid is None else valid)


def test_decision_labels_by_hand() -> None:
    """d = v_now · a(+0.5 s); v_now = 5 m/s along x: a = 1 m/s² gives d = 5 (accelerate),
    -2 m/s² gives -10 (decelerate), 0.01 m/s² gives 0.05 (keep), constant speed 0 (keep)."""
    t = np.arange(1, 81) * 0.1
    gap = np.ones(80, bool)
    gap[5] = False  # the 0.6 s step the central difference needs
    samples = [_with_speed_profile(5.0 + 1.0 * t), _with_speed_profile(5.0 - 2.0 * t.clip(max=2.0)),
               _with_speed_profile(5.0 + 0.01 * t), _with_speed_profile(np.full(80, 5.0)),
               _with_speed_profile(5.0 + t, valid=gap), _with_speed_profile(5.0 - t, v_now=-5.0)]
    labels = decision_labels(collate(samples))
    assert labels.tolist() == [ACCELERATE, DECELERATE, KEEP, KEEP, IGNORE, ACCELERATE]


def test_labels_come_from_the_batch_fields() -> None:
    rng = np.random.default_rng(1)
    batch = collate([random_features(rng, FEATURES) for _ in range(4)])
    lab = alignment_labels(batch)
    assert torch.equal(lab.motion, batch.ego_state[:, 3:5]) and torch.equal(lab.light, batch.light_ahead)
    assert torch.equal(lab.adjacent, batch.adjacent_lanes.float())
    assert torch.equal(lab.lane_change, batch.lane_change_soon.float())


def _tiny_encoder(seed: int = 0) -> SemanticEncoder:
    torch.manual_seed(seed)
    tok = PromptTokenizer.load()
    return SemanticEncoder(build_llm(TINY_LLM, tok), tok, scene_config(FEATURES))


def test_alignment_loss_decreases_on_a_tiny_batch() -> None:
    rng = np.random.default_rng(2)
    batch = collate([random_features(rng, FEATURES) for _ in range(8)])
    enc, heads = _tiny_encoder(), AlignmentHeads()
    torch.manual_seed(0)
    opt = torch.optim.AdamW(parameter_groups(torch.nn.ModuleList([enc, heads]), 0.0), lr=3e-3)
    losses = []
    for _ in range(25):
        terms, _, _ = alignment_step(enc, heads, batch)
        opt.zero_grad()
        terms["total"].backward()
        opt.step()
        losses.append(float(terms["total"].detach()))
    assert set(terms) == {"motion", "decision", "light", "adjacent", "lane_change", "total"}
    assert losses[-1] < 0.5 * losses[0]


def test_all_unknown_decisions_give_a_zero_term_not_nan() -> None:
    heads = AlignmentHeads()
    sample = _with_speed_profile(np.full(80, 5.0), valid=np.zeros(80, bool))
    batch = collate([sample])
    terms = alignment_loss(heads(torch.randn(1, 128)), alignment_labels(batch))
    assert float(terms["decision"].detach()) == 0.0 and bool(torch.isfinite(terms["total"]))


def test_tied_parameters_are_in_one_optimizer_group_once() -> None:
    enc = _tiny_encoder()
    groups = parameter_groups(enc, 0.01)
    ids = [id(p) for g in groups for p in g["params"]]
    assert len(ids) == len(set(ids)) == len({id(p) for p in enc.parameters()})


def test_run_round_trip_and_corruption(tmp_path: Path) -> None:
    enc, heads = _tiny_encoder(seed=4), AlignmentHeads()
    spec = EncoderSpec(llm=TINY_LLM, scene=scene_config(FEATURES))
    save_run(tmp_path / "run", enc, heads, spec, {"note": "test"})
    loaded = load_run(tmp_path / "run")
    rng = np.random.default_rng(5)
    batch = collate([random_features(rng, FEATURES) for _ in range(3)])
    ins = training_instructions(batch)
    torch.testing.assert_close(loaded.encoder.features(batch, ins), enc.eval().features(batch, ins))
    assert set(loaded.heads) == {f"{k}" for k in heads.state_dict()}
    assert not any(p.requires_grad for p in loaded.encoder.parameters())
    assert read_record(tmp_path / "run")["note"] == "test" and run_digest(tmp_path / "run") == loaded.digest
    with pytest.raises(DataError, match="not empty"):
        save_run(tmp_path / "run", enc, heads, spec, {})
    weights = tmp_path / "run" / "semantic.safetensors"
    data = bytearray(weights.read_bytes())
    data[-5] ^= 0xFF
    weights.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="checksum mismatch"):
        load_run(tmp_path / "run")
    with pytest.raises(CheckpointError, match="not an LLM run"):
        load_run(tmp_path)


def test_trained_run_on_a_feature_cache(llm_run: Path) -> None:
    record = json.loads((llm_run / "config.json").read_text())
    assert record["model"]["llm"]["hidden_size"] == TINY_LLM.hidden_size
    assert record["model"]["scene"]["features"] == dataclasses.asdict(FEATURES)
    hist = record["history"]
    assert hist and "train/total" in hist[-1] and "val/total" in hist[-1] and "val/decision_acc" in hist[-1]
    assert (llm_run / "tokenizer.json").read_text() == PromptTokenizer.load().json
    with pytest.raises(DataError, match="unknown setting"):
        AlignConfig.with_overrides({"colour": 1})
