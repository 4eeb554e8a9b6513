"""The project's own BPE tokenizer for the LLM input, and a wrapper shared with local checkpoints.

The shipped asset ``diffplan/assets/tokenizer.json`` is a byte-level BPE (``tokenizers``) trained on
the sentences the pipeline emits: the default system prompt and template, and navigation
instructions over every command and a spread of distances (``corpus``). Byte-level means any text
still encodes (a custom system prompt just takes more tokens). Special tokens: ``<pad>`` 0,
``<bos>`` 1, ``<eos>`` 2, ``<map>`` 3, ``</map>`` 4 (the scene span; never split).

Regenerate it (deterministic; a test checks the shipped file matches)::

    python -m diffplan.model.semantics.tokenizer            # rewrite the asset
    python -m diffplan.model.semantics.tokenizer --check    # exit 1 if it differs

A local Hugging Face checkpoint (``llm.load_pretrained``) brings its own tokenizer; ``PromptTokenizer``
gives both the same interface.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import sys
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from diffplan.errors import DataError
from diffplan.model.semantics.prompt import (
    COMMANDS,
    DEFAULT_SYSTEM_PROMPT,
    MAP_CLOSE,
    MAP_OPEN,
    Maneuver,
    PromptConfig,
    instruction_text,
)

PAD, BOS, EOS = "<pad>", "<bos>", "<eos>"
SPECIAL_TOKENS = (PAD, BOS, EOS, MAP_OPEN, MAP_CLOSE)
VOCAB_SIZE = 1024  #: target size of the BPE vocabulary (the corpus is small; fewer may be learned)
CORPUS_SEED = 0
CORPUS_INSTRUCTIONS = 4000


_NAVIGATION = "\x00navigation\x00"  # stands for the instruction while a prompt is framed


@dataclass(frozen=True)
class PromptFrame:
    """A prompt's text around the scene tokens: ``prefix`` ends with ``<map>``, ``suffix`` starts
    with ``</map>`` and holds the navigation instruction's place; ``bos`` / ``eos``: whether the
    ids get the tokenizer's ``<bos>`` in front and ``<eos>`` at the end."""

    prefix: str
    suffix: str
    bos: bool
    eos: bool

    def suffix_text(self, instruction: str) -> str:
        return self.suffix.replace(_NAVIGATION, instruction)


def asset_path() -> Path:
    return Path(str(resources.files("diffplan") / "assets" / "tokenizer.json"))


def corpus(seed: int = CORPUS_SEED, count: int = CORPUS_INSTRUCTIONS) -> Iterator[str]:
    """The training sentences: the default prompt around instructions of 1-4 maneuvers with
    distances 0.1-150 m (always the same list for the same arguments)."""
    rng = np.random.default_rng(seed)
    prompt = PromptConfig()
    yield DEFAULT_SYSTEM_PROMPT
    for command in COMMANDS:
        for d in np.arange(0.0, 150.0, 0.7):
            yield Maneuver(command, float(d)).phrase()
    for _ in range(count):
        n = int(rng.integers(1, 5))
        items = [Maneuver(COMMANDS[int(rng.integers(len(COMMANDS)))], float(rng.uniform(0.1, 150.0)))
                 for _ in range(n)]
        before, after = prompt.split(instruction_text(items))
        yield before + after


def train_tokenizer(texts: Iterator[str], vocab_size: int = VOCAB_SIZE) -> Any:
    """A byte-level BPE ``tokenizers.Tokenizer`` with SPECIAL_TOKENS at ids 0-4."""
    from tokenizers import Tokenizer, decoders, models, normalizers, pre_tokenizers, trainers

    tok = Tokenizer(models.BPE())
    tok.normalizer = normalizers.NFKC()
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(vocab_size=vocab_size, special_tokens=list(SPECIAL_TOKENS), show_progress=False,
                                  initial_alphabet=pre_tokenizers.ByteLevel.alphabet())
    tok.train_from_iterator(list(texts), trainer=trainer)
    return tok


def build_asset_text() -> str:
    """The asset's JSON text, regenerated from ``corpus``."""
    text: str = train_tokenizer(corpus()).to_str(pretty=True)
    return text


def write_asset(path: Path | None = None) -> Path:
    path = path or asset_path()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / f".{path.name}.tmp-{uuid.uuid4().hex[:8]}"
    tmp.write_text(build_asset_text())
    os.replace(tmp, path)
    return path


