"""What a training run starts from: the grounder its settings build (a registry config, a
checkpoint to fine-tune or a LLaVA-1.5 folder), its training and evaluation samples, the device.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from model.data.types import GroundingSample
from model.training.settings import PROMPT_KINDS, TrainSettings

logger = logging.getLogger(__name__)


def build_grounder(settings: TrainSettings, device: torch.device) -> Any:
    """A trainable `Grounder`: a fresh `settings.config` (+ overrides), or `settings.init_from`.

    From a checkpoint, its LoRA update is merged into the base weights and fresh adapters (B = 0,
    so the function is unchanged) are trained on top, at the (possibly overridden) rank.
    """
    from model.loaders.checkpoint import load_checkpoint, load_state_dict_strict, resolve_checkpoint
    from model.network.config import LLMI3DConfig
    from model.network.heads import head_keys
    from model.network.llmi3d import LLMI3D
    from model.network.lora import merge_lora
    from model.pipeline.grounder import Grounder

    if settings.init_from is None:
        from model.loaders.build import build_model

        config = LLMI3DConfig.from_name(settings.config, **settings.overrides)
        # Under --amp the frozen pretrained parts (from config.base / hr_base) are stored in
        # bfloat16: a 7B LLM in 14 GB instead of 28; what trains stays float32.
        frozen = torch.bfloat16 if settings.amp else torch.float32
        return Grounder(build_model(config, dtype=frozen), device=device)
    path = resolve_checkpoint(settings.init_from)
    if path is None:
        raise FileNotFoundError(f"no checkpoint for --init-from {settings.init_from!r}")
    state, card = load_checkpoint(path)
    if card["config"].get("base") or card["config"].get("hr_base"):
        raise ValueError(
            f"--from {path}: continuing a model built from pretrained folders is not supported; "
            "--resume its run directory instead"
        )
    base = LLMI3D(LLMI3DConfig.from_dict(card["config"]))
    load_state_dict_strict(base, state)
    merge_lora(base)
    state = {k: v for k, v in base.state_dict().items() if "lora_" not in k}
    config = base.config.replace(**settings.overrides)
    model = LLMI3D(config)
    allow_missing: tuple[str, ...] = ("lora_",)
    if config.dense_heads and not base.config.dense_heads:
        # Turning the dense heads on: they start fresh, and the MLPs' last layers restart at
        # zero because they now predict a residual on the dense read-out, not the whole value.
        state = {k: v for k, v in state.items() if not _is_head_output(k)}
        allow_missing += ("heads.dense.", *(f"heads.heads.{k}.2." for k in head_keys(config)))
        logger.info("dense heads added to %s: new dense maps, residual MLP outputs", path)
    if config.dense_context and not base.config.dense_context and base.config.dense_heads:
        # Context channels added after the map's: zero weights, so the function is unchanged.
        key = "heads.dense.net.0.weight"
        w = state[key]  # (out, map_dim, 3, 3)
        extra = model.state_dict()[key].shape[1] - w.shape[1]
        state[key] = torch.cat([w, w.new_zeros(w.shape[0], extra, *w.shape[2:])], dim=1)
        logger.info("dense context added to %s: %d zero-initialised input channels", path, extra)
    load_state_dict_strict(model, state, allow_missing=allow_missing)
    return Grounder(model, device=device)


def _is_head_output(key: str) -> bool:
    """A state-dict key of the last layer of one of BoxHeads' MLPs."""
    parts = key.split(".")
    return len(parts) == 5 and parts[:2] == ["heads", "heads"] and parts[3] == "2"


def synthetic_config(overrides: dict[str, Any]) -> Any:
    from model.data.synthetic import SyntheticConfig

    fields = {f.name for f in dataclasses.fields(SyntheticConfig)}
    unknown = sorted(set(overrides) - fields)
    if unknown:
        raise ValueError(f"unknown synthetic data settings {unknown}; known: {sorted(fields)}")
    values = {k: tuple(v) if isinstance(v, list) else v for k, v in overrides.items()}
    return SyntheticConfig(**values)


def training_samples(
    spec: str, kinds: Sequence[str], synthetic: dict[str, Any] | None = None
) -> Sequence[GroundingSample]:
    """The samples a data spec names (`model.data.load_dataset`): `synthetic:SEED:N` (generated
    on the fly, prompts of `kinds`, `synthetic` replacing SyntheticConfig fields) or an Omni3D /
    mono3d JSON file, whose caption samples are repeated as box / point prompts (the object's
    2D box / projected centre) for those kinds. JSON data has no VQA answers."""
    from model.data import load_dataset

    kinds = tuple(kinds)
    if spec.startswith("synthetic"):
        return load_dataset(spec, config=synthetic_config(synthetic or {}), prompt_kinds=kinds)
    if synthetic:
        raise ValueError(f"synthetic data settings given for non-synthetic data {spec!r}")
    if not Path(spec.removeprefix("real:")).is_file():
        raise ValueError(
            f"bad data spec {spec!r}: expected synthetic:SEED:N, real:JSON or a JSON file"
        )
    if "vqa" in kinds and len(kinds) == 1:
        raise ValueError(f"{spec} has no VQA questions/answers; use caption, box or point")
    samples = []
    for sample in load_dataset(spec):
        obj = sample.object
        for kind in kinds:
            if kind == "vqa":
                continue
            samples.append(
                dataclasses.replace(
                    sample,
                    kind=kind,
                    box_2d=tuple(float(x) for x in obj.bbox_2d) if kind == "box" else None,
                    point_2d=tuple(float(x) for x in obj.center_2d) if kind == "point" else None,
                )
            )
    if not samples:
        raise ValueError(f"{spec} holds no annotated objects")
    return samples


def eval_samples(
    spec: str, kind: str, synthetic: dict[str, Any] | None = None
) -> Sequence[GroundingSample]:
    """Evaluation samples of one prompt kind (see `training_samples`)."""
    if kind not in PROMPT_KINDS:
        raise ValueError(f"prompt must be one of {PROMPT_KINDS}, got {kind!r}")
    return training_samples(spec, (kind,), synthetic)


def load_grounder(name_or_path: str, device: str = "cpu") -> Any:
    """`Grounder.from_pretrained`, also accepting a training run directory."""
    from model.pipeline.grounder import Grounder

    return Grounder.from_pretrained(name_or_path, device=device)  # resolves run directories


def resolve_device(name: str) -> torch.device:
    if name not in ("cpu", "cuda") and not name.startswith("cuda:"):
        raise ValueError(f"device must be cpu or cuda[:N], got {name!r}")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"device {name!r} requested but CUDA is not available")
    return torch.device(name)
