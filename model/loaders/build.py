"""`build_model`: the one constructor of an `LLMI3D` whose parts come from standard checkpoints.

With neither `config.base` nor `config.hr_base` it is `LLMI3D(config)`. With `base` (a LLaVA-1.5
folder) the CLIP tower, projector, LLM and tokenizer are read from it and the config's LR/LLM
numbers are replaced by the folder's; with `hr_base` the HR ConvNeXt is read and its dims/depths
replace the config's. The 3D parts (fusion, heads, 3D Query) start from the seeded init. The LLM
is built on the meta device and adopts its tensors, so nothing is held twice.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import torch

from model.loaders import clip, convnext, llama, llava
from model.loaders.weights import LoaderError, WeightSource
from model.network.config import LLMI3DConfig
from model.network.llmi3d import LLMI3D
from model.network.tokenizer import Tokenizer

logger = logging.getLogger(__name__)

PAPER_CONFIG = "llmi3d-7b"  # the registry variant a bare LLaVA folder is served as


def resolved_config(config: LLMI3DConfig) -> LLMI3DConfig:
    """`config` with the numbers its `base` / `hr_base` checkpoints fix (read, not loaded)."""
    changes: dict[str, Any] = {}
    if config.hr_base is not None:
        source = WeightSource(_existing(config.hr_base, "hr_base"))
        dims, depths = convnext.convnext_shape(convnext.convnext_key_map(source.keys()), source)
        changes |= {"convnext_dims": dims, "convnext_depths": depths}
    if config.base is not None:
        spec = llava.read_llava_config(_existing(config.base, "base"))
        vocab = _tokenizer(config.base, spec).vocab_size
        changes |= llava.llmi3d_fields(spec, vocab)
    changed = {k: v for k, v in changes.items() if getattr(config, k) != v}
    if changed:
        logger.info("%s: the checkpoints fix %s", config.name, changed)
    return config.replace(**changes) if changes else config


def build_model(
    config: LLMI3DConfig, tokenizer: Tokenizer | None = None, dtype: torch.dtype = torch.float32
) -> LLMI3D:
    """An LLMI3D for `config`, its pretrained parts read from `config.base` / `config.hr_base`.

    `dtype` is the storage dtype of the pretrained backbones and LLM that stay frozen
    (bfloat16 halves a 7B model's memory); parts that train are float32 (AdamW's master copy).
    """
    if config.base is None and config.hr_base is None:
        return LLMI3D(config, tokenizer)
    config = resolved_config(config)

    def storage(part: str) -> torch.dtype:
        return torch.float32 if part in config.trainable else dtype

    vit = decoder = None
    base_source = None
    if config.base is not None:
        spec = llava.read_llava_config(config.base)
        base_source = WeightSource(config.base)
        llava.check_keys(base_source.keys(), config.base)
        tokenizer = _tokenizer(config.base, spec)
        vit = clip.tower_from_config(
            spec["vision_config"], int(spec.get("vision_feature_layer", -2)), config.base
        )
        clip.load_clip_tower(vit, base_source, llava.vision_key).to(storage("encoder_backbone"))
        decoder = llama.build_llama_decoder(
            spec["text_config"],
            base_source,
            llava.llm_key,
            dtype=storage("llm"),
            vocab_size=config.vocab_size,
            max_seq_len=config.max_seq_len,
            lora_rank=config.lora_rank,
            lora_alpha=config.lora_alpha,
            lora_dropout=config.lora_dropout,
            lora_targets=config.lora_targets,
        )
    model = LLMI3D(config, tokenizer, vit=vit, decoder=decoder)
    if base_source is not None:
        keys = [k for k in base_source if llava.projector_key(k) is not None]
        state = {llava.projector_key(k): t for k, t in base_source.read(keys)}
        from model.loaders.checkpoint import load_state_dict_strict

        load_state_dict_strict(model.projector, state)  # type: ignore[arg-type]
    if config.hr_base is not None:
        assert model.encoder.convnext is not None, "hr_base needs use_hr_branch"
        convnext.load_convnext(model.encoder.convnext, WeightSource(config.hr_base))
        model.encoder.convnext.to(storage("encoder_backbone"))
    model.set_trainable(config.trainable)
    return model


def config_for_folder(path: str | Path, **overrides: Any) -> LLMI3DConfig:
    """The config a bare checkpoint folder is served as: llmi3d-7b with `base` = the folder."""
    if not llava.is_llava_folder(path):
        raise LoaderError(f"{path} is not a LLaVA-1.5 folder (config.json model_type 'llava')")
    return LLMI3DConfig.from_name(PAPER_CONFIG, base=str(path), **overrides)


def base_parts(config: LLMI3DConfig) -> tuple[str, ...]:
    """State-dict prefixes that come from the checkpoints, unchanged unless trained: a saved
    checkpoint of such a model may leave them out, and loading takes them from `base`."""
    parts: list[str] = []
    if config.base is not None:
        if "encoder_backbone" not in config.trainable:
            parts.append("encoder.vit.")
        if "llm" not in config.trainable:
            parts.append("decoder.")
    if config.hr_base is not None and "encoder_backbone" not in config.trainable:
        parts.append("encoder.convnext.")
    return tuple(parts)


def _tokenizer(base: str, spec: dict[str, Any]) -> Tokenizer:
    from model.loaders.hf_tokenizer import HFTokenizerAdapter

    folder = Path(base)
    if not any((folder / name).is_file() for name in ("tokenizer.json", "tokenizer.model")):
        raise LoaderError(f"{folder} has no tokenizer (tokenizer.json or tokenizer.model)")
    return HFTokenizerAdapter(folder, min_vocab_size=int(spec["text_config"]["vocab_size"]))


def _existing(path: str, field: str) -> str:
    if not Path(path).exists():
        raise LoaderError(f"{field} {path!r} does not exist (a local folder or file; no downloads)")
    return path


# --------------------------------------------------------------------------------------------
# Checkpoints of models built from folders: X.safetensors + X.json hold what the folders do not
# (fusion, heads, 3D Query, projector, anything else trained); the LoRA factors live in peft
# format in X_adapter/ (adapter_config.json + adapter_model.safetensors) beside them.


def adapter_dir(path: str | Path) -> Path:
    """Where the peft adapter of checkpoint `X.safetensors` lives: `X_adapter/`."""
    path = Path(path)
    return path.with_name(path.name.removesuffix(".safetensors") + "_adapter")


def save_model(
    path: str | Path,
    model: LLMI3D,
    card: dict[str, Any],
    state: dict[str, torch.Tensor] | None = None,
) -> Path:
    """`save_checkpoint`, leaving out what `model.network.config.base` / `hr_base` hold; LoRA in
    peft.
    `state`: the model's full state when it is not `model.state_dict()` (gathered FSDP shards)."""
    from model.loaders.checkpoint import save_checkpoint
    from model.loaders.peft_format import write_peft

    state = model.state_dict() if state is None else state
    skipped = base_parts(model.config)
    if not skipped:
        return save_checkpoint(path, model, card, state=state)[0]

    def is_lora(key: str) -> bool:
        return key.startswith("decoder.") and key.endswith((".lora_A", ".lora_B"))

    own = {
        k: v
        for k, v in state.items()
        if not k.startswith(skipped) and not (k.startswith("decoder.") and "lora_" in k)
    }
    weights, _ = save_checkpoint(path, model, card, state=own)
    factors = {k.removeprefix("decoder."): v for k, v in state.items() if is_lora(k)}
    if factors:
        c = model.config
        layout = "llava" if c.base is not None else "llama"
        write_peft(
            factors, adapter_dir(weights), c.base, c.lora_rank, c.lora_alpha, layout, c.lora_dropout
        )
    return weights


