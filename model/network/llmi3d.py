"""LLMI3D: image encoder + projector + LLM + 3D Query heads (DESIGN section 2, all of it).

Sequence layout of one row (ids from model/network/tokenizer.py):

    <bos> <image>×N  [USER: q\\nASSISTANT: a\\n]*  USER: {text}\\nASSISTANT:  ...tail

The N `<image>` slots take the projected SECBA tokens (section 2.1) instead of token embeddings.
Tail by task and box decoding (`config.box_decoding`):

- "query", ground: `<pos> <query>`; vqa training: answer `<pos> <query>`; vqa inference:
  nothing (the answer and `<pos>` are generated, then the 3D Query is fed).
- "text" (Text3D), ground: `<pos>` (training: + box text `<eos>`); vqa training: answer `<pos>`
  box text `<eos>`; vqa inference: nothing.

The `<query>` slot's input embedding is the learnable 3D Query; the LLM's final-layer hidden state
there is F_3D, which the heads read (section 2.2). Rows are right-padded with `<pad>` and masked;
RoPE positions are 0..T-1 per row, so padding changes nothing a real token sees.

Losses (section 2.5): L1 in head space (model/network/heads.py) on the rows with a box target, L1
on the
depth map (log virtual depth) at the pixels inside object boxes, cross-entropy on the answer
bytes, `<pos>` and (Text3D) the box text; "total" is the weighted sum with `config.loss_weights`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from model.network.config import LLMI3DConfig
from model.network.decoder import Decoder
from model.network.encoder import SpatialEnhancedEncoder
from model.network.heads import BoxHeads, head_dims, head_keys, head_l1
from model.network.tokenizer import ByteTokenizer, Tokenizer

if TYPE_CHECKING:
    from model.network.inputs import PreparedInput

IGNORE_INDEX = -100  # text label of positions without a next-token target
# Image normalisation (ImageNet statistics, as ConvNeXt and CLIP-style ViTs expect).
IMAGE_MEAN = (0.485, 0.456, 0.406)
IMAGE_STD = (0.229, 0.224, 0.225)


@dataclass
class Batch:
    """Padded model inputs (and optional targets) for B rows; built by `LLMI3D.collate`."""

    hr: Tensor  # (B, 3, S_hr, S_hr) float, normalised
    lr: Tensor  # (B, 3, S_lr, S_lr) float, normalised
    ids: Tensor  # (B, T) long, right-padded with <pad>
    key_mask: Tensor  # (B, T) bool, True at real tokens
    positions: Tensor  # (B, T) long, 0..T-1
    lengths: Tensor  # (B,) long, real tokens per row
    query_index: Tensor  # (B,) long, index of <query> (-1: none)
    K: Tensor  # (B, 3, 3) float64, intrinsics of the HR canvas
    # (B, 4) a box prompt on the HR canvas, normalised to [0, 1] (x1, y1, x2, y2); NaN: none
    prompt_box: Tensor | None = None
    head_targets: dict[str, Tensor] | None = None  # {key: (B, dim)} head space
    box_mask: Tensor | None = None  # (B,) bool, rows with a box target
    depth_target: Tensor | None = None  # (B, 1, h, w) log virtual depth
    depth_mask: Tensor | None = None  # (B, 1, h, w) bool, pixels inside an object box
    text_labels: Tensor | None = None  # (B, T) long, next-token targets, IGNORE_INDEX elsewhere
    dense_cells: Tensor | None = None  # (B, M) long, cells that objects own (dense heads)
    dense_mask: Tensor | None = None  # (B, M) bool, real entries of dense_cells
    dense_head: dict[str, Tensor] | None = None  # {key: (B, M, dim)} head space at those cells
    dense_target: Tensor | None = None  # (B, M) bool, cells the prompted object owns

    @property
    def batch_size(self) -> int:
        return self.ids.shape[0]

    def to(self, device: torch.device | str) -> Batch:
        def move(value: Any) -> Any:
            if isinstance(value, Tensor):
                return value.to(device)
            if isinstance(value, dict):
                return {k: v.to(device) for k, v in value.items()}
            return value

        return Batch(**{f.name: move(getattr(self, f.name)) for f in fields(self)})


def _canvas_boxes(items: Sequence[PreparedInput], side: int) -> Tensor:
    """(B, 4) float: each item's user box prompt on the HR canvas, in [0, 1]; NaN rows for
    items without one (captions, points, and boxes the 2D detector found)."""
    out = torch.full((len(items), 4), float("nan"))
    for b, it in enumerate(items):
        if it.box_2d is not None and not it.detected:
            sx, sy, px, py = it.letterbox
            x1, y1, x2, y2 = it.box_2d
            out[b] = torch.tensor([sx * x1 + px, sy * y1 + py, sx * x2 + px, sy * y2 + py]) / side
    return out


class LLMI3D(nn.Module):
    """The whole network; `forward(batch)` → raw outputs, `loss(batch)` → losses."""

    def __init__(
        self,
        config: LLMI3DConfig,
        tokenizer: Tokenizer | None = None,
        *,
        vit: nn.Module | None = None,
        decoder: Decoder | None = None,
    ) -> None:
        """`vit` / `decoder`: pretrained LR branch and LLM built by model/loaders (else the
        config's random ones); `model.loaders.build_model` is the one place that passes them."""
        super().__init__()
        self.config = config
        self.tokenizer: Tokenizer = tokenizer if tokenizer is not None else ByteTokenizer()
        if self.tokenizer.vocab_size != config.vocab_size:
            raise ValueError(
                f"tokenizer vocab_size {self.tokenizer.vocab_size} != config.vocab_size "
                f"{config.vocab_size}"
            )
        self.encoder = SpatialEnhancedEncoder(config, vit=vit)
        # LLaVA-1.5-style 2-layer MLP projector: SECBA tokens → LLM width.
        self.projector = nn.Sequential(
            nn.Linear(config.vit_dim, config.n_embd),
            nn.GELU(),
            nn.Linear(config.n_embd, config.n_embd),
        )
        self.decoder = (
            decoder
            if decoder is not None
            else Decoder(
                vocab_size=config.vocab_size,
                n_layer=config.n_layer,
                n_head=config.n_head,
                n_embd=config.n_embd,
                max_seq_len=config.max_seq_len,
                mlp=config.mlp,
                lora_rank=config.lora_rank,
                lora_alpha=config.lora_alpha,
                lora_dropout=config.lora_dropout,
                lora_targets=config.lora_targets,
            )
        )
        self.query_embedding = nn.Parameter(torch.randn(config.n_embd) * 0.02)  # the 3D Query
        self.heads = BoxHeads(config, self.encoder.map_dim)
        self.register_buffer(
            "image_mean", torch.tensor(IMAGE_MEAN).view(1, 3, 1, 1), persistent=False
        )
        self.register_buffer(
            "image_std", torch.tensor(IMAGE_STD).view(1, 3, 1, 1), persistent=False
        )
        self.set_trainable(config.trainable)

    # ----------------------------------------------------------------------------- parameters

    def parameter_part(self, name: str) -> str:
        """Which TRAINABLE_PARTS group a parameter belongs to."""
        if name.startswith("decoder."):
            return "lora" if name.rpartition(".")[2] in ("lora_A", "lora_B") else "llm"
        if name.startswith(("encoder.vit.", "encoder.convnext.")):
            return "encoder_backbone"
        if name.startswith("encoder."):
            return "encoder_fusion"
        if name.startswith("projector."):
            return "projector"
        if name.startswith("heads."):
            return "heads"
        if name == "query_embedding":
            return "query"
        raise AssertionError(f"parameter {name} belongs to no part")

    def set_trainable(self, parts: Sequence[str]) -> list[str]:
        """requires_grad only on the parameter groups named in `parts`; returns trainable names."""
        parts = tuple(parts)
        trainable = []
        for name, p in self.named_parameters():
            keep = self.parameter_part(name) in parts
            p.requires_grad_(keep)
            if keep:
                trainable.append(name)
        return trainable

    def num_parameters(self, trainable_only: bool = False) -> int:
        return sum(p.numel() for p in self.parameters() if p.requires_grad or not trainable_only)

    # ----------------------------------------------------------------------------- batching

    def collate(self, items: Sequence[PreparedInput]) -> Batch:
        """Stack prepared inputs into one padded, masked batch (with targets if all have them)."""
        if not items:
            raise ValueError("collate needs at least one PreparedInput")
        tok = self.tokenizer
        device = self.query_embedding.device
        hr = torch.from_numpy(np.stack([it.hr_image for it in items]))  # (B, S, S, 3) uint8
        lr = torch.from_numpy(np.stack([it.lr_image for it in items]))  # (B, s, s, 3) uint8
        lengths = torch.tensor([len(it.token_ids) for it in items], dtype=torch.long)
        T = int(lengths.max())
        ids = torch.full((len(items), T), tok.pad_id, dtype=torch.long)
        for b, it in enumerate(items):
            ids[b, : len(it.token_ids)] = torch.as_tensor(np.asarray(it.token_ids, dtype=np.int64))
        key_mask = torch.arange(T)[None, :] < lengths[:, None]  # (B, T)
        is_query = ids == tok.query_id
        query_index = torch.where(is_query.any(1), is_query.int().argmax(1), -1)  # (B,)
        batch = Batch(
            hr=self._normalise(hr.to(device)),
            lr=self._normalise(lr.to(device)),
            ids=ids.to(device),
            key_mask=key_mask.to(device),
            positions=torch.arange(T).expand(len(items), T).to(device),
            lengths=lengths.to(device),
            query_index=query_index.to(device),
            K=torch.from_numpy(np.stack([it.K for it in items]).astype(np.float64)).to(device),
            prompt_box=_canvas_boxes(items, self.config.hr_size).to(device),
        )
        if all(it.targets is not None for it in items):
            self._collate_targets(batch, items, T)
        return batch

    def _normalise(self, images: Tensor) -> Tensor:
        x = images.permute(0, 3, 1, 2).float() / 255.0  # (B, 3, S, S)
        return (x - self.image_mean) / self.image_std

    def _collate_targets(self, batch: Batch, items: Sequence[PreparedInput], T: int) -> None:
        device = batch.ids.device
        targets = [it.targets for it in items]
        batch.head_targets = {
            k: torch.from_numpy(np.stack([t.head.get(k, np.zeros(d)) for t in targets]))
            .float()
            .to(device)
            for k, d in head_dims(self.config).items()
        }
        batch.box_mask = torch.tensor([bool(t.head) for t in targets]).to(device)
        labels = torch.full((len(items), T), IGNORE_INDEX, dtype=torch.long)
        for b, t in enumerate(targets):
            labels[b, : len(t.text_labels)] = torch.from_numpy(t.text_labels)
        batch.text_labels = labels.to(device)
        if self.config.dense_heads and all(t.dense_cells is not None for t in targets):
            self._collate_dense(batch, targets)
        if all(t.depth_map is not None for t in targets):
            depth = np.stack([t.depth_map for t in targets])[:, None]  # (B, 1, h, w)
            batch.depth_target = torch.from_numpy(np.nan_to_num(depth, nan=0.0)).float().to(device)
            batch.depth_mask = torch.from_numpy(np.isfinite(depth)).to(device)

    def _collate_dense(self, batch: Batch, targets: Sequence[Any]) -> None:
        device = batch.ids.device
        M = max(1, max(len(t.dense_cells) for t in targets))
        cells = torch.zeros((len(targets), M), dtype=torch.long)
        mask = torch.zeros((len(targets), M), dtype=torch.bool)
        owned = torch.zeros((len(targets), M), dtype=torch.bool)
        head = {k: torch.zeros((len(targets), M, d)) for k, d in head_dims(self.config).items()}
        for b, t in enumerate(targets):
            m = len(t.dense_cells)
            cells[b, :m] = torch.from_numpy(t.dense_cells)
            mask[b, :m] = True
            owned[b, :m] = torch.from_numpy(t.dense_target)
            for k in head:
                head[k][b, :m] = torch.from_numpy(t.dense_head[k])
        batch.dense_cells, batch.dense_mask = cells.to(device), mask.to(device)
        batch.dense_head = {k: v.to(device) for k, v in head.items()}
        batch.dense_target = owned.to(device)

    # ----------------------------------------------------------------------------- forward

    def embed_inputs(self, batch: Batch) -> tuple[Tensor, Tensor | None, Tensor]:
        """Input embeddings with image tokens and the 3D Query spliced in →
        ((B, T, C), M_depth (B, 1, h, w) or None, spatial map (B, C_map, h, w))."""
        n_img = self.config.n_img_tokens
        tokens, m_depth, spatial = self.encoder.forward_features(batch.hr, batch.lr)  # (B, N, D)
        image = self.projector(tokens)  # (B, N, C)
        x = self.decoder.embed(batch.ids)  # (B, T, C)
        x = torch.cat([x[:, :1], image.to(x.dtype), x[:, 1 + n_img :]], dim=1)  # (B, T, C)
        is_query = (batch.ids == self.tokenizer.query_id)[..., None]  # (B, T, 1)
        x = torch.where(is_query, self.query_embedding.to(x.dtype), x)  # (B, T, C)
        return x, m_depth, spatial

    def forward(self, batch: Batch, with_logits: bool = False) -> dict[str, Any]:
        """Raw outputs: "heads" {key: (B, dim)} at <query> (rows without one read position 0),
        "depth_map" (B, 1, h, w) or None, "hidden" (B, T, C), "logits" (B, T, V) if asked."""
        x, m_depth, spatial = self.embed_inputs(batch)
        hidden, _ = self.decoder(x, batch.positions, batch.key_mask)  # (B, T, C)
        rows = torch.arange(batch.batch_size, device=hidden.device)
        f_3d = hidden[rows, batch.query_index.clamp(min=0)]  # (B, C)
        region = batch.prompt_box if self.config.query_region else None
        heads = self.heads(f_3d, spatial, m_depth, K=batch.K, region=region)
        out: dict[str, Any] = {"heads": heads, "depth_map": m_depth, "hidden": hidden}
        if with_logits:
            out["logits"] = self.decoder.logits(hidden)  # (B, T, V)
        return out

    def loss(self, batch: Batch) -> dict[str, Tensor]:
        """{"total", and one entry per active term}; needs a batch collated with targets."""
        if batch.text_labels is None or batch.head_targets is None or batch.box_mask is None:
            raise ValueError(
                "loss needs a batch with targets (PreparedInput from prepare_training_input)"
            )
        x, m_depth, spatial = self.embed_inputs(batch)
        hidden, _ = self.decoder(x, batch.positions, batch.key_mask)  # (B, T, C)
        w = self.config.loss_weights
        losses: dict[str, Tensor] = {}

        dense = None
        if self.config.dense_heads and batch.dense_cells is not None:
            dense = self.heads.dense_maps(spatial, m_depth, batch.K)  # {key: (B, dim, h, w)}
            losses["dense"] = self._dense_loss(dense, batch)

        has_query = batch.box_mask & (batch.query_index >= 0)  # (B,)
        if self.config.box_decoding == "query" and bool(has_query.any()):
            rows = has_query.nonzero(as_tuple=True)[0]
            f_3d = hidden[rows, batch.query_index[rows]]  # (b, C)
            pred, logits = self.heads.predict(
                f_3d,
                spatial[rows],
                None if m_depth is None else m_depth[rows],
                None if dense is None else {k: v[rows] for k, v in dense.items()},
                batch.K[rows],
            )
            for key in head_keys(self.config):
                losses[key] = head_l1(key, pred[key], batch.head_targets[key][rows], self.config)
            if logits is not None and batch.dense_target is not None:
                select = self._select_loss(logits, batch, rows)
                if select is not None:
                    losses["select"] = select

        if m_depth is not None and batch.depth_target is not None and batch.depth_mask is not None:
            mask = batch.depth_mask
            if bool(mask.any()):
                losses["depth_map"] = (m_depth - batch.depth_target).abs()[mask].mean()

        supervised = batch.text_labels != IGNORE_INDEX  # (B, T)
        if bool(supervised.any()):
            logits = self.decoder.logits(hidden[supervised][None])[0]  # (n, V)
            losses["text"] = F.cross_entropy(logits, batch.text_labels[supervised])

        if not losses:
            raise ValueError("batch has no supervised term (no box, depth or text target)")
        losses["total"] = sum(w[k] * v for k, v in losses.items())  # type: ignore[assignment]
        return losses

    def _dense_loss(self, dense: dict[str, Tensor], batch: Batch) -> Tensor:
        """L1 of the dense maps at every object's centre cell, summed over head keys."""
        assert batch.dense_cells is not None and batch.dense_mask is not None
        assert batch.dense_head is not None
        mask = batch.dense_mask  # (B, M)
        total = torch.zeros((), device=mask.device)
        if not bool(mask.any()):
            return total
        for key, m in dense.items():
            flat = m.flatten(2)  # (B, dim, hw)
            idx = batch.dense_cells[:, None, :].expand(-1, flat.shape[1], -1)  # (B, dim, M)
            at = flat.gather(2, idx).transpose(1, 2)  # (B, M, dim)
            target = batch.dense_head[key][mask].to(at.dtype)
            total = total + head_l1(key, at[mask], target, self.config)
        return total

    def _select_loss(self, logits: Tensor, batch: Batch, rows: Tensor) -> Tensor | None:
        """-log of the attention mass on the prompted object's cells, (b, h·w) logits of the
        rows `rows`; None when no row's object owns a cell (e.g. wholly hidden)."""
        assert batch.dense_cells is not None and batch.dense_target is not None
        owned = batch.dense_target[rows]  # (b, M)
        counts = torch.zeros(logits.shape, dtype=torch.long, device=logits.device)  # (b, hw)
        on_target = counts.scatter_add_(1, batch.dense_cells[rows], owned.long()) > 0
        has = on_target.any(-1)
        if not bool(has.any()):
            return None
        masked = logits.masked_fill(~on_target, float("-inf"))
        return (logits.logsumexp(-1) - masked.logsumexp(-1))[has].mean()
