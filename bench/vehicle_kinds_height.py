"""Does the ImageNet head tell a tall vehicle from a low one on real photographs? (issue 24)

Issue 24 asks for size sub-types from a crop classifier "if it measurably helps": the region
reader's EfficientNet-Lite0 keeps its ImageNet-1000 head, whose classes name minivans, jeeps,
pickups, moving vans, cabs and sports cars, whose heights differ by half a metre. Every car, van
and truck of a real_dev-format set is cropped on its dataset box (`imagenet_kinds.kind_crops`),
classified, and its ImageNet probability over the vehicle classes split into TALL (minivan,
jeep, pickup, police van, moving van, ambulance, minibus, recreational vehicle) and the rest.
Reported per category: the Spearman rank correlation of the tall share with the true height
(a sub-type size prior can only help where it is clearly positive), the mean tall share of the
objects above and below the category's median height, and each object's likeliest class.

    python bench/vehicle_kinds_height.py [--data ../shared/data/real_dev/annotations.json]

Writes bench/results/vehicle_kinds_height.json.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch

RESULTS = Path(__file__).resolve().parent / "results"
REAL_DEV = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real_dev"
VEHICLES = ("car", "van", "truck")
# ImageNet-1k vehicle classes (standard order) and their names.
NAMES: dict[int, str] = {
    436: "beach wagon", 468: "cab", 511: "convertible", 609: "jeep", 627: "limousine",
    661: "Model T", 751: "racer", 817: "sports car", 479: "car wheel", 581: "grille",
    407: "ambulance", 654: "minibus", 656: "minivan", 675: "moving van", 734: "police van",
    757: "recreational vehicle", 555: "fire engine", 569: "garbage truck", 717: "pickup",
    864: "tow truck", 867: "trailer truck", 779: "school bus", 874: "trolleybus",
    829: "streetcar",
}  # fmt: skip
TALL = (656, 609, 717, 734, 675, 407, 654, 757)


def spearman(a: list[float], b: list[float]) -> float | None:
    """Rank correlation of two equal-length lists (None under three pairs)."""
    if len(a) < 3:
        return None
    ra = np.argsort(np.argsort(a)).astype(float)
    rb = np.argsort(np.argsort(b)).astype(float)
    return float(np.corrcoef(ra, rb)[0, 1])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", default=str(REAL_DEV / "annotations.json"))
    p.add_argument("--model", default="default")
    p.add_argument("--out", type=Path, default=RESULTS / "vehicle_kinds_height.json")
    args = p.parse_args(argv)
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from model.data import load_dataset
    from model.pipeline.imagenet_kinds import kind_crops
    from model.pipeline.region_reader import crop_tensor
    from model.training.evaluate import grounding_input
    from model.training.run_setup import load_grounder

    grounder = load_grounder(args.model)
    if grounder.region is None:
        raise SystemExit("the model has no region reader, so no ImageNet head")
    ids = list(NAMES)
    tall = [ids.index(i) for i in TALL]
    rows: list[dict[str, Any]] = []
    for s in load_dataset(f"real:{args.data}"):
        o = s.object
        if o.category not in VEHICLES:
            continue
        crops = kind_crops(grounding_input(s, "box").image, [o.bbox_2d])
        with torch.inference_mode():
            probs = grounder.region.backbone.classify(crop_tensor(crops)).softmax(-1)[0].numpy()
        sub = probs[ids]
        total = float(sub.sum())
        rows.append(
            {
                "image": s.scene.image_id,
                "category": o.category,
                "height_m": round(float(o.size[1]), 3),
                "box_height_px": round(float(o.bbox_2d[3] - o.bbox_2d[1]), 1),
                "vehicle_probability": round(total, 4),
                "tall_share": round(float(sub[tall].sum()) / max(total, 1e-12), 4),
                "likeliest": NAMES[ids[int(np.argmax(sub))]],
            }
        )
    summary: dict[str, Any] = {}
    for category in VEHICLES:
        mine = [r for r in rows if r["category"] == category]
        if not mine:
            continue
        heights = [r["height_m"] for r in mine]
        shares = [r["tall_share"] for r in mine]
        median = statistics.median(heights)
        above = [r["tall_share"] for r in mine if r["height_m"] > median]
        below = [r["tall_share"] for r in mine if r["height_m"] <= median]
        summary[category] = {
            "n": len(mine),
            "spearman_tall_share_height": spearman(shares, heights),
            "median_height_m": median,
            "tall_share_above_median": statistics.mean(above) if above else None,
            "tall_share_at_or_below_median": statistics.mean(below) if below else None,
            "likeliest_counts": {
                name: sum(r["likeliest"] == name for r in mine)
                for name in sorted({r["likeliest"] for r in mine})
            },
        }
        rho = summary[category]["spearman_tall_share_height"]
        print(f"{category:6s} n {len(mine):3d}  spearman(tall share, height) {rho}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"data": args.data, "summary": summary, "rows": rows}, indent=1))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
