"""A Hugging Face LLaVA-1.5 folder → LLMI3D's LR branch, projector, LLM and tokenizer.

LLaVA-1.5 (Liu et al. 2023) is CLIP ViT-L/14-336 + a 2-layer GELU MLP projector + Vicuna-7B:
the LR branch, projector and LLM of the paper's LLMI3D (Mini-Gemini-7B adds the ConvNeXt HR
branch, model/loaders/convnext.py). The folder is what `LlavaForConditionalGeneration
.save_pretrained` writes: `config.json` (`model_type` "llava", `vision_config` CLIP,
`text_config` LLaMA), sharded safetensors, the tokenizer files. Keys, in the transformers 4
layout (llava-hf on the Hub) or the transformers 5 one:

    vision_tower.[vision_model.]X  | model.vision_tower.X        -> LR branch (loaders/clip.py)
    multi_modal_projector.linear_1 | model.multi_modal_projector -> projector.0
    multi_modal_projector.linear_2                               -> projector.2
    language_model.model.X         | model.language_model.X      -> LLM (model/loaders/llama.py)
    language_model.lm_head.weight  | lm_head.weight              -> LLM lm_head

What the project cannot represent is refused with `LoaderError` before any weight is read:
another model_type (llava_next's tiling, a SigLIP tower), a list of feature layers, the "full"
feature strategy (the class token would add an image slot), a projector activation other than
GELU or without biases, an LLM the Decoder does not implement (model/loaders/llama.py).
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

from model.loaders.weights import LoaderError

logger = logging.getLogger(__name__)

# Defaults of transformers' CLIPVisionConfig / LlamaConfig: llava-hf's config.json leaves out
# every field equal to them (llava-1.5-7b-hf's text_config names only vocab and positions).
CLIP_VISION_DEFAULTS: dict[str, Any] = {
    "hidden_size": 768,
    "intermediate_size": 3072,
    "num_hidden_layers": 12,
    "num_attention_heads": 12,
    "image_size": 224,
    "patch_size": 32,
    "hidden_act": "quick_gelu",
    "layer_norm_eps": 1e-5,
    "num_channels": 3,
    "model_type": "clip_vision_model",
}
LLAMA_DEFAULTS: dict[str, Any] = {
    "hidden_size": 4096,
    "intermediate_size": 11008,
    "num_hidden_layers": 32,
    "num_attention_heads": 32,
    "vocab_size": 32000,
    "max_position_embeddings": 2048,
    "rms_norm_eps": 1e-6,
    "hidden_act": "silu",
    "model_type": "llama",
}


def is_llava_folder(path: str | Path) -> bool:
    config = Path(path) / "config.json"
    if not config.is_file():
        return False
    try:
        return json.loads(config.read_text()).get("model_type") == "llava"
    except (json.JSONDecodeError, UnicodeDecodeError, AttributeError):
        return False


def read_llava_config(folder: str | Path) -> dict[str, Any]:
    """The folder's config.json with the CLIP / LLaMA defaults filled in, or LoaderError."""
    from model.loaders.llama import check_llama_config

    folder = Path(folder)
    path = folder / "config.json"
    if not path.is_file():
        raise LoaderError(f"{folder} has no config.json: not a Hugging Face model folder")
    try:
        config = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise LoaderError(f"{path} is not valid JSON ({err})") from err
    kind = config.get("model_type")
    if kind != "llava":
        raise LoaderError(
            f"{path}: model_type {kind!r} is not 'llava'; llmi3d-7b builds from LLaVA-1.5 "
            "folders (CLIP vision tower + MLP projector + LLaMA LLM)"
        )
    vision = {**CLIP_VISION_DEFAULTS, **(config.get("vision_config") or {})}
    text = {**LLAMA_DEFAULTS, **(config.get("text_config") or {})}
    layer = config.get("vision_feature_layer", -2)
    strategy = config.get("vision_feature_select_strategy", "default")
    act = config.get("projector_hidden_act", "gelu")
    problems = []
    if vision["model_type"] != "clip_vision_model":
        problems.append(f"vision tower {vision['model_type']!r} (only clip_vision_model)")
    if isinstance(layer, bool) or not isinstance(layer, int):
        problems.append(f"vision_feature_layer {layer!r} (one int layer only)")
    if strategy != "default":
        problems.append(f"vision_feature_select_strategy {strategy!r} (only 'default')")
    if act != "gelu":
        problems.append(f"projector_hidden_act {act!r} (only 'gelu')")
    if config.get("multimodal_projector_bias", True) is not True:
        problems.append("a projector without biases")
    if vision["image_size"] % vision["patch_size"]:
        problems.append(f"image_size {vision['image_size']} not a multiple of the patch")
    if problems:
        raise LoaderError(f"{path}: cannot represent " + "; ".join(problems))
    try:
        check_llama_config(text, f"{path} text_config")
    except (ValueError, NotImplementedError) as err:
        raise LoaderError(str(err)) from err
    return {**config, "vision_config": vision, "text_config": text}


def llm_key(key: str) -> str | None:
    """A LLaVA key in plain LLaMA naming, or None if it is not the LLM's."""
    for prefix in ("language_model.", "model.language_model."):
        if key.startswith(prefix):
            rest = key[len(prefix) :]
            # transformers 4: language_model.{model.X, lm_head}; 5: model.language_model.X
            return rest if prefix == "language_model." else f"model.{rest}"
    return "lm_head.weight" if key == "lm_head.weight" else None


def vision_key(key: str) -> str | None:
    for prefix in ("vision_tower.vision_model.", "vision_tower.", "model.vision_tower."):
        if key.startswith(prefix):
            return key[len(prefix) :].removeprefix("vision_model.")
    return None


def projector_key(key: str) -> str | None:
    """LLaVA's projector key → ours in `projector` (a Sequential: 0 = linear_1, 2 = linear_2)."""
    for prefix in ("multi_modal_projector.", "model.multi_modal_projector."):
        if key.startswith(prefix):
            rest = key[len(prefix) :]
            for theirs, ours in (("linear_1.", "0."), ("linear_2.", "2.")):
                if rest.startswith(theirs):
                    return ours + rest[len(theirs) :]
            raise LoaderError(f"unexpected projector weight {key!r}")
    return None


def check_keys(keys: list[str], where: str) -> None:
    """Every key belongs to the tower, the projector or the LLM (nothing silently dropped)."""
    unknown = [
        k for k in keys if vision_key(k) is None and projector_key(k) is None and llm_key(k) is None
    ]
    if unknown:
        raise LoaderError(f"{where}: weights outside a LLaVA-1.5 model: {unknown[:5]}")


def llmi3d_fields(config: dict[str, Any], vocab_size: int) -> dict[str, Any]:
    """The LLMI3DConfig numbers a checked LLaVA config fixes (they replace the variant's)."""
    vision, text = config["vision_config"], config["text_config"]
    return {
        "lr_size": int(vision["image_size"]),
        "vit_patch": int(vision["patch_size"]),
        "vit_dim": int(vision["hidden_size"]),
        "vit_depth": int(vision["num_hidden_layers"]),
        "vit_heads": int(vision["num_attention_heads"]),
        "n_layer": int(text["num_hidden_layers"]),
        "n_head": int(text["num_attention_heads"]),
        "n_embd": int(text["hidden_size"]),
        "vocab_size": vocab_size,
    }
