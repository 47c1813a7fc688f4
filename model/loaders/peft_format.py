"""LoRA adapters in peft's format (DESIGN section 7): `adapter_config.json` +
`adapter_model.safetensors`, readable by `peft.PeftModel.from_pretrained` on the same base.

Our `LoRALinear` is peft's LoRA: y = x Wᵀ + (alpha / r) · x Aᵀ Bᵀ, A (r, in), B (out, r), so the
factors transfer unchanged; only the names differ. Per layer i and target:

    blocks.i.attn.{q,k,v,proj}.lora_X  <-> PREFIX.layers.i.self_attn.{q,k,v,o}_proj.lora_X.weight
    blocks.i.mlp.{fc1,fc3,fc2}.lora_X  <-> PREFIX.layers.i.mlp.{gate,up,down}_proj.lora_X.weight

(X = A or B)

PREFIX is `base_model.model.model` for a `LlamaForCausalLM` base and
`base_model.model.model.language_model` for a `LlavaForConditionalGeneration` one (transformers
>= 4.52; the older `base_model.model.language_model.model` is read too). For a LLaVA base the
config's `target_modules` is a regex on the language model, so peft leaves CLIP's q/k/v alone.

What peft variants we do not implement (rsLoRA, DoRA, biases, per-layer ranks, fan_in_fan_out)
are refused on import.
"""

from __future__ import annotations

import json
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file
from torch import nn

from model.network.lora import LoRALinear

ADAPTER_CONFIG = "adapter_config.json"
ADAPTER_WEIGHTS = "adapter_model.safetensors"
# Our LoRA target name -> LLaMA's module name (and where it sits in a layer).
PEFT_NAMES = {
    "q": "self_attn.q_proj",
    "k": "self_attn.k_proj",
    "v": "self_attn.v_proj",
    "proj": "self_attn.o_proj",
    "fc1": "mlp.gate_proj",
    "fc3": "mlp.up_proj",
    "fc2": "mlp.down_proj",
}
PREFIXES = {
    "llama": "base_model.model.model",
    "llava": "base_model.model.model.language_model",
}
_OLD_LLAVA_PREFIX = "base_model.model.language_model.model"
_PEFT_KEY = re.compile(r"(.+)\.layers\.(\d+)\.(self_attn|mlp)\.(\w+)\.lora_([AB])\.weight")


def _adapters(decoder: nn.Module) -> dict[str, LoRALinear]:
    return {n: m for n, m in decoder.named_modules() if isinstance(m, LoRALinear)}


def export_peft(
    decoder: nn.Module,
    out_dir: str | Path,
    base: str | None,
    layout: str = "llama",
    dropout: float = 0.0,
) -> Path:
    """Write the decoder's LoRA factors as a peft adapter in `out_dir`; returns the folder."""
    adapters = _adapters(decoder)
    if not adapters:
        raise ValueError("the decoder has no LoRA adapters to export")
    if any(m.merged for m in adapters.values()):
        raise ValueError("LoRA is merged into the base weights: unmerge before exporting")
    ranks = {m.rank for m in adapters.values()}
    alphas = {m.alpha for m in adapters.values()}
    assert len(ranks) == 1 and len(alphas) == 1, "one rank and alpha for every adapter"
    factors = {
        f"{name}.lora_{ab}": getattr(m, f"lora_{ab}") for name, m in adapters.items() for ab in "AB"
    }
    return write_peft(factors, out_dir, base, ranks.pop(), alphas.pop(), layout, dropout)


