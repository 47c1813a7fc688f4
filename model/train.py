"""LoRA fine-tuning / training of LLMI3D (DESIGN section 2.5; LLMI3D paper, Sec. 3.4 and 4.1).

The recipe: LoRA adapters on the LLM plus full training of the parts the config names
(`LLMI3DConfig.trainable`), the model's own losses (`LLMI3D.loss`: L1 on (u, v), virtual depth,
sizes, 6D rotation, 2D height and the object-level depth map; cross-entropy on VQA answer text),
AdamW with decoupled weight decay (none on norms, biases and other 1-D parameters), linear warmup
then cosine decay of the learning rate, gradient clipping, gradient accumulation and mixed
precision where the device has it (bf16 autocast; fp16 + GradScaler on CUDA without bf16).

Samples are generated on the fly (`model.data.load_dataset`) and turned into model inputs by
`Grounder.prepare_training` inside DataLoader workers. Every sample is a pure function of its
index (each `__getitem__` runs under an RNG seeded from (seed, index)), and the sampler is an
infinite stream of per-epoch permutations that can start at any offset: so `--resume` continues
exactly, whatever `num_workers` is.

Outputs in `out/`: `checkpoint.safetensors` + `checkpoint.json` (weights + model card),
`optimizer.safetensors` + `trainer_state.json` (optimizer moments, the EMA if any, schedule,
RNG, step, samples seen; no pickles), `metrics.jsonl` (one line per optimizer step) and
`loss_curve.png`. With `ema_decay > 0` also `ema.safetensors` + `ema.json`: the same model with
an exponential moving average of the trainable weights (Polyak averaging), a checkpoint of its
own to evaluate or ship.
A model built from pretrained folders (`config.base` / `hr_base`, model/loaders) writes only
its own tensors there and its LoRA in peft format in `checkpoint_adapter/`.

Under torchrun (`--nproc N`) the run is data-parallel (DDP, or FSDP with `fsdp`), rank 0 writes
every file; model/distributed.py says how the batches are split and why resume works on any
world size.
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import json
import logging
import math
import os
import random
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from torch import nn
from torch.utils.data import DataLoader, Dataset, Sampler

from model import distributed
from model.checkpoint import RUN_CHECKPOINT
from model.data.types import GroundingSample

logger = logging.getLogger(__name__)

PROMPT_KINDS: tuple[str, ...] = ("caption", "box", "point", "vqa")
CHECKPOINT_NAME = RUN_CHECKPOINT  # out/checkpoint.safetensors + out/checkpoint.json
STATE_NAME = "trainer_state.json"
OPTIMIZER_NAME = "optimizer.safetensors"
METRICS_NAME = "metrics.jsonl"
CURVE_NAME = "loss_curve.png"
EMA_NAME = "ema"  # out/ema.safetensors + out/ema.json when ema_decay > 0


@dataclass
class TrainSettings:
    """Everything one training run needs; saved in `trainer_state.json` for `--resume`."""

    config: str = "tiny"  # a registered config name (model/config.py)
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


class WarmupCosine:
    """Learning rate: linear warmup over `warmup` steps, then cosine from `lr` to `lr·min_ratio`.

    `progress` in [0, 1] drives the cosine: steps done / total steps, or the fraction of a time
    budget spent (whichever ends the run first).
    """

    def __init__(self, lr: float, warmup: int, min_ratio: float) -> None:
        self.lr, self.warmup, self.min_ratio = lr, warmup, min_ratio

    def __call__(self, step: int, progress: float) -> float:
        if step < self.warmup:
            return self.lr * (step + 1) / self.warmup
        cosine = 0.5 * (1.0 + math.cos(math.pi * min(max(progress, 0.0), 1.0)))
        return self.lr * (self.min_ratio + (1.0 - self.min_ratio) * cosine)


def build_optimizer(model: nn.Module, settings: TrainSettings) -> torch.optim.AdamW:
    """AdamW over the trainable parameters; no weight decay on 1-D ones (norms, biases, scales)."""
    decay, no_decay = [], []
    for _, param in model.named_parameters():
        if param.requires_grad:
            (decay if param.ndim >= 2 else no_decay).append(param)
    if not decay and not no_decay:
        raise ValueError("the model has no trainable parameters")
    groups = [
        {"params": decay, "weight_decay": settings.weight_decay},
        {"params": no_decay, "weight_decay": 0.0},
    ]
    return torch.optim.AdamW(groups, lr=settings.lr, betas=settings.betas)


# --------------------------------------------------------------------------------------------
# Data: index-deterministic samples and a resumable infinite sampler


@contextlib.contextmanager
def seeded_rng(seed: int) -> Iterator[None]:
    """Run a block under python/numpy/torch RNGs seeded with `seed`, then restore them."""
    py_state, np_state = random.getstate(), np.random.get_state()
    with torch.random.fork_rng(devices=[]):
        random.seed(seed)
        np.random.seed(seed % 2**32)
        torch.manual_seed(seed)
        try:
            yield
        finally:
            random.setstate(py_state)
            np.random.set_state(np_state)


class PreparedSamples(Dataset):
    """`samples[i]` turned into model inputs + targets by `prepare` under an RNG seeded by i."""

    def __init__(self, samples: Sequence[GroundingSample], prepare: Any, seed: int) -> None:
        self.samples, self.prepare, self.seed = samples, prepare, seed

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, index: int) -> Any:
        with seeded_rng(self.seed * 1_000_003 + index):
            return self.prepare(self.samples[index])


class ResumableSampler(Sampler[int]):
    """An endless stream of indices: epoch e is a permutation seeded by (seed, e); the stream
    starts `start` indices in, so a resumed run sees exactly the samples it would have seen."""

    def __init__(self, n: int, seed: int, start: int = 0) -> None:
        if n < 1:
            raise ValueError(f"cannot sample from an empty dataset (n={n})")
        self.n, self.seed, self.start = n, seed, start

    def __iter__(self) -> Iterator[int]:
        epoch, offset = divmod(self.start, self.n)
        while True:
            g = torch.Generator().manual_seed(self.seed * 7919 + epoch)
            order = torch.randperm(self.n, generator=g).tolist()
            yield from order[offset:]
            epoch, offset = epoch + 1, 0

    def __len__(self) -> int:  # DataLoader asks; the stream is endless
        return 2**62


def _seed_worker(worker_id: int) -> None:
    # Samples are seeded per index; this only fixes anything else a worker might draw.
    torch.set_num_threads(1)  # the main process owns the cores for the model
    seed = torch.initial_seed() % 2**32
    random.seed(seed)
    np.random.seed(seed)


def make_loader(
    samples: Sequence[GroundingSample],
    prepare: Any,
    settings: TrainSettings,
    start_sample: int,
    ctx: distributed.DistContext | None = None,
) -> DataLoader:
    """Batches of `settings.batch_size` from the global stream at `start_sample`; under
    torchrun, this rank's slice of each global batch (`distributed.ShardedSampler`)."""
    g = torch.Generator().manual_seed(settings.seed)
    sampler: Sampler[int] = ResumableSampler(len(samples), settings.seed, start_sample)
    if ctx is not None and ctx.enabled:
        sampler = distributed.ShardedSampler(sampler, settings.batch_size, ctx)
    return DataLoader(
        PreparedSamples(samples, prepare, settings.seed),
        batch_size=settings.batch_size,
        sampler=sampler,
        collate_fn=list,  # the model collates on its own device, in the main process
        num_workers=settings.num_workers,
        worker_init_fn=_seed_worker,
        generator=g,
        persistent_workers=False,
        prefetch_factor=4 if settings.num_workers > 0 else None,
    )


