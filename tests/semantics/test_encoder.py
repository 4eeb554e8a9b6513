"""Φ (Eq. 3) and F_sem: the scene tokens sit right after <map>, the last real token is read under
padding, packing equals masking, F_sem is 128-d."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from diffplan.features.batch import PlanningBatch, collate
from diffplan.model.semantics.encoder import SemanticEncoder, reference_instructions, scene_config
from diffplan.model.semantics.llm import PRESETS, LLMConfig, backbone, build_llm, count_parameters
from diffplan.model.semantics.prompt import PromptConfig
from diffplan.model.semantics.tokenizer import PromptTokenizer
from tests.model.synthetic import random_features
from tests.semantics.conftest import FEATURES, TINY_LLM

INSTRUCTIONS = ["go straight in 5.0 meters.", "turn left in 12.5 meters. stop. go straight in 3.0 meters."]


def _encoder() -> SemanticEncoder:
    torch.manual_seed(0)
    tok = PromptTokenizer.load()
    return SemanticEncoder(build_llm(TINY_LLM, tok), tok, scene_config(FEATURES)).eval()


def _batch() -> PlanningBatch:
    """Two samples with different numbers of real agents and lanes (so different scene lengths)."""
    rng = np.random.default_rng(3)
    return collate([random_features(rng, FEATURES, num_agents=2, num_lanes=2),
                    random_features(rng, FEATURES, num_agents=6, num_lanes=4, num_crosswalks=0)])


def test_scene_tokens_are_spliced_right_after_the_map_marker() -> None:
    enc = _encoder()
    tok = enc.tokenizer
    batch = _batch()
    with torch.no_grad():
        scene = enc.scene(batch)
        inp = enc.build_inputs(scene, INSTRUCTIONS)
        table = backbone(enc.llm).get_input_embeddings().weight
        prefix = torch.tensor([tok.bos_id, *tok.encode(PromptConfig().prefix())])
        p = inp.scene_start
        assert p == len(prefix) and int(prefix[-1]) == tok.map_open_id
        counts = scene.mask.sum(1)
        assert counts[0] != counts[1]  # padding is exercised
        for i, text in enumerate(INSTRUCTIONS):
            n = int(counts[i])
            suffix = [*tok.encode(PromptConfig().split(text)[1]), tok.eos_id]
            assert int(inp.scene_count[i]) == n
            assert torch.equal(inp.embeds[i, :p], table[prefix])  # <bos> prompt ... <map>
            real = scene.tokens[i][scene.mask[i]]
            assert torch.allclose(inp.embeds[i, p:p + n], enc.scene_proj(real), atol=1e-6)
            assert suffix[0] == tok.map_close_id
            assert torch.equal(inp.embeds[i, p + n:p + n + len(suffix)], table[torch.tensor(suffix)])
            assert int(inp.last[i]) == p + n + len(suffix) - 1
            assert inp.mask[i].tolist() == [k <= int(inp.last[i]) for k in range(inp.mask.shape[1])]
            assert inp.positions[i].tolist() == list(range(inp.mask.shape[1]))


def test_last_real_token_under_padding_equals_the_masked_sequence_and_the_sample_alone() -> None:
    """Reference: the unpacked sequence [prefix | all N scene slots | suffix] with the padded slots
    masked out of attention and positions counted over the real tokens (the formulation packing
    replaces), read at each sample's own last token."""
    enc = _encoder()
    tok = enc.tokenizer
    batch = _batch()
    with torch.no_grad():
        packed = enc(batch, INSTRUCTIONS).f_sem
        alone = torch.cat([enc(batch.select(slice(i, i + 1)), [INSTRUCTIONS[i]]).f_sem for i in range(2)])
        scene = enc.scene(batch)
        embed = backbone(enc.llm).get_input_embeddings()
        prefix = torch.tensor([tok.bos_id, *tok.encode(PromptConfig().prefix())])
        for i, text in enumerate(INSTRUCTIONS):
            suffix = torch.tensor([*tok.encode(PromptConfig().split(text)[1]), tok.eos_id])
            seq = torch.cat([embed(prefix), enc.scene_proj(scene.tokens[i]), embed(suffix)])[None]
            mask = torch.cat([torch.ones(len(prefix), dtype=torch.bool), scene.mask[i],
                              torch.ones(len(suffix), dtype=torch.bool)])[None]
            pos = (mask.long().cumsum(-1) - 1).clamp(min=0)
            out = backbone(enc.llm)(inputs_embeds=seq, attention_mask=mask.long(), position_ids=pos)
            torch.testing.assert_close(packed[i], out.last_hidden_state[0, -1], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(packed, alone, atol=1e-5, rtol=1e-5)
    assert not torch.allclose(packed[0], packed[1])  # different scenes, different features


def test_f_sem_and_F_sem_shapes_and_gradients() -> None:
    enc = _encoder().train()
    out = enc(_batch(), INSTRUCTIONS)
    assert out.f_sem.shape == (2, TINY_LLM.hidden_size) and out.f_sem.dtype == torch.float32
    assert out.feature.shape == (2, 128) and bool(torch.isfinite(out.feature).all())
    out.feature.square().sum().backward()
    for name in ("scene", "scene_proj", "llm", "adapter"):
        grads = [p.grad for p in getattr(enc, name).parameters() if p.requires_grad]
        assert grads and any(g is not None and bool(g.abs().sum() > 0) for g in grads), name
    frozen = enc.freeze()
    assert not frozen.training and not any(p.requires_grad for p in frozen.parameters())
    assert frozen.features(_batch(), INSTRUCTIONS).shape == (2, 128)


def test_reference_instructions_of_straight_lines() -> None:
    """The synthetic reference lines run straight along +x at 1 m spacing: 30 m straight."""
    assert reference_instructions(_batch()) == ["go straight in 30.0 meters."] * 2


def _llama_parameters(c: LLMConfig) -> int:
    """LLaMA's parameter count by hand: tied embedding, per layer q/k/v/o + gate/up/down + two
    RMSNorms, the final norm."""
    h, kv = c.hidden_size, c.hidden_size // c.num_heads * c.num_kv_heads
    layer = 2 * h * h + 2 * h * kv + 3 * h * c.intermediate_size + 2 * h
    return c.vocab_size * c.hidden_size + c.num_layers * layer + c.hidden_size


def test_presets_sizes() -> None:
    tok = PromptTokenizer.load()
    small = build_llm(PRESETS["small"], tok)
    assert count_parameters(small) == _llama_parameters(PRESETS["small"])
    assert count_parameters(build_llm(TINY_LLM, tok)) == _llama_parameters(TINY_LLM)
    assert 95e6 < _llama_parameters(PRESETS["llama-100m"]) < 115e6  # ~100M (with LLaMA's 32k vocabulary)
    assert 1.0e9 < _llama_parameters(PRESETS["llama-1b"]) < 1.2e9
    assert backbone(small).config._attn_implementation == "sdpa"
    with pytest.raises(Exception, match="vocab"):
        build_llm(LLMConfig(vocab_size=100), tok)
