"""LoRA adapters for the LLM (DESIGN section 2.5; Hu et al. 2021, "LoRA", section 4.1).

A frozen linear map `W` (out, in) gets a trainable low-rank update:

    y = x Wᵀ + b + (alpha / r) · dropout(x) Aᵀ Bᵀ,    A (r, in), B (out, r)

`A` starts Kaiming-uniform and `B` at zero, so an adapted model equals its base at init.
`merge()` folds the update into `W` (W += scale · B A) for inference; `unmerge()` takes it out.

`LoRALinear` adopts the wrapped `nn.Linear`'s `weight`/`bias` Parameters under the same names, so
a state dict key such as `blocks.0.attn.q.weight` is the same with or without LoRA: base weights
load unchanged into an adapted model, and the adapter adds `lora_A`, `lora_B`, `lora_merged`.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterable
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

logger = logging.getLogger(__name__)

LORA_PARAM_NAMES = ("lora_A", "lora_B")


def _check_lora_args(rank: int, alpha: float, dropout: float) -> None:
    if isinstance(rank, bool) or not isinstance(rank, int) or rank <= 0:
        raise ValueError(f"LoRA rank must be a positive int, got {rank!r}")
    if not (isinstance(alpha, int | float) and math.isfinite(alpha) and alpha > 0):
        raise ValueError(f"LoRA alpha must be a positive finite number, got {alpha!r}")
    if not (isinstance(dropout, int | float) and 0.0 <= dropout < 1.0):
        raise ValueError(f"LoRA dropout must be in [0, 1), got {dropout!r}")


class LoRALinear(nn.Module):
    """An `nn.Linear` with a frozen weight and a trainable rank-`rank` update."""

    def __init__(
        self, base: nn.Linear, rank: int, alpha: float = 16.0, dropout: float = 0.0
    ) -> None:
        super().__init__()
        if not isinstance(base, nn.Linear):
            raise ValueError(f"LoRALinear wraps an nn.Linear, got {type(base).__name__}")
        _check_lora_args(rank, alpha, dropout)
        self.in_features = base.in_features
        self.out_features = base.out_features
        self.rank = rank
        self.alpha = float(alpha)
        self.scale = self.alpha / rank
        if rank > min(self.in_features, self.out_features):
            logger.warning(
                "LoRA rank %d exceeds min(in, out) = %d: the update is full-rank anyway",
                rank,
                min(self.in_features, self.out_features),
            )
        self.weight = base.weight  # (out, in), frozen
        self.weight.requires_grad_(False)
        self.bias = base.bias  # (out,) or None, frozen
        if self.bias is not None:
            self.bias.requires_grad_(False)
        factory: dict[str, Any] = {"device": base.weight.device, "dtype": base.weight.dtype}
        self.lora_A = nn.Parameter(torch.empty(rank, self.in_features, **factory))  # (r, in)
        self.lora_B = nn.Parameter(torch.empty(self.out_features, rank, **factory))  # (out, r)
        self.lora_dropout = nn.Dropout(dropout) if dropout > 0 else nn.Identity()
        # Persistent so that a saved merged model reloads as merged (not double-counted).
        self.register_buffer(
            "lora_merged", torch.zeros((), dtype=torch.bool, device=factory["device"])
        )
        self.merged = False  # python mirror of `lora_merged`: no device sync in forward
        self.reset_lora_parameters()

    def reset_lora_parameters(self) -> None:
        """A ~ Kaiming-uniform (as nn.Linear, a=sqrt(5)), B = 0: the update starts at zero."""
        nn.init.kaiming_uniform_(self.lora_A, a=math.sqrt(5))
        nn.init.zeros_(self.lora_B)

    def materialize_lora_(self, device: torch.device | str, dtype: torch.dtype) -> None:
        """Fresh LoRA factors and state on `device` (after building the model on `meta`)."""
        self.lora_A = nn.Parameter(
            torch.empty(self.rank, self.in_features, device=device, dtype=dtype)
        )
        self.lora_B = nn.Parameter(
            torch.empty(self.out_features, self.rank, device=device, dtype=dtype)
        )
        self.lora_merged = torch.zeros((), dtype=torch.bool, device=device)
        self.merged = False
        self.reset_lora_parameters()

    def delta_weight(self) -> Tensor:
        return (self.lora_B @ self.lora_A) * self.scale  # (out, in)

    def forward(self, x: Tensor) -> Tensor:
        y = F.linear(x, self.weight, self.bias)  # (..., out)
        if self.merged:
            return y
        h = F.linear(self.lora_dropout(x).to(self.lora_A.dtype), self.lora_A)  # (..., r)
        return y + (F.linear(h, self.lora_B) * self.scale).to(y.dtype)  # (..., out)

    @torch.no_grad()
    def merge(self) -> None:
        """W += scale · B A; afterwards the layer is a plain linear map. Idempotent."""
        if not self.merged:
            self.weight += self.delta_weight().to(self.weight.dtype)
            self._set_merged(True)

    @torch.no_grad()
    def unmerge(self) -> None:
        """Undo `merge()` (W -= scale · B A). Idempotent."""
        if self.merged:
            self.weight -= self.delta_weight().to(self.weight.dtype)
            self._set_merged(False)

    def _set_merged(self, merged: bool) -> None:
        self.merged = merged
        self.lora_merged.fill_(merged)

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs) -> None:  # type: ignore[no-untyped-def]
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)
        key = prefix + "lora_merged"
        if key in state_dict:
            self.merged = bool(state_dict[key])

    def extra_repr(self) -> str:
        return (
            f"in_features={self.in_features}, out_features={self.out_features}, "
            f"rank={self.rank}, alpha={self.alpha}, merged={self.merged}"
        )


def _matches(name: str, targets: Iterable[str]) -> bool:
    """A dotted module name matches a target equal to its last part or to a dotted suffix."""
    return any(name == t or name.endswith("." + t) for t in targets)


def apply_lora(
    module: nn.Module,
    targets: Iterable[str],
    rank: int,
    alpha: float = 16.0,
    dropout: float = 0.0,
) -> list[str]:
    """Replace every `nn.Linear` under `module` whose name matches a target by a `LoRALinear`.

    A target matches a module's last name part (`"q"` matches `blocks.3.attn.q`) or a dotted
    suffix (`"attn.proj"`). Returns the replaced names; raises ValueError if nothing matched.
    """
    targets = tuple(targets)
    if not targets or not all(isinstance(t, str) and t for t in targets):
        raise ValueError(f"LoRA targets must be non-empty names, got {targets!r}")
    _check_lora_args(rank, alpha, dropout)
    replaced: list[str] = []
    for name, child in list(module.named_modules()):
        if isinstance(child, nn.Linear) and _matches(name, targets):
            parent_name, _, attr = name.rpartition(".")
            parent = module.get_submodule(parent_name) if parent_name else module
            setattr(parent, attr, LoRALinear(child, rank, alpha, dropout))
            replaced.append(name)
    if not replaced:
        raise ValueError(f"no nn.Linear submodule matches LoRA targets {targets!r}")
    return replaced


def lora_modules(module: nn.Module) -> list[LoRALinear]:
    return [m for m in module.modules() if isinstance(m, LoRALinear)]


def lora_parameters(module: nn.Module) -> list[nn.Parameter]:
    """The trainable LoRA factors (`lora_A`, `lora_B`) of every adapter under `module`."""
    return [p for m in lora_modules(module) for p in (m.lora_A, m.lora_B)]


def mark_only_lora_trainable(module: nn.Module, also_trainable: Iterable[str] = ()) -> list[str]:
    """Freeze everything except LoRA factors and parameters under the `also_trainable` prefixes.

    A prefix names a submodule or parameter by its dotted path (`"heads"`, `"encoder.secba"`,
    `"query_embed"`); it matches on a dot boundary. Returns the names left trainable.
    """
    if isinstance(also_trainable, str):
        raise ValueError(f"also_trainable must be an iterable of names, got {also_trainable!r}")
    prefixes = tuple(also_trainable)
    trainable: list[str] = []
    for name, param in module.named_parameters():
        is_lora = name.rpartition(".")[2] in LORA_PARAM_NAMES
        keep = is_lora or any(name == p or name.startswith(p + ".") for p in prefixes)
        param.requires_grad_(keep)
        if keep:
            trainable.append(name)
    return trainable


def merge_lora(module: nn.Module) -> int:
    """Merge every adapter under `module` into its base weight; returns how many were merged."""
    layers = lora_modules(module)
    for layer in layers:
        layer.merge()
    return len(layers)


def unmerge_lora(module: nn.Module) -> int:
    layers = lora_modules(module)
    for layer in layers:
        layer.unmerge()
    return len(layers)
