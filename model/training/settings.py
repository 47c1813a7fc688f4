"""The training run's settings (`llmi3d train`): `TrainSettings`, command-line overrides, and the
settings a run directory recorded.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from model.loaders.checkpoint import RUN_CHECKPOINT

PROMPT_KINDS: tuple[str, ...] = ("caption", "box", "point", "vqa")


@dataclass
class TrainSettings:
    """Everything one training run needs; saved in `trainer_state.json` for `--resume`."""

    config: str = "tiny"  # a registered config name (model/network/config.py)
    overrides: dict[str, Any] = field(default_factory=dict)  # config fields replaced (--set)
    init_from: str | None = None  # a checkpoint name or path to start from (--from)
    data: str = "synthetic:0:1000000"  # `model.data.load_dataset` spec
    prompt_kinds: tuple[str, ...] = PROMPT_KINDS
    steps: int | None = None  # optimizer steps; None = until `time_budget_min`
    time_budget_min: float | None = None
    batch_size: int = 16
    grad_accum: int = 1
    lr: float = 1e-3
    min_lr_ratio: float = 0.1  # the cosine decays to lr · min_lr_ratio
    warmup_steps: int | None = None  # None: 5% of `steps` (or 30 steps under a time budget)
    weight_decay: float = 0.05
    betas: tuple[float, float] = (0.9, 0.95)
    grad_clip: float = 1.0  # max global grad norm; 0 = off
    ema_decay: float = 0.0  # > 0: keep an EMA of the trainable weights (e.g. 0.999); 0 = off
    device: str = "cpu"
    amp: bool = False  # bf16 autocast (CPU/CUDA), fp16 + GradScaler on CUDA without bf16
    fsdp: bool = False  # under torchrun: shard the model with FSDP2 instead of DDP replicas
    grad_checkpointing: bool = False  # recompute LLM/CLIP block activations in backward
    num_workers: int = 0
    threads: int | None = None  # torch intra-op threads; 1 is far faster on a crowded CPU
    seed: int = 0
    out: str = "runs/train"
    checkpoint_every: int = 200  # optimizer steps between checkpoints
    eval_data: str | None = None  # held-out spec evaluated at the end, recorded in the card
    eval_prompts: tuple[str, ...] = ("caption",)
    synthetic: dict[str, Any] = field(default_factory=dict)  # SyntheticConfig fields replaced
    progress: bool = True  # tqdm bar
    plot: bool = True  # write loss_curve.png at the end

    def __post_init__(self) -> None:
        self.prompt_kinds = tuple(self.prompt_kinds)
        self.eval_prompts = tuple(self.eval_prompts)
        self.betas = (float(self.betas[0]), float(self.betas[1]))
        if self.steps is None and self.time_budget_min is None:
            raise ValueError("give steps or time_budget_min (or both)")
        if self.steps is not None and (not isinstance(self.steps, int) or self.steps < 1):
            raise ValueError(f"steps must be a positive int, got {self.steps!r}")
        if self.time_budget_min is not None and not self.time_budget_min > 0:
            raise ValueError(f"time_budget_min must be > 0, got {self.time_budget_min!r}")
        for key in ("batch_size", "grad_accum", "checkpoint_every"):
            value = getattr(self, key)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"{key} must be a positive int, got {value!r}")
        if not (math.isfinite(self.lr) and self.lr > 0):
            raise ValueError(f"lr must be > 0, got {self.lr!r}")
        if not 0 <= self.min_lr_ratio <= 1:
            raise ValueError(f"min_lr_ratio must be in [0, 1], got {self.min_lr_ratio!r}")
        if self.weight_decay < 0 or self.grad_clip < 0:
            raise ValueError(
                "weight_decay and grad_clip must be >= 0, got "
                f"{self.weight_decay}, {self.grad_clip}"
            )
        if not 0 <= self.ema_decay < 1:
            raise ValueError(f"ema_decay must be in [0, 1), got {self.ema_decay!r}")
        if self.fsdp and self.ema_decay > 0:
            raise ValueError("ema_decay is not supported with fsdp (the EMA would be sharded)")
        if self.threads is not None and (not isinstance(self.threads, int) or self.threads < 1):
            raise ValueError(f"threads must be a positive int, got {self.threads!r}")
        if self.num_workers < 0:
            raise ValueError(f"num_workers must be >= 0, got {self.num_workers}")
        if self.warmup_steps is not None and self.warmup_steps < 0:
            raise ValueError(f"warmup_steps must be >= 0, got {self.warmup_steps}")
        for kinds, name in (
            (self.prompt_kinds, "prompt_kinds"),
            (self.eval_prompts, "eval_prompts"),
        ):
            bad = [k for k in kinds if k not in PROMPT_KINDS]
            if not kinds or bad:
                raise ValueError(
                    f"{name} must be a non-empty subset of {PROMPT_KINDS}, got {kinds}"
                )

    @property
    def samples_per_step(self) -> int:
        return self.batch_size * self.grad_accum

    @property
    def resolved_warmup(self) -> int:
        if self.warmup_steps is not None:
            return self.warmup_steps
        return max(1, self.steps // 20) if self.steps is not None else 30

    def to_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        for key in ("prompt_kinds", "eval_prompts", "betas"):
            out[key] = list(out[key])
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainSettings:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ValueError(f"unknown training settings {unknown}")
        return cls(**data)


def parse_overrides(items: Sequence[str]) -> dict[str, Any]:
    """`["depth_mode=virtual", "use_secba=false", "lora_rank=8"]` -> a dict of config fields.

    Values parse as JSON where they can (numbers, booleans, lists), else stay strings.
    """
    out: dict[str, Any] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"--set expects key=value, got {item!r}")
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        out[key.strip()] = value
    return out


def load_settings(run_dir: str | Path) -> TrainSettings:
    """The settings a run in `run_dir` was started with (for `--resume`)."""
    path = Path(run_dir) / STATE_NAME
    if not path.is_file():
        raise ValueError(f"--resume: {run_dir} has no {STATE_NAME} (not a training run directory)")
    return TrainSettings.from_dict(json.loads(path.read_text())["settings"])


CHECKPOINT_NAME = RUN_CHECKPOINT  # out/checkpoint.safetensors + out/checkpoint.json


STATE_NAME = "trainer_state.json"


OPTIMIZER_NAME = "optimizer.safetensors"


METRICS_NAME = "metrics.jsonl"


CURVE_NAME = "loss_curve.png"


EMA_NAME = "ema"  # out/ema.safetensors + out/ema.json when ema_decay > 0
