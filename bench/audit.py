"""The service audit, rerun: schema-driven cases (schemathesis) and hostile cases against a real
``llmi3d serve``; counts every status, and every 5xx (or WebSocket 1011) with its case.

Schema-driven: every operation in the server's own ``/openapi.json`` (``/ground`` publishes
its JSON and multipart bodies, ``/v1/chat/completions`` its chat body), ``--examples`` cases
each in schemathesis' positive and negative modes. Hostile: hand-made requests in the style of
``tests/service/test_audit.py`` and ``test_hostile.py`` (degenerate cameras and prompts, bad
charsets, crafted and truncated images, decompression bombs, bad multipart, SSRF URLs, OpenAI
conversations and their extension fields, header and method abuse, heads and bodies that
break HTTP/1.1) and WebSocket frames (bad JSON, binary and oversized frames, bad cameras and
images in ``session.update``, requests before an image, request ids, ping floods, two sessions
numbering their requests from "1").

Soak (``--soak N``, after the rest, same server): N mixed valid requests (/ground with caption,
box and point prompts and VQA; /v1/chat/completions, some streamed; /chat sessions with
``session.update`` and a question) by ``--soak-concurrency`` closed-loop clients, after a
warm-up; the server's RSS (with its children) sampled every N/40 requests. Every answer must be
200 (or 503, the queue limit, counted). Signals (``--signals``): each sent to a fresh server,
then ``/health/live``: recorded, not a target.

    .venv/bin/python bench/audit.py                     # -> bench/results/audit.json
    .venv/bin/python bench/audit.py --examples 50 --soak 200 --signals ''   # a quick run

Target: 0 x 5xx, every soak request 200, flat RSS. Needs the ``bench`` extra (schemathesis).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import signal
import sys
import tempfile
import time
from pathlib import Path

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parent))

import batching  # bench/batching.py: starts `llmi3d serve`
from audit_bombs import bomb_check
from audit_http import hostile_http
from audit_images import ground
from audit_record import Tally, log
from audit_schema import schema_cases
from audit_signals import signal_check
from audit_soak import soak
from audit_ws import hostile_ws

ROOT = batching.ROOT


def parse(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument(
        "--model", default="tiny", help="the served model (the audit is of the service)"
    )
    parser.add_argument(
        "--examples",
        type=int,
        default=640,
        help="schema cases per operation and mode (640: 2 564 in all, the audit had 2 529)",
    )
    parser.add_argument(
        "--soak", type=int, default=2000, help="mixed valid requests after the rest (0: none)"
    )
    parser.add_argument("--soak-concurrency", type=int, default=8)
    parser.add_argument("--soak-warmup", type=int, default=100, help="requests before RSS start")
    parser.add_argument(
        "--signals",
        default="SIGHUP,SIGUSR1",
        help="signals each sent to a fresh server, comma-separated ('' : none)",
    )
    parser.add_argument(
        "--bombs", type=int, default=8, help="concurrent 6000² PNG bombs, own server (0: none)"
    )
    parser.add_argument(
        "--hostile",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="the hand-made HTTP and WebSocket cases",
    )
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "audit.json")
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse(argv)
    started = time.monotonic()
    with tempfile.TemporaryDirectory() as logs:
        server = batching.start_ours(args.model, 8, 5.0, 1, Path(logs))
        try:
            schema, hostile = Tally(), Tally(keep_cases=True)
            per_operation = {}
            if args.examples:
                per_operation = schema_cases(server.base, args.examples, schema)
            if args.hostile:
                hostile_http(server.base, hostile)
                asyncio.run(hostile_ws(server.base, hostile))
                log(f"hostile: {hostile.summary()['cases']} cases")
            still = httpx.post(
                server.base + "/ground", json=ground(), timeout=60
            ).status_code  # the server still serves after it all
            soaked = None
            if args.soak:
                log(f"soak: {args.soak} requests by {args.soak_concurrency} clients")
                soaked = soak(
                    server.base, server.proc.pid, args.soak, args.soak_concurrency, args.soak_warmup
                )
            alive = server.proc.poll() is None
        finally:
            server.stop()
        names = [name.strip() for name in args.signals.split(",") if name.strip()]
        signals = signal_check(
            args.model, Path(logs), tuple(signal.Signals[name] for name in names)
        )
        bombs = bomb_check(args.model, Path(logs), args.bombs) if args.bombs else None
    results = {
        "plan": {
            "model": args.model,
            "examples_per_operation_and_mode": args.examples,
            "soak_requests": args.soak,
            "signals": names,
        },
        "machine": {"cpus": os.cpu_count(), "load_average": list(os.getloadavg())},
        "seconds": round(time.monotonic() - started, 1),
        "schema": {**schema.summary(), "operations": per_operation},
        "hostile": hostile.summary(),
        "serves_afterwards": still,
        "soak": soaked,
        "server_alive_after_soak": alive,
        "signals": signals,
        "bombs": bombs,
    }
    args.out.write_text(json.dumps(results, indent=2) + "\n")
    for family in ("schema", "hostile"):
        summary = results[family]
        log(
            f"{family}: {summary['cases']} cases, {summary['5xx']} x 5xx, "
            f"by status {summary['by_status']}"
        )
    if soaked is not None:
        log(
            f"soak: {soaked['cases']} requests, by status {soaked['by_status']}, "
            f"RSS MB {soaked['rss_mb']}"
        )
    log(f"signals: {signals}")
    log(f"bombs: {bombs}")
    log(f"wrote {args.out}")
    failed = schema.failures or hostile.failures or (soaked is not None and soaked["failures"])
    if bombs is not None:
        failed = failed or any(s.startswith("5") and s != "503" for s in bombs["by_status"])
    return 1 if failed or not alive else 0


if __name__ == "__main__":
    raise SystemExit(main())
