"""Ray Serve scale-out: POST /ground throughput with 1 vs 2 model replicas (issue 16).

One local Ray instance; the application (service/ray_serve.py: gateway + replicas) is deployed
with 1 and then 2 replicas of the same model (one torch thread each), in alternating rounds so
that drift of this shared machine hits both alike. Closed-loop clients (each sends its next
request when the previous answer is back) POST the KITTI frame for a fixed time after a
warm-up. Each round also measures the same load against plain ``llmi3d serve`` (one uvicorn
process, no Ray) as a reference for what the Ray path (proxy -> gateway -> replica) costs.
Reported: requests/s per round, the medians, and the ratio 2 / 1 replicas (per round and of
the medians). Results go to ``bench/results/ray_replicas.json``.

    .venv/bin/python bench/ray_replicas.py                   # default model, 3 rounds
    .venv/bin/python bench/ray_replicas.py --model tiny --rounds 1 --seconds 5   # a smoke run
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import json
import os
import platform
import signal
import socket
import statistics
import subprocess
import sys
import time
from pathlib import Path

import httpx
import ray
from batching import KITTI, KITTI_CAMERA, RESULTS  # bench/batching.py: the same frame
from ray import serve

from service.ray_serve import APP_NAME, REPLICA_HEADER, RayOptions, build_app
from service.settings import Settings


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


async def closed_loop(url: str, body: bytes, clients: int, warmup: float, seconds: float) -> dict:
    """Requests/s of ``clients`` closed-loop clients over ``seconds`` (after ``warmup``)."""
    done: list[tuple[float, int, str]] = []
    headers = {"content-type": "application/json"}
    started = time.perf_counter()
    end = started + warmup + seconds

    async def client(http: httpx.AsyncClient) -> None:
        while time.perf_counter() < end:
            r = await http.post(f"{url}/ground", content=body, headers=headers)
            done.append((time.perf_counter(), r.status_code, r.headers.get(REPLICA_HEADER, "")))

    async with httpx.AsyncClient(timeout=120) as http:
        await asyncio.gather(*(client(http) for _ in range(clients)))
    measured = [d for d in done if d[0] >= started + warmup]
    ok = [d for d in measured if d[1] == 200]
    return {
        "requests_per_s": len(ok) / seconds,
        "errors": len(measured) - len(ok),
        "replicas_answering": len({d[2] for d in ok}),
    }


def direct_point(args: argparse.Namespace, body: bytes) -> dict:
    """The same load against ``llmi3d serve`` (uvicorn, one process, one torch thread)."""
    port = free_port()
    cmd = [str(Path(sys.executable).with_name("llmi3d")), "serve", "--model", args.model]
    cmd += ["--port", str(port), "--threads", "1", "--max-batch-size", str(args.max_batch_size)]
    env = {k: v for k, v in os.environ.items() if not k.startswith("LLMI3D_")}
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    url = f"http://127.0.0.1:{port}"
    try:
        end = time.monotonic() + 120
        while True:
            try:
                if httpx.get(f"{url}/health/ready", timeout=5).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            if time.monotonic() > end or proc.poll() is not None:
                raise RuntimeError("llmi3d serve did not get ready")
            time.sleep(0.5)
        return asyncio.run(closed_loop(url, body, args.clients, args.warmup, args.seconds))
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(120)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--model", default="default")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--seconds", type=float, default=15.0)
    parser.add_argument("--warmup", type=float, default=3.0)
    parser.add_argument("--clients", type=int, default=8)
    parser.add_argument("--max-batch-size", type=int, default=8)
    args = parser.parse_args()

    port = free_port()
    settings = Settings(model=args.model, port=port, threads=1, max_batch_size=args.max_batch_size)
    image = "data:image/png;base64," + base64.b64encode(KITTI.read_bytes()).decode()
    body = json.dumps(
        {"image": image, "camera": KITTI_CAMERA, "prompt": {"text": "the white car"}}
    ).encode()
    url = f"http://127.0.0.1:{port}"

    ray.init(include_dashboard=False, log_to_driver=False)
    serve.start(http_options={"host": "127.0.0.1", "port": port})
    rounds: list[dict] = []
    try:
        for index in range(args.rounds):
            row: dict = {"round": index + 1, "direct": direct_point(args, body)}
            print(f"round {index + 1}, llmi3d serve (no Ray): {row['direct']}")
            for replicas in (1, 2):
                options = RayOptions(replicas=replicas, num_cpus=0.5)
                serve.run(build_app(settings, options), name=APP_NAME, route_prefix="/")
                point = asyncio.run(closed_loop(url, body, args.clients, args.warmup, args.seconds))
                print(f"round {index + 1}, {replicas} replica(s): {point}")
                row[f"replicas_{replicas}"] = point
                serve.delete(APP_NAME)
            row["ratio_2_over_1"] = (
                row["replicas_2"]["requests_per_s"] / row["replicas_1"]["requests_per_s"]
            )
            rounds.append(row)
    finally:
        serve.shutdown()
        ray.shutdown()

    one = statistics.median(r["replicas_1"]["requests_per_s"] for r in rounds)
    two = statistics.median(r["replicas_2"]["requests_per_s"] for r in rounds)
    direct = statistics.median(r["direct"]["requests_per_s"] for r in rounds)
    result = {
        "benchmark": "ray_replicas",
        "model": args.model,
        "clients": args.clients,
        "seconds": args.seconds,
        "max_batch_size": args.max_batch_size,
        "torch_threads_per_replica": 1,
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform()},
        "rounds": rounds,
        "median_requests_per_s": {"direct": direct, "replicas_1": one, "replicas_2": two},
        "ratio_of_medians_2_over_1": two / one,
        "median_round_ratio_2_over_1": statistics.median(r["ratio_2_over_1"] for r in rounds),
        "ratio_of_medians_1_replica_over_direct": one / direct,
    }
    RESULTS.mkdir(parents=True, exist_ok=True)
    out = RESULTS / (
        "ray_replicas.json" if args.model == "default" else f"ray_replicas-{args.model}.json"
    )
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(
        f"direct {direct:.1f} req/s, 1 replica {one:.1f}, 2 replicas {two:.1f}: "
        f"ratio {two / one:.2f}"
    )


if __name__ == "__main__":
    main()
