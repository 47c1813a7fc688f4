"""LoRA fine-tuning / training of LLMI3D (DESIGN section 2.5; LLMI3D paper, Sec. 3.4 and 4.1).

The recipe: LoRA adapters on the LLM plus full training of the parts the config names
(`LLMI3DConfig.trainable`), the model's own losses (`LLMI3D.loss`: L1 on (u, v), virtual depth,
sizes, 6D rotation, 2D height and the object-level depth map; cross-entropy on VQA answer text),
AdamW with decoupled weight decay (none on norms, biases and other 1-D parameters), linear warmup
then cosine decay of the learning rate, gradient clipping, gradient accumulation and mixed
precision where the device has it (bf16 autocast; fp16 + GradScaler on CUDA without bf16).

Samples are generated on the fly (`model.data.load_dataset`) and turned into model inputs by
`prepare_training_input` (model/training/targets.py) inside DataLoader workers. Every sample is a
pure function of its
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
every file; model/training/distributed.py says how the batches are split and why resume works on any
world size.
"""

from __future__ import annotations

import functools
import json
import logging
import math
import random
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from torch import nn
from torch.utils.data import DataLoader, Dataset, Sampler

from model.data.types import GroundingSample
from model.training import distributed
from model.training.metrics import (
    append_metrics,
    json_safe,
    plot_loss_curve,
    read_metrics,
    write_metrics,
)
from model.training.run_setup import build_grounder, eval_samples, resolve_device, training_samples
from model.training.settings import (
    CHECKPOINT_NAME,
    CURVE_NAME,
    EMA_NAME,
    METRICS_NAME,
    OPTIMIZER_NAME,
    STATE_NAME,
    TrainSettings,
)
from model.training.state import (
    WeightEMA,
    optimizer_from_safetensors,
    optimizer_to_safetensors,
    rng_state,
    seeded_rng,
    set_rng_state,
)
from model.training.targets import prepare_training_input

logger = logging.getLogger(__name__)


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


# --------------------------------------------------------------------------------------------
# Weight averaging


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
        self.device = resolve_device(settings.device)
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
        rng_tensors, rng_meta = rng_state()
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
        set_rng_state({k: v for k, v in tensors.items() if k.startswith("rng.")}, state["rng"])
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
        self.history = [r for r in read_metrics(self.out / METRICS_NAME) if r["step"] <= self.step]
        write_metrics(self.out / METRICS_NAME, self.history)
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
            functools.partial(
                prepare_training_input,
                config=self.grounder.config,
                tokenizer=self.grounder.tokenizer,
            ),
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
                    append_metrics(self.out / METRICS_NAME, record)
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
        from model.training.evaluate import evaluate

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


# --------------------------------------------------------------------------------------------
# model and data construction


# --------------------------------------------------------------------------------------------
# helpers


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