def sha256_text(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()


@dataclass(frozen=True, eq=False)
class PromptTokenizer:
    """Text -> ids for the LLM, with the ids of the special tokens it needs.

    ``backend`` is a ``tokenizers.Tokenizer`` (the project's) or a Hugging Face tokenizer; ``json``
    is the serialised project tokenizer (None for a Hugging Face one). A tokenizer with a chat
    template frames the prompt with it (``frame``).
    """

    backend: Any
    pad_id: int
    bos_id: int
    eos_id: int
    map_open_id: int
    map_close_id: int
    vocab_size: int
    json: str | None = None
    chat_template: str | None = None  #: a Hugging Face tokenizer's chat template, if it has one

    @staticmethod
    def from_json(text: str, source: str = "tokenizer.json") -> PromptTokenizer:
        from tokenizers import Tokenizer

        try:
            tok = Tokenizer.from_str(text)
        except Exception as exc:  # tokenizers raises a bare Exception on bad JSON
            raise DataError(source, "tokenizer", None, f"not a tokenizers JSON file ({exc})") from exc
        ids: dict[str, int] = {}
        for name in SPECIAL_TOKENS:
            found = tok.token_to_id(name)
            if found is None:
                raise DataError(source, "special_tokens", name, "the tokenizer lacks this special token")
            ids[name] = int(found)
        return PromptTokenizer(backend=tok, pad_id=ids[PAD], bos_id=ids[BOS], eos_id=ids[EOS],
                               map_open_id=ids[MAP_OPEN], map_close_id=ids[MAP_CLOSE],
                               vocab_size=int(tok.get_vocab_size()), json=text)

    @staticmethod
    def load(path: Path | str | None = None) -> PromptTokenizer:
        """The shipped asset (default) or another tokenizers JSON file."""
        p = Path(path) if path is not None else asset_path()
        if not p.is_file():
            raise DataError(p, "tokenizer", str(p), "no such tokenizer file")
        return PromptTokenizer.from_json(p.read_text(), str(p))

    @staticmethod
    def from_hf(tok: Any, source: str = "checkpoint") -> PromptTokenizer:
        """A Hugging Face tokenizer that already holds ``<map>`` and ``</map>`` as special tokens."""
        ids = {name: tok.convert_tokens_to_ids(name) for name in (MAP_OPEN, MAP_CLOSE)}
        unk = getattr(tok, "unk_token_id", None)
        if any(i is None or (unk is not None and i == unk) for i in ids.values()):
            raise DataError(source, "special_tokens", [MAP_OPEN, MAP_CLOSE], "add them to the tokenizer first")
        bos, eos = tok.bos_token_id, tok.eos_token_id
        if eos is None:
            raise DataError(source, "eos_token", None, "the checkpoint's tokenizer has no end-of-sequence token")
        pad = tok.pad_token_id if tok.pad_token_id is not None else eos
        template = getattr(tok, "chat_template", None)
        return PromptTokenizer(backend=tok, pad_id=int(pad), bos_id=int(bos if bos is not None else eos),
                               eos_id=int(eos), map_open_id=int(ids[MAP_OPEN]), map_close_id=int(ids[MAP_CLOSE]),
                               vocab_size=len(tok), chat_template=template if isinstance(template, str) else None)

    def frame(self, prompt: PromptConfig) -> PromptFrame:
        """How a prompt becomes token ids around the scene span.

        Without a chat template (the project's tokenizer): ``<bos>`` + the template text + ``<eos>``;
        f_sem is the ``<eos>`` state. With one (an instruct model): the system prompt as the system
        message, the rest of the template as the user message, then the template's generation
        prompt (the assistant turn's header); f_sem is the state of its last token, where the model
        would start its answer."""
        if self.chat_template is None:
            before, after = prompt.split(_NAVIGATION)
            return PromptFrame(prefix=before, suffix=after, bos=True, eos=True)
        text = str(self.backend.apply_chat_template(prompt.chat_messages(_NAVIGATION), tokenize=False,
                                                    add_generation_prompt=True))
        span = MAP_OPEN + MAP_CLOSE
        if text.count(span) != 1 or text.count(_NAVIGATION) != 1 or text.index(_NAVIGATION) < text.index(span):
            raise DataError("chat_template", "template", self.chat_template[:80],
                            "does not keep the prompt's scene span and navigation in order")
        before, after = text.split(span)
        return PromptFrame(prefix=before + MAP_OPEN, suffix=MAP_CLOSE + after, bos=False, eos=False)

    def encode(self, text: str) -> list[int]:
        """Token ids of ``text`` without bos/eos (special tokens in the text stay single tokens)."""
        if self.json is not None:
            return list(self.backend.encode(text, add_special_tokens=False).ids)
        return list(self.backend(text, add_special_tokens=False)["input_ids"])

    def decode(self, ids: list[int]) -> str:
        return str(self.backend.decode(ids, skip_special_tokens=False))

    def digest(self) -> str:
        """sha256 of the serialised tokenizer (and of a Hugging Face one's chat template)."""
        if self.json is not None:
            return sha256_text(self.json)
        fast = getattr(self.backend, "backend_tokenizer", None)
        text = fast.to_str() if fast is not None else str(getattr(self.backend, "name_or_path", ""))
        return sha256_text(text + "\0" + (self.chat_template or ""))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="Regenerate the shipped tokenizer asset deterministically.")
    ap.add_argument("--check", action="store_true", help="only compare; exit 1 when the asset differs")
    ap.add_argument("-o", "--output", type=Path, default=None, help="write here instead of the package asset")
    args = ap.parse_args(argv)
    target = args.output or asset_path()
    if args.check:
        same = target.is_file() and target.read_text() == build_asset_text()
        print(f"{target}: {'up to date' if same else 'differs from the regenerated tokenizer'}")
        return 0 if same else 1
    path = write_asset(target)
    print(f"wrote {path} ({PromptTokenizer.load(path).vocab_size} tokens)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