def load_weights(model: LLMI3D, path: str | Path, state: dict[str, Any] | None = None) -> None:
    """Load checkpoint `path` into `model` (built by `build_model` from the same card)."""
    from model.loaders.checkpoint import load_checkpoint, load_state_dict_strict
    from model.loaders.peft_format import import_peft

    if state is None:
        state, _ = load_checkpoint(path)
    skipped = base_parts(model.config)
    if not skipped:
        load_state_dict_strict(model, state)
        return
    load_state_dict_strict(model, state, allow_missing=[*skipped, "lora_"])
    adapter = adapter_dir(path)
    if (adapter / "adapter_config.json").is_file():
        import_peft(model.decoder, adapter)
    elif any(k.startswith("decoder.") and "lora_" in k for k in model.state_dict()):
        raise FileNotFoundError(f"{path}: its LoRA adapter {adapter} is missing")


def load_model(path: str | Path, dtype: torch.dtype = torch.float32) -> tuple[LLMI3D, dict]:
    """(model, card) of checkpoint `path`, built from its card's config (and folders)."""
    from model.loaders.checkpoint import load_checkpoint
    from model.loaders.tokenizers import tokenizer_from_dict

    state, card = load_checkpoint(path)
    if not isinstance(card, dict) or not isinstance(card.get("config"), dict):
        raise ValueError(f"model card of {path} has no 'config' dict")
    # Cards written before the 3D Query readout existed describe the paper's plain heads.
    config = LLMI3DConfig.from_dict({"query_readout": False, **card["config"]})
    tokenizer = None
    if config.base is None and "tokenizer" in card:
        tokenizer = tokenizer_from_dict(card["tokenizer"])
    model = build_model(config, tokenizer, dtype)
    load_weights(model, path, state)
    return model, card


# How a served checkpoint answers VQA (its card's `vqa_answers`): from the grounded boxes
# (model/pipeline/scene_qa.py) or generated by its LLM.
VQA_ANSWERS = ("structured", "generated")


def load_served_checkpoint(
    path: Path, dtype: torch.dtype = torch.float32
) -> tuple[LLMI3D, str, Path | None, str | None]:
    """A checkpoint to serve → (model, its name, the region checkpoint its card names beside
    it, if any, and how its VQA answers are written: the card's `vqa_answers`, one of
    `VQA_ANSWERS`, or None)."""
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    model, card = load_model(path, dtype)
    name = card.get("name") or f"llmi3d-{model.config.name}"
    region = card.get("region_checkpoint")
    if region is not None and not isinstance(region, str):
        raise ValueError(f"model card of {path}: 'region_checkpoint' must be a file name")
    answers = card.get("vqa_answers")
    if answers not in (None, *VQA_ANSWERS):
        raise ValueError(f"model card of {path}: 'vqa_answers' must be one of {VQA_ANSWERS}")
    return model, str(name), None if region is None else path.parent / region, answers
