"""The indoor finder (model/pipeline/indoor_finder.py, issue 25): its threshold and its cost.

`--negatives`: the verification threshold is chosen on images that hold none of the finder's
objects, never on real_dev: shared/data/kitti_000007 (a street) and the scikit-image
photographs the training textures use (model/data/photos.py: an astronaut, a cat, a coffee cup,
a rocket launch, brick, gravel and grass). Every category of `INDOOR_CLASSES` is looked for in
each with no threshold, its proposals the activation regions and the 2D detector's boxes as
the caption path gives them (`processor.detector_proposals`); the highest verified score per
category and overall is reported (a threshold above it accepts none of these false finds).

`--latency`: the extra time of a caption naming a category the detector lacks (the finder runs)
over one it covers (the finder does not run), in-process through `Grounder.prepare` +
`Grounder.ground` on the same frame, `--repeats` times each, interleaved; the p50s and ratio.

    python bench/indoor_finder.py --negatives
    python bench/indoor_finder.py --latency --image ../shared/data/real_dev/sunrgbd_000001.jpg

Writes bench/results/indoor_finder-negatives.json / indoor_finder-latency.json.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

RESULTS = Path(__file__).resolve().parent / "results"
KITTI = Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti_000007" / "000007.png"


def negatives() -> dict[str, Any]:
    from model.data.photos import PHOTO_FILES, load_photos
    from model.network.efficientnet import load_pretrained
    from model.pipeline.detectors import load_detector
    from model.pipeline.indoor_finder import IndoorFinder
    from model.pipeline.processor import detector_proposals

    images = {"kitti_000007": cv2.cvtColor(cv2.imread(str(KITTI)), cv2.COLOR_BGR2RGB)}
    images |= dict(zip(PHOTO_FILES, load_photos(), strict=False))
    finder = IndoorFinder(load_pretrained().fold_batch_norms(), least=0.0)
    detector = load_detector()
    categories = sorted(finder.categories)
    best: dict[str, dict[str, Any]] = {}
    for name, image in images.items():
        extra = detector_proposals(detector.detect(image)) if detector is not None else ()
        for d in finder.find(image, categories, extra):
            if d.score > best.get(d.category or "", {}).get("score", -1.0):
                best[d.category or ""] = {"score": d.score, "image": name, "box": d.box}
    overall = max(best.values(), key=lambda b: b["score"])
    return {"images": list(images), "best_per_category": best, "overall": overall}


def latency(image_path: Path, repeats: int) -> dict[str, Any]:
    from model.pipeline.grounder import Grounder
    from model.pipeline.processor import GroundingInput

    grounder = Grounder.from_pretrained("default", num_threads=1)
    image = cv2.cvtColor(cv2.imread(str(image_path)), cv2.COLOR_BGR2RGB)
    h, w = image.shape[:2]
    f = w / 2 / np.tan(np.radians(30))
    K = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1]])
    captions = {"finder": "the lamp", "covered": "the bed"}
    times: dict[str, list[float]] = {k: [] for k in captions}
    for _ in range(repeats + 1):  # the first round warms up
        for key, text in captions.items():
            started = time.perf_counter()
            grounder.ground([grounder.prepare(GroundingInput(image=image, K=K, text=text))])
            times[key].append(1000 * (time.perf_counter() - started))
    p50 = {k: statistics.median(v[1:]) for k, v in times.items()}
    return {
        "image": image_path.name,
        "captions": captions,
        "p50_ms": p50,
        "ratio_finder_over_covered": p50["finder"] / p50["covered"],
        "repeats": repeats,
        "threads": 1,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--negatives", action="store_true")
    p.add_argument("--latency", action="store_true")
    p.add_argument("--image", default=None, help="the frame for --latency")
    p.add_argument("--repeats", type=int, default=5)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    RESULTS.mkdir(parents=True, exist_ok=True)
    if args.negatives:
        result = negatives()
        (RESULTS / "indoor_finder-negatives.json").write_text(json.dumps(result, indent=2) + "\n")
        sys.stdout.write(json.dumps(result["overall"]) + "\n")
        for c, b in sorted(result["best_per_category"].items(), key=lambda kv: -kv[1]["score"]):
            sys.stdout.write(f"{c:14s} {b['score']:.3f} {b['image']}\n")
    if args.latency:
        if args.image is None:
            raise SystemExit("--latency needs --image")
        result = latency(Path(args.image), args.repeats)
        (RESULTS / "indoor_finder-latency.json").write_text(json.dumps(result, indent=2) + "\n")
        sys.stdout.write(json.dumps(result) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
