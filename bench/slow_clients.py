"""Slow-client benchmark (issue 17's audit, item 1): trickling uploads against normal requests.

Starts ``llmi3d serve`` (``--max-queue 16``: the audit's setting, where 20 tricklers refused
every request for 16 s), measures normal ``POST /ground`` requests alone ("quiet"), then again
while N clients trickle a request body at 1 byte / 100 ms and never finish it. Reports how many
normal requests were served and their p50 against the quiet p50 (target: 100 % and <= 2x).

    .venv/bin/python bench/slow_clients.py                  # 300 tricklers, results JSON
    .venv/bin/python bench/slow_clients.py --tricklers 20   # the audit's smaller case
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import contextlib
import json
import os
import platform
import socket
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import httpx

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results"
KITTI = ROOT.parent / "shared" / "data" / "kitti_000007" / "000007.png"
if not KITTI.is_file():
    KITTI = Path("/work/shared/data/kitti_000007/000007.png")


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def start_server(port: int, model: str) -> subprocess.Popen[bytes]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("LLMI3D_")}
    command = [
        sys.executable, "-m", "clients.cli", "serve", "--model", model, "--port", str(port),
        "--threads", "1", "--max-queue", "16", "--log-level", "warning",
    ]  # fmt: skip
    proc = subprocess.Popen(command, cwd=ROOT, env=env)
    end = time.monotonic() + 180
    while time.monotonic() < end:
        with contextlib.suppress(httpx.HTTPError):
            if httpx.get(f"http://127.0.0.1:{port}/health/ready", timeout=2).status_code == 200:
                return proc
        time.sleep(0.2)
    proc.kill()
    raise SystemExit("the server did not become ready")


async def normal_requests(url: str, body: bytes, n: int) -> tuple[list[float], dict[int, int]]:
    """``n`` sequential requests: latencies (ms) of the 200s, and the count of every status."""
    latencies, statuses = [], {}
    headers = {"content-type": "application/json"}
    async with httpx.AsyncClient(timeout=60) as client:
        for _ in range(n):
            started = time.perf_counter()
            r = await client.post(f"{url}/ground", content=body, headers=headers)
            statuses[r.status_code] = statuses.get(r.status_code, 0) + 1
            if r.status_code == 200:
                latencies.append(1000 * (time.perf_counter() - started))
    return latencies, statuses


async def trickle(port: int, body: bytes, stop: asyncio.Event) -> str:
    """One slow client: the head, then 1 byte every 100 ms until stopped or cut off."""
    try:
        reader, writer = await asyncio.open_connection("127.0.0.1", port)
    except OSError as exc:
        return f"connect failed: {type(exc).__name__}"
    head = (
        "POST /ground HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
        f"Content-Length: {len(body)}\r\n\r\n"
    )
    try:
        writer.write(head.encode())
        for i in range(len(body)):
            if stop.is_set():
                return "still open"
            writer.write(body[i : i + 1])
            await writer.drain()
            await asyncio.sleep(0.1)
        return "finished"
    except (ConnectionError, OSError):
        line = await reader.read(64) if not reader.at_eof() else b""
        return f"cut off {line[:12].decode(errors='replace')!r}"
    finally:
        writer.close()


def _target(name: str, value: float, goal: str, met: bool) -> dict[str, Any]:
    return {"target": name, "value": value, "goal": goal, "met": met}


async def measure(port: int, body: bytes, tricklers: int, n: int) -> dict[str, Any]:
    url = f"http://127.0.0.1:{port}"
    quiet, quiet_statuses = await normal_requests(url, body, n)
    stop = asyncio.Event()
    slow = [asyncio.create_task(trickle(port, body, stop)) for _ in range(tricklers)]
    await asyncio.sleep(1.0)  # every trickler has sent its head and is inside the route
    loaded, loaded_statuses = await normal_requests(url, body, n)
    stop.set()
    ends = await asyncio.gather(*slow)
    p50_quiet, p50_loaded = statistics.median(quiet), statistics.median(loaded)
    served = loaded_statuses.get(200, 0) / n
    return {
        "tricklers": tricklers,
        "normal_requests": n,
        "quiet": {"p50_ms": round(p50_quiet, 2), "statuses": quiet_statuses},
        "with_tricklers": {"p50_ms": round(p50_loaded, 2), "statuses": loaded_statuses},
        "trickler_ends": {end: ends.count(end) for end in set(ends)},
        "targets": [
            _target("normal requests served while trickling", served, "1.0", served == 1.0),
            _target(
                "p50 with tricklers / quiet p50",
                round(p50_loaded / p50_quiet, 3),
                "<= 2",
                p50_loaded <= 2 * p50_quiet,
            ),
        ],
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tricklers", type=int, default=300)
    parser.add_argument("--requests", type=int, default=40, help="normal requests per phase")
    parser.add_argument("--model", default="tiny")
    parser.add_argument("--out", type=Path, default=RESULTS / "slow_clients.json")
    args = parser.parse_args()
    image = "data:image/png;base64," + base64.b64encode(KITTI.read_bytes()).decode()
    body = json.dumps({"image": image, "prompt": {"text": "the car"}}).encode()
    port = free_port()
    proc = start_server(port, args.model)
    try:
        result = asyncio.run(measure(port, body, args.tricklers, args.requests))
    finally:
        proc.terminate()
        proc.wait(60)
    result["machine"] = {"cpus": os.cpu_count(), "python": platform.python_version(),
                         "note": "shared 2-core CPU; other jobs ran at the same time"}  # fmt: skip
    result["model"] = args.model
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
