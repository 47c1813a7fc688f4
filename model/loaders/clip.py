"""A CLIP vision tower (Hugging Face `CLIPVisionModel` naming) → `CLIPVisionTower`.

Key map (HF prefix `vision_model.` optional; in LLaVA folders also `vision_tower.`):

    embeddings.class_embedding               -> class_embedding            (D,)
    embeddings.patch_embedding.weight        -> patch_embed.weight         (D, 3, p, p)
    embeddings.position_embedding.weight     -> pos_embed                  (1, 1 + N, D)
    pre_layrnorm.{weight,bias}               -> norm_pre.*
    encoder.layers.i.layer_norm1 / 2         -> blocks.i.norm1 / norm2
    encoder.layers.i.self_attn.{q,k,v}_proj  -> blocks.i.attn.{q,k,v}
    encoder.layers.i.self_attn.out_proj      -> blocks.i.attn.proj
    encoder.layers.i.mlp.fc1 / fc2           -> blocks.i.mlp.fc1 / fc2
    skipped: layers past the feature layer, post_layernorm, embeddings.position_ids

The tower's shape comes from the `vision_config` dict; what it cannot represent (another
activation, a non-square or other-channel input) is refused with `LoaderError`.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor

from model.loaders.checkpoint import load_state_dict_strict
from model.loaders.weights import LoaderError, WeightSource
from model.network.clip_vit import CLIPVisionTower

_LAYER = re.compile(r"encoder\.layers\.(\d+)\.(.+)")
_LAYER_NAMES = {
    "layer_norm1": "norm1",
    "layer_norm2": "norm2",
    "self_attn.q_proj": "attn.q",
    "self_attn.k_proj": "attn.k",
    "self_attn.v_proj": "attn.v",
    "self_attn.out_proj": "attn.proj",
    "mlp.fc1": "mlp.fc1",
    "mlp.fc2": "mlp.fc2",
}
_TOP_NAMES = {
    "embeddings.class_embedding": "class_embedding",
    "embeddings.patch_embedding.weight": "patch_embed.weight",
    "embeddings.position_embedding.weight": "pos_embed",
    "pre_layrnorm.weight": "norm_pre.weight",
    "pre_layrnorm.bias": "norm_pre.bias",
}
_SKIPPED = ("post_layernorm.", "embeddings.position_ids")


def clip_to_tower_key(key: str, n_blocks: int) -> str | None:
    """Our key for a CLIP vision key (prefixes stripped); None for weights the tower skips."""
    if key in _TOP_NAMES:
        return _TOP_NAMES[key]
    if key.startswith(_SKIPPED):
        return None
    match = _LAYER.fullmatch(key)
    if match:
        layer, rest = int(match.group(1)), match.group(2)
        module, _, param = rest.rpartition(".")
        if module in _LAYER_NAMES and param in ("weight", "bias"):
            return f"blocks.{layer}.{_LAYER_NAMES[module]}.{param}" if layer < n_blocks else None
    raise LoaderError(f"unexpected CLIP vision weight {key!r}")


def tower_from_config(vision: dict[str, Any], feature_layer: int, where: str) -> CLIPVisionTower:
    """An (uninitialised-weights) tower shaped by a CLIP `vision_config` dict."""
    if vision.get("model_type", "clip_vision_model") != "clip_vision_model":
        raise LoaderError(
            f"{where}: vision tower {vision.get('model_type')!r} is not CLIP; the LR branch "
            "represents CLIP ViTs only (clip_vision_model)"
        )
    act = vision.get("hidden_act", "quick_gelu")
    if act != "quick_gelu":
        raise LoaderError(f"{where}: CLIP hidden_act {act!r} is not quick_gelu")
    if vision.get("num_channels", 3) != 3:
        raise LoaderError(f"{where}: CLIP num_channels {vision['num_channels']} is not 3")
    try:
        return CLIPVisionTower(
            image_size=int(vision.get("image_size", 224)),
            patch=int(vision.get("patch_size", 32)),
            dim=int(vision.get("hidden_size", 768)),
            depth=int(vision.get("num_hidden_layers", 12)),
            n_head=int(vision.get("num_attention_heads", 12)),
            mlp_hidden=int(vision.get("intermediate_size", 3072)),
            eps=float(vision.get("layer_norm_eps", 1e-5)),
            feature_layer=feature_layer,
        )
    except ValueError as err:
        raise LoaderError(f"{where}: {err}") from err


def load_clip_tower(
    tower: CLIPVisionTower,
    source: WeightSource,
    clip_key: Callable[[str], str | None],
    dtype: torch.dtype = torch.float32,
) -> CLIPVisionTower:
    """Fill `tower` from `source`; `clip_key` strips a key's prefix (None: not the tower's)."""
    n_blocks = len(tower.blocks)
    ours: dict[str, str] = {}
    for key in source:
        name = clip_key(key)
        if name is not None and (mapped := clip_to_tower_key(name, n_blocks)) is not None:
            ours[key] = mapped
    state: dict[str, Tensor] = {}
    for key, tensor in source.read(list(ours), dtype):
        state[ours[key]] = tensor[None] if ours[key] == "pos_embed" else tensor  # (1, 1 + N, D)
    load_state_dict_strict(tower, state)
    return tower
