"""The language model: a LLaMA-architecture causal LM from Hugging Face ``transformers``.

Two ways to get one, both offline (no hub access anywhere: ``HF_HUB_OFFLINE=1`` and
``local_files_only=True``):

- ``build_llm(LLMConfig)``: random weights from a config. Presets: ``small`` (the default; trains
  on two CPU cores, all its weights are trained: LoRA on random weights would learn nothing) and
  ``llama-100m`` (~110M parameters with LLaMA's 32k vocabulary, for timing). Both use the project's
  tokenizer.
- ``load_pretrained(path)``: a LOCAL Hugging Face checkpoint directory (e.g. a LLaMA-series model,
  or the converted copy of a registered one such as SmolLM2-135M-Instruct, ``pretrained``) in the
  given precision, with its own tokenizer (and chat template) extended by ``<map>`` / ``</map>``
  and adapted with LoRA through ``peft`` (AsyncDriver: r = 8, α = 32, dropout 0.05 on
  q/k/v/o/gate/up/down by default); only the LoRA weights train.

Attention is SDPA. The semantic encoder calls the decoder stack (``backbone``) and never the LM
head: only hidden states are needed.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import torch
from torch import nn

from diffplan.errors import DataError
from diffplan.model.semantics.prompt import MAP_CLOSE, MAP_OPEN
from diffplan.model.semantics.tokenizer import PromptTokenizer

LORA_TARGETS = ("q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj")


@dataclass(frozen=True)
class LLMConfig:
    hidden_size: int = 256
    intermediate_size: int = 688
    num_layers: int = 4
    num_heads: int = 4
    num_kv_heads: int = 4
    vocab_size: int = 1024  # >= the tokenizer's vocabulary
    max_positions: int = 512
    rope_theta: float = 10000.0
    rms_norm_eps: float = 1e-6

    def __post_init__(self) -> None:
        ok = {"hidden_size": self.hidden_size > 0 and self.hidden_size % self.num_heads == 0,
              "num_heads": self.num_heads > 0, "num_kv_heads": self.num_kv_heads > 0 and
              self.num_heads % self.num_kv_heads == 0, "num_layers": self.num_layers >= 1,
              "intermediate_size": self.intermediate_size > 0, "vocab_size": self.vocab_size > 0,
              "max_positions": self.max_positions > 0}
        for name, good in ok.items():
            if not good:
                raise DataError("LLMConfig", name, getattr(self, name), "out of range (hidden_size must be a "
                                "multiple of num_heads, num_heads of num_kv_heads)")

    def to_llama(self) -> Any:
        from transformers import LlamaConfig

        config = LlamaConfig(vocab_size=self.vocab_size, hidden_size=self.hidden_size,
                             intermediate_size=self.intermediate_size, num_hidden_layers=self.num_layers,
                             num_attention_heads=self.num_heads, num_key_value_heads=self.num_kv_heads,
                             max_position_embeddings=self.max_positions, rms_norm_eps=self.rms_norm_eps,
                             rope_parameters={"rope_type": "default", "rope_theta": self.rope_theta},
                             tie_word_embeddings=True, use_cache=False, pad_token_id=0, bos_token_id=1,
                             eos_token_id=2)
        config._attn_implementation = "sdpa"
        return config

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @staticmethod
    def from_dict(data: dict[str, Any], source: str = "llm config") -> LLMConfig:
        known = {f.name: f for f in fields(LLMConfig)}
        for key, value in data.items():
            if key not in known:
                raise DataError(source, key, value, f"unknown LLM setting; known: {', '.join(sorted(known))}")
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise DataError(source, key, value, "must be a number")
        kwargs: dict[str, Any] = {k: (float(v) if str(known[k].type) == "float" else int(v)) for k, v in data.items()}
        return LLMConfig(**kwargs)


PRESETS: dict[str, LLMConfig] = {
    "small": LLMConfig(),
    # ~110M parameters (tied embeddings over LLaMA's 32k vocabulary), a GPT-2-small-sized LLaMA
    "llama-100m": LLMConfig(hidden_size=768, intermediate_size=2048, num_layers=12, num_heads=12, num_kv_heads=12,
                            vocab_size=32000, max_positions=1024),
    # a TinyLlama-1.1B-shaped config for GPU timing
    "llama-1b": LLMConfig(hidden_size=2048, intermediate_size=5632, num_layers=22, num_heads=32, num_kv_heads=4,
                          vocab_size=32000, max_positions=2048),
}


def llm_preset(name: str) -> LLMConfig:
    if name not in PRESETS:
        raise DataError("--preset", "preset", name, f"unknown LLM preset; known: {', '.join(PRESETS)}")
    return PRESETS[name]


def _offline() -> None:
    os.environ["HF_HUB_OFFLINE"] = "1"
    os.environ["TRANSFORMERS_OFFLINE"] = "1"


def build_llm(cfg: LLMConfig, tokenizer: PromptTokenizer | None = None) -> nn.Module:
    """A randomly initialised ``LlamaForCausalLM`` (float32, SDPA attention, all weights trainable)."""
    _offline()
    from transformers import LlamaForCausalLM

    if tokenizer is not None and tokenizer.vocab_size > cfg.vocab_size:
        raise DataError("LLMConfig", "vocab_size", cfg.vocab_size,
                        f"smaller than the tokenizer's vocabulary ({tokenizer.vocab_size})")
    model: nn.Module = LlamaForCausalLM(cfg.to_llama())
    return model


@dataclass(frozen=True)
class LoRASettings:
    """peft LoRA as in AsyncDriver."""

    r: int = 8
    alpha: int = 32
    dropout: float = 0.05
    targets: tuple[str, ...] = LORA_TARGETS


def default_lora(pretrained: str | None) -> LoRASettings:
    """LoRA for a pretrained base: a registered model's own targets, else AsyncDriver's seven."""
    from diffplan.model.semantics.pretrained import REGISTRY

    entry = REGISTRY.get(pretrained) if pretrained is not None else None
    return LoRASettings(targets=entry.lora_targets) if entry is not None else LoRASettings()


_DTYPES = {"float16": torch.float16, "bfloat16": torch.bfloat16, "float32": torch.float32}


def parse_dtype(name: str) -> torch.dtype:
    if name not in _DTYPES:
        raise DataError("--llm-dtype", "dtype", name, f"use one of {', '.join(_DTYPES)}")
    return _DTYPES[name]


def checkpoint_identity(path: Path) -> dict[str, Any]:
    """What identifies a local checkpoint: its path, config and the names and sizes of its files."""
    files = sorted(p for p in path.iterdir() if p.is_file())
    return {"path": str(path.resolve()), "config": json.loads((path / "config.json").read_text()),
            "files": [[p.name, p.stat().st_size] for p in files]}


def load_pretrained(path: Path | str, dtype: torch.dtype = torch.float16,
                    lora: LoRASettings = LoRASettings()) -> tuple[nn.Module, PromptTokenizer]:
    """A local Hugging Face LLaMA checkpoint in ``dtype`` with LoRA adapters (only they train) and
    its tokenizer extended by the scene markers (their embedding rows built from the base
    tokenizer's pieces of each marker)."""
    _offline()
    from peft import LoraConfig, get_peft_model
    from transformers import AutoConfig, AutoTokenizer, LlamaForCausalLM
    from transformers.utils import logging as hf_logging

    hf_logging.disable_progress_bar()  # a local file read needs no per-tensor progress bar
    p = Path(path)
    if not (p / "config.json").is_file():
        raise DataError(p, "config.json", str(p), "not a local Hugging Face checkpoint directory "
                        "(no config.json); the hub is never contacted")
    config = AutoConfig.from_pretrained(str(p), local_files_only=True)
    if getattr(config, "model_type", None) != "llama":
        raise DataError(p / "config.json", "model_type", getattr(config, "model_type", None),
                        "only LLaMA-architecture checkpoints are supported")
    try:
        tok = AutoTokenizer.from_pretrained(str(p), local_files_only=True)
    except (OSError, ValueError) as exc:
        raise DataError(p, "tokenizer", str(p), f"the checkpoint has no usable tokenizer ({exc})") from exc
    model = LlamaForCausalLM.from_pretrained(str(p), dtype=dtype, local_files_only=True, attn_implementation="sdpa")
    missing = [t for t in (MAP_OPEN, MAP_CLOSE) if t not in tok.get_vocab()]
    if missing:
        # each new marker's embedding: the mean of the rows of the pieces the base tokenizer cut
        # it into ("<", "map", ">"), so the two differ and a reload rebuilds them exactly
        pieces = {t: tok(t, add_special_tokens=False)["input_ids"] for t in missing}
        tok.add_special_tokens({"additional_special_tokens": missing})
        model.resize_token_embeddings(len(tok), mean_resizing=False)
        table: Any = model.get_input_embeddings().weight
        with torch.no_grad():
            for t, ids in pieces.items():
                table[tok.convert_tokens_to_ids(t)] = table[ids].float().mean(0).to(table.dtype)
    peft_cfg = LoraConfig(r=lora.r, lora_alpha=lora.alpha, lora_dropout=lora.dropout,
                          target_modules=list(lora.targets), bias="none")
    peft_model: nn.Module = get_peft_model(model, peft_cfg)
    return peft_model, PromptTokenizer.from_hf(tok, str(p))


def backbone(llm: nn.Module) -> Any:
    """The decoder stack (``LlamaModel``) of a ``LlamaForCausalLM``, peft-wrapped or not (LoRA
    layers are injected in place, so the stack runs them)."""
    inner: Any = llm
    if hasattr(inner, "get_base_model"):
        inner = inner.get_base_model()
    stack = getattr(inner, "model", None)
    if not isinstance(stack, nn.Module):
        raise TypeError(f"{type(llm).__name__} has no decoder stack (.model)")
    return stack


def config_of(llm: nn.Module) -> LLMConfig:
    """The sizes of a built or loaded LLaMA (what a run records for a local checkpoint)."""
    c = backbone(llm).config
    rope = getattr(c, "rope_parameters", None) or {}
    return LLMConfig(hidden_size=int(c.hidden_size), intermediate_size=int(c.intermediate_size),
                     num_layers=int(c.num_hidden_layers), num_heads=int(c.num_attention_heads),
                     num_kv_heads=int(c.num_key_value_heads or c.num_attention_heads), vocab_size=int(c.vocab_size),
                     max_positions=int(c.max_position_embeddings),
                     rope_theta=float(rope.get("rope_theta", 10000.0)), rms_norm_eps=float(c.rms_norm_eps))


def hidden_size(llm: nn.Module) -> int:
    return int(backbone(llm).config.hidden_size)


def llm_dtype(llm: nn.Module) -> torch.dtype:
    return next(backbone(llm).parameters()).dtype


def count_parameters(module: nn.Module, trainable_only: bool = False) -> int:
    seen: set[int] = set()
    total = 0
    for p in module.parameters():
        if (trainable_only and not p.requires_grad) or id(p) in seen:
            continue
        seen.add(id(p))
        total += p.numel()
    return total
