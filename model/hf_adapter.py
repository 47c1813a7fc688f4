"""Optional Hugging Face adapter for the paper-scale LLM (DESIGN section 7).

The paper's LLM is a 7B LLaMA-family model. `load_llama_decoder` reads a local Hugging Face
folder (`config.json` + `*.safetensors`, sharded or not) into our `Decoder` without the
`transformers` package: LLaMA's layout is ours under other names, and our RoPE already uses HF's
half-split `rotate_half` convention, so the tensors transfer unchanged:

    model.embed_tokens.weight                    -> wte.weight
    model.layers.N.input_layernorm.weight        -> blocks.N.norm1.weight
    model.layers.N.self_attn.{q,k,v,o}_proj      -> blocks.N.attn.{q,k,v,proj}
    model.layers.N.post_attention_layernorm      -> blocks.N.norm2.weight
    model.layers.N.mlp.{gate,up,down}_proj       -> blocks.N.mlp.{fc1,fc3,fc2}
    model.norm.weight / lm_head.weight           -> norm_f.weight / lm_head.weight

Grouped-query attention (`num_key_value_heads`) maps onto `Decoder(n_kv_head=...)`. Things the
Decoder does not implement (RoPE scaling, attention/MLP biases, a non-SiLU activation, a
decoupled head_dim) are refused with NotImplementedError rather than loaded wrongly.

`HFTokenizerAdapter` wraps a `transformers` tokenizer from a local folder (imported lazily:
`pip install 'llmi3d[hf]'`) and adds LLMI3D's special tokens. Nothing here downloads.
"""

from __future__ import annotations

import json
import logging
import os
import re
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import torch
from safetensors import safe_open
from torch import Tensor

from model.checkpoint import load_state_dict_strict
from model.decoder import Decoder
from model.lora import lora_modules
from model.tokenizer import PrefixStreamDecoder

logger = logging.getLogger(__name__)

_LAYER_KEY = re.compile(r"model\.layers\.(\d+)\.(.+)")
_LAYER_NAMES = {
    "input_layernorm.weight": "norm1.weight",
    "self_attn.q_proj.weight": "attn.q.weight",
    "self_attn.k_proj.weight": "attn.k.weight",
    "self_attn.v_proj.weight": "attn.v.weight",
    "self_attn.o_proj.weight": "attn.proj.weight",
    "post_attention_layernorm.weight": "norm2.weight",
    "mlp.gate_proj.weight": "mlp.fc1.weight",
    "mlp.up_proj.weight": "mlp.fc3.weight",
    "mlp.down_proj.weight": "mlp.fc2.weight",
}
_TOP_NAMES = {
    "model.embed_tokens.weight": "wte.weight",
    "model.norm.weight": "norm_f.weight",
    "lm_head.weight": "lm_head.weight",
}
# Decoder arguments a caller may set; the architecture itself comes from config.json.
_CALLER_KWARGS = frozenset(
    {"max_seq_len", "vocab_size", "lora_rank", "lora_alpha", "lora_dropout", "lora_targets"}
)
_REQUIRED_CONFIG = (
    "hidden_size",
    "num_hidden_layers",
    "num_attention_heads",
    "intermediate_size",
    "vocab_size",
)


def hf_to_decoder_key(key: str) -> str | None:
    """Our state-dict key for a Hugging Face LLaMA key; None for keys we deliberately skip."""
    if key in _TOP_NAMES:
        return _TOP_NAMES[key]
    match = _LAYER_KEY.fullmatch(key)
    if match:
        layer, rest = match.groups()
        if rest == "self_attn.rotary_emb.inv_freq":  # recomputed from rope_theta
            return None
        if rest in _LAYER_NAMES:
            return f"blocks.{layer}.{_LAYER_NAMES[rest]}"
    raise ValueError(f"unexpected weight {key!r}: not part of a LLaMA decoder this adapter maps")


