"""2D detector recall per category on real_dev, and the detectors' time per KITTI frame (issue 23).

An object counts as found when a detection of an accepted category has IoU ≥ 0.5 with the
object's `bbox_2d`. Accepted categories (`ACCEPT`): the object's own; COCO has no "van", so for
a van or a truck any road vehicle (car, van, truck, bus) counts ("vehicle hits", reported beside
the strict own-category recall); a cyclist is a person on a bicycle, so a pedestrian or bicycle
box counts for it. `any` is recall with any detection of any class (localisation alone).

Rows: the Open Images detector (model/pipeline/detector.py, tiles, at its loaded min score); NanoDet
(model/pipeline/coco_detector.py) reading the whole frame once at its own size (`native`, with
per-class and class-agnostic NMS) and reading 416² windows (`tiles`: the whole frame stretched or
letterboxed, then square tiles); the union of the Open Images boxes with each NanoDet row's.
real_dev is for measuring only: nothing here is chosen on it (the rows are all reported).

Timing: ms per KITTI frame (1242×375: native reads one 1248×384 input, tiles seven 416² ones),
the median of `--repeats` runs after a warm-up, batch 1 (`detect`) and batch 8 (`detect_batch`
of 8 frames, per frame), on 1 and 2 torch threads; the Open Images detector (TFLite) beside it.

    python bench/detector_recall.py --data ../shared/data/real_dev/annotations.json

Writes bench/results/detector_recall.json.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import cv2
import numpy as np
import torch

from model.geometry.box_fit import box_iou_2d
from model.pipeline.coco_detector import CocoDetector, default_dir
from model.pipeline.detector import Detection, default_path
from model.pipeline.detectors import load_detector

RESULTS = Path(__file__).resolve().parent / "results"
ROAD_VEHICLES = frozenset({"car", "van", "truck", "bus"})
ACCEPT: dict[str, frozenset[str]] = {
    "van": ROAD_VEHICLES,
    "truck": ROAD_VEHICLES,
    "cyclist": frozenset({"cyclist", "pedestrian", "bicycle"}),
    "books": frozenset({"books", "book"}),
}
TARGET = ("car", "van", "truck", "pedestrian", "cyclist")


def load_images(annotations: Path) -> list[tuple[np.ndarray, list[dict]]]:
    spec = json.loads(annotations.read_text())
    out = []
    for entry in spec["images"]:
        bgr = cv2.imread(str(annotations.parent / entry["file"]), cv2.IMREAD_COLOR)
        if bgr is None:
            sys.exit(f"cannot read {entry['file']}")
        out.append((cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), entry["objects"]))
    return out


def found(objects: list[dict], detections: list[Detection], strict: bool) -> list[tuple]:
    """(category, hit, any-class hit) per object."""
    rows = []
    for obj in objects:
        truth = torch.tensor(obj["bbox_2d"], dtype=torch.float64)
        accepted = {obj["category"]} if strict else ACCEPT.get(obj["category"], {obj["category"]})
        hits = [
            d.category in accepted for d in detections
            if float(box_iou_2d(torch.tensor(d.box, dtype=torch.float64), truth)) >= 0.5
        ]  # fmt: skip
        rows.append((obj["category"], any(hits), bool(hits)))
    return rows


def recall(rows: Sequence[tuple]) -> dict:
    per: dict[str, dict] = {}
    for category, hit, anyhit in rows:
        entry = per.setdefault(category, {"n": 0, "found": 0, "any": 0})
        entry["n"] += 1
        entry["found"] += int(hit)
        entry["any"] += int(anyhit)
    for entry in per.values():
        entry["recall"] = round(entry["found"] / entry["n"], 3)
        entry["recall_any_class"] = round(entry["any"] / entry["n"], 3)
    target = [r for r in rows if r[0] in TARGET]
    return {
        "per_category": dict(sorted(per.items())),
        "target_categories": round(sum(r[1] for r in target) / max(len(target), 1), 3),
        "all": round(sum(r[1] for r in rows) / max(len(rows), 1), 3),
    }


def evaluate(images, detect: Callable[[np.ndarray], list[Detection]]) -> dict:
    detections = [detect(image) for image, _ in images]
    out = {}
    for strict in (False, True):
        rows = [
            r
            for (_, objs), d in zip(images, detections, strict=True)
            for r in found(objs, d, strict)
        ]
        out["strict" if strict else "vehicle_hits"] = recall(rows)
    out["detections_per_image"] = round(float(np.mean([len(d) for d in detections])), 1)
    return out


def median_ms(run: Callable[[], object], frames: int, repeats: int) -> dict[str, float]:
    """Per frame: the median and least wall time and the median CPU time of this process (on a
    shared machine the wall time also holds the waits for a core)."""
    run()  # warm-up
    wall, cpu = [], []
    for _ in range(repeats):
        start, start_cpu = time.perf_counter(), time.process_time()
        run()
        wall.append((time.perf_counter() - start) * 1000 / frames)
        cpu.append((time.process_time() - start_cpu) * 1000 / frames)
    return {
        "wall_median": round(statistics.median(wall), 1),
        "wall_min": round(min(wall), 1),
        "cpu_median": round(statistics.median(cpu), 1),
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--data", type=Path, default=Path("../shared/data/real_dev/annotations.json"))
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--out", type=Path, default=RESULTS / "detector_recall.json")
    args = p.parse_args()
    torch.set_num_threads(1)
    images = load_images(args.data)
    folder = default_dir()
    if folder is None:
        sys.exit("no COCO detector: run `make setup`")
    oi = load_detector(default_path())  # the Open Images detector (no path: the COCO one)
    coco = {
        "nanodet_native": CocoDetector(folder),
        "nanodet_native_agnostic_nms": CocoDetector(folder, per_class_nms=False),
        "nanodet_tiles": CocoDetector(folder, mode="tiles"),
        "nanodet_tiles_letterbox": CocoDetector(folder, mode="tiles", letterbox=True),
    }
    rows: dict[str, dict] = {}
    if oi is not None:
        rows["openimages_tiles"] = evaluate(images, oi.detect)
    for name, detector in coco.items():
        rows[name] = evaluate(images, detector.detect)
        print(name, rows[name]["vehicle_hits"]["target_categories"], flush=True)
    if oi is not None:
        for name in ("nanodet_native", "nanodet_tiles"):
            rows[f"union_openimages_{name}"] = evaluate(
                images, lambda image, d=coco[name]: oi.detect(image) + d.detect(image)
            )
    kitti = [image for image, _ in images if image.shape[1] > 1.5 * image.shape[0]][:8]
    timing: dict[str, dict] = {}
    for threads in (1, 2):
        torch.set_num_threads(threads)
        entry = timing[f"{threads}_threads"] = {}
        for name in ("nanodet_native", "nanodet_tiles"):
            d = coco[name]
            entry[f"{name}_batch1_ms_per_frame"] = median_ms(
                lambda d=d: [d.detect(image) for image in kitti], len(kitti), args.repeats
            )
            entry[f"{name}_batch8_ms_per_frame"] = median_ms(
                lambda d=d: d.detect_batch(kitti), len(kitti), args.repeats
            )
    torch.set_num_threads(1)
    if oi is not None:
        timing["1_threads"]["openimages_tiles_ms_per_frame"] = median_ms(
            lambda: [oi.detect(image) for image in kitti], len(kitti), args.repeats
        )
    result = {
        "data": str(args.data),
        "objects": sum(len(objs) for _, objs in images),
        "iou": 0.5,
        "min_score": {
            "nanodet": coco["nanodet_tiles"].min_score,
            "openimages": oi and oi.min_score,
        },
        "accept": {k: sorted(v) for k, v in ACCEPT.items()},
        "recall": rows,
        "timing_kitti_frames": len(kitti),
        "timing": timing,
        "torch": torch.__version__,
        "load_average_at_end": [round(x, 2) for x in os.getloadavg()],
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps({k: v["vehicle_hits"]["per_category"] for k, v in rows.items()}, indent=1))
    print(json.dumps(timing, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
