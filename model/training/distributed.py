"""Data-parallel training on torch.distributed (DDP, or FSDP for the 7B path).

`llmi3d train --nproc N` relaunches itself under `torchrun --nproc_per_node N` (or run torchrun
yourself); every process builds the same seeded model and takes its slice of each global batch:

    global batch s = samples [s·W·b, (s+1)·W·b) of the one resumable sample stream
    rank r         = its b samples [s·W·b + r·b, s·W·b + (r+1)·b)

so W processes × batch b see exactly what 1 process × batch W·b sees, and DDP's gradient mean
over ranks is that batch's gradient when every loss term is a per-sample mean (the depth-map L1
averages pixels over the whole batch, so with it the split weighs images slightly differently).
Rank 0 writes checkpoints, metrics and logs. The stream position is saved in samples, so
`--resume` continues on any world size.

FSDP (`--fsdp`): each LLM block and then the whole model is sharded with `fully_shard` (FSDP2:
frozen base weights and trainable LoRA factors may share a block); checkpoints gather the full
state to rank 0. Gradient checkpointing (`--grad-checkpointing`) recomputes each LLM and CLIP
block's activations in the backward pass instead of keeping them.

Backends: NCCL on CUDA, gloo on CPU (the tests run 2 gloo processes).
"""

from __future__ import annotations

import logging
import os
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import torch
import torch.distributed as dist
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint
from torch.utils.data import Sampler

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class DistContext:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1


def init_from_env(device_type: str) -> DistContext:
    """The process group torchrun describes in the environment (world size 1 without it)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistContext()
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device_type == "cuda" else "gloo")
    ctx = DistContext(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", 0)))
    logger.info("rank %d of %d (%s)", ctx.rank, ctx.world_size, dist.get_backend())
    return ctx


class ShardedSampler(Sampler[int]):
    """This rank's `per_rank` indices of every `world · per_rank` indices of `stream`."""

    def __init__(self, stream: Sampler[int], per_rank: int, ctx: DistContext) -> None:
        self.stream, self.per_rank, self.ctx = stream, per_rank, ctx

    def __iter__(self) -> Iterator[int]:
        chunk: list[int] = []
        lo = self.ctx.rank * self.per_rank
        for index in self.stream:
            chunk.append(index)
            if len(chunk) == self.ctx.world_size * self.per_rank:
                yield from chunk[lo : lo + self.per_rank]
                chunk = []

    def __len__(self) -> int:
        return len(self.stream)  # type: ignore[arg-type]


class LossModule(nn.Module):
    """`model.loss(batch)` as a forward, so DDP / FSDP see the call they hook."""

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.model = model

    def forward(self, batch: Any) -> dict[str, Tensor]:
        return self.model.loss(batch)


def wrap_for_training(model: nn.Module, ctx: DistContext, fsdp: bool) -> nn.Module:
    """The module whose forward(batch) gives the losses: plain, DDP, or FSDP-sharded."""
    loss = LossModule(model)
    if not ctx.enabled:
        return loss
    if fsdp:
        from torch.distributed.fsdp import fully_shard

        for block in model.decoder.blocks:
            fully_shard(block)
        fully_shard(loss)
        return loss
    from torch.nn.parallel import DistributedDataParallel

    device_ids = [ctx.local_rank] if next(model.parameters()).is_cuda else None
    # Not every trainable part gets a gradient in every batch (e.g. the select loss needs an
    # object that owns a cell), so DDP must look for unused parameters.
    return DistributedDataParallel(loss, device_ids=device_ids, find_unused_parameters=True)


def full_state_dict(model: nn.Module, ctx: DistContext, fsdp: bool) -> dict[str, Tensor] | None:
    """The whole state on rank 0 (a collective under FSDP: every rank must call it)."""
    if not (ctx.enabled and fsdp):
        return model.state_dict() if ctx.is_main else None
    from torch.distributed.checkpoint.state_dict import StateDictOptions, get_model_state_dict

    options = StateDictOptions(full_state_dict=True, cpu_offload=True)
    state = get_model_state_dict(model, options=options)
    return state if ctx.is_main else None


def mean_over_ranks(values: dict[str, float], ctx: DistContext) -> dict[str, float]:
    """Average logged loss terms over ranks (a term missing on a rank counts as 0 there)."""
    if not ctx.enabled:
        return values
    keys = sorted(values)
    gathered: list[list[str]] = [[] for _ in range(ctx.world_size)]
    dist.all_gather_object(gathered, keys)
    every = sorted({k for ks in gathered for k in ks})
    t = torch.tensor([values.get(k, 0.0) for k in every], dtype=torch.float64)
    dist.all_reduce(t)
    return {k: float(v) / ctx.world_size for k, v in zip(every, t.tolist(), strict=True)}


def max_over_ranks(value: float, ctx: DistContext) -> float:
    if not ctx.enabled:
        return value
    t = torch.tensor([value], dtype=torch.float64)
    dist.all_reduce(t, op=dist.ReduceOp.MAX)
    return float(t)


def barrier(ctx: DistContext) -> None:
    if ctx.enabled:
        dist.barrier()


def shutdown(wait: bool = True) -> None:
    """End this process's part in a torchrun job: wait for the other ranks (`wait`, after a
    run that succeeded: a failed rank must not wait for ranks still in a collective), then
    destroy the process group. Left to the interpreter's exit, the gloo group's threads can
    abort a rank ("terminate called without an active exception", SIGABRT) after its work is
    done, and torchrun then fails the whole job."""
    if dist.is_available() and dist.is_initialized():
        try:
            if wait:
                dist.barrier()
        finally:
            dist.destroy_process_group()


def enable_gradient_checkpointing(model: nn.Module) -> int:
    """Recompute every LLM block (and CLIP block) in backward; returns how many are wrapped."""
    blocks = list(model.decoder.blocks)
    vit_blocks = getattr(model.encoder.vit, "blocks", None)
    if vit_blocks is not None:
        blocks += list(vit_blocks)
    for block in blocks:
        if getattr(block, "_checkpointed", False):
            continue
        forward = block.forward

        def checkpointed(*args: Any, _forward: Any = forward) -> Any:
            if not torch.is_grad_enabled():
                return _forward(*args)
            return checkpoint(_forward, *args, use_reentrant=False)

        block.forward = checkpointed  # type: ignore[method-assign]
        block._checkpointed = True  # type: ignore[assignment]
    return len(blocks)


def torchrun_command(nproc: int, argv: list[str]) -> list[str]:
    """`python -m torch.distributed.run --nproc_per_node N -m model.cli <argv>`."""
    import sys

    return [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        f"--nproc_per_node={nproc}",
        "-m",
        "model.cli",
        *argv,
    ]
