"""The COCO detector's (NanoDet) forward in the two memory layouts: NCHW against channels-last.

One torch thread; a KITTI-sized whole-frame read (1 × 3 × 384 × 1248) and a caption's zoomed
re-reads (12 × 3 × 416 × 416); the layouts alternate over `--rounds` rounds and each figure is
the median of its rounds' medians. Also the largest output difference between the layouts.

    .venv/bin/python bench/detector_layout.py [--rounds 3]

Writes bench/results/detector_layout.json.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import torch

from model.pipeline.coco_detector import default_dir, load_nanodet

RESULTS = Path(__file__).resolve().parent / "results"
INPUTS = {"whole frame 384x1248": (1, 3, 384, 1248), "12 re-reads 416x416": (12, 3, 416, 416)}


def _median_ms(model: torch.nn.Module, x: torch.Tensor, repeats: int = 3) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        model(x)
        times.append(time.perf_counter() - start)
    return statistics.median(times) * 1000


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args(argv)
    folder = default_dir()
    if folder is None:
        raise SystemExit("no COCO detector files (`make setup`)")
    torch.set_num_threads(1)
    torch.manual_seed(0)
    model = load_nanodet(folder)
    out: dict[str, dict[str, float]] = {}
    with torch.inference_mode():
        for name, shape in INPUTS.items():
            x = torch.randn(shape)
            times: dict[str, list[float]] = {"nchw": [], "channels_last": []}
            for _ in range(args.rounds):
                model.to(memory_format=torch.contiguous_format)
                times["nchw"].append(_median_ms(model, x.contiguous()))
                reference = model(x.contiguous())
                model.to(memory_format=torch.channels_last)
                last = x.contiguous(memory_format=torch.channels_last)
                times["channels_last"].append(_median_ms(model, last))
                outputs = model(last)
            difference = max(
                float((a - b).abs().max())
                for pair_a, pair_b in zip(reference, outputs, strict=True)
                for a, b in zip(pair_a, pair_b, strict=True)
            )
            nchw, cl = (statistics.median(times[k]) for k in ("nchw", "channels_last"))
            out[name] = {
                "nchw_ms": round(nchw, 1),
                "channels_last_ms": round(cl, 1),
                "ratio": round(cl / nchw, 3),
                "max_output_difference": difference,
            }
            print(name, out[name])
    RESULTS.mkdir(exist_ok=True)
    path = RESULTS / "detector_layout.json"
    path.write_text(json.dumps({"threads": 1, "rounds": args.rounds, "inputs": out}, indent=1))
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