# --------------------------------------------------------------------------------------------
# Optimizer / trainer state as safetensors + JSON (no pickles)


def optimizer_to_safetensors(
    optimizer: torch.optim.Optimizer,
) -> tuple[dict[str, torch.Tensor], dict]:
    """Split an optimizer state dict into tensors (`state.{i}.{key}`) and a JSON-ready rest."""
    sd = optimizer.state_dict()
    tensors: dict[str, torch.Tensor] = {}
    scalars: dict[str, dict[str, Any]] = {}
    for idx, state in sd["state"].items():
        for key, value in state.items():
            if isinstance(value, torch.Tensor):
                tensors[f"state.{idx}.{key}"] = value.detach().cpu().contiguous()
            else:
                scalars.setdefault(str(idx), {})[key] = value
    return tensors, {"param_groups": sd["param_groups"], "scalars": scalars}


def optimizer_from_safetensors(
    optimizer: torch.optim.Optimizer, tensors: dict[str, torch.Tensor], meta: dict
) -> None:
    state: dict[int, dict[str, Any]] = {}
    for name, value in tensors.items():
        _, idx, key = name.split(".", 2)
        state.setdefault(int(idx), {})[key] = value
    for idx, extra in meta.get("scalars", {}).items():
        state.setdefault(int(idx), {}).update(extra)
    params = [p for group in optimizer.param_groups for p in group["params"]]
    for idx, entry in state.items():
        if not 0 <= idx < len(params):
            raise ValueError(f"optimizer state for parameter {idx}, but there are {len(params)}")
        for key, value in entry.items():
            if isinstance(value, torch.Tensor) and value.ndim and value.shape != params[idx].shape:
                raise ValueError(
                    f"optimizer state {idx}.{key} has shape {tuple(value.shape)}, "
                    f"parameter has {tuple(params[idx].shape)}"
                )
    optimizer.load_state_dict({"state": state, "param_groups": meta["param_groups"]})


