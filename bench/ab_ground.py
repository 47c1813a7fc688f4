"""A/B of ``POST /ground`` serving: this checkout against an earlier revision, and LitServe.

The three servers run side by side (this tree's ``llmi3d serve``, the same command from a
``git archive`` of ``--base``, and ``bench/batching.py``'s LitServe peer) with the same model
and batching settings; closed-loop clients hit each in turn at every concurrency, ``--repeats``
rounds interleaved, so background load on a shared machine hits all three alike. Reports each
point's median throughput and p50 and the ratios new / base and new / LitServe.

    .venv/bin/python bench/ab_ground.py --base f607786 --preprocess-processes 1
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import statistics
import subprocess
import sys
import tarfile
import tempfile
from io import BytesIO
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

import batching  # bench/batching.py: the servers and the closed-loop clients

ROOT = batching.ROOT


def checkout(revision: str, into: Path) -> Path:
    archive = subprocess.run(
        ["git", "archive", revision, "model", "service", "clients"],
        cwd=ROOT,
        capture_output=True,
        check=True,
    ).stdout
    with tarfile.open(fileobj=BytesIO(archive)) as tar:
        tar.extractall(into, filter="data")
    return into


def imported_from(env: dict[str, str]) -> list[Path]:
    """The files `model` and `service` import from in a server started with `env` (as
    `start_serve` starts it: -P, from the checkout's folder)."""
    probe = "import model, service; print(model.__file__); print(service.__file__)"
    out = subprocess.run(
        [sys.executable, "-P", "-c", probe],
        env=env, cwd=ROOT, capture_output=True, text=True, check=True,
    ).stdout  # fmt: skip
    return [Path(line).resolve() for line in out.splitlines()]


def start_serve(root: Path, name: str, plan: argparse.Namespace, log_dir: Path) -> Any:
    port = batching.free_port()
    env = {
        **{k: v for k, v in os.environ.items() if not k.startswith("LLMI3D_")},
        "PYTHONPATH": str(root),  # this tree or the archived revision, ahead of the install
        "LLMI3D_MODEL": plan.model,
        "LLMI3D_THREADS": "1",
        "LLMI3D_MAX_BATCH_SIZE": str(plan.batch),
        "LLMI3D_MAX_WAIT_MS": str(plan.max_wait_ms),
        "LLMI3D_MAX_QUEUE": "1024",
        "LLMI3D_REQUEST_TIMEOUT_S": "300",
        "LLMI3D_LOG_LEVEL": "warning",
    }
    if plan.preprocess_processes >= 0:  # else each revision's own default
        env["LLMI3D_PREPROCESS_PROCESSES"] = str(plan.preprocess_processes)
    command = [
        # -P: no current directory (the checkout) ahead of PYTHONPATH on sys.path, so the
        # archived revision's code is the code that runs
        sys.executable, "-P", "-c", "import sys; from clients.cli import main; sys.exit(main())",
        "serve", "--host", "127.0.0.1", "--port", str(port),
    ]  # fmt: skip
    if not all(f.is_relative_to(root.resolve()) for f in imported_from(env)):
        raise SystemExit(f"{name} would run {imported_from(env)}, not the code under {root}")
    return batching._spawn(name, command, env, port, "/health/ready", log_dir)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--base", required=True, help="git revision to compare against")
    parser.add_argument("--model", default=batching.default_model())
    parser.add_argument("--concurrency", type=int, nargs="+", default=[1, 4, 16, 64])
    parser.add_argument("--seconds", type=float, default=4.0)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--max-wait-ms", type=float, default=5.0)
    parser.add_argument(
        "--preprocess-processes", type=int, default=1, help="-1: each revision's own default"
    )
    parser.add_argument("--out", type=Path, default=batching.RESULTS / "ab_ground.json")
    plan = parser.parse_args()
    body = batching.ground_body(batching.kitti_jpeg())
    points: dict[tuple[str, int], list[dict[str, Any]]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        log_dir = Path(tmp)
        base_root = checkout(plan.base, log_dir / "base")
        servers = {}
        try:
            servers["new"] = start_serve(ROOT, "new", plan, log_dir)
            servers["base"] = start_serve(base_root, "base", plan, log_dir)
            servers["litserve"] = batching.start_litserve(
                plan.model, plan.batch, plan.max_wait_ms, 1, log_dir
            )
            for round_ in range(plan.repeats):
                for c in plan.concurrency:
                    for label, server in servers.items():
                        path = "/predict" if label == "litserve" else "/ground"
                        point = asyncio.run(
                            batching.ground_point(server.base + path, body, c, 1.5, plan.seconds)
                        )
                        batching.log(f"  [{round_}] {label} c={c}: {point}")
                        points.setdefault((label, c), []).append(point)
        finally:
            for server in servers.values():
                server.stop()
    table = {
        label: {
            str(c): {
                "throughput_rps": statistics.median(
                    p["throughput_rps"] for p in points[(label, c)]
                ),
                "p50_ms": statistics.median(p["p50_ms"] for p in points[(label, c)]),
                "rounds": [p["throughput_rps"] for p in points[(label, c)]],
            }
            for c in plan.concurrency
        }
        for label in ("new", "base", "litserve")
    }

    def ratio(a: str, b: str) -> dict[str, float]:
        return {
            str(c): round(
                table[a][str(c)]["throughput_rps"] / table[b][str(c)]["throughput_rps"], 3
            )
            for c in plan.concurrency
        }

    def p50_ratio(a: str, b: str) -> dict[str, float]:
        return {
            str(c): round(table[a][str(c)]["p50_ms"] / table[b][str(c)]["p50_ms"], 3)
            for c in plan.concurrency
        }

    result = {
        "plan": {**vars(plan), "out": str(plan.out)},
        "machine": {"cpus": os.cpu_count(), "load_average": os.getloadavg()},
        "ground": table,
        "throughput_new_over_base": ratio("new", "base"),
        "throughput_new_over_litserve": ratio("new", "litserve"),
        "throughput_base_over_litserve": ratio("base", "litserve"),
        "p50_new_over_litserve": p50_ratio("new", "litserve"),
        "p50_new_over_base": p50_ratio("new", "base"),
    }
    plan.out.write_text(json.dumps(result, indent=2) + "\n")
    ratios = {k: v for k, v in result.items() if k.startswith(("throughput", "p50"))}
    print(json.dumps(ratios, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
