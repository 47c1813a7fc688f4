"""How good can a monocular model be on our synthetic scenes? Accuracy of oracle predictions.

No network runs here: each "prediction" is the ground-truth box changed in one controlled way,
scored with the same exact oriented IoU as `llmi3d eval`. Two questions:

1. **Scale ambiguity.** A cuboid seen from one camera looks the same at depth Z with size S as
   at depth kZ with size kS (the image changes only through its ground contact and shadow). A
   model that perceives everything in 2D perfectly but knows an object's size only from its
   category can do no better than scaling the true box about the camera centre until its size is
   the category-typical one. `scale_oracle` is that prediction.
2. **Error budget.** Gaussian errors on log depth (the whole box slides along its ray), log
   size and yaw: which accuracy does each level of error allow?

    python bench/oracles.py [--data synthetic:1000000:500] [--prompt caption]

Writes bench/results/oracles.json.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from model.data.synthetic import CATEGORY_SIZES, SyntheticDataset
from model.evaluate import BoxArrays, box_ious

RESULTS = Path(__file__).resolve().parent / "results" / "oracles.json"
# (sigma log depth, sigma log size, sigma yaw in radians)
ERROR_LEVELS = (
    (0.05, 0.05, 0.1),
    (0.1, 0.05, 0.1),
    (0.1, 0.1, 0.2),
    (0.15, 0.1, 0.2),
    (0.2, 0.1, 0.2),
    (0.3, 0.15, 0.3),
    (0.5, 0.15, 0.3),
)


def _yaw(theta: np.ndarray) -> np.ndarray:
    """Rotations about the camera's y axis (down), (N, 3, 3)."""
    c, s = np.cos(theta), np.sin(theta)
    R = np.zeros((len(theta), 3, 3))
    R[:, 0, 0], R[:, 0, 2], R[:, 1, 1], R[:, 2, 0], R[:, 2, 2] = c, s, 1.0, -s, c
    return R


def _accuracy(ious: np.ndarray) -> dict[str, float]:
    return {"Acc@0.25": float((ious > 0.25).mean()), "Acc@0.5": float((ious > 0.5).mean())}


def scale_oracle(gt: BoxArrays, categories: list[str]) -> BoxArrays:
    """The true box scaled about the camera centre to its category-typical size."""
    prior = np.array([CATEGORY_SIZES[c] for c in categories])  # (N, 3)
    scale = np.exp(np.log(prior / gt.size).mean(axis=1))[:, None]  # (N, 1)
    return BoxArrays(gt.center * scale, gt.size * scale, gt.rotation)


def perturbed(gt: BoxArrays, levels: tuple[float, float, float], seed: int) -> BoxArrays:
    sd_depth, sd_size, sd_yaw = levels
    rng = np.random.default_rng(seed)
    n = len(gt.center)
    center = gt.center * np.exp(rng.normal(0, sd_depth, n))[:, None]
    size = gt.size * np.exp(rng.normal(0, sd_size, gt.size.shape))
    return BoxArrays(center, size, _yaw(rng.normal(0, sd_yaw, n)) @ gt.rotation)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--data", default="synthetic:1000000:500", help="synthetic:SEED:N")
    parser.add_argument("--prompt", default="caption", choices=("caption", "box", "point", "vqa"))
    args = parser.parse_args(argv)
    _, seed, n = args.data.split(":")
    samples = SyntheticDataset(int(seed), int(n), prompt_kinds=(args.prompt,))
    objects = [s.object for s in samples]
    gt = BoxArrays.from_annotations(objects)
    scaled = scale_oracle(gt, [o.category for o in objects])
    depth_error = np.abs(scaled.center[:, 2] - gt.center[:, 2])
    result: dict[str, object] = {
        "data": args.data,
        "prompt": args.prompt,
        "n": len(objects),
        "median_depth_m": float(np.median(gt.center[:, 2])),
        "scale_oracle": {
            **_accuracy(box_ious(scaled, gt)),
            "DepthError": float(depth_error.mean()),
            "mean_abs_log_scale": float(
                np.abs(np.log(scaled.center[:, 2] / gt.center[:, 2])).mean()
            ),
        },
        "error_budget": [
            {"sigma_log_depth": d, "sigma_log_size": s, "sigma_yaw_rad": y}
            | _accuracy(box_ious(perturbed(gt, (d, s, y), seed=i), gt))
            for i, (d, s, y) in enumerate(ERROR_LEVELS)
        ],
    }
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
