"""The project tokenizer: the shipped asset is the regenerated one, round trips, special tokens."""

from __future__ import annotations

from pathlib import Path

import pytest

from diffplan.errors import DataError
from diffplan.model.semantics import tokenizer as tk
from diffplan.model.semantics.prompt import Maneuver, PromptConfig, instruction_text


def test_shipped_asset_equals_a_fresh_deterministic_build(tmp_path: Path) -> None:
    shipped = tk.asset_path().read_text()
    assert tk.build_asset_text() == shipped
    assert tk.main(["--check"]) == 0
    assert tk.main(["-o", str(tmp_path / "t.json")]) == 0 and (tmp_path / "t.json").read_text() == shipped
    (tmp_path / "t.json").write_text(shipped.replace('"turn"', '"tunr"'))
    assert tk.main(["--check", "-o", str(tmp_path / "t.json")]) == 1


def test_special_tokens_have_fixed_ids_and_stay_whole() -> None:
    tok = tk.PromptTokenizer.load()
    assert (tok.pad_id, tok.bos_id, tok.eos_id, tok.map_open_id, tok.map_close_id) == (0, 1, 2, 3, 4)
    assert tok.vocab_size <= tk.VOCAB_SIZE
    ids = tok.encode("Scene: <map></map>\nRoute")
    assert ids.count(3) == 1 and ids.count(4) == 1 and ids.index(4) == ids.index(3) + 1
    assert tok.encode("<map>") == [3] and tok.encode("</map>") == [4]
    # the literal text of a special token inside a word is still that token, not bytes
    assert 3 in tok.encode("x<map>y")


@pytest.mark.parametrize("text", [
    "go straight in 12.3 meters. turn left in 7.0 meters. stop.",
    PromptConfig().split("turn right in 150.0 meters.")[0],
    "A custom prompt, unseen words: Kreuzung, Ampel grün, 42 m/s^2 and tabs\tand\nnewlines.",
])
def test_round_trip(text: str) -> None:
    tok = tk.PromptTokenizer.load()
    ids = tok.encode(text)
    assert tok.decode(ids) == text
    assert all(0 <= i < tok.vocab_size for i in ids)


def test_text_is_nfkc_normalised() -> None:
    tok = tk.PromptTokenizer.load()
    assert tok.decode(tok.encode("4 m/s²")) == "4 m/s2"


def test_pipeline_sentences_are_short_and_known_words_are_single_tokens() -> None:
    tok = tk.PromptTokenizer.load()
    sentence = instruction_text([Maneuver("go straight", 23.4), Maneuver("turn left", 9.0)])
    ids = tok.encode(sentence)
    assert len(ids) <= 2 * len(sentence.split())  # words and numbers, not bytes
    assert [tok.decode([i]) for i in tok.encode(" straight")] == [" straight"]


def test_bad_tokenizer_files_are_refused(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="no such tokenizer file"):
        tk.PromptTokenizer.load(tmp_path / "missing.json")
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(DataError, match="not a tokenizers JSON"):
        tk.PromptTokenizer.load(tmp_path / "bad.json")
    plain = tk.train_tokenizer(iter(["only words here", "and more words"]), vocab_size=300)
    text = plain.to_str().replace('"<map>"', '"<mop>"')
    (tmp_path / "nomap.json").write_text(text)
    with pytest.raises(DataError, match="special token"):
        tk.PromptTokenizer.load(tmp_path / "nomap.json")
