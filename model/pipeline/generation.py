"""Step-wise VQA generation for `Grounder` (`GenerationMixin`, as transformers' `GenerationMixin`
beside its models): greedy decoding with one KV cache per `Generation`; `step` stacks the live
caches (`KVCache.stack`), runs one batched decoding step and splits them back, so sessions join
and leave between steps (continuous batching). When a generation emits `<pos>`, its next input
is the 3D Query and that step's hidden state gives the box; with `box_decoding="text"` (the
Text3D baseline) the box is generated as text after `<pos>` and parsed.
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor

from model.network.config import LLMI3DConfig
from model.network.decoder import KVCache
from model.network.inputs import PreparedInput
from model.network.llmi3d import LLMI3D
from model.network.text3d import parse_box_text
from model.network.tokenizer import StreamDecoderLike, Tokenizer
from model.pipeline.prediction import Box3DPrediction

logger = logging.getLogger(__name__)


@dataclass
class StepEvent:
    text_delta: str  # decoded UTF-8 text this step (may be "")
    done: bool
    answer: str | None  # full answer text when done
    detection: Box3DPrediction | None  # when <pos> was emitted and the 3D Query decoded


@dataclass(eq=False)
class Generation:
    """One VQA answer being generated: its own KV cache and the token to feed next."""

    item: PreparedInput
    cache: KVCache  # one row, real positions only
    pending: int  # the token chosen last, not yet fed (or emitted)
    stream: StreamDecoderLike
    tokens: list[int] = field(default_factory=list)  # emitted tokens
    text: list[str] = field(default_factory=list)  # streamed answer pieces
    box_text: list[int] = field(default_factory=list)  # Text3D: bytes after <pos>
    after_pos: bool = False
    spatial: Tensor | None = None  # (1, C_map, h, w) what the 3D Query reads (query_readout)
    depth_map: Tensor | None = None  # (1, 1, h, w) M_depth
    done: bool = False
    answer: str | None = None
    detection: Box3DPrediction | None = None

    @property
    def length(self) -> int:
        """Positions in the cache = the RoPE position of the next input."""
        return self.cache.length


# --------------------------------------------------------------------------------------------
# Grounder
# --------------------------------------------------------------------------------------------


class GenerationMixin:
    """`start` / `step` / `answer` over the grounder's network (what `Grounder` provides)."""

    model: LLMI3D
    config: LLMI3DConfig
    tokenizer: Tokenizer
    device: torch.device
    _inference: Callable[[], contextlib.AbstractContextManager[None]]
    _decode: Callable[[dict[str, Tensor], Tensor], dict[str, np.ndarray]]
    _prediction: Callable[..., Box3DPrediction]

    def start(self, batch: list[PreparedInput]) -> list[Generation]:
        """Batched prefill of the prompts; each Generation owns its cache and first token."""
        if not batch:
            return []
        for item in batch:
            if item.task != "vqa" and self.config.box_decoding == "query":
                raise ValueError(f"start() takes task 'vqa' inputs, got {item.task!r}")
        with self._inference():
            b = self.model.collate(batch)
            x, m_depth, spatial = self.model.embed_inputs(b)  # (B, T, C)
            hidden, cache = self.model.decoder(x, b.positions, b.key_mask, use_cache=True)
            rows = torch.arange(b.batch_size, device=hidden.device)
            last = hidden[rows, b.lengths - 1][:, None]  # (B, 1, C)
            first = self.model.decoder.logits(last)[:, 0].argmax(-1).tolist()  # (B,)
        assert cache is not None
        return [
            Generation(
                item=item,
                cache=row_cache,
                pending=int(token),
                stream=self.tokenizer.stream_decoder(),
                after_pos=item.task == "ground",  # Text3D ground: the prompt ends with <pos>
                spatial=spatial[i : i + 1] if self.config.query_readout else None,
                depth_map=None if m_depth is None else m_depth[i : i + 1],
            )
            for i, (item, row_cache, token) in enumerate(
                zip(batch, cache.split(), first, strict=True)
            )
        ]

    def step(self, live: list[Generation]) -> list[StepEvent]:
        """One decoding step for every generation in `live`, one batched forward; an event each."""
        for g in live:
            if g.done:
                raise ValueError("step() got a generation that has already finished")
        tok = self.tokenizer
        text_mode = self.config.box_decoding == "text"
        events: dict[int, StepEvent] = {}
        feed: list[tuple[int, Generation, bool]] = []  # (index, generation, feeds the 3D Query)
        for i, g in enumerate(live):
            token = g.pending
            if token == tok.eos_id:
                delta = g.stream.flush()
                g.text.append(delta)
                events[i] = self._finish(g, delta)
                continue
            g.tokens.append(token)
            query_step = False
            if token == tok.pos_id and not g.after_pos:
                delta = g.stream.flush()
                g.after_pos = True
                query_step = not text_mode  # the next input is the 3D Query
            elif g.after_pos:  # Text3D: the box text is parsed at the end, not streamed
                g.box_text.append(token)
                delta = ""
            else:
                delta = g.stream.feed(token)
            # prepare() reserved max_new_tokens + 1 positions, so the query step always fits.
            go_on = query_step or (
                len(g.tokens) < self.config.max_new_tokens and g.length < self.config.max_seq_len
            )
            if not go_on:
                delta += g.stream.flush()
            g.text.append(delta)
            if go_on:
                feed.append((i, g, query_step))
                events[i] = StepEvent(delta, False, None, None)
            else:
                events[i] = self._finish(g, delta)
        if feed:
            self._decode_step(feed, events)
        return [events[i] for i in range(len(live))]

    def _decode_step(
        self, feed: list[tuple[int, Generation, bool]], events: dict[int, StepEvent]
    ) -> None:
        model, device = self.model, self.device
        with self._inference():
            ids = torch.tensor([[g.pending] for _, g, _ in feed], dtype=torch.long, device=device)
            x = model.decoder.embed(ids)  # (n, 1, C)
            is_query = torch.tensor([q for _, _, q in feed], device=device)[
                :, None, None
            ]  # (n, 1, 1)
            x = torch.where(is_query, model.query_embedding.to(x.dtype), x)  # (n, 1, C)
            past = KVCache.stack([g.cache for _, g, _ in feed])
            key_mask = torch.cat([past.key_mask, past.key_mask.new_ones(len(feed), 1)], dim=1)
            positions = torch.tensor(
                [[g.length] for _, g, _ in feed], dtype=torch.long, device=device
            )
            hidden, cache = model.decoder(x, positions, key_mask, cache=past)  # (n, 1, C)
            assert cache is not None
            next_tokens = model.decoder.logits(hidden)[:, 0].argmax(-1).tolist()  # (n,)
            query_rows = [j for j, (_, _, q) in enumerate(feed) if q]
            boxes = None
            if query_rows:
                queried = [feed[j][1] for j in query_rows]
                spatial = (
                    torch.cat([g.spatial for g in queried]) if self.config.query_readout else None
                )  # (q, C_map, h, w)
                depth_map = (
                    torch.cat([g.depth_map for g in queried])
                    if all(g.depth_map is not None for g in queried)
                    else None
                )  # (q, 1, h, w)
                K = torch.from_numpy(np.stack([feed[j][1].item.K for j in query_rows])).to(device)
                heads = model.heads(
                    hidden[query_rows, 0], spatial, depth_map, K=K
                )  # {key: (q, dim)}
                boxes = self._decode(heads, K)
        for j, ((i, g, is_q), row_cache, token) in enumerate(
            zip(feed, cache.split(), next_tokens, strict=True)
        ):
            g.cache = row_cache
            g.pending = int(token)
            if is_q:
                assert boxes is not None
                answer = "".join(g.text).strip()
                g.detection = self._prediction(
                    g.item, boxes, query_rows.index(j), answer or g.item.label
                )
                events[i] = self._finish(g, events[i].text_delta)

    def _finish(self, g: Generation, delta: str) -> StepEvent:
        """Mark `g` done; `delta` is this step's text (already in g.text)."""
        g.done = True
        g.answer = "".join(g.text)
        if self.config.box_decoding == "text" and g.after_pos and g.detection is None:
            g.detection = self._parse_box(g)
        return StepEvent(text_delta=delta, done=True, answer=g.answer, detection=g.detection)

    def _parse_box(self, g: Generation) -> Box3DPrediction | None:
        text = self.tokenizer.decode(g.box_text)
        try:
            heads = parse_box_text(text, self.config)
        except ValueError as err:
            logger.info("Text3D box text did not parse: %s", err)
            return None
        boxes = self._decode(heads, torch.from_numpy(g.item.K)[None])
        label = "".join(g.text).strip() or g.item.label
        return self._prediction(g.item, boxes, 0, label)

    def answer(self, item: PreparedInput) -> tuple[str, Box3DPrediction | None]:
        """Generate a whole answer (no streaming): start + step until done."""
        (g,) = self.start([item])
        while not g.done:
            self.step([g])
        return g.answer or "", g.detection
