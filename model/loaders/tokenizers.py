"""A model card's tokenizer record (`Tokenizer.to_dict()`) → the tokenizer: the byte-level one of
model/network/tokenizer.py, or a Hugging Face tokenizer folder through
model/loaders/hf_tokenizer.py (imported only then: transformers is optional).
"""

from __future__ import annotations

from typing import Any

from model.network.tokenizer import ByteTokenizer, Tokenizer


def tokenizer_from_dict(data: dict[str, Any]) -> Tokenizer:
    """Rebuild the tokenizer a model card recorded with `Tokenizer.to_dict()`."""
    kind = data.get("type") if isinstance(data, dict) else None
    if kind == "byte":
        tokenizer = ByteTokenizer()
        recorded = data.get("special_tokens", tokenizer.special_tokens)
        if recorded != tokenizer.special_tokens or data.get("vocab_size") != tokenizer.vocab_size:
            raise ValueError(
                "byte tokenizer in the model card does not match this version: "
                f"vocab_size={data.get('vocab_size')}, special_tokens={recorded}"
            )
        return tokenizer
    if kind == "hf":
        from model.loaders.hf_tokenizer import HFTokenizerAdapter  # lazy: transformers is optional

        return HFTokenizerAdapter(data["path"], min_vocab_size=data.get("min_vocab_size"))
    raise ValueError(f"unknown tokenizer type {kind!r} in {data!r}; expected 'byte' or 'hf'")