def write_peft(
    factors: Mapping[str, torch.Tensor],
    out_dir: str | Path,
    base: str | None,
    rank: int,
    alpha: float,
    layout: str = "llama",
    dropout: float = 0.0,
) -> Path:
    """`factors` {"blocks.i.attn.q.lora_A": (r, in), ...} (decoder names) as a peft adapter."""
    if layout not in PREFIXES:
        raise ValueError(f"layout must be one of {sorted(PREFIXES)}, got {layout!r}")
    prefix = PREFIXES[layout]
    tensors: dict[str, torch.Tensor] = {}
    targets: set[str] = set()
    for name, value in factors.items():
        match = re.fullmatch(r"blocks\.(\d+)\.(attn|mlp)\.(\w+)\.lora_([AB])", name)
        assert match is not None, f"LoRA factor {name}, outside the transformer blocks"
        theirs = PEFT_NAMES[match[3]]
        targets.add(theirs.rpartition(".")[2])
        key = f"{prefix}.layers.{match[1]}.{theirs}.lora_{match[4]}.weight"
        tensors[key] = value.detach().float().contiguous().cpu()
    names = sorted(targets)
    target_modules: Any = names
    if layout == "llava":  # only the language model's projections, not CLIP's q/k/v
        target_modules = rf".*language_model.*\.({'|'.join(names)})"
    config = {
        "peft_type": "LORA",
        "task_type": "CAUSAL_LM" if layout == "llama" else None,
        "base_model_name_or_path": base,
        "r": int(rank),
        "lora_alpha": float(alpha),
        "lora_dropout": dropout,
        "target_modules": target_modules,
        "bias": "none",
        "fan_in_fan_out": False,
        "inference_mode": True,
        "init_lora_weights": True,
        "use_rslora": False,
        "use_dora": False,
        "modules_to_save": None,
        "layers_to_transform": None,
        "rank_pattern": {},
        "alpha_pattern": {},
    }
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    save_file(tensors, str(out / ADAPTER_WEIGHTS), metadata={"format": "pt"})
    (out / ADAPTER_CONFIG).write_text(json.dumps(config, indent=2) + "\n")
    return out


def read_adapter_config(adapter_dir: str | Path) -> dict[str, Any]:
    """A peft LoRA config this project represents exactly, or ValueError naming what it is not."""
    path = Path(adapter_dir) / ADAPTER_CONFIG
    if not path.is_file():
        raise FileNotFoundError(f"no {ADAPTER_CONFIG} in {adapter_dir}: not a peft adapter")
    config = json.loads(path.read_text())
    if config.get("peft_type") != "LORA":
        raise ValueError(f"{path}: peft_type {config.get('peft_type')!r} is not LORA")
    unsupported = {
        "use_rslora": bool(config.get("use_rslora")),
        "use_dora": bool(config.get("use_dora")),
        "bias": config.get("bias", "none") != "none",
        "fan_in_fan_out": bool(config.get("fan_in_fan_out")),
        "rank_pattern": bool(config.get("rank_pattern")),
        "alpha_pattern": bool(config.get("alpha_pattern")),
        "modules_to_save": bool(config.get("modules_to_save")),
    }
    refused = [k for k, bad in unsupported.items() if bad]
    if refused:
        raise ValueError(f"{path}: LoRA variants not implemented here: {refused}")
    return config


def import_peft(decoder: nn.Module, adapter_dir: str | Path) -> int:
    """Load a peft LoRA adapter into the decoder's `LoRALinear`s (same rank and alpha, the
    same targets); returns how many layers were filled. Every adapter of the decoder must get
    its factors and every tensor of the file must find its layer."""
    config = read_adapter_config(adapter_dir)
    adapters = _adapters(decoder)
    if not adapters:
        raise ValueError(
            "the decoder has no LoRA adapters (build it with lora_rank = the adapter's r)"
        )
    some = next(iter(adapters.values()))
    if (some.rank, some.alpha) != (int(config["r"]), float(config["lora_alpha"])):
        raise ValueError(
            f"adapter r={config['r']} alpha={config['lora_alpha']} but the model has "
            f"r={some.rank} alpha={some.alpha}: set lora_rank / lora_alpha to the adapter's"
        )
    ours_of = {theirs: ours for ours, theirs in PEFT_NAMES.items()}
    tensors = load_file(str(Path(adapter_dir) / ADAPTER_WEIGHTS))
    filled: set[str] = set()
    with torch.no_grad():
        for key, value in tensors.items():
            match = _PEFT_KEY.fullmatch(key.replace(".default.", "."))
            if match is None or match[1] not in (*PREFIXES.values(), _OLD_LLAVA_PREFIX):
                raise ValueError(f"{key}: not a LoRA factor of a LLaMA layer")
            theirs = f"{match[3]}.{match[4]}"
            block = "attn" if match[3] == "self_attn" else "mlp"
            name = f"blocks.{match[2]}.{block}.{ours_of.get(theirs, theirs)}"
            if name not in adapters:
                raise ValueError(f"{key}: the model has no LoRA on {name}")
            param = getattr(adapters[name], f"lora_{match[5]}")
            if param.shape != value.shape:
                raise ValueError(f"{key}: shape {tuple(value.shape)} vs {tuple(param.shape)}")
            param.copy_(value.to(param.dtype))
            filled.add(f"{name}.{match[5]}")
    missing = sorted({f"{n}.{ab}" for n in adapters for ab in "AB"} - filled)
    if missing:
        raise ValueError(f"the adapter lacks factors for {missing[:5]} ({len(missing)} in all)")
    return len(adapters)
