"""A local Hugging Face checkpoint (saved here to tmp_path, never downloaded): half precision, the
scene markers added to its tokenizer, LoRA on q/k/v/o/gate/up/down, only the LoRA weights train."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from diffplan.errors import CheckpointError, DataError
from diffplan.features.batch import collate
from diffplan.model.semantics.alignment import AlignmentHeads, alignment_step, parameter_groups
from diffplan.model.semantics.encoder import SemanticEncoder, scene_config, training_instructions
from diffplan.model.semantics.llm import LORA_TARGETS, backbone, count_parameters, llm_preset, load_pretrained
from diffplan.model.semantics.run import EncoderSpec, load_run, save_run
from tests.model.synthetic import random_features
from tests.semantics.conftest import FEATURES

HIDDEN, INTER, LAYERS = 32, 64, 2


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny LlamaForCausalLM and a tokenizer of its own (no scene markers), saved the way a
    downloaded LLaMA checkpoint directory looks."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import LlamaConfig, LlamaForCausalLM, PreTrainedTokenizerFast

    path = tmp_path_factory.mktemp("hf") / "tiny-llama"
    raw = Tokenizer(models.BPE(unk_token="<unk>"))
    raw.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    raw.decoder = decoders.ByteLevel()
    raw.train_from_iterator(["go straight in 12.5 meters. turn left.", "Scene: Route guidance: Summary:"] * 20,
                            trainers.BpeTrainer(vocab_size=400, special_tokens=["<unk>", "<s>", "</s>"],
                                                initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
                                                show_progress=False))
    tok = PreTrainedTokenizerFast(tokenizer_object=raw, bos_token="<s>", eos_token="</s>", unk_token="<unk>")
    tok.save_pretrained(str(path))
    torch.manual_seed(0)
    cfg = LlamaConfig(vocab_size=len(tok), hidden_size=HIDDEN, intermediate_size=INTER, num_hidden_layers=LAYERS,
                      num_attention_heads=2, num_key_value_heads=2, max_position_embeddings=512,
                      bos_token_id=tok.bos_token_id, eos_token_id=tok.eos_token_id)
    LlamaForCausalLM(cfg).save_pretrained(str(path))
    return path


def test_load_in_half_precision_with_lora_only_trainable(checkpoint: Path) -> None:
    os.environ.pop("HF_HUB_OFFLINE", None)
    llm, tok = load_pretrained(checkpoint)
    assert os.environ["HF_HUB_OFFLINE"] == "1"
    base_vocab = json.loads((checkpoint / "config.json").read_text())["vocab_size"]
    assert tok.vocab_size == base_vocab + 2 and tok.map_close_id == tok.map_open_id + 1
    assert tok.encode("Scene: <map></map>").count(tok.map_open_id) == 1
    stack = backbone(llm)
    assert stack.get_input_embeddings().weight.shape[0] == base_vocab + 2
    trainable = {n for n, p in llm.named_parameters() if p.requires_grad}
    assert trainable and all("lora_" in n for n in trainable)
    assert {n.split(".lora_")[0].rsplit(".", 1)[-1] for n in trainable} == set(LORA_TARGETS)
    # r (in + out) per adapted projection: q, k, v, o are 32 -> 32; gate, up 32 -> 64; down 64 -> 32
    per_layer = 8 * (4 * (HIDDEN + HIDDEN) + 3 * (HIDDEN + INTER))
    assert count_parameters(llm, trainable_only=True) == LAYERS * per_layer
    frozen = [p for n, p in llm.named_parameters() if "lora_" not in n]
    assert all(p.dtype == torch.float16 for p in frozen)
    peft: Any = llm
    cfg = peft.peft_config["default"]
    assert (cfg.r, cfg.lora_alpha, cfg.lora_dropout) == (8, 32, 0.05)


def test_a_training_step_changes_only_the_lora_weights_of_the_llm(checkpoint: Path) -> None:
    llm, tok = load_pretrained(checkpoint)
    torch.manual_seed(0)
    enc, heads = SemanticEncoder(llm, tok, scene_config(FEATURES)), AlignmentHeads()
    before = {n: p.detach().clone() for n, p in enc.llm.named_parameters()}
    opt = torch.optim.AdamW(parameter_groups(torch.nn.ModuleList([enc, heads]), 0.0), lr=1e-2)
    batch = collate([random_features(np.random.default_rng(k), FEATURES) for k in range(4)])
    for _ in range(2):
        terms, _, _ = alignment_step(enc, heads, batch)
        opt.zero_grad()
        terms["total"].backward()
        opt.step()
    assert bool(torch.isfinite(terms["total"]))
    for n, p in enc.llm.named_parameters():
        changed = not torch.equal(before[n], p.detach())
        assert changed == ("lora_B" in n or "lora_A" in n), n
    out = enc.eval()(batch, training_instructions(batch))
    assert out.f_sem.dtype == torch.float32 and out.feature.shape == (4, 128)


def test_a_pretrained_run_stores_only_lora_weights_and_reloads(checkpoint: Path, tmp_path: Path) -> None:
    llm, tok = load_pretrained(checkpoint)
    torch.manual_seed(1)
    enc = SemanticEncoder(llm, tok, scene_config(FEATURES))
    for n, p in enc.llm.named_parameters():
        if "lora_B" in n:
            p.data.normal_()  # as if trained: LoRA B starts at zero
    spec = EncoderSpec(llm=llm_preset("small"), scene=scene_config(FEATURES), preset="pretrained",
                       pretrained=str(checkpoint))
    save_run(tmp_path / "run", enc, AlignmentHeads(), spec, {})
    from safetensors.torch import load_file

    stored = load_file(str(tmp_path / "run" / "semantic.safetensors"))
    llm_keys = [k for k in stored if k.startswith("encoder.llm.")]
    assert llm_keys and all("lora_" in k for k in llm_keys)
    assert not (tmp_path / "run" / "tokenizer.json").exists()  # the checkpoint's own tokenizer
    batch = collate([random_features(np.random.default_rng(7), FEATURES) for _ in range(2)])
    ins = training_instructions(batch)
    loaded = load_run(tmp_path / "run")
    torch.testing.assert_close(loaded.encoder.features(batch, ins), enc.eval().features(batch, ins))
    (checkpoint / "extra.bin").write_bytes(b"x")  # the base checkpoint changed since training
    try:
        with pytest.raises(CheckpointError, match="changed since training"):
            load_run(tmp_path / "run")
    finally:
        (checkpoint / "extra.bin").unlink()


def test_bad_checkpoint_directories(checkpoint: Path, tmp_path: Path) -> None:
    with pytest.raises(DataError, match="not a local Hugging Face checkpoint"):
        load_pretrained(tmp_path / "nowhere")
    other = tmp_path / "gpt"
    other.mkdir()
    cfg = json.loads((checkpoint / "config.json").read_text())
    (other / "config.json").write_text(json.dumps({**cfg, "model_type": "gpt2", "architectures": ["GPT2LMHeadModel"]}))
    with pytest.raises(DataError, match="LLaMA-architecture"):
        load_pretrained(other)


def test_alignment_on_a_local_checkpoint_end_to_end(checkpoint: Path, sumo_cache: Path, tmp_path: Path) -> None:
    """``diffplan llm train --llm PATH``: LoRA on the checkpoint, the run records its sizes and reloads."""
    from diffplan.model.semantics.alignment import AlignConfig, train_alignment

    result = train_alignment(sumo_cache, tmp_path / "run", pretrained=str(checkpoint),
                             cfg=AlignConfig(epochs=1, batch_size=8, max_steps=2))
    assert result.steps == 2
    record = json.loads((tmp_path / "run" / "config.json").read_text())
    assert record["model"]["pretrained"] == str(checkpoint) and record["model"]["dtype"] == "float16"
    assert record["model"]["llm"]["hidden_size"] == HIDDEN and record["model"]["llm"]["num_layers"] == LAYERS
    loaded = load_run(tmp_path / "run")
    trainable_llm = LAYERS * 8 * (4 * (HIDDEN + HIDDEN) + 3 * (HIDDEN + INTER))
    others = result.trainable - trainable_llm
    assert 0 < others < result.parameters  # the scene encoder, projection, adapter and heads also train
    assert result.parameters - result.trainable == count_parameters(loaded.encoder.llm) - trainable_llm