def read_llama_config(directory: Path) -> dict[str, Any]:
    config_path = directory / "config.json"
    if not config_path.is_file():
        raise FileNotFoundError(f"no config.json in {directory}: not a Hugging Face model folder")
    config = json.loads(config_path.read_text())
    missing = [k for k in _REQUIRED_CONFIG if k not in config]
    if missing:
        raise ValueError(f"{config_path} lacks {missing}")
    for key in _REQUIRED_CONFIG:
        value = config[key]
        if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
            raise ValueError(f"{config_path}: {key} must be a positive int, got {value!r}")
    if config.get("model_type", "llama") not in ("llama", "mistral"):
        logger.warning("model_type %r is not llama; loading it as LLaMA", config.get("model_type"))
    unsupported = {
        "rope_scaling": config.get("rope_scaling") is not None,
        "attention_bias": bool(config.get("attention_bias", False)),
        "mlp_bias": bool(config.get("mlp_bias", False)),
        "hidden_act": config.get("hidden_act", "silu") != "silu",
        "head_dim": config.get("head_dim", None)
        not in (None, config["hidden_size"] // config["num_attention_heads"]),
    }
    refused = [k for k, bad in unsupported.items() if bad]
    if refused:
        raise NotImplementedError(
            f"{config_path}: the Decoder does not implement {', '.join(refused)} = "
            f"{[config.get(k) for k in refused]}"
        )
    return config


def _weight_files(directory: Path) -> dict[str, Path]:
    """HF key -> the safetensors file holding it (sharded index or every *.safetensors)."""
    index = directory / "model.safetensors.index.json"
    if index.is_file():
        weight_map = json.loads(index.read_text()).get("weight_map")
        if not isinstance(weight_map, dict):
            raise ValueError(f"{index} has no 'weight_map' object")
        return {key: directory / name for key, name in weight_map.items()}
    files = sorted(directory.glob("*.safetensors"))
    if not files:
        raise FileNotFoundError(f"no *.safetensors weights in {directory} (pickle .bin is refused)")
    where: dict[str, Path] = {}
    for path in files:
        with safe_open(str(path), framework="pt") as f:
            where.update(dict.fromkeys(f.keys(), path))
    return where


def load_llama_decoder(
    directory: str | os.PathLike[str],
    *,
    dtype: torch.dtype = torch.float32,
    device: str | torch.device = "cpu",
    **decoder_kwargs: Any,
) -> Decoder:
    """A `Decoder` holding the weights of the local Hugging Face LLaMA folder `directory`.

    `decoder_kwargs` may set `max_seq_len` (default: max_position_embeddings), `vocab_size` (>=
    the checkpoint's; new rows, e.g. for LLMI3D's special tokens, start at the mean embedding)
    and the `lora_*` arguments. The model is built on the meta device and adopts the loaded
    tensors, so a 7B model needs its weights' memory once, in `dtype`, on `device`.
    """
    directory = Path(directory)
    config = read_llama_config(directory)
    bad = sorted(set(decoder_kwargs) - _CALLER_KWARGS)
    if bad:
        raise ValueError(f"{bad} come from config.json; only {sorted(_CALLER_KWARGS)} may be set")
    hf_vocab = int(config["vocab_size"])
    vocab_size = int(decoder_kwargs.pop("vocab_size", hf_vocab))
    if vocab_size < hf_vocab:
        raise ValueError(f"vocab_size {vocab_size} is smaller than the checkpoint's {hf_vocab}")
    kwargs: dict[str, Any] = {
        "vocab_size": vocab_size,
        "n_layer": int(config["num_hidden_layers"]),
        "n_head": int(config["num_attention_heads"]),
        "n_kv_head": int(config.get("num_key_value_heads") or config["num_attention_heads"]),
        "n_embd": int(config["hidden_size"]),
        "max_seq_len": int(config.get("max_position_embeddings", 4096)),
        "mlp": "swiglu",
        "mlp_hidden": int(config["intermediate_size"]),
        "rope_base": float(config.get("rope_theta", 10000.0)),
        "norm_eps": float(config.get("rms_norm_eps", 1e-6)),
        **decoder_kwargs,
    }
    with torch.device("meta"):
        decoder = Decoder(**kwargs)

    by_file: dict[Path, list[str]] = {}
    for hf_key, path in _weight_files(directory).items():
        by_file.setdefault(path, []).append(hf_key)
    state: dict[str, Tensor] = {}
    for path, hf_keys in by_file.items():
        if not path.is_file():
            raise FileNotFoundError(f"weight file {path} (for {hf_keys[0]}) is missing")
        with safe_open(str(path), framework="pt", device=str(device)) as f:
            for hf_key in hf_keys:
                key = hf_to_decoder_key(hf_key)
                if key is not None:
                    state[key] = f.get_tensor(hf_key).to(dtype)
    if (
        "lm_head.weight" not in state
        and config.get("tie_word_embeddings")
        and "wte.weight" in state
    ):
        state["lm_head.weight"] = state["wte.weight"].clone()  # tied in HF; untied here
    for key in ("wte.weight", "lm_head.weight"):
        if key in state and state[key].shape[0] == hf_vocab < vocab_size:
            rows = state[key]  # (V_hf, C)
            extra = rows.mean(0, keepdim=True).expand(vocab_size - hf_vocab, -1)  # (V_new, C)
            state[key] = torch.cat([rows, extra])  # (V, C)
    load_state_dict_strict(decoder, state, allow_missing=["lora_"], assign=True)
    for layer in lora_modules(decoder):
        layer.materialize_lora_(device, torch.float32)  # LoRA trains in float32
    meta = [n for n, t in [*decoder.named_parameters(), *decoder.named_buffers()] if t.is_meta]
    assert not meta, f"left on meta device: {meta}"
    logger.info("loaded %s: %d layers, n_embd %d", directory, kwargs["n_layer"], kwargs["n_embd"])
    return decoder.eval()


# LLMI3D's special tokens beyond what a LLaMA tokenizer has (it brings bos/eos, maybe pad).
_EXTRA_SPECIALS = ("<image>", "<pos>", "<query>", "<sep>")


class HFTokenizerAdapter:
    """A Hugging Face tokenizer behind the `model.tokenizer.Tokenizer` protocol.

    User text never yields special ids: text is split around every special-token string and
    each such string is encoded in two pieces (`"<"`, `"pos>"`), neither of which is special.
    """

    def __init__(self, directory: str | os.PathLike[str], tokenizer: Any = None) -> None:
        self.path = str(directory)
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
            tokenizer.add_special_tokens(
                {"additional_special_tokens": new}, replace_additional_special_tokens=False
            )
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
        self.vocab_size = len(tokenizer)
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
        self._special_ids = frozenset(tokenizer.all_special_ids) | set(self.special_tokens.values())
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
        return self._tok.decode(ids, skip_special_tokens=skip_special)

    def stream_decoder(self, skip_special: bool = True) -> PrefixStreamDecoder:
        return PrefixStreamDecoder(self, skip_special=skip_special)

    def to_dict(self) -> dict[str, Any]:
        return {
            "type": "hf",
            "path": self.path,
            "vocab_size": self.vocab_size,
            "special_tokens": dict(self.special_tokens),
        }
