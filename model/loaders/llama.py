"""LLaMA-family decoder weights (Hugging Face layout) → our `Decoder` (DESIGN section 7).

LLaMA's layout is ours under other names, and our RoPE uses HF's half-split `rotate_half`
convention, so the tensors transfer unchanged:

    model.embed_tokens.weight                    -> wte.weight
    model.layers.N.input_layernorm.weight        -> blocks.N.norm1.weight
    model.layers.N.self_attn.{q,k,v,o}_proj      -> blocks.N.attn.{q,k,v,proj}
    model.layers.N.post_attention_layernorm      -> blocks.N.norm2.weight
    model.layers.N.mlp.{gate,up,down}_proj       -> blocks.N.mlp.{fc1,fc3,fc2}
    model.norm.weight / lm_head.weight           -> norm_f.weight / lm_head.weight

Grouped-query attention (`num_key_value_heads`) maps onto `Decoder(n_kv_head=...)`. What the
Decoder does not implement (RoPE scaling, attention/MLP biases, a non-SiLU activation, a
decoupled head_dim) is refused with NotImplementedError rather than loaded wrongly. The same
mapping serves a plain LLaMA folder (`load_llama_decoder`) and the `text_config` half of a
LLaVA folder (model/loaders/llava.py), whose keys carry a prefix.
"""

from __future__ import annotations

import json
import logging
import os
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from model.loaders.checkpoint import load_state_dict_strict
from model.loaders.weights import WeightSource
from model.network.decoder import Decoder
from model.network.lora import lora_modules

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
CALLER_KWARGS = frozenset(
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


def rope_theta(config: dict[str, Any]) -> float:
    """RoPE base: `rope_theta` (transformers 4) or `rope_parameters.rope_theta` (5)."""
    params = config.get("rope_parameters") or {}
    return float(config.get("rope_theta", params.get("rope_theta", 10000.0)))


def check_llama_config(config: dict[str, Any], where: str) -> dict[str, Any]:
    """`config` (a LLaMA config.json dict) if the Decoder represents it exactly, else raise."""
    missing = [k for k in _REQUIRED_CONFIG if k not in config]
    if missing:
        raise ValueError(f"{where} lacks {missing}")
    for key in _REQUIRED_CONFIG:
        value = config[key]
        if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
            raise ValueError(f"{where}: {key} must be a positive int, got {value!r}")
    if config.get("model_type", "llama") not in ("llama", "mistral"):
        logger.warning("model_type %r is not llama; loading it as LLaMA", config.get("model_type"))
    params = config.get("rope_parameters") or {}
    unsupported = {
        "rope_scaling": config.get("rope_scaling") is not None,
        "rope_parameters": params.get("rope_type", "default") != "default",
        "attention_bias": bool(config.get("attention_bias", False)),
        "mlp_bias": bool(config.get("mlp_bias", False)),
        "hidden_act": config.get("hidden_act", "silu") != "silu",
        "head_dim": config.get("head_dim")
        not in (None, config["hidden_size"] // config["num_attention_heads"]),
    }
    refused = [k for k, bad in unsupported.items() if bad]
    if refused:
        raise NotImplementedError(
            f"{where}: the Decoder does not implement {', '.join(refused)} = "
            f"{[config.get(k) for k in refused]}"
        )
    return config


def read_llama_config(directory: Path) -> dict[str, Any]:
    config_path = directory / "config.json"
    if not config_path.is_file():
        raise FileNotFoundError(f"no config.json in {directory}: not a Hugging Face model folder")
    return check_llama_config(json.loads(config_path.read_text()), str(config_path))


def decoder_kwargs_from_config(config: dict[str, Any], **overrides: Any) -> dict[str, Any]:
    """`Decoder(**kwargs)` for a checked LLaMA config; `overrides` from CALLER_KWARGS only."""
    bad = sorted(set(overrides) - CALLER_KWARGS)
    if bad:
        raise ValueError(f"{bad} come from config.json; only {sorted(CALLER_KWARGS)} may be set")
    hf_vocab = int(config["vocab_size"])
    vocab_size = int(overrides.pop("vocab_size", hf_vocab))
    if vocab_size < hf_vocab:
        raise ValueError(f"vocab_size {vocab_size} is smaller than the checkpoint's {hf_vocab}")
    return {
        "vocab_size": vocab_size,
        "n_layer": int(config["num_hidden_layers"]),
        "n_head": int(config["num_attention_heads"]),
        "n_kv_head": int(config.get("num_key_value_heads") or config["num_attention_heads"]),
        "n_embd": int(config["hidden_size"]),
        "max_seq_len": int(config.get("max_position_embeddings", 4096)),
        "mlp": "swiglu",
        "mlp_hidden": int(config["intermediate_size"]),
        "rope_base": rope_theta(config),
        "norm_eps": float(config.get("rms_norm_eps", 1e-6)),
        **overrides,
    }


def build_llama_decoder(
    config: dict[str, Any],
    source: WeightSource,
    llama_key: Callable[[str], str | None] = lambda key: key,
    *,
    dtype: torch.dtype = torch.float32,
    device: str | torch.device = "cpu",
    **decoder_kwargs: Any,
) -> Decoder:
    """A `Decoder` filled from `source`. `llama_key` names each source key in plain LLaMA
    naming (None: not the LLM's, skipped); the model is built on the meta device and adopts the
    loaded tensors, so a 7B model needs its weights' memory once, in `dtype`, on `device`."""
    kwargs = decoder_kwargs_from_config(config, **decoder_kwargs)
    hf_vocab, vocab_size = int(config["vocab_size"]), kwargs["vocab_size"]
    with torch.device("meta"):
        decoder = Decoder(**kwargs)
    ours: dict[str, str] = {}
    for key in source:
        name = llama_key(key)
        if name is not None and (mapped := hf_to_decoder_key(name)) is not None:
            ours[key] = mapped
    state: dict[str, Tensor] = {
        ours[key]: tensor for key, tensor in source.read(list(ours), dtype, str(device))
    }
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
    logger.info("loaded %s: %d layers, n_embd %d", source.path, kwargs["n_layer"], kwargs["n_embd"])
    return decoder.eval()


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
    and the `lora_*` arguments.
    """
    directory = Path(directory)
    config = read_llama_config(directory)
    decoder_kwargs_from_config(config, **decoder_kwargs)  # refuse bad kwargs before reading
    return build_llama_decoder(
        config, WeightSource(directory), dtype=dtype, device=device, **decoder_kwargs
    )
