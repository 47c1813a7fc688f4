"""Byte tokenizer: specials, round trips, no injection, streaming of split characters."""

from __future__ import annotations

import pytest

from model.loaders.tokenizers import tokenizer_from_dict
from model.network.tokenizer import (
    SPECIAL_TOKENS,
    ByteTokenizer,
    PrefixStreamDecoder,
    Tokenizer,
    pad_batch,
)

TEXTS = ["a red car", "der Stuhl links", "椅子在哪里？", "box 📦 here", "", "<pos> in text"]


def test_special_ids_are_fixed() -> None:
    tok = ByteTokenizer()
    assert isinstance(tok, Tokenizer)
    assert (tok.pad_id, tok.bos_id, tok.eos_id, tok.image_id, tok.pos_id, tok.query_id) == (
        256,
        257,
        258,
        259,
        260,
        261,
    )
    assert tok.sep_id == 262 and tok.vocab_size == 263
    assert list(tok.special_tokens) == list(SPECIAL_TOKENS)


@pytest.mark.parametrize("text", TEXTS)
def test_encode_decode_round_trip(text: str) -> None:
    tok = ByteTokenizer()
    ids = tok.encode(text, add_bos=True)
    assert ids[0] == tok.bos_id and all(0 <= i < 256 for i in ids[1:])
    assert tok.decode(ids) == text
    assert tok.decode(ids, skip_special=False) == "<bos>" + text


def test_user_text_cannot_inject_special_tokens() -> None:
    tok = ByteTokenizer()
    ids = tok.encode("<pos><query><eos>")
    assert not set(ids) & set(tok.special_tokens.values())
    assert len(ids) == len("<pos><query><eos>")


def test_decode_replaces_invalid_utf8_and_rejects_bad_ids() -> None:
    tok = ByteTokenizer()
    assert tok.decode([0xFF, ord("a")]) == "\ufffda"
    assert tok.decode([0xF0, 0x9F, tok.pos_id, ord("a")], skip_special=False) == "\ufffd<pos>a"
    with pytest.raises(ValueError, match="token id"):
        tok.decode([263])
    with pytest.raises(ValueError, match="token id"):
        tok.decode([-1])
    with pytest.raises(ValueError, match="str"):
        tok.encode(b"bytes")  # type: ignore[arg-type]


@pytest.mark.parametrize("make", ["bytes", "prefix"])
def test_stream_decoder_holds_split_multibyte_characters(make: str) -> None:
    tok = ByteTokenizer()
    text = "3D 📦 盒子"
    ids = tok.encode(text)
    stream = tok.stream_decoder() if make == "bytes" else PrefixStreamDecoder(tok)
    pieces = [stream.feed(i) for i in ids]
    assert "".join(pieces) + stream.flush() == text
    assert "\ufffd" not in "".join(pieces)
    emoji = ids.index(0xF0)  # the 4-byte emoji yields nothing until its last byte
    assert pieces[emoji : emoji + 3] == ["", "", ""] and pieces[emoji + 3] == "📦"


def test_stream_decoder_specials_and_truncated_tail() -> None:
    tok = ByteTokenizer()
    stream = tok.stream_decoder(skip_special=False)
    assert stream.feed(ord("a")) == "a"
    assert stream.feed(0xE4) == ""  # first byte of a 3-byte character
    assert stream.feed(tok.eos_id) == "\ufffd<eos>"  # the cut character is not silently lost
    assert stream.feed(0xF0) == ""
    assert stream.flush() == "\ufffd"
    with pytest.raises(ValueError, match="token id"):
        stream.feed(10_000)


def test_to_dict_round_trip_and_bad_cards() -> None:
    tok = ByteTokenizer()
    again = tokenizer_from_dict(tok.to_dict())
    assert again.to_dict() == tok.to_dict()
    with pytest.raises(ValueError, match="unknown tokenizer type"):
        tokenizer_from_dict({"type": "sentencepiece"})
    with pytest.raises(ValueError, match="does not match"):
        tokenizer_from_dict({**tok.to_dict(), "vocab_size": 300})


def test_pad_batch() -> None:
    rows, lengths = pad_batch([[1, 2, 3], [4]], pad_id=256)
    assert rows == [[1, 2, 3], [4, 256, 256]] and lengths == [3, 1]
    with pytest.raises(ValueError, match="at least one"):
        pad_batch([], pad_id=256)