def _rng_state() -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    tensors = {"rng.torch": torch.get_rng_state()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        tensors["rng.cuda"] = torch.cuda.get_rng_state()
    np_state = np.random.get_state()
    py_state = random.getstate()
    meta = {
        "numpy": [np_state[0], np_state[1].tolist(), *np_state[2:]],
        "python": [py_state[0], list(py_state[1]), py_state[2]],
    }
    return tensors, meta


def _set_rng_state(tensors: dict[str, torch.Tensor], meta: dict[str, Any]) -> None:
    torch.set_rng_state(tensors["rng.torch"])
    if "rng.cuda" in tensors and torch.cuda.is_available():
        torch.cuda.set_rng_state(tensors["rng.cuda"])
    kind, keys, pos, has_gauss, gauss = meta["numpy"]
    np.random.set_state((kind, np.asarray(keys, dtype=np.uint32), pos, has_gauss, gauss))
    version, internal, gauss_next = meta["python"]
    random.setstate((version, tuple(internal), gauss_next))


# --------------------------------------------------------------------------------------------
# Weight averaging


class WeightEMA:
    """An exponential moving average of a model's trainable parameters (Polyak averaging).

    After each optimizer step `update` moves the average towards the weights by `1 - d`, with
    `d = min(decay, (1 + n) / (10 + n))` after `n` updates, so early averages are not dominated
    by the starting weights. `applied()` swaps the averages into the model for a block
    (evaluation, saving) and restores the trained weights after it.
    """

    def __init__(self, model: nn.Module, decay: float) -> None:
        if not 0 < decay < 1:
            raise ValueError(f"EMA decay must be in (0, 1), got {decay!r}")
        self.decay = decay
        self.updates = 0
        self.params = {n: p for n, p in model.named_parameters() if p.requires_grad}
        self.shadow = {n: p.detach().float().clone() for n, p in self.params.items()}

    @torch.no_grad()
    def update(self) -> None:
        d = min(self.decay, (1 + self.updates) / (10 + self.updates))
        for name, param in self.params.items():
            self.shadow[name].lerp_(param.detach().float(), 1.0 - d)
        self.updates += 1

    @contextlib.contextmanager
    def applied(self) -> Iterator[None]:
        with torch.no_grad():
            saved = {n: p.detach().clone() for n, p in self.params.items()}
            for name, param in self.params.items():
                param.copy_(self.shadow[name])
        try:
            yield
        finally:
            with torch.no_grad():
                for name, param in self.params.items():
                    param.copy_(saved[name])

    def state_tensors(self) -> dict[str, torch.Tensor]:
        return {f"ema.{n}": t.cpu().contiguous() for n, t in self.shadow.items()}

    def load_state_tensors(self, tensors: dict[str, torch.Tensor], updates: int) -> None:
        names = {k.removeprefix("ema.") for k in tensors if k.startswith("ema.")}
        if names != set(self.shadow):
            missing, extra = sorted(set(self.shadow) - names), sorted(names - set(self.shadow))
            raise ValueError(
                f"EMA state does not match the model: missing {missing}, extra {extra}"
            )
        for name in self.shadow:
            value = tensors[f"ema.{name}"]
            if value.shape != self.shadow[name].shape:
                raise ValueError(f"EMA state {name} has shape {tuple(value.shape)}")
            self.shadow[name] = value.to(self.shadow[name].device, torch.float32).clone()
        self.updates = updates


# --------------------------------------------------------------------------------------------
# The trainer


@dataclass
class TrainResult:
    out: Path
    steps: int
    samples: int
    elapsed_s: float
    final_loss: float
    metrics: dict[str, Any]


class Trainer:
    """One training run: build (or resume) the model, loop, log, checkpoint."""

    def __init__(self, settings: TrainSettings, resume: str | Path | None = None) -> None:
        self.settings = settings
        self.out = Path(settings.out)
        self.out.mkdir(parents=True, exist_ok=True)
        self.device = _resolve_device(settings.device)
        self.dist = distributed.init_from_env(self.device.type)
        if self.dist.enabled and self.device.type == "cuda":
            self.device = torch.device("cuda", self.dist.local_rank)
            torch.cuda.set_device(self.device)
        if settings.threads is not None:
            torch.set_num_threads(settings.threads)
        torch.manual_seed(settings.seed)
        self.grounder = build_grounder(settings, self.device)
        self.model = self.grounder.model
        if settings.grad_checkpointing:
            distributed.enable_gradient_checkpointing(self.model)
        self.model.train()
        # The losses through DDP / FSDP (or the model itself in one process); FSDP shards the
        # parameters in place, so the optimizer is built after it.
        self.loss_fn = distributed.wrap_for_training(self.model, self.dist, settings.fsdp)
        self.optimizer = build_optimizer(self.model, settings)
        self.ema = WeightEMA(self.model, settings.ema_decay) if settings.ema_decay > 0 else None
        self.schedule = WarmupCosine(settings.lr, settings.resolved_warmup, settings.min_lr_ratio)
        self.autocast_dtype, use_scaler = _amp_plan(self.device, settings.amp)
        self.scaler = torch.amp.GradScaler(self.device.type, enabled=use_scaler)
        self.samples = training_samples(settings.data, settings.prompt_kinds, settings.synthetic)
        self.step = 0
        self.samples_seen = 0  # position in the global sample stream (all ranks together)
        self.elapsed_s = 0.0
        self.history: list[dict[str, Any]] = []
        if resume is not None:
            self._load_state(Path(resume))
        n_train = sum(p.numel() for p in self.model.parameters() if p.requires_grad)
        n_all = sum(p.numel() for p in self.model.parameters())
        logger.info(
            "config %s: %d parameters, %d trainable; data %s (%d samples); out %s",
            self.grounder.config.name,
            n_all,
            n_train,
            settings.data,
            len(self.samples),
            self.out,
        )

    # -- state ---------------------------------------------------------------------------

    def _card(self, metrics: dict[str, Any] | None = None) -> dict[str, Any]:
        s = self.settings
        return {
            "name": f"llmi3d-{self.grounder.config.name}",
            "config_name": self.grounder.config.name,
            "config": self.grounder.config.to_dict(),
            "tokenizer": self.model.tokenizer.to_dict(),
            "training": {
                "data": s.data,
                "synthetic": s.synthetic,
                "prompt_kinds": list(s.prompt_kinds),
                "init_from": s.init_from,
                "steps": self.step,
                "samples": self.samples_seen,
                "world_size": self.dist.world_size,
                "fsdp": s.fsdp,
                "time_s": round(self.elapsed_s, 1),
                "batch_size": s.batch_size,
                "grad_accum": s.grad_accum,
                "lr": s.lr,
                "weight_decay": s.weight_decay,
                "lora_rank": self.grounder.config.lora_rank,
                "lora_alpha": self.grounder.config.lora_alpha,
                "trainable": list(self.grounder.config.trainable),
                "device": str(self.device),
                "amp": s.amp,
                "seed": s.seed,
                "ema_decay": s.ema_decay,
                "final_loss": self.history[-1]["total"] if self.history else None,
            },
            "metrics": metrics or {},
        }

    def save(
        self, metrics: dict[str, Any] | None = None, ema_metrics: dict[str, Any] | None = None
    ) -> Path:
        """Write weights + card (and the EMA's), optimizer + trainer state (safetensors / JSON).
        A collective under torchrun: every rank calls it, rank 0 writes."""
        from model.loaders.build import save_model

        path = self.out / f"{CHECKPOINT_NAME}.safetensors"
        model_state = distributed.full_state_dict(self.model, self.dist, self.settings.fsdp)
        opt_tensors, opt_meta = self._optimizer_state()
        if not self.dist.is_main:
            distributed.barrier(self.dist)
            return path
        save_model(path, self.model, self._card(metrics), state=model_state)
        ema_tensors: dict[str, torch.Tensor] = {}
        if self.ema is not None:
            with self.ema.applied():
                save_model(
                    self.out / f"{EMA_NAME}.safetensors", self.model, self._card(ema_metrics)
                )
            ema_tensors = self.ema.state_tensors()
        rng_tensors, rng_meta = _rng_state()
        tmp_opt = self.out / (OPTIMIZER_NAME + ".tmp")
        save_file({**opt_tensors, **rng_tensors, **ema_tensors}, str(tmp_opt))
        tmp_opt.replace(self.out / OPTIMIZER_NAME)
        state = {
            "settings": self.settings.to_dict(),
            "step": self.step,
            "samples": self.samples_seen,
            "world_size": self.dist.world_size,
            "global_batch": self.settings.samples_per_step * self.dist.world_size,
            "elapsed_s": self.elapsed_s,
            "optimizer": opt_meta,
            "scaler": self.scaler.state_dict() if self.scaler.is_enabled() else None,
            "rng": rng_meta,
            "ema_updates": self.ema.updates if self.ema is not None else None,
        }
        tmp = self.out / (STATE_NAME + ".tmp")
        tmp.write_text(json.dumps(state))
        tmp.replace(self.out / STATE_NAME)
        distributed.barrier(self.dist)
        return path

    def _optimizer_state(self) -> tuple[dict[str, torch.Tensor], dict]:
        """The optimizer state as tensors + JSON (whole under DDP: every rank holds it all)."""
        if self.settings.fsdp and self.dist.enabled:
            from torch.distributed.checkpoint.state_dict import (
                StateDictOptions,
                get_optimizer_state_dict,
            )

            options = StateDictOptions(full_state_dict=True, cpu_offload=True)
            full = get_optimizer_state_dict(self.model, self.optimizer, options=options)
            # Gathered on rank 0 only (the other ranks get an empty dict).
            tensors = {
                f"fsdp.{name}.{key}": value
                for name, entry in full.get("state", {}).items()
                for key, value in entry.items()
                if isinstance(value, torch.Tensor)
            }
            return tensors, {"fsdp": True, "param_groups": full.get("param_groups", [])}
        return optimizer_to_safetensors(self.optimizer)

    def _load_state(self, run_dir: Path) -> None:
        from model.loaders.build import load_weights

        state_path = run_dir / STATE_NAME
        if not state_path.is_file():
            raise ValueError(f"--resume: no {STATE_NAME} in {run_dir}")
        state = json.loads(state_path.read_text())
        if state["optimizer"].get("fsdp"):
            raise ValueError(
                f"--resume: {run_dir} was trained with fsdp; resuming FSDP runs is not "
                "implemented yet (its checkpoint.safetensors + adapter can start a new run)"
            )
        load_weights(self.model, run_dir / f"{CHECKPOINT_NAME}.safetensors")
        tensors = load_file(str(run_dir / OPTIMIZER_NAME))
        opt = {k: v for k, v in tensors.items() if k.startswith("state.")}
        optimizer_from_safetensors(self.optimizer, opt, state["optimizer"])
        if state.get("scaler") and self.scaler.is_enabled():
            self.scaler.load_state_dict(state["scaler"])
        _set_rng_state({k: v for k, v in tensors.items() if k.startswith("rng.")}, state["rng"])
        if self.ema is not None:
            self.ema.load_state_tensors(tensors, int(state.get("ema_updates") or 0))
        world = self.dist.world_size
        saved_batch = int(state.get("global_batch", self.settings.samples_per_step))
        if saved_batch != self.global_batch:
            # Another world size: keep the global batch (so the run continues as it was).
            per_rank, rest = divmod(saved_batch, world * self.settings.grad_accum)
            if rest or per_rank < 1:
                raise ValueError(
                    f"--resume: the run's global batch {saved_batch} does not split over "
                    f"{world} processes × grad_accum {self.settings.grad_accum}"
                )
            logger.info("resuming on %d processes: batch %d per process", world, per_rank)
            self.settings.batch_size = per_rank
        self.step = int(state["step"])
        # Runs saved before the sample count was recorded ran in one process.
        self.samples_seen = int(state.get("samples", self.step * self.settings.samples_per_step))
        self.elapsed_s = float(state["elapsed_s"])
        self.history = [r for r in _read_metrics(self.out / METRICS_NAME) if r["step"] <= self.step]
        _write_metrics(self.out / METRICS_NAME, self.history)
        logger.info("resumed %s at step %d (%.0f s trained)", run_dir, self.step, self.elapsed_s)

    # -- loop ----------------------------------------------------------------------------

    def _progress(self) -> float:
        s = self.settings
        parts = []
        if s.steps is not None:
            parts.append(self.step / s.steps)
        if s.time_budget_min is not None:
            parts.append(self.elapsed_s / (60.0 * s.time_budget_min))
        return max(parts)

    def _done(self) -> bool:
        return self._progress() >= 1.0

    @property
    def global_batch(self) -> int:
        return self.settings.samples_per_step * self.dist.world_size

    def _micro_step(self, items: list[Any]) -> dict[str, float]:
        batch = self.model.collate(items)  # on the model's device
        with torch.autocast(
            self.device.type,
            dtype=self.autocast_dtype or torch.float32,
            enabled=self.autocast_dtype is not None,
        ):
            losses = self.loss_fn(batch)
        total = losses["total"]
        if not torch.isfinite(total):
            raise FloatingPointError(f"non-finite loss at step {self.step}: {total.item()}")
        self.scaler.scale(total / self.settings.grad_accum).backward()
        return {k: float(v.detach()) for k, v in losses.items()}

    def train(self, until_step: int | None = None) -> TrainResult:
        """Train until the step / time budget is spent (or `until_step`, as if interrupted there:
        the state is saved and `--resume` continues). Ctrl-C also saves before it stops."""
        s = self.settings
        loader = make_loader(
            self.samples,
            self.grounder.prepare_training,
            s,
            start_sample=self.samples_seen,
            ctx=self.dist,
        )
        batches = iter(loader)
        bar = _progress_bar(s, self.step)
        trainable = [p for p in self.model.parameters() if p.requires_grad]
        last_save = self.step
        try:
            while not self._done() and (until_step is None or self.step < until_step):
                t0 = time.perf_counter()
                lr = self.schedule(self.step, self._progress())
                for group in self.optimizer.param_groups:
                    group["lr"] = lr
                terms: dict[str, float] = {}
                for _ in range(s.grad_accum):
                    for key, value in self._micro_step(next(batches)).items():
                        terms[key] = terms.get(key, 0.0) + value / s.grad_accum
                self.scaler.unscale_(self.optimizer)
                grad_norm = (
                    float(torch.nn.utils.clip_grad_norm_(trainable, s.grad_clip))
                    if s.grad_clip > 0
                    else float("nan")
                )
                self.scaler.step(self.optimizer)
                self.scaler.update()
                self.optimizer.zero_grad(set_to_none=True)
                if self.ema is not None:
                    self.ema.update()
                terms = distributed.mean_over_ranks(terms, self.dist)
                # Every rank stops at the same step: the slowest rank's clock decides.
                dt = distributed.max_over_ranks(time.perf_counter() - t0, self.dist)
                self.step += 1
                self.samples_seen += self.global_batch
                self.elapsed_s += dt
                record = {
                    "step": self.step,
                    **{k: round(v, 6) for k, v in terms.items()},
                    "lr": lr,
                    "grad_norm": round(grad_norm, 4),
                    "samples_per_s": round(self.global_batch / dt, 2),
                    "elapsed_s": round(self.elapsed_s, 2),
                }
                self.history.append(record)
                if self.dist.is_main:
                    _append_metrics(self.out / METRICS_NAME, record)
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(
                        loss=f"{terms['total']:.3f}", sps=f"{record['samples_per_s']:.1f}"
                    )
                if self.step - last_save >= s.checkpoint_every:
                    self.save()
                    last_save = self.step
        except KeyboardInterrupt:
            logger.warning("interrupted at step %d: saving %s for --resume", self.step, self.out)
            self.save()
            raise
        finally:
            if bar is not None:
                bar.close()
            del batches  # stop DataLoader workers
        finished = self._done()
        metrics = self.evaluate() if s.eval_data and finished else {}
        ema_metrics: dict[str, Any] = {}
        if self.ema is not None and s.eval_data and finished:
            with self.ema.applied():
                ema_metrics = self.evaluate()
        self.save(metrics, ema_metrics)
        if s.plot and self.dist.is_main:
            plot_loss_curve(self.history, self.out / CURVE_NAME)
        return TrainResult(
            out=self.out,
            steps=self.step,
            samples=self.samples_seen,
            elapsed_s=self.elapsed_s,
            final_loss=self.history[-1]["total"] if self.history else float("nan"),
            metrics=metrics,
        )

    def evaluate(self) -> dict[str, Any]:
        """Held-out metrics per prompt kind (`eval_data`, `eval_prompts`) for the model card."""
        from model.evaluate import evaluate

        s = self.settings
        assert s.eval_data is not None
        self.model.eval()
        results: dict[str, Any] = {"data": s.eval_data}
        try:
            with torch.inference_mode():
                for kind in s.eval_prompts:
                    samples = eval_samples(s.eval_data, kind, s.synthetic)
                    m = evaluate(self.grounder, samples, kind, batch_size=s.batch_size)
                    results[kind] = json_safe({k: v for k, v in m.items() if k != "per_category"})
                    logger.info(
                        "eval %s: Acc@0.25 %.3f Acc@0.5 %.3f (n=%d)",
                        kind,
                        m["Acc@0.25"],
                        m["Acc@0.5"],
                        m["n"],
                    )
        finally:
            self.model.train()
        return results


def train(settings: TrainSettings, resume: str | Path | None = None) -> TrainResult:
    """Run (or resume) one training run; see `TrainSettings`."""
    return Trainer(settings, resume).train()


def load_settings(run_dir: str | Path) -> TrainSettings:
    """The settings a run in `run_dir` was started with (for `--resume`)."""
    path = Path(run_dir) / STATE_NAME
    if not path.is_file():
        raise ValueError(f"--resume: {run_dir} has no {STATE_NAME} (not a training run directory)")
    return TrainSettings.from_dict(json.loads(path.read_text())["settings"])


# --------------------------------------------------------------------------------------------
# model and data construction


def build_grounder(settings: TrainSettings, device: torch.device) -> Any:
    """A trainable `Grounder`: a fresh `settings.config` (+ overrides), or `settings.init_from`.

    From a checkpoint, its LoRA update is merged into the base weights and fresh adapters (B = 0,
    so the function is unchanged) are trained on top, at the (possibly overridden) rank.
    """
    from model.checkpoint import load_checkpoint, load_state_dict_strict, resolve_checkpoint
    from model.config import LLMI3DConfig
    from model.heads import head_keys
    from model.inference import Grounder
    from model.llmi3d import LLMI3D
    from model.lora import merge_lora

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


def record_metrics(checkpoint: str | Path, key: str, metrics: dict[str, Any]) -> Path:
    """Store `metrics` under `card["metrics"][key]` of checkpoint `X` (its weights unchanged).

    The read-modify-write holds an exclusive lock on `<card>.lock`, so evaluations recording
    into one card at the same time (one per prompt kind, say) all keep their metrics."""
    from model.checkpoint import checkpoint_paths, read_model_card

    _, card_path = checkpoint_paths(checkpoint)
    with _locked(card_path.with_name(card_path.name + ".lock")):
        card = read_model_card(checkpoint)
        card["metrics"][key] = json_safe(metrics)
        tmp = card_path.with_name(f"{card_path.name}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps(card, indent=2, sort_keys=True) + "\n")
        tmp.replace(card_path)
    return card_path


@contextlib.contextmanager
def _locked(path: Path) -> Iterator[None]:
    """An exclusive advisory lock on `path` (created if missing) for the `with` block."""
    with open(path, "a") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def load_grounder(name_or_path: str, device: str = "cpu") -> Any:
    """`Grounder.from_pretrained`, also accepting a training run directory."""
    from model.inference import Grounder

    return Grounder.from_pretrained(name_or_path, device=device)  # resolves run directories


# --------------------------------------------------------------------------------------------
# helpers


def _resolve_device(name: str) -> torch.device:
    if name not in ("cpu", "cuda") and not name.startswith("cuda:"):
        raise ValueError(f"device must be cpu or cuda[:N], got {name!r}")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"device {name!r} requested but CUDA is not available")
    return torch.device(name)


def _amp_plan(device: torch.device, amp: bool) -> tuple[torch.dtype | None, bool]:
    """(autocast dtype or None, use a GradScaler)."""
    if not amp:
        return None, False
    if device.type == "cuda":
        if torch.cuda.is_bf16_supported():
            return torch.bfloat16, False
        return torch.float16, True
    return torch.bfloat16, False


def _progress_bar(settings: TrainSettings, initial: int) -> Any:
    if not settings.progress:
        return None
    from tqdm import tqdm

    return tqdm(total=settings.steps, initial=initial, unit="step", dynamic_ncols=True)


def json_safe(value: Any) -> Any:
    """NaN / inf -> None, recursively (JSON has no NaN)."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    return value


def _append_metrics(path: Path, record: dict[str, Any]) -> None:
    with path.open("a") as f:
        f.write(json.dumps(record) + "\n")


def _read_metrics(path: Path) -> list[dict[str, Any]]:
    if not path.is_file():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _write_metrics(path: Path, records: list[dict[str, Any]]) -> None:
    path.write_text("".join(json.dumps(r) + "\n" for r in records))


def plot_loss_curve(history: Sequence[dict[str, Any]], path: Path) -> None:
    """Total loss (and its terms) per optimizer step, log-scale, with a moving average."""
    if not history:
        return
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = np.array([r["step"] for r in history])
    fig, ax = plt.subplots(figsize=(7, 4), dpi=110)
    skip = {"step", "lr", "grad_norm", "samples_per_s", "elapsed_s"}
    terms = sorted({k for r in history for k in r} - skip, key=lambda k: (k == "total", k))
    window = max(1, len(history) // 50)
    kernel = np.ones(window)
    for key in terms:
        # A term can be absent from a step (e.g. "text" without VQA rows): average what is there.
        values = np.array([r.get(key, np.nan) for r in history], dtype=float)
        present = np.isfinite(values)
        sums = np.convolve(np.where(present, values, 0.0), kernel, mode="valid")
        counts = np.convolve(present.astype(float), kernel, mode="valid")
        with np.errstate(invalid="ignore", divide="ignore"):
            smooth = np.where(counts > 0, sums / counts, np.nan)
        ax.plot(steps[window - 1 :], smooth, lw=2.0 if key == "total" else 1.0, label=key)
    ax.set_yscale("log")
    ax.set_xlabel("optimizer step")
    ax.set_ylabel(f"loss (moving average over {window} steps)")
    ax.legend(fontsize=7, ncol=3)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
