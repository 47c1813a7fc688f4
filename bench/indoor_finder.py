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
    python bench/indoor_finder.py --positives
    python bench/indoor_finder.py --diagnose ../shared/data/real_dev/annotations.json

`--positives`: a control that the mechanism finds an object the classifier knows, with the
real weights: a coffee cup (scikit-image's photograph; ImageNet's coffee mug / espresso / cup)
in its photograph and pasted at known boxes into the brick texture and the KITTI street.

`--diagnose`: measurement on real_dev (no threshold is read from it): per object of a category
the finder knows, its best verified score, the proposal overlapping the object most, and the
score of the object's own dataset box (what the classifier can do at best).

Writes bench/results/indoor_finder-{negatives,positives,latency,diagnose}.json.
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


# The positive control: scikit-image's coffee photograph, the cup's extent read by eye, and that
# cup pasted at known boxes into a texture and into the KITTI street (the answer is where it
# was pasted). Its ImageNet classes: coffee mug, espresso, cup.
CUP_CLASSES = {"cup": (504, 967, 968)}
CUP_BOX = (172, 18, 410, 305)
PASTED = {"brick.png": (256, 200, 375, 344), "kitti_000007": (600, 150, 680, 247)}


def positives() -> dict[str, Any]:
    from model.data.photos import PHOTO_FILES, load_photos
    from model.network.efficientnet import load_pretrained
    from model.pipeline.indoor_finder import IndoorFinder

    photos = dict(zip(PHOTO_FILES, load_photos(), strict=False))
    photos["kitti_000007"] = cv2.cvtColor(cv2.imread(str(KITTI)), cv2.COLOR_BGR2RGB)
    x1, y1, x2, y2 = CUP_BOX
    cup = photos["coffee.png"][y1:y2, x1:x2]
    cases = {"coffee.png": (photos["coffee.png"], CUP_BOX)}
    for name, box in PASTED.items():
        canvas = photos[name].copy()
        bx1, by1, bx2, by2 = box
        canvas[by1:by2, bx1:bx2] = cv2.resize(
            cup, (bx2 - bx1, by2 - by1), interpolation=cv2.INTER_AREA
        )
        cases[f"cup pasted into {name}"] = (canvas, box)
    finder = IndoorFinder(load_pretrained().fold_batch_norms(), classes=CUP_CLASSES)
    rows = {}
    for name, (image, truth) in cases.items():
        found = finder.find(image, ["cup"])
        rows[name] = {
            "truth": truth,
            "found": [{"box": d.box, "score": d.score, "iou": _iou(d.box, truth)} for d in found],
        }
    return {"classes": CUP_CLASSES, "least": finder.least, "cases": rows}


def _iou(a: Any, b: Any) -> float:
    from model.pipeline.indoor_finder import _iou as iou

    return iou(a, b)


def diagnose(data: Path) -> dict[str, Any]:
    """Measurement only (no threshold is read from it): for each object of a real_dev-format
    file whose category the finder knows, the finder's proposals with no threshold: the best
    verified score, the proposal overlapping the object most (its 2D IoU and score), and the
    score of the object's own dataset box read the same way (the classifier's ceiling)."""
    from model.geometry.box_fit import box_iou_2d
    from model.network.efficientnet import load_pretrained
    from model.pipeline.detectors import load_detector
    from model.pipeline.imagenet_kinds import INDOOR_CLASSES, kinds
    from model.pipeline.indoor_finder import IndoorFinder
    from model.pipeline.processor import detector_proposals

    backbone = load_pretrained().fold_batch_norms()
    finder, detector = IndoorFinder(backbone, least=0.0), load_detector()
    t = lambda v: torch.tensor(v, dtype=torch.float64)  # noqa: E731
    rows = []
    for im in json.loads(data.read_text())["images"]:
        objects = [o for o in im["objects"] if o["category"] in INDOOR_CLASSES]
        if not objects:
            continue
        image = cv2.cvtColor(cv2.imread(str(data.parent / im["file"])), cv2.COLOR_BGR2RGB)
        extra = detector_proposals(detector.detect(image)) if detector is not None else ()
        cats = sorted({o["category"] for o in objects})
        found = finder.find(image, cats, extra)
        own = kinds(backbone, image, [o["bbox_2d"] for o in objects], INDOOR_CLASSES)
        for o, read in zip(objects, own, strict=True):
            mine = [d for d in found if d.category == o["category"]]
            ious = [float(box_iou_2d(t(d.box), t(o["bbox_2d"]))) for d in mine]
            k = int(np.argmax(ious)) if ious else None
            rows.append(
                {
                    "image": im["file"],
                    "category": o["category"],
                    "best_score": mine[0].score if mine else None,
                    "best_score_iou": ious[0] if ious else None,
                    "most_overlapping_iou": None if k is None else ious[k],
                    "most_overlapping_score": None if k is None else mine[k].score,
                    "dataset_box_score": read[o["category"]],
                }
            )
    return {"data": str(data), "rows": rows}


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
    p.add_argument("--positives", action="store_true")
    p.add_argument("--image", default=None, help="the frame for --latency")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--diagnose", help="a real_dev-format annotations.json to measure on")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    RESULTS.mkdir(parents=True, exist_ok=True)
    if args.negatives:
        result = negatives()
        (RESULTS / "indoor_finder-negatives.json").write_text(json.dumps(result, indent=2) + "\n")
        sys.stdout.write(json.dumps(result["overall"]) + "\n")
        for c, b in sorted(result["best_per_category"].items(), key=lambda kv: -kv[1]["score"]):
            sys.stdout.write(f"{c:14s} {b['score']:.3f} {b['image']}\n")
    if args.positives:
        result = positives()
        (RESULTS / "indoor_finder-positives.json").write_text(json.dumps(result, indent=2) + "\n")
        sys.stdout.write(json.dumps(result["cases"]) + "\n")
    if args.diagnose:
        result = diagnose(Path(args.diagnose))
        (RESULTS / "indoor_finder-diagnose.json").write_text(json.dumps(result, indent=2) + "\n")
        for r in result["rows"]:
            sys.stdout.write(json.dumps(r) + "\n")
    if args.latency:
        if args.image is None:
            raise SystemExit("--latency needs --image")
        result = latency(Path(args.image), args.repeats)
        (RESULTS / "indoor_finder-latency.json").write_text(json.dumps(result, indent=2) + "\n")
        sys.stdout.write(json.dumps(result) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
