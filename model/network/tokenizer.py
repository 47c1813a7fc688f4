"""Byte-level tokenizer with LLMI3D's special tokens (DESIGN section 2.2 and 2.4).

Ids 0..255 are the UTF-8 bytes of the text, so any string round-trips and nothing is ever out of
vocabulary. The special tokens follow, in this order:

    <pad>=256  <bos>=257  <eos>=258  <image>=259  <pos>=260  <query>=261  <sep>=262

`<image>` marks the slots that the SECBA image tokens fill, `<pos>` is what the LLM emits before
the box, and `<query>` is the slot of the learnable 3D Query embedding (section 2.2). Special
tokens are never parsed out of user text: `encode("<pos>")` gives the five bytes, so a caption
cannot inject a control token. Programs place specials by id (`tokenizer.pos_id`).

`Tokenizer` is the protocol the rest of the model codes against; `ByteTokenizer` fills it here and
`model.loaders.hf_tokenizer.HFTokenizerAdapter` fills it for a Hugging Face tokenizer.
"""

from __future__ import annotations

import codecs
from collections.abc import Iterable, Sequence
from typing import Any, Protocol, runtime_checkable

# Order fixes the ids: 256 + index.
SPECIAL_TOKENS: tuple[str, ...] = (
    "<pad>",
    "<bos>",
    "<eos>",
    "<image>",
    "<pos>",
    "<query>",
    "<sep>",
)
NUM_BYTES = 256


class StreamDecoderLike(Protocol):
    """Incremental detokenizer: feed one id at a time, get back the newly completed text."""

    def feed(self, token_id: int) -> str: ...

    def flush(self) -> str: ...


@runtime_checkable
class Tokenizer(Protocol):
    """What the model, training and inference need from a tokenizer."""

    pad_id: int
    bos_id: int
    eos_id: int
    image_id: int
    pos_id: int
    query_id: int
    sep_id: int
    vocab_size: int
    special_tokens: dict[str, int]

    def encode(self, text: str, add_bos: bool = False) -> list[int]: ...

    def decode(self, ids: Iterable[int], skip_special: bool = True) -> str: ...

    def stream_decoder(self, skip_special: bool = True) -> StreamDecoderLike: ...

    def to_dict(self) -> dict[str, Any]: ...


class ByteTokenizer:
    """UTF-8 bytes plus the special tokens listed in the module docstring (vocab_size 263)."""

    def __init__(self) -> None:
        self.special_tokens: dict[str, int] = {
            name: NUM_BYTES + i for i, name in enumerate(SPECIAL_TOKENS)
        }
        self._special_names: dict[int, str] = {i: n for n, i in self.special_tokens.items()}
        self.pad_id = self.special_tokens["<pad>"]
        self.bos_id = self.special_tokens["<bos>"]
        self.eos_id = self.special_tokens["<eos>"]
        self.image_id = self.special_tokens["<image>"]
        self.pos_id = self.special_tokens["<pos>"]
        self.query_id = self.special_tokens["<query>"]
        self.sep_id = self.special_tokens["<sep>"]
        self.vocab_size = NUM_BYTES + len(SPECIAL_TOKENS)

    def encode(self, text: str, add_bos: bool = False) -> list[int]:
        """UTF-8 bytes of `text` (special strings stay plain bytes), after <bos> if asked."""
        if not isinstance(text, str):
            raise ValueError(f"text must be a str, got {type(text).__name__}")
        ids = list(text.encode("utf-8"))
        return [self.bos_id, *ids] if add_bos else ids

    def is_special(self, token_id: int) -> bool:
        return token_id in self._special_names

    def decode(self, ids: Iterable[int], skip_special: bool = True) -> str:
        """Text of `ids`; invalid UTF-8 becomes U+FFFD; specials dropped or written by name."""
        out: list[str] = []
        buf = bytearray()
        for token_id in ids:
            token_id = self._check_id(token_id)
            if token_id < NUM_BYTES:
                buf.append(token_id)
                continue
            out.append(buf.decode("utf-8", errors="replace"))
            buf.clear()
            if not skip_special:
                out.append(self._special_names[token_id])
        out.append(buf.decode("utf-8", errors="replace"))
        return "".join(out)

    def stream_decoder(self, skip_special: bool = True) -> StreamDecoder:
        return StreamDecoder(self, skip_special=skip_special)

    def to_dict(self) -> dict[str, Any]:
        return {
            "type": "byte",
            "vocab_size": self.vocab_size,
            "special_tokens": dict(self.special_tokens),
        }

    def _check_id(self, token_id: int) -> int:
        token_id = int(token_id)
        if not 0 <= token_id < self.vocab_size:
            raise ValueError(f"token id must be in [0, {self.vocab_size}), got {token_id}")
        return token_id


class StreamDecoder:
    """Incremental UTF-8 detokenizer for `ByteTokenizer`.

    `feed(id)` returns the text completed by this id: "" while a multi-byte character is still
    partial, the whole character once its last byte arrives. A special token ends any partial
    sequence (which then decodes to U+FFFD, as `decode` would). `flush()` ends the stream.
    """

    def __init__(self, tokenizer: ByteTokenizer, skip_special: bool = True) -> None:
        self._tokenizer = tokenizer
        self._skip_special = skip_special
        self._utf8 = codecs.getincrementaldecoder("utf-8")(errors="replace")

    def feed(self, token_id: int) -> str:
        token_id = self._tokenizer._check_id(token_id)
        if token_id < NUM_BYTES:
            return self._utf8.decode(bytes([token_id]))
        text = self.flush()
        if not self._skip_special:
            text += self._tokenizer._special_names[token_id]
        return text

    def flush(self) -> str:
        """Text of any pending partial character (U+FFFD), then a fresh state."""
        text = self._utf8.decode(b"", final=True)
        self._utf8.reset()
        return text


class PrefixStreamDecoder:
    """Incremental detokenizer for any `Tokenizer`: re-decodes the ids so far, emits the new tail.

    Used for tokenizers (e.g. Hugging Face BPE) whose pieces only make sense in context. A tail
    ending in U+FFFD is held back until the next id completes it or `flush()` is called.
    """

    def __init__(self, tokenizer: Tokenizer, skip_special: bool = True) -> None:
        self._tokenizer = tokenizer
        self._skip_special = skip_special
        self._ids: list[int] = []
        self._emitted = 0  # characters of the decoded text already returned

    def feed(self, token_id: int) -> str:
        self._ids.append(int(token_id))
        text = self._tokenizer.decode(self._ids, skip_special=self._skip_special)
        if text.endswith("\ufffd"):
            return ""
        return self._take(text)

    def flush(self) -> str:
        text = self._take(self._tokenizer.decode(self._ids, skip_special=self._skip_special))
        self._ids.clear()
        self._emitted = 0
        return text

    def _take(self, text: str) -> str:
        new = text[self._emitted :]
        self._emitted = len(text)
        return new


def pad_batch(sequences: Sequence[Sequence[int]], pad_id: int) -> tuple[list[list[int]], list[int]]:
    """Right-pad id lists to the longest; returns (padded rows, real lengths)."""
    if not sequences:
        raise ValueError("pad_batch needs at least one sequence")
    width = max(len(s) for s in sequences)
    return [[*s, *([pad_id] * (width - len(s)))] for s in sequences], [len(s) for s in sequences]
