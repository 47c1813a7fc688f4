"""Caption /ground through the batched COCO detector: batched against max_batch_size 1 (issue 23).

The issue's targets: "/ground caption throughput at 16 clients ≥ 1.5× the same server with
--max-batch-size 1" and "a caption request on a KITTI frame at 1 client: p50 ≤ 350 ms". Our
server (`llmi3d serve`, the shipped model, its default settings otherwise) runs with the COCO
detector (model/pipeline/coco_detector.py: every caption of a batch detected in one batched
forward inside `Grounder.ground`), with it run per request in the preprocessing pool
(`LLMI3D_BATCH_DETECTION=0`) and, for comparison, with the Open Images one
(`LLMI3D_COCO_DETECTOR_DIR=` turns the COCO detector off: each caption detected alone in
`prepare`), each at max_batch_size 1 and batched. Closed-loop clients POST bench/batching.py's
caption body (the KITTI frame, "the white car on the left"); the points interleave over
`--rounds` rounds and each figure is the median of its rounds.

    python -m bench.caption_batching --rounds 2 --setups coco   # 24 s windows, 6 s warm-up

Writes bench/results/caption_batching.json. On a shared machine whose other jobs hold the cores,
the served throughput says little; `--in-process` instead measures the CPU time the serving
process spends per caption request (`Grounder.prepare` + `Grounder.ground`, one torch thread)
at batch 1 and 16 for each setup, and where it is spent (detector vs the rest), written to
bench/results/caption_batching-inprocess.json. With per-request detection the detector's share
runs in the preprocessing pool (other processes, other cores), not in the serving process.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import statistics
import sys
import tempfile
from pathlib import Path

from bench.batching import (
    RESULTS,
    Process,
    default_model,
    ground_body,
    ground_point,
    kitti_jpeg,
    served_run,
    start_ours,
)

SETUPS: dict[str, dict[str, str]] = {
    "coco": {},  # batched in Grounder.ground
    "coco_per_request": {"LLMI3D_BATCH_DETECTION": "0"},  # in the preprocessing pool
    "openimages": {"LLMI3D_COCO_DETECTOR_DIR": ""},
}


def in_process(model: str, repeats: int, out: Path) -> int:
    """CPU ms per caption request in the serving process, per setup and batch size."""
    import time

    import cv2
    import numpy as np
    import torch

    from bench.batching import CAPTION, KITTI, KITTI_CAMERA
    from model.pipeline.detector import ENV_BATCH, default_path
    from model.pipeline.detectors import detector_at
    from model.pipeline.grounder import Grounder
    from model.pipeline.processor import GroundingInput

    torch.set_num_threads(1)
    rgb = cv2.cvtColor(cv2.imread(str(KITTI), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    c = KITTI_CAMERA
    K = np.array([[c["fx"], 0, c["cx"]], [0, c["fy"], c["cy"]], [0, 0, 1.0]])
    grounder = Grounder.from_pretrained(model, detector_threads=1)
    coco = grounder.detector
    detectors = {"coco": coco, "coco_per_request": coco, "openimages": detector_at(default_path())}
    rows: dict[str, dict] = {}
    for setup, detector in detectors.items():
        os.environ[ENV_BATCH] = "0" if setup == "coco_per_request" else "1"
        grounder.detector = detector
        for size in (1, 16):
            items = [GroundingInput(rgb, K, CAPTION) for _ in range(size)]

            def run(items: list = items) -> None:
                grounder.ground([grounder.prepare(item) for item in items])

            run()  # warm-up
            times, prepare_times = [], []
            for _ in range(repeats):
                start = time.process_time()
                prepared = [grounder.prepare(item) for item in items]
                middle = time.process_time()
                grounder.ground(prepared)
                times.append((time.process_time() - start) * 1000 / size)
                prepare_times.append((middle - start) * 1000 / size)
            rows[f"{setup} batch {size}"] = {
                "cpu_ms_per_request": round(statistics.median(times), 1),
                "of_which_prepare_ms": round(statistics.median(prepare_times), 1),
            }
            print(setup, size, rows[f"{setup} batch {size}"], flush=True)
    os.environ.pop(ENV_BATCH, None)
    result = {
        "model": model,
        "torch_threads": 1,
        "repeats": repeats,
        "caption": CAPTION,
        "load_average_at_end": [round(x, 2) for x in os.getloadavg()],
        "rows": rows,
    }
    out.write_text(json.dumps(result, indent=2) + "\n")
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", default=None)
    p.add_argument("--rounds", type=int, default=3)
    # 16 closed-loop clients whose captions take seconds each need windows of tens of seconds
    # (at 6 s a point completed 2 to 16 requests: noise)
    p.add_argument("--seconds", type=float, default=24.0)
    p.add_argument("--warmup", type=float, default=6.0)
    p.add_argument("--concurrency", type=int, nargs="+", default=[1, 16])
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--max-wait-ms", type=float, default=5.0)
    p.add_argument("--threads", type=int, default=2, help="the server's torch threads")
    p.add_argument("--setups", nargs="+", default=list(SETUPS), choices=list(SETUPS))
    p.add_argument("--out", type=Path, default=RESULTS / "caption_batching.json")
    p.add_argument("--in-process", action="store_true", help="CPU time per request, no server")
    args = p.parse_args(argv)
    model = args.model or default_model()
    if args.in_process:
        return in_process(model, args.rounds, RESULTS / "caption_batching-inprocess.json")
    body = ground_body(kitti_jpeg())
    log_dir = Path(tempfile.mkdtemp(prefix="llmi3d-caption-"))
    servers: dict[str, Process] = {}
    points: dict[str, list[dict]] = {}
    try:
        for setup in args.setups:
            for batch in (1, args.batch):
                name = f"{setup} b{batch}"
                wait = 0.0 if batch == 1 else args.max_wait_ms
                servers[name] = start_ours(
                    model, batch, wait, args.threads, log_dir, -1, SETUPS[setup]
                )
        for round_ in range(args.rounds):
            for c in args.concurrency:
                for name, server in servers.items():
                    point = asyncio.run(
                        ground_point(server.base + "/ground", body, c, args.warmup, args.seconds)
                    )
                    points.setdefault(f"{name} c={c}", []).append(point)
                    print(f"[{round_}] {name} c={c}: {point}", flush=True)
    finally:
        for server in servers.values():
            server.stop()
    table = {
        key: {
            "throughput_rps": statistics.median(r["throughput_rps"] for r in runs),
            "p50_ms": statistics.median(r["p50_ms"] for r in runs if r["p50_ms"] is not None),
            "mean_batch_size": statistics.median(r["mean_batch_size"] or 1.0 for r in runs),
            "rounds": [r["throughput_rps"] for r in runs],
            "errors": sum(sum(r["errors"].values()) for r in runs),
        }
        for key, runs in points.items()
    }
    high = max(args.concurrency)
    targets = {}
    for setup in args.setups:
        batched, single = table[f"{setup} b{args.batch} c={high}"], table[f"{setup} b1 c={high}"]
        targets[setup] = {
            f"throughput_ratio_c{high}": round(
                batched["throughput_rps"] / single["throughput_rps"], 2
            ),
            "goal_ratio": 1.5,
            "p50_ms_c1_batched": table[f"{setup} b{args.batch} c=1"]["p50_ms"],
            "goal_p50_ms": 350,
        }
    result = served_run(model, args, points=table, targets=targets)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(targets, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
