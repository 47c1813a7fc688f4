"""The own MiniLM sentence encoder and WordPiece tokenizer against transformers' BERT, built from
the same packaged files (model/language/minilm.py)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from model.language.minilm import (
    MAX_TOKENS,
    WEIGHTS_FILE,
    SentenceEncoder,
    WordPieceTokenizer,
    basic_tokens,
    package_dir,
)
from tests.hf_folders import needs_transformers

SENTENCES = [
    "the nearest car",
    "The SECOND pedestrian from the left!",
    "a bike-rider next to the bus, isn't it?",
    "Café crème — naïve façade",  # accents are stripped
    "night_stand; nightstand, night-stand",
    "$100 @ 3:45pm (approx.) ~ 50% off #1",
    "汽车 in 東京",  # CJK characters become words of their own
    "\tcontrol\x00chars\u200b and\ufffd tabs\n",
    "supercalifragilisticexpialidocious antidisestablishmentarianism",
    "x" * 120,  # longer than WordPiece's 100-character limit: [UNK]
    "",
    "1st 2nd 3rd 4th twentieth",
    "the white SUV parked behind the lorry, furthest to the right",
]


@pytest.fixture(scope="module")
def encoder() -> SentenceEncoder:
    return SentenceEncoder.load()


@pytest.fixture(scope="module")
def hf_files() -> Path:
    """The package's model folder as transformers reads it (config, weights, vocabulary)."""
    return package_dir() / "model"


@needs_transformers
def test_token_ids_match_transformers_bert_tokenizer(encoder: SentenceEncoder, hf_files) -> None:  # type: ignore[no-untyped-def]
    from transformers import BertTokenizer

    reference = BertTokenizer(str(hf_files / "vocab.txt"), do_lower_case=True)
    for text in SENTENCES:
        expected = reference(text, truncation=True, max_length=MAX_TOKENS)["input_ids"]
        assert encoder.tokenizer.encode(text) == expected, text


@needs_transformers
def test_long_text_is_truncated_like_transformers(encoder: SentenceEncoder, hf_files) -> None:  # type: ignore[no-untyped-def]
    from transformers import BertTokenizer

    reference = BertTokenizer(str(hf_files / "vocab.txt"), do_lower_case=True)
    text = " ".join(["the car on the left"] * 80)  # 400 words
    ids = encoder.tokenizer.encode(text)
    assert len(ids) == MAX_TOKENS
    assert ids == reference(text, truncation=True, max_length=MAX_TOKENS)["input_ids"]


@needs_transformers
def test_embeddings_match_transformers_bert_mean_pooled(encoder: SentenceEncoder, hf_files) -> None:  # type: ignore[no-untyped-def]
    from transformers import BertModel

    reference = BertModel.from_pretrained(str(hf_files), local_files_only=True).eval()
    texts = [t for t in SENTENCES if t]
    ids, mask = encoder.tokenizer.batch(texts)
    with torch.inference_mode():
        tokens = reference(input_ids=ids, attention_mask=mask.long()).last_hidden_state
    weight = mask[..., None].float()
    expected = torch.nn.functional.normalize((tokens * weight).sum(1) / weight.sum(1), dim=-1)
    ours = encoder.encode(texts)
    assert ours.dtype == np.float32 and ours.shape == (len(texts), 384)
    np.testing.assert_allclose(ours, expected.numpy(), atol=1e-4)


def test_rows_are_unit_and_batching_does_not_change_them(encoder: SentenceEncoder) -> None:
    texts = ["car", "a very long sentence about a red car parked far away on the left", "lamp"]
    together = encoder.encode(texts)
    alone = np.concatenate([encoder.encode([t]) for t in texts])
    np.testing.assert_allclose(np.linalg.norm(together, axis=1), 1.0, atol=1e-5)
    np.testing.assert_allclose(together, alone, atol=1e-5)  # padding is masked out


def test_similar_words_are_nearer_than_unrelated_ones(encoder: SentenceEncoder) -> None:
    car, automobile, banana = encoder.encode(["car", "automobile", "banana"])
    assert car @ automobile > car @ banana + 0.2


def test_no_texts_and_bad_input(encoder: SentenceEncoder) -> None:
    assert encoder.encode([]).shape == (0, 384)
    with pytest.raises(TypeError, match="sequence of texts"):
        encoder.encode("a car")  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="must be a str"):
        encoder.encode([3])  # type: ignore[list-item]


def test_load_is_cached_per_process() -> None:
    assert SentenceEncoder.load() is SentenceEncoder.load()


def test_importing_loads_no_weights() -> None:
    code = "import model.language.minilm as m; assert m._LOADED is None"
    subprocess.run([sys.executable, "-c", code], check=True, cwd=Path(__file__).parents[3])


def test_weights_with_another_digest_are_refused(tmp_path: Path) -> None:
    (tmp_path / "model").mkdir()
    (tmp_path / WEIGHTS_FILE).write_bytes(b"not the packaged weights")
    with pytest.raises(ValueError, match="SHA-256"):
        SentenceEncoder.load(tmp_path)


def test_missing_files_are_named(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match=r"model\.safetensors"):
        SentenceEncoder.load(tmp_path)


def test_basic_tokens_and_word_pieces() -> None:
    assert basic_tokens("Hello,World! naïve") == ["hello", ",", "world", "!", "naive"]
    tokenizer = WordPieceTokenizer(["[PAD]", "[UNK]", "[CLS]", "[SEP]", "un", "##aff", "##able"])
    assert tokenizer.word_pieces("unaffable") == [4, 5, 6]
    assert tokenizer.word_pieces("unknown") == [1]  # no piece for "known": the whole word
    with pytest.raises(ValueError, match=r"\[CLS\]"):
        WordPieceTokenizer(["[PAD]", "[UNK]"])
