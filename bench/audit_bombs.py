"""The audit's concurrent decompression bombs (``bench/audit.py --bombs N``): N 6000² PNGs at
once against a server whose per-image cap lets one decode, its peak RSS against the pixel
budget."""

from __future__ import annotations

import asyncio
import collections
import threading
from pathlib import Path
from typing import Any

import batching  # bench/batching.py: starts `llmi3d serve`
import httpx
from audit_images import crafted_png, ground, url_of
from audit_record import rss_bytes

from service.settings import Settings

# ---- concurrent decompression bombs ------------------------------------------------------------

BOMB_SIDE = 6000  # a ~105 KB PNG that decodes to 6000 x 6000 x 3: 108 MB


def bomb_check(model: str, log_dir: Path, n: int) -> dict[str, Any]:
    """``n`` concurrent 6000² PNG bombs against a server whose per-image cap lets one decode
    (``max_image_pixels`` = 36 MP, above the 16.8 MP default that refuses them unread) and
    whose default server-wide budget (``max_pixels_in_flight``) holds one at a time: statuses
    and the server's peak RSS over its RSS before, against the budget in bytes."""
    cap, budget = BOMB_SIDE * BOMB_SIDE, Settings().max_pixels_in_flight
    server = batching.start_ours(
        model, 8, 5.0, 1, log_dir, settings={"LLMI3D_MAX_IMAGE_PIXELS": str(cap)}
    )
    body = ground(image=url_of(crafted_png(BOMB_SIDE, BOMB_SIDE)))
    try:
        before = rss_bytes(server.proc.pid)
        peak, done = before, threading.Event()

        def sample() -> None:
            nonlocal peak
            while not done.is_set():
                peak = max(peak, rss_bytes(server.proc.pid))
                done.wait(0.01)

        sampler = threading.Thread(target=sample)
        sampler.start()

        async def fire() -> list[int]:
            async with httpx.AsyncClient(timeout=120) as http:
                replies = await asyncio.gather(
                    *(http.post(server.base + "/ground", json=body) for _ in range(n))
                )
            return [r.status_code for r in replies]

        try:
            statuses = asyncio.run(fire())
        finally:
            done.set()
            sampler.join()
        after = httpx.post(server.base + "/ground", json=ground(), timeout=60).status_code
    finally:
        server.stop()
    return {
        "bombs": n,
        "image": f"{BOMB_SIDE}x{BOMB_SIDE} PNG, {len(crafted_png(BOMB_SIDE, BOMB_SIDE))} bytes",
        "max_image_pixels": cap,
        "max_pixels_in_flight": budget,
        "budget_mb": round(budget * 3 / 1e6, 1),  # RGB uint8
        "by_status": dict(collections.Counter(str(s) for s in statuses)),
        "rss_before_mb": round(before / 1e6, 1),
        "rss_peak_over_before_mb": round((peak - before) / 1e6, 1),
        "serves_afterwards": after,
    }
