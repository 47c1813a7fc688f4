"""Optional Hugging Face adapter for the paper-scale LLM (DESIGN section 7).

The LLaMA weight mapping lives in `model/loaders/llama.py` (re-exported here: `load_llama_decoder`,
`hf_to_decoder_key`, `read_llama_config`); LLaVA folders in `model/loaders/llava.py`.

`HFTokenizerAdapter` wraps a `transformers` tokenizer from a local folder (imported lazily:
`pip install 'llmi3d[hf]'`) and adds LLMI3D's special tokens. Nothing here downloads.
"""

from __future__ import annotations

import logging
import os
import re
from collections.abc import Iterable
from typing import Any

from model.loaders.llama import hf_to_decoder_key, load_llama_decoder, read_llama_config
from model.network.tokenizer import PrefixStreamDecoder

__all__ = ["HFTokenizerAdapter", "hf_to_decoder_key", "load_llama_decoder", "read_llama_config"]

logger = logging.getLogger(__name__)


# LLMI3D's special tokens beyond what a LLaMA tokenizer has (it brings bos/eos, maybe pad).
_EXTRA_SPECIALS = ("<image>", "<pos>", "<query>", "<sep>")


class HFTokenizerAdapter:
    """A Hugging Face tokenizer behind the `model.network.tokenizer.Tokenizer` protocol.

    User text never yields special ids: text is split around every special-token string and
    each such string is encoded in two pieces (`"<"`, `"pos>"`), neither of which is special.
    """

    def __init__(
        self,
        directory: str | os.PathLike[str],
        tokenizer: Any = None,
        min_vocab_size: int | None = None,
    ) -> None:
        """`min_vocab_size`: the LLM's embedding rows when the checkpoint pads its vocabulary
        past the tokenizer (llava-1.5-hf: 32064 rows, 32002 tokens); ids past the tokenizer
        decode to nothing."""
        self.path = str(directory)
        self.min_vocab_size = min_vocab_size
        if tokenizer is None:
            try:
                from transformers import AutoTokenizer
            except ImportError as exc:
                raise ImportError(
                    "HFTokenizerAdapter needs the optional 'transformers' package: "
                    "pip install 'llmi3d[hf]'"
                ) from exc
            tokenizer = AutoTokenizer.from_pretrained(self.path, local_files_only=True)
        self._tok = tokenizer
        vocab = tokenizer.get_vocab()
        new = [t for t in _EXTRA_SPECIALS if t not in vocab]
        if new:
            try:
                tokenizer.add_special_tokens(
                    {"additional_special_tokens": new}, replace_additional_special_tokens=False
                )
            except TypeError:  # transformers 5 dropped the argument (and keeps earlier tokens)
                tokenizer.add_special_tokens({"additional_special_tokens": new})
        for attr, name in (("pad_token", "<pad>"), ("bos_token", "<bos>"), ("eos_token", "<eos>")):
            if getattr(tokenizer, attr, None) is None:
                tokenizer.add_special_tokens({attr: name})
        ids = tokenizer.convert_tokens_to_ids
        self.pad_id = int(tokenizer.pad_token_id)
        self.bos_id = int(tokenizer.bos_token_id)
        self.eos_id = int(tokenizer.eos_token_id)
        self.image_id, self.pos_id, self.query_id, self.sep_id = (
            int(ids(t)) for t in _EXTRA_SPECIALS
        )
        self.n_tokens = len(tokenizer)
        self.vocab_size = max(self.n_tokens, min_vocab_size or 0)
        self.special_tokens: dict[str, int] = {
            "<pad>": self.pad_id,
            "<bos>": self.bos_id,
            "<eos>": self.eos_id,
            "<image>": self.image_id,
            "<pos>": self.pos_id,
            "<query>": self.query_id,
            "<sep>": self.sep_id,
        }
        strings = sorted({*tokenizer.all_special_tokens, *_EXTRA_SPECIALS}, key=len, reverse=True)
        # <unk> is what unknown user text encodes to: harmless, unlike the control tokens.
        unk = {getattr(tokenizer, "unk_token_id", None)} - {self.pad_id, self.bos_id, self.eos_id}
        control = frozenset(tokenizer.all_special_ids) - unk
        self._special_ids = control | set(self.special_tokens.values())
        self._split = re.compile("(" + "|".join(re.escape(s) for s in strings if s) + ")")

    def encode(self, text: str, add_bos: bool = False) -> list[int]:
        if not isinstance(text, str):
            raise ValueError(f"text must be a str, got {type(text).__name__}")
        ids = [self.bos_id] if add_bos else []
        for i, piece in enumerate(self._split.split(text)):
            parts = (piece[:1], piece[1:]) if i % 2 else (piece,)  # odd pieces are special strings
            for part in parts:
                if part:
                    ids.extend(self._tok.encode(part, add_special_tokens=False))
        leaked = [t for t in ids[int(add_bos) :] if t in self._special_ids]
        assert not leaked, f"special ids {leaked} leaked from user text"
        return ids

    def decode(self, ids: Iterable[int], skip_special: bool = True) -> str:
        ids = [int(i) for i in ids]
        bad = [i for i in ids if not 0 <= i < self.vocab_size]
        if bad:
            raise ValueError(f"token ids must be in [0, {self.vocab_size}), got {bad[:5]}")
        known = [i for i in ids if i < self.n_tokens]  # padding rows of the embedding: no text
        return self._tok.decode(known, skip_special_tokens=skip_special)

    def stream_decoder(self, skip_special: bool = True) -> PrefixStreamDecoder:
        return PrefixStreamDecoder(self, skip_special=skip_special)

    def to_dict(self) -> dict[str, Any]:
        return {
            "type": "hf",
            "path": self.path,
            "vocab_size": self.vocab_size,
            "min_vocab_size": self.min_vocab_size,
            "special_tokens": dict(self.special_tokens),
        }
