"""The audit's soak (``bench/audit.py --soak N``): N mixed valid requests (/ground with caption,
box and point prompts and VQA; /v1/chat/completions, some streamed; /chat sessions) by
closed-loop clients after a warm-up, with the server's RSS sampled every N/40 requests."""

from __future__ import annotations

import asyncio
import collections
import json
import time
from typing import Any

import batching  # bench/batching.py: the KITTI frame, its camera, the VQA question
import httpx
import numpy as np
import websockets
from audit_record import Tally, rss_bytes
from audit_ws import frame

# ---- soak ------------------------------------------------------------------------------------

SOAK_ALLOWED = frozenset({"200", "503"})  # 503: the documented queue limit, counted apart
# One round of the soak's mix: /ground caption, box, point and VQA, OpenAI (one streamed), /chat
SOAK_MIX = (
    ("ground caption",) * 5
    + ("ground box",) * 4
    + ("ground point",) * 4
    + ("ground vqa",)
    + ("openai", "openai", "openai stream")
    + ("chat",) * 3
)
KITTI_BOX = [565.0, 175.0, 617.0, 225.0]


class Soak:
    """Mixed valid requests against one server; statuses per kind and RSS samples."""

    def __init__(self, base: str, pid: int, image: str) -> None:
        self.base, self.pid, self.image = base, pid, image
        self.tally = Tally(allowed=SOAK_ALLOWED)
        self.by_kind: dict[str, collections.Counter[str]] = collections.defaultdict(
            collections.Counter
        )
        self.samples: list[tuple[int, int]] = []  # (requests done, RSS bytes)

    def ground_body(self, kind: str, i: int) -> dict[str, Any]:
        prompt: dict[str, Any] = {"text": f"the car {i % 7}"}
        if kind == "ground box":
            prompt["box_2d"] = [v + i % 5 for v in KITTI_BOX]
        elif kind == "ground point":
            prompt["point_2d"] = [590.0 + i % 9, 200.0]
        body = {"image": self.image, "camera": batching.KITTI_CAMERA, "prompt": prompt}
        if kind == "ground vqa":
            body.update(task="vqa", prompt={"text": f"{batching.QUESTION} ({i})"})
        return body

    def openai_body(self, i: int, stream: bool) -> dict[str, Any]:
        content = [
            {"type": "text", "text": f"how far is the car? ({i})"},
            {"type": "image_url", "image_url": {"url": self.image}},
        ]
        return {
            "messages": [{"role": "user", "content": content}],
            "stream": stream,
            "llmi3d": {"camera": batching.KITTI_CAMERA},
        }

    async def one(self, http: httpx.AsyncClient, i: int) -> tuple[str, int | str, str]:
        kind = SOAK_MIX[i % len(SOAK_MIX)]
        if kind.startswith("ground"):
            response = await http.post("/ground", json=self.ground_body(kind, i))
            return kind, response.status_code, response.text
        if kind.startswith("openai"):
            stream = kind == "openai stream"
            body = self.openai_body(i, stream)
            if not stream:
                response = await http.post("/v1/chat/completions", json=body)
                return kind, response.status_code, response.text
            async with http.stream("POST", "/v1/chat/completions", json=body) as response:
                events = [line async for line in response.aiter_lines() if line]
            ended = bool(events) and events[-1] == "data: [DONE]"  # else an error event
            status = response.status_code if ended else "stream error"
            return kind, status, "\n".join(events[-2:])
        return kind, *await self.chat(i)

    async def chat(self, i: int) -> tuple[int | str, str]:
        """One /chat session: the image, then one question, to its response.done."""
        url = self.base.replace("http://", "ws://") + "/chat"
        async with websockets.connect(url, max_size=None, open_timeout=120) as ws:
            await ws.recv()  # session.created
            await ws.send(frame("session.update", image=self.image, camera=batching.KITTI_CAMERA))
            await ws.send(frame("chat.message", text=f"{batching.QUESTION} ({i})", request_id="1"))
            while True:
                reply = json.loads(await asyncio.wait_for(ws.recv(), 300))
                if reply["type"] == "error":
                    return int(reply["error"]["status"]), json.dumps(reply)
                if reply["type"] == "response.done":
                    ok = reply.get("status") == "completed"
                    return (200 if ok else str(reply.get("status"))), json.dumps(reply)

    async def run(self, n: int, concurrency: int, sample_every: int, first: int = 0) -> None:
        """Requests ``first`` .. ``first + n - 1`` by ``concurrency`` closed-loop clients."""
        next_i, done = first, 0
        limits = httpx.Limits(max_connections=concurrency, max_keepalive_connections=concurrency)

        async def client(http: httpx.AsyncClient) -> None:
            nonlocal next_i, done
            while next_i < first + n:
                i, next_i = next_i, next_i + 1
                try:
                    kind, status, detail = await self.one(http, i)
                except (httpx.HTTPError, OSError, websockets.WebSocketException) as exc:
                    kind, status = SOAK_MIX[i % len(SOAK_MIX)], "transport error"
                    detail = f"{type(exc).__name__}: {exc}"
                self.tally.add(f"soak {kind} #{i}", status, detail)
                self.by_kind[kind][str(status)] += 1
                done += 1
                if sample_every and done % sample_every == 0:
                    self.samples.append((done, rss_bytes(self.pid)))

        async with httpx.AsyncClient(base_url=self.base, timeout=300, limits=limits) as http:
            await asyncio.gather(*(client(http) for _ in range(concurrency)))


def soak(base: str, pid: int, n: int, concurrency: int, warmup: int) -> dict[str, Any]:
    """``warmup`` requests, then ``n``; RSS at start, every n/40 requests, at the end."""
    image = batching.data_url(batching.kitti_jpeg())
    warm = Soak(base, pid, image)
    asyncio.run(warm.run(warmup, concurrency, 0))
    started = time.monotonic()
    measured = Soak(base, pid, image)
    start_rss = rss_bytes(pid)
    asyncio.run(measured.run(n, concurrency, max(1, n // 40), first=warmup))
    seconds = time.monotonic() - started
    end_rss = rss_bytes(pid)
    samples = [(0, start_rss), *measured.samples, (n, end_rss)]

    def mb(value: float) -> float:
        return round(value / 2**20, 1)

    q2 = [rss for done, rss in samples if n / 4 <= done <= n / 2]  # the 2nd quarter
    q2_median = float(np.median(q2)) if q2 else float(start_rss)
    later = [(done, rss) for done, rss in samples if done >= n / 4]
    slope = float(np.polyfit(*zip(*later, strict=True), 1)[0]) if len(later) > 2 else 0.0
    return {
        "requests": n,
        "warmup_requests": warmup,
        "concurrency": concurrency,
        "mix_per_round": dict(collections.Counter(SOAK_MIX)),
        "seconds": round(seconds, 1),
        "requests_per_s": round(n / seconds, 2),
        "rss_mb": {
            "start": mb(start_rss),
            "end": mb(end_rss),
            "max": mb(max(rss for _, rss in samples)),
            "second_quarter_median": mb(q2_median),
            "growth_second_quarter_to_end": mb(end_rss - q2_median),
            "slope_per_1000_requests_after_first_quarter": mb(1000 * slope),
        },
        "rss_samples_mb": [[done, mb(rss)] for done, rss in samples],
        "warmup": warm.tally.summary(),
        **measured.tally.summary(),
        "by_kind": {kind: dict(c) for kind, c in sorted(measured.by_kind.items())},
    }
