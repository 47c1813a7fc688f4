"""WebSocket /chat with the structured VQA: 16 sessions against 1, batched or not (issue 25).

The issue's target: "chat continuous batching keeps its 16-vs-1-session gain". With the shipped
default's structured answerer (model/pipeline/scene_qa.py) a turn is not a stream of generated
tokens but a plan whose candidates are grounded through the same batcher as `/ground`, so the
measure is answers per second. Two servers (`llmi3d serve`, the shipped model): batched
(`--batch`, the default max_wait) and `--max-batch-size 1`. For each, `--sessions` WebSockets ask
the KITTI frame's question turn after turn (bench/batching.py's `chat_point`); the points
interleave over `--rounds` rounds and each figure is the median of its rounds.

    python -m bench.chat_batching --rounds 3 --seconds 10

Writes bench/results/chat_batching.json: answers/s and answer p50 per server and session count,
the 16-vs-1-session ratio of each server and the batched-vs-unbatched ratio at 16 sessions.
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import json
import statistics
import sys
import tempfile
from pathlib import Path

from bench.batching import (
    RESULTS,
    Process,
    chat_point,
    default_model,
    kitti_jpeg,
    served_run,
    start_ours,
)

QUESTION = "How far away is the nearest car?"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--model", default=None)
    p.add_argument("--sessions", type=int, nargs="+", default=[1, 16])
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--warmup", type=float, default=3.0)
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--max-wait-ms", type=float, default=10.0)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--question", default=QUESTION)
    p.add_argument("--out", type=Path, default=RESULTS / "chat_batching.json")
    args = p.parse_args(argv)
    model = args.model or default_model()
    image = "data:image/jpeg;base64," + base64.b64encode(kitti_jpeg()).decode()
    log_dir = Path(tempfile.mkdtemp(prefix="llmi3d-chat-"))
    servers: dict[str, Process] = {}
    points: dict[str, list[dict]] = {}
    try:
        for batch in (1, args.batch):
            wait = 0.0 if batch == 1 else args.max_wait_ms
            servers[f"b{batch}"] = start_ours(model, batch, wait, args.threads, log_dir)
        for round_ in range(args.rounds):
            for n in args.sessions:
                for name, server in servers.items():
                    url = server.base.replace("http://", "ws://") + "/chat"
                    point = asyncio.run(
                        chat_point(url, image, n, args.warmup, args.seconds, args.question)
                    )
                    points.setdefault(f"{name} sessions={n}", []).append(point)
                    print(f"[{round_}] {name} sessions={n}: {point}", flush=True)
    finally:
        for server in servers.values():
            server.stop()
    table = {
        key: {
            "answers_per_s": statistics.median(r["answers_per_s"] for r in runs),
            "answer_p50_ms": statistics.median(
                r["answer_p50_ms"] for r in runs if r["answer_p50_ms"] is not None
            )
            if any(r["answer_p50_ms"] is not None for r in runs)
            else None,
            "rounds": [r["answers_per_s"] for r in runs],
            "errors": sum(sum(r["errors"].values()) for r in runs),
        }
        for key, runs in points.items()
    }
    low, high = min(args.sessions), max(args.sessions)

    def rate(name: str, n: int) -> float:
        return table[f"{name} sessions={n}"]["answers_per_s"]

    ratios = {
        f"b{b} sessions {high} / {low}": round(
            rate(f"b{b}", high) / max(rate(f"b{b}", low), 1e-9), 2
        )
        for b in (1, args.batch)
    }
    ratios[f"sessions {high}: b{args.batch} / b1"] = round(
        rate(f"b{args.batch}", high) / max(rate("b1", high), 1e-9), 2
    )
    result = served_run(model, args, question=args.question, points=table, ratios=ratios)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(ratios, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
