"""Throughput of the exact oriented 3D IoU (model/geometry/iou3d.py) on CPU.

Random overlapping oriented box pairs, batches of 1k and 10k, median of several runs.
Prints JSON and writes bench/results/iou3d.json.

    .venv/bin/python bench/iou3d.py [--repeats 7] [--threads N]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path

import torch

from model.geometry import box_corners, quaternion_to_matrix
from model.geometry.iou3d import box3d_iou, box3d_iou_axis_aligned

RESULTS = Path(__file__).resolve().parent / "results" / "iou3d.json"


def random_overlapping_pairs(n: int, dtype: torch.dtype, seed: int = 0):
    """Pairs whose centres are close enough that almost all of them overlap."""
    gen = torch.Generator().manual_seed(seed)

    def boxes(offset: torch.Tensor) -> torch.Tensor:
        size = torch.rand(n, 3, generator=gen, dtype=torch.float64) * 3 + 0.5
        R = quaternion_to_matrix(torch.randn(n, 4, generator=gen, dtype=torch.float64))
        return box_corners(offset, size, R).to(dtype)  # (n, 8, 3)

    centre = torch.randn(n, 3, generator=gen, dtype=torch.float64) * 5 + torch.tensor([0, 0, 30.0])
    jitter = torch.randn(n, 3, generator=gen, dtype=torch.float64) * 0.5
    return boxes(centre), boxes(centre + jitter)


def time_pairs_per_s(fn, a: torch.Tensor, b: torch.Tensor, repeats: int) -> dict:
    fn(a, b)  # warm-up
    wall, cpu = [], []
    for _ in range(repeats):
        start, start_cpu = time.perf_counter(), time.process_time()
        fn(a, b)
        wall.append(time.perf_counter() - start)
        cpu.append(time.process_time() - start_cpu)
    median, median_cpu = statistics.median(wall), statistics.median(cpu)
    # On a shared machine wall time includes waiting for a core; CPU time does not.
    return {
        "median_s": median,
        "pairs_per_s": a.shape[0] / median,
        "median_cpu_s": median_cpu,
        "pairs_per_cpu_s": a.shape[0] / max(median_cpu, 1e-9),
        "runs": repeats,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    results = []
    for dtype in (torch.float32, torch.float64):
        for n in (1_000, 10_000):
            a, b = random_overlapping_pairs(n, dtype)
            with torch.inference_mode():
                overlap = (box3d_iou(a, b) > 0).double().mean().item()
                exact = time_pairs_per_s(box3d_iou, a, b, args.repeats)
                aabb = time_pairs_per_s(box3d_iou_axis_aligned, a, b, args.repeats)
            results.append(
                {
                    "dtype": str(dtype).removeprefix("torch."),
                    "pairs": n,
                    "overlapping_fraction": round(overlap, 4),
                    "box3d_iou": exact,
                    "box3d_iou_axis_aligned": aabb,
                }
            )
    report = {
        "benchmark": "iou3d",
        "device": "cpu",
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "load_average_1min": round(os.getloadavg()[0], 2),
        "machine": platform.processor() or platform.machine(),
        "results": results,
    }
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(report, indent=2) + "\n")
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
