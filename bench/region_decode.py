"""How the region reader's yaw is read out, chosen on synthetic validation crops (issue 14).

For each region checkpoint: fresh crops of the selection scenes (seed 2 000 000 on, disjoint
from training and test; `model.training.region.synthetic_region_samples`), plain and with
the training's
real-photo augmentation and edge truncation, read four ways: the circular mean of the bins or
its peak (`decode_yaw(peak=)`), with and without the mirrored crop averaged in
(`RegionModel.estimate(flip=)`). Median and mean |α error| (mod 180°) per way. No real photo is
read here: the inference defaults `FLIP_AVERAGE` and `PEAK_DECODE` are set from this table.

    .venv/bin/python bench/region_decode.py --region model/checkpoints/default_region.safetensors
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np
import torch

from model.data.photos import load_photos
from model.pipeline.region_reader import load_region
from model.training.region import synthetic_region_samples

RESULTS = Path(__file__).parent / "results"


def yaw_errors(alpha: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    d = np.remainder(alpha - truth, math.pi)
    d = np.minimum(d, math.pi - d) * 180 / math.pi
    return float(np.median(d)), float(np.mean(d))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--region", action="append", required=True, help="region checkpoint(s)")
    p.add_argument("--scenes", type=int, default=300, help="selection scenes")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", default=str(RESULTS / "region_decode.json"))
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    seeds = range(2_000_000, 2_000_000 + args.scenes)
    sets = {
        "plain": synthetic_region_samples(seeds, np.random.default_rng(1)),
        "augmented": synthetic_region_samples(
            seeds, np.random.default_rng(1), photos=load_photos(), truncation=0.15
        ),
    }
    result: dict[str, object] = {"scenes": args.scenes, "n_crops": {}, "regions": {}}
    for name, samples in sets.items():
        result["n_crops"][name] = len(samples)  # type: ignore[index]
    for path in args.region:
        model = load_region(path)
        rows: dict[str, dict[str, float]] = {}
        for name, samples in sets.items():
            crops = [s[0] for s in samples]
            numbers = [s[1] for s in samples]
            truth = np.array([s[2] for s in samples])
            for flip in (False, True):
                for peak in (False, True):
                    alpha = np.concatenate(
                        [
                            model.estimate(
                                c, numbers[i : i + 64], [None] * len(c), flip, peak
                            ).alpha
                            for i in range(0, len(crops), 64)
                            for c in [crops[i : i + 64]]
                        ]
                    )
                    median, mean = yaw_errors(alpha, truth)
                    key = f"{name} flip={flip} peak={peak}"
                    rows[key] = {"median_deg": median, "mean_deg": mean}
                    sys.stdout.write(f"{Path(path).stem:28s} {key:34s} {median:6.2f} {mean:6.2f}\n")
        result["regions"][Path(path).stem] = rows  # type: ignore[index]
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
