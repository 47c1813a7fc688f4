"""The LLM of LLMI3D: a causal LLaMA-style transformer with a KV cache (DESIGN sections 2.2, 5, 7).

The paper fine-tunes a LLaMA-family LLM with LoRA; this module is that LLM at any scale: RMSNorm
(pre-norm), rotary position embeddings, SwiGLU (or GELU) MLP, optional grouped-query attention,
and LoRA adapters on chosen projections (`model/network/lora.py`). The weights use Hugging Face
LLaMA's
layout (`model/loaders/hf_tokenizer.py` maps the key names), including its RoPE convention: the head
dimension is split into halves, `rotate_half(x) = cat(-x2, x1)`, not interleaved pairs.

The LLM seam (docs/ARCHITECTURE.md) takes embeddings, not ids, because LLMI3D splices image
tokens and the 3D Query embedding into the sequence:

    x = decoder.embed(ids)                                      # (B, T) -> (B, T, C)
    hidden, cache = decoder(x, positions, key_mask, cache)      # final-normed (B, T, C)
    logits = decoder.logits(hidden)                             # (B, T, V)

`positions` (B, T) are explicit per row (RoPE), so right-padded rows and cache rows of different
lengths batch together. `key_mask` (B, T_past + T) is True at real tokens; a new token t sees
every real past key and the real new tokens at or before t. `KVCache.split()` / `stack()` re-pack
sessions between decoding steps (continuous batching). Keys are cached after RoPE, so dropping
padding from a cache changes nothing the queries see.

The LM head is untied from `wte`: LLaMA-7B unties them, so Hugging Face checkpoints carry a
separate `lm_head.weight`, and the output rows of new special tokens (`<pos>`) learn freely.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from model.network.lora import apply_lora

# LoRA target aliases: LLaMA's projection names map onto this module's names.
LORA_TARGET_ALIASES: dict[str, str] = {"o": "proj", "gate": "fc1", "down": "fc2", "up": "fc3"}
LORA_TARGETS: frozenset[str] = frozenset({"q", "k", "v", "proj", "fc1", "fc2", "fc3"})


class RMSNorm(nn.Module):
    """x / rms(x) · g, computed in float32 as LLaMA does (Zhang & Sennrich 2019)."""

    def __init__(self, dim: int, eps: float = 1e-5) -> None:
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(dim))  # (C,)

    def forward(self, x: Tensor) -> Tensor:
        xf = x.float()
        xf = xf * torch.rsqrt(xf.pow(2).mean(-1, keepdim=True) + self.eps)  # (..., C)
        return self.weight * xf.to(x.dtype)


def rope_cos_sin(
    positions: Tensor, head_dim: int, base: float, dtype: torch.dtype
) -> tuple[Tensor, Tensor]:
    """cos/sin tables for rotary embeddings at explicit positions (Su et al. 2021, RoFormer).

    theta_i = base^(-2i / head_dim); the angle of position p is p · theta_i, repeated for both
    halves of the head dimension (HF LLaMA's layout). Returns two (B, 1, T, head_dim) tensors.
    """
    exponent = torch.arange(0, head_dim, 2, device=positions.device).float() / head_dim
    inv_freq = 1.0 / (base**exponent)  # (hs/2,)
    angles = positions.float()[..., None] * inv_freq  # (B, T, hs/2)
    angles = torch.cat((angles, angles), dim=-1)  # (B, T, hs)
    return angles.cos().to(dtype)[:, None], angles.sin().to(dtype)[:, None]  # (B, 1, T, hs)


def rotate_half(x: Tensor) -> Tensor:
    x1, x2 = x.chunk(2, dim=-1)  # (..., hs/2) each
    return torch.cat((-x2, x1), dim=-1)  # (..., hs)


def apply_rope(x: Tensor, cos: Tensor, sin: Tensor) -> Tensor:
    return x * cos + rotate_half(x) * sin


class CausalSelfAttention(nn.Module):
    """Multi-head (or grouped-query) attention with RoPE, over cached plus new keys."""

    def __init__(self, n_embd: int, n_head: int, n_kv_head: int) -> None:
        super().__init__()
        self.n_head = n_head
        self.n_kv_head = n_kv_head
        self.head_dim = n_embd // n_head
        self.q = nn.Linear(n_embd, n_head * self.head_dim, bias=False)
        self.k = nn.Linear(n_embd, n_kv_head * self.head_dim, bias=False)
        self.v = nn.Linear(n_embd, n_kv_head * self.head_dim, bias=False)
        self.proj = nn.Linear(n_head * self.head_dim, n_embd, bias=False)

    def forward(
        self, x: Tensor, cos: Tensor, sin: Tensor, mask: Tensor, past_k: Tensor, past_v: Tensor
    ) -> tuple[Tensor, Tensor, Tensor]:
        B, T, _ = x.shape
        nh, nkv, hs = self.n_head, self.n_kv_head, self.head_dim
        q = self.q(x).view(B, T, nh, hs).transpose(1, 2)  # (B, nh, T, hs)
        k = self.k(x).view(B, T, nkv, hs).transpose(1, 2)  # (B, nkv, T, hs)
        v = self.v(x).view(B, T, nkv, hs).transpose(1, 2)  # (B, nkv, T, hs)
        q, k = apply_rope(q, cos, sin), apply_rope(k, cos, sin)
        k = torch.cat((past_k, k), dim=2)  # (B, nkv, S, hs), S = T_past + T
        v = torch.cat((past_v, v), dim=2)  # (B, nkv, S, hs)
        # Grouped-query attention: kv head j serves query heads j*g .. j*g+g-1 (HF repeat_kv).
        group = nh // nkv
        k_all = k.repeat_interleave(group, dim=1)  # (B, nh, S, hs)
        v_all = v.repeat_interleave(group, dim=1)  # (B, nh, S, hs)
        y = F.scaled_dot_product_attention(q, k_all, v_all, attn_mask=mask)  # (B, nh, T, hs)
        y = y.transpose(1, 2).reshape(B, T, nh * hs)  # (B, T, nh*hs)
        return self.proj(y), k, v  # (B, T, C), cache tensors (B, nkv, S, hs)


class SwiGLU(nn.Module):
    """fc2(silu(fc1 x) * fc3 x): LLaMA's MLP (Shazeer 2020); fc1/fc3/fc2 = HF gate/up/down."""

    def __init__(self, n_embd: int, hidden: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(n_embd, hidden, bias=False)
        self.fc3 = nn.Linear(n_embd, hidden, bias=False)
        self.fc2 = nn.Linear(hidden, n_embd, bias=False)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(F.silu(self.fc1(x)) * self.fc3(x))  # (B, T, H) -> (B, T, C)


class GeluMLP(nn.Module):
    """fc2(gelu(fc1 x)): the GPT-2 MLP."""

    def __init__(self, n_embd: int, hidden: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(n_embd, hidden, bias=False)
        self.fc2 = nn.Linear(hidden, n_embd, bias=False)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(F.gelu(self.fc1(x)))  # (B, T, H) -> (B, T, C)


class Block(nn.Module):
    """Pre-norm transformer block: x + attn(norm1 x), then + mlp(norm2 x)."""

    def __init__(
        self, n_embd: int, n_head: int, n_kv_head: int, mlp: nn.Module, norm_eps: float
    ) -> None:
        super().__init__()
        self.norm1 = RMSNorm(n_embd, norm_eps)
        self.attn = CausalSelfAttention(n_embd, n_head, n_kv_head)
        self.norm2 = RMSNorm(n_embd, norm_eps)
        self.mlp = mlp

    def forward(
        self, x: Tensor, cos: Tensor, sin: Tensor, mask: Tensor, past_k: Tensor, past_v: Tensor
    ) -> tuple[Tensor, Tensor, Tensor]:
        a, k, v = self.attn(self.norm1(x), cos, sin, mask, past_k, past_v)
        x = x + a
        x = x + self.mlp(self.norm2(x))
        return x, k, v


@dataclass
class KVCache:
    """Keys/values of every layer for a batch of sequences, and which cached positions are real.

    k[i], v[i]: (B, n_kv_head, T, head_dim) for layer i, keys after RoPE; key_mask (B, T) bool.
    """

    k: list[Tensor]
    v: list[Tensor]
    key_mask: Tensor

    def __post_init__(self) -> None:
        if len(self.k) != len(self.v) or not self.k:
            raise ValueError(
                f"KVCache needs as many k as v layers (>0): {len(self.k)}, {len(self.v)}"
            )
        if self.key_mask.dtype != torch.bool or self.key_mask.ndim != 2:
            raise ValueError(
                f"key_mask must be a (B, T) bool tensor, got {tuple(self.key_mask.shape)} "
                f"{self.key_mask.dtype}"
            )
        B, T = self.key_mask.shape
        for t in (*self.k, *self.v):
            if t.ndim != 4 or t.shape[0] != B or t.shape[2] != T or t.shape != self.k[0].shape:
                raise ValueError(
                    f"cache tensors must all be (B={B}, n_kv_head, T={T}, head_dim), "
                    f"got {tuple(t.shape)}"
                )

    @property
    def length(self) -> int:
        return self.key_mask.shape[1]

    @property
    def batch_size(self) -> int:
        return self.key_mask.shape[0]

    @property
    def n_layer(self) -> int:
        return len(self.k)

    def split(self) -> list[KVCache]:
        """One cache per row, keeping only that row's real positions (key_mask all True)."""
        out = []
        for b in range(self.batch_size):
            real = self.key_mask[b].nonzero(as_tuple=True)[0]  # (L_b,)
            out.append(
                KVCache(
                    k=[k[b : b + 1, :, real] for k in self.k],  # (1, nkv, L_b, hs) each
                    v=[v[b : b + 1, :, real] for v in self.v],  # (1, nkv, L_b, hs) each
                    key_mask=self.key_mask.new_ones(1, real.numel()),  # (1, L_b)
                )
            )
        return out

    @staticmethod
    def stack(caches: Sequence[KVCache]) -> KVCache:
        """Concatenate caches along the batch, right-padding each to the longest (mask False)."""
        if not caches:
            raise ValueError("KVCache.stack needs at least one cache")
        first = caches[0]
        for c in caches:
            if (
                c.n_layer != first.n_layer
                or c.k[0].shape[1] != first.k[0].shape[1]
                or c.k[0].shape[3] != first.k[0].shape[3]
                or c.k[0].dtype != first.k[0].dtype
                or c.k[0].device != first.k[0].device
            ):
                raise ValueError(
                    "caches to stack must share n_layer, n_kv_head, head_dim, dtype and device: "
                    f"{c.n_layer} layers {tuple(c.k[0].shape)} {c.k[0].dtype} vs "
                    f"{first.n_layer} layers {tuple(first.k[0].shape)} {first.k[0].dtype}"
                )
        width = max(c.length for c in caches)

        def pad(t: Tensor, n: int) -> Tensor:
            return F.pad(t, (0, 0, 0, n))  # (b, nkv, T + n, hs)

        k = [
            torch.cat([pad(c.k[i], width - c.length) for c in caches]) for i in range(first.n_layer)
        ]
        v = [
            torch.cat([pad(c.v[i], width - c.length) for c in caches]) for i in range(first.n_layer)
        ]
        key_mask = torch.cat([F.pad(c.key_mask, (0, width - c.length)) for c in caches])  # (B, W)
        return KVCache(k=k, v=v, key_mask=key_mask)

    def to(self, device: torch.device | str) -> KVCache:
        return KVCache(
            k=[t.to(device) for t in self.k],
            v=[t.to(device) for t in self.v],
            key_mask=self.key_mask.to(device),
        )


def _default_mlp_hidden(mlp: str, n_embd: int) -> int:
    if mlp == "gelu":
        return 4 * n_embd
    # SwiGLU has three matrices: 8/3·C keeps the parameter count of a 4·C GELU MLP (LLaMA),
    # rounded up to a multiple of 8 for friendly matmul shapes.
    return 8 * math.ceil(8 * n_embd / 3 / 8)


class Decoder(nn.Module):
    """Causal LLaMA-style language model over input embeddings (see the module docstring)."""

    def __init__(
        self,
        vocab_size: int,
        n_layer: int,
        n_head: int,
        n_embd: int,
        max_seq_len: int,
        mlp: str = "swiglu",
        mlp_hidden: int | None = None,
        rope_base: float = 10000.0,
        norm_eps: float = 1e-5,
        lora_rank: int = 0,
        lora_alpha: float = 16.0,
        lora_dropout: float = 0.0,
        lora_targets: Sequence[str] = ("q", "k", "v", "o"),
        n_kv_head: int | None = None,  # None = n_head (plain multi-head attention)
    ) -> None:
        super().__init__()
        n_kv_head = n_head if n_kv_head is None else n_kv_head
        for name, value in (
            ("vocab_size", vocab_size),
            ("n_layer", n_layer),
            ("n_head", n_head),
            ("n_embd", n_embd),
            ("max_seq_len", max_seq_len),
            ("n_kv_head", n_kv_head),
        ):
            if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
                raise ValueError(f"{name} must be a positive int, got {value!r}")
        if n_embd % n_head:
            raise ValueError(f"n_embd ({n_embd}) must be divisible by n_head ({n_head})")
        if (n_embd // n_head) % 2:
            raise ValueError(
                f"head_dim n_embd/n_head must be even for RoPE, got {n_embd // n_head}"
            )
        if n_head % n_kv_head:
            raise ValueError(f"n_head ({n_head}) must be divisible by n_kv_head ({n_kv_head})")
        if mlp not in ("swiglu", "gelu"):
            raise ValueError(f"mlp must be 'swiglu' or 'gelu', got {mlp!r}")
        mlp_hidden = _default_mlp_hidden(mlp, n_embd) if mlp_hidden is None else mlp_hidden
        if isinstance(mlp_hidden, bool) or not isinstance(mlp_hidden, int) or mlp_hidden <= 0:
            raise ValueError(f"mlp_hidden must be a positive int, got {mlp_hidden!r}")
        if not (rope_base > 0 and math.isfinite(rope_base)):
            raise ValueError(f"rope_base must be positive and finite, got {rope_base!r}")
        if not (norm_eps > 0 and math.isfinite(norm_eps)):
            raise ValueError(f"norm_eps must be positive and finite, got {norm_eps!r}")
        if isinstance(lora_rank, bool) or not isinstance(lora_rank, int) or lora_rank < 0:
            raise ValueError(f"lora_rank must be an int >= 0 (0 = no LoRA), got {lora_rank!r}")

        self.vocab_size = vocab_size
        self.n_layer = n_layer
        self.n_head = n_head
        self.n_kv_head = n_kv_head
        self.n_embd = n_embd
        self.head_dim = n_embd // n_head
        self.max_seq_len = max_seq_len
        self.rope_base = float(rope_base)
        mlp_cls = SwiGLU if mlp == "swiglu" else GeluMLP

        self.wte = nn.Embedding(vocab_size, n_embd)
        self.blocks = nn.ModuleList(
            Block(n_embd, n_head, n_kv_head, mlp_cls(n_embd, mlp_hidden), norm_eps)
            for _ in range(n_layer)
        )
        self.norm_f = RMSNorm(n_embd, norm_eps)
        self.lm_head = nn.Linear(n_embd, vocab_size, bias=False)
        self._init_weights()
        self.lora_targets: tuple[str, ...] = ()
        if lora_rank > 0:
            self.lora_targets = self._resolve_lora_targets(lora_targets, mlp)
            apply_lora(self.blocks, self.lora_targets, lora_rank, lora_alpha, lora_dropout)

    def _init_weights(self) -> None:
        """GPT-2 / LLaMA init: N(0, 0.02); residual projections scaled by 1/sqrt(2·n_layer)."""
        for module in self.modules():
            if isinstance(module, nn.Linear | nn.Embedding):
                nn.init.normal_(module.weight, mean=0.0, std=0.02)
        for block in self.blocks:
            for residual in (block.attn.proj, block.mlp.fc2):
                nn.init.normal_(residual.weight, mean=0.0, std=0.02 / math.sqrt(2 * self.n_layer))

    @staticmethod
    def _resolve_lora_targets(targets: Sequence[str], mlp: str) -> tuple[str, ...]:
        if isinstance(targets, str) or not targets:
            raise ValueError(f"lora_targets must be a non-empty list of names, got {targets!r}")
        resolved = tuple(dict.fromkeys(LORA_TARGET_ALIASES.get(t, t) for t in targets))
        allowed = LORA_TARGETS - ({"fc3"} if mlp == "gelu" else set())
        unknown = [t for t in targets if LORA_TARGET_ALIASES.get(t, t) not in allowed]
        if unknown:
            raise ValueError(
                f"unknown LoRA targets {unknown} for mlp={mlp!r}; choose from q, k, v, o (proj), "
                "fc1 (gate), fc2 (down)" + (", fc3 (up)" if mlp == "swiglu" else "")
            )
        return resolved

    def embed(self, ids: Tensor) -> Tensor:
        """Token embeddings: (B, T) long ids -> (B, T, C)."""
        if ids.ndim != 2 or ids.dtype.is_floating_point or ids.dtype == torch.bool:
            raise ValueError(
                f"ids must be a (B, T) integer tensor, got {tuple(ids.shape)} {ids.dtype}"
            )
        if ids.numel() and (int(ids.min()) < 0 or int(ids.max()) >= self.vocab_size):
            raise ValueError(
                f"token ids must be in [0, {self.vocab_size}), got min {int(ids.min())} "
                f"max {int(ids.max())}"
            )
        return self.wte(ids)  # (B, T, C)

    def forward(
        self,
        x: Tensor,
        positions: Tensor,
        key_mask: Tensor,
        cache: KVCache | None = None,
        use_cache: bool = False,
    ) -> tuple[Tensor, KVCache | None]:
        """Run the transformer over new embeddings `x` (B, T, C), after `cache` if given.

        Returns the final-normed hidden states (B, T, C) and the cache extended by these T
        positions (when `cache` was given or `use_cache`), else None.
        """
        B, T = self._check_inputs(x, positions, key_mask, cache)
        T_past = key_mask.shape[1] - T
        causal = torch.ones(T, T_past + T, dtype=torch.bool, device=x.device).tril(T_past)  # (T, S)
        mask = key_mask[:, None, :] & causal  # (B, T, S)
        # A query with nothing to attend (a padding row) attends everywhere instead: its output
        # is never used, but a fully masked softmax would be NaN and poison the batch.
        mask = (mask | ~mask.any(dim=-1, keepdim=True))[:, None]  # (B, 1, T, S)
        cos, sin = rope_cos_sin(positions, self.head_dim, self.rope_base, x.dtype)  # (B, 1, T, hs)

        if cache is None:
            empty = x.new_zeros(B, self.n_kv_head, 0, self.head_dim)  # (B, nkv, 0, hs)
            past = [(empty, empty)] * self.n_layer
        else:
            past = list(zip(cache.k, cache.v, strict=True))
        new_k: list[Tensor] = []
        new_v: list[Tensor] = []
        for block, (past_k, past_v) in zip(self.blocks, past, strict=True):
            x, k, v = block(x, cos, sin, mask, past_k, past_v)  # x (B, T, C); k, v (B, nkv, S, hs)
            new_k.append(k)
            new_v.append(v)
        hidden = self.norm_f(x)  # (B, T, C)
        if cache is None and not use_cache:
            return hidden, None
        return hidden, KVCache(k=new_k, v=new_v, key_mask=key_mask)

    def logits(self, hidden: Tensor) -> Tensor:
        """Next-token logits: (B, T, C) -> (B, T, V)."""
        if hidden.ndim != 3 or hidden.shape[-1] != self.n_embd:
            raise ValueError(f"hidden must be (B, T, {self.n_embd}), got {tuple(hidden.shape)}")
        return self.lm_head(hidden)  # (B, T, V)

    def _check_inputs(
        self, x: Tensor, positions: Tensor, key_mask: Tensor, cache: KVCache | None
    ) -> tuple[int, int]:
        if x.ndim != 3 or x.shape[-1] != self.n_embd or x.shape[1] == 0:
            raise ValueError(f"x must be (B, T>0, {self.n_embd}), got {tuple(x.shape)}")
        B, T, _ = x.shape
        if (
            positions.shape != (B, T)
            or positions.dtype.is_floating_point
            or positions.dtype == torch.bool
        ):
            raise ValueError(
                f"positions must be a ({B}, {T}) integer tensor, got {tuple(positions.shape)} "
                f"{positions.dtype}"
            )
        lo, hi = int(positions.min()), int(positions.max())
        if lo < 0 or hi >= self.max_seq_len:
            raise ValueError(
                f"positions must be in [0, max_seq_len={self.max_seq_len}), got min {lo} max {hi}"
            )
        T_past = 0 if cache is None else cache.length
        if key_mask.dtype != torch.bool or key_mask.shape != (B, T_past + T):
            raise ValueError(
                f"key_mask must be a ({B}, T_past + T = {T_past + T}) bool tensor, got "
                f"{tuple(key_mask.shape)} {key_mask.dtype}"
            )
        if cache is not None:
            expected = (B, self.n_kv_head, cache.length, self.head_dim)
            if cache.n_layer != self.n_layer or tuple(cache.k[0].shape) != expected:
                raise ValueError(
                    f"cache must have {self.n_layer} layers of {expected}, got {cache.n_layer} "
                    f"of {tuple(cache.k[0].shape)}"
                )
        return B, T
