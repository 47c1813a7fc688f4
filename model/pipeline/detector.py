"""A pretrained 2D detector that turns a caption or a point into a 2D box (issue 14).

Box prompts go through the prompt's geometry (`Grounder.use_prompt_geometry`: the region
reader's yaw and size, the translation fitted to the box); captions and points have no box. This
module finds one: MediaPipe Objectron's first stage, an SSD-MobileNetV2 trained on Open Images V4
for 24 classes (car, person, chair, table, ...), shipped in the npm package `@mediapipe/objectron`
(Apache-2.0). `make setup` fetches the pinned package into `.venv/npm/` and unpacks the TFLite
file out of the package's asset bundle (`python -m model.pipeline.detector unpack`, SHA-256
checked);
it runs on CPU with PyPI `ai-edge-litert`. Nothing downloads at run time.

The model's own pipeline (the `ObjectDetectionOidV4Subgraph` options inside the package's
graph, read out of its wasm):

    input      300×300 RGB, stretched (no letterbox), values in [-1, 1]
    anchors    MediaPipe SsdAnchorsCalculator: 6 layers, strides 16…512, scales 0.2…0.95,
               aspect ratios 1, 2, 1/2, 3, 1/3 (+ an interpolated scale), a reduced lowest
               layer (scales 0.1, 0.2, 0.2 at ratios 1, 2, 1/2): 1917 anchors (xc, yc, w, h)
    boxes      raw (dy, dx, dh, dw) per anchor: yc = dy/10 · h_a + yc_a, xc = dx/10 · w_a + xc_a,
               h = exp(dh/5) · h_a, w = exp(dw/5) · w_a   (normalised image coordinates)
    scores     sigmoid of the 24 class logits; class 0 is the background ("???"), ignored; each
               anchor keeps its best class
    NMS        greedy, IoU 0.5, class-agnostic

Photographs are often wide (KITTI is 1242×375: a car 50 px wide is 12 px after the stretch to
300), so besides the whole image the detector also reads square tiles of the image's short side,
stepping along its long side with half a tile of overlap: an object no wider than half the short
side lies whole inside one tile. A tile's detections that touch one of its inner edges (a cut
object) are dropped; the whole-image pass and the neighbouring tiles see those. All passes are
merged by the same NMS.

Categories: each Open Images name maps to the project's category names
(`model/geometry/size_priors.py` `canonical_category`) through `OPENIMAGES_NAMES`; "Vehicle" (any
road vehicle) also matches the captions of the vehicle categories in `VEHICLES`.
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import queue
import re
import sys
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from model.geometry.box_fit import box_iou_2d
from model.geometry.ground_plane import GroundEstimate, estimate_ground
from model.geometry.size_priors import canonical_category
from model.language.vocabulary import prompt_category
from model.loaders.checkpoint import sha256_file

logger = logging.getLogger(__name__)

PACKAGE = "@mediapipe/objectron"
PACKAGE_VERSION = "0.4.1675468480"
MODEL_FILE = "object_detection_ssd_mobilenetv2_oidv4_fp16.tflite"
MODEL_SHA256 = "d0a5255bf8c4f5a0bc4240741a76c41d5e939f7655078f945f50ab53a9375da6"
ASSETS_FILE = "objectron_solution_packed_assets.data"  # the package's bundle of model files
ASSETS_LOADER = "objectron_solution_packed_assets_loader.js"  # its table of contents
LABELMAP_FILE = "object_detection_oidv4_labelmap.txt"
ENV_PATH = "LLMI3D_DETECTOR_PATH"  # a .tflite path; empty: no detector
ENV_BATCH = "LLMI3D_BATCH_DETECTION"  # 0: a batching detector still detects one prompt at a time

# The package's label map (`object_detection_oidv4_labelmap.txt`), index = class channel.
LABELS: tuple[str, ...] = (
    "???",
    "Bicycle",
    "Boot",
    "Laptop",
    "Person",
    "Chair",
    "Cattle",
    "Desk",
    "Cat",
    "Computer mouse",
    "Computer monitor",
    "Box",
    "Mug",
    "Coffee cup",
    "Stationary bicycle",
    "Table",
    "Bottle",
    "High heels",
    "Vehicle",
    "Footwear",
    "Dog",
    "Book",
    "Camera",
    "Car",
)
# Open Images names whose project name is not their own (None: no project category); the rest go
# through `canonical_category` as they are ("Person" → "pedestrian", "Car" → "car").
OPENIMAGES_NAMES: dict[str, str | None] = {
    "Boot": "shoe",
    "High heels": "shoe",
    "Footwear": "shoe",
    "Coffee cup": "cup",
    "Stationary bicycle": None,  # an exercise bike, not a bicycle's size
    "Vehicle": "car",
}
# The caption categories a "Vehicle" detection may be (Open Images' Vehicle holds them all).
VEHICLES = frozenset({"car", "van", "truck", "bus", "tram", "trailer", "construction vehicle"})
# Detector labels that name a road vehicle without its kind (Open Images' "Car" and "Vehicle").
ANY_VEHICLE = frozenset({"Car", "Vehicle"})
# The caption categories a detection of another category may be: neither label set has "van",
# which detectors see as a car or a truck (model/pipeline/coco_detector.py).
ALSO_MATCHES: dict[str, frozenset[str]] = {
    "car": frozenset({"van"}),
    "truck": frozenset({"van", "trailer", "construction vehicle"}),
}

INPUT_SIDE = 300
# The least score a detection needs to stand for a prompt, per prompt kind, chosen on synthetic
# held-out scenes only (bench/detector_threshold.py, seeds 1 000 000 × 500): the lowest at which
# neither kind's Acc@0.25 falls below the detector-free path's (caption 0.4: 0.248 < 0.258;
# point 0.3: 0.304 < 0.306). A point needs less: it already says where the object is.
MIN_SCORE: dict[str, float] = {"caption": 0.5, "point": 0.4}
NMS_IOU = 0.5
MAX_DETECTIONS = 100
REFINE_ZOOM = 4.0  # refinement window side / the box's longest side
EDGE_MARGIN = 0.01  # of the tile side: a box this close to an inner tile edge is cut off
_BOX_SCALE = np.array([10.0, 10.0, 5.0, 5.0])  # y, x, h, w: the box coder's scales


@dataclass(frozen=True)
class Detection:
    box: tuple[float, float, float, float]  # x1, y1, x2, y2, original image pixels
    label: str  # the Open Images class name
    category: (
        str | None
    )  # the project's category name (model/geometry/size_priors.py), None if none
    score: float  # 0..1

    def matches(self, category: str | None) -> bool:
        """Whether this detection can be an object of the caption's `category`."""
        if category is None:
            return False
        return (
            category == self.category
            or (self.label == "Vehicle" and category in VEHICLES)
            or category in ALSO_MATCHES.get(self.category or "", ())
        )

    def contains(self, point: Sequence[float]) -> bool:
        x1, y1, x2, y2 = self.box
        return x1 <= point[0] <= x2 and y1 <= point[1] <= y2

    @property
    def area(self) -> float:
        x1, y1, x2, y2 = self.box
        return max(x2 - x1, 0.0) * max(y2 - y1, 0.0)


def project_category(label: str) -> str | None:
    """The project's category for an Open Images class name."""
    name = OPENIMAGES_NAMES.get(label, label)
    return None if name is None else canonical_category(name)


def ssd_anchors() -> np.ndarray:
    """(1917, 4) anchors (xc, yc, w, h), normalised, in the model's output order."""
    strides = (16, 32, 64, 128, 256, 512)
    ratios = np.array([1.0, 2.0, 0.5, 3.0, 0.3333])
    scales = np.linspace(0.2, 0.95, len(strides))  # min + (max - min) · i / (n - 1)
    layers = []
    for i, stride in enumerate(strides):
        if i == 0:  # reduce_boxes_in_lowest_layer
            ar, sc = np.array([1.0, 2.0, 0.5]), np.array([0.1, scales[0], scales[0]])
        else:  # the ratios at this scale, then ratio 1 at the geometric mean with the next
            following = scales[i + 1] if i + 1 < len(strides) else 1.0
            ar = np.append(ratios, 1.0)
            sc = np.append(np.full(len(ratios), scales[i]), np.sqrt(scales[i] * following))
        side = math.ceil(INPUT_SIDE / stride)
        centres = (np.arange(side) + 0.5) / side
        yc, xc = np.meshgrid(centres, centres, indexing="ij")  # (side, side)
        w, h = sc * np.sqrt(ar), sc / np.sqrt(ar)  # (A,)
        grid = np.broadcast_arrays(xc[..., None], yc[..., None], w, h)  # 4 × (side, side, A)
        layers.append(np.stack(grid, axis=-1).reshape(-1, 4))
    return np.concatenate(layers)  # (1917, 4)


def decode_boxes(raw: np.ndarray, anchors: np.ndarray) -> np.ndarray:
    """(N, 4) raw (dy, dx, dh, dw) → (N, 4) x1, y1, x2, y2 normalised to the input."""
    d = raw / _BOX_SCALE  # (N, 4)
    xc = d[:, 1] * anchors[:, 2] + anchors[:, 0]
    yc = d[:, 0] * anchors[:, 3] + anchors[:, 1]
    half_w, half_h = np.exp(d[:, 3]) * anchors[:, 2] / 2, np.exp(d[:, 2]) * anchors[:, 3] / 2
    return np.stack([xc - half_w, yc - half_h, xc + half_w, yc + half_h], axis=1)  # (N, 4)


def best_class(logits: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, C) class logits → each anchor's best non-background class (N,) and its score (N,)."""
    scores = 1.0 / (1.0 + np.exp(-logits[:, 1:]))  # (N, C - 1), background dropped
    best = scores.argmax(axis=1)  # (N,)
    return best + 1, scores[np.arange(len(best)), best]


def is_vehicle(detection: Detection) -> bool:
    """A road vehicle's detection: the Open Images "Car" / "Vehicle" or a COCO car, bus, truck."""
    return detection.label in ANY_VEHICLE or detection.category in VEHICLES


def non_max_suppression(
    boxes: np.ndarray, scores: np.ndarray, iou: float = NMS_IOU, limit: int = MAX_DETECTIONS
) -> np.ndarray:
    """Greedy NMS: indices of the kept (N, 4) boxes, highest score first."""
    order = np.argsort(-scores, kind="stable")
    b = torch.from_numpy(np.asarray(boxes, dtype=np.float64)[order])
    overlap = box_iou_2d(b[:, None], b[None]).numpy()  # (N, N)
    alive = np.ones(len(order), dtype=bool)
    kept: list[int] = []
    for i in range(len(order)):
        if not alive[i]:
            continue
        kept.append(i)
        if len(kept) == limit:
            break
        alive &= overlap[i] <= iou  # suppresses i itself too
    return order[np.asarray(kept, dtype=np.int64)]


# The most square tiles `tiles` cuts an image into (KITTI's 1242×375 takes 6).
MAX_TILES = 8


def tiles(width: int, height: int) -> list[tuple[int, int, int, int]]:
    """Windows (x, y, w, h) the detector reads: the whole image, then square tiles of the short
    side along the long side with at least half a tile of overlap (none for a square image);
    at most MAX_TILES of them: a longer strip's tiles are stretched along it to cover it (each
    window is one input of the detector, so an image's cost stays bounded)."""
    out = [(0, 0, width, height)]
    side, length = min(width, height), max(width, height)
    if length == side:
        return out
    n = min(math.ceil((length - side) / (side / 2)) + 1, MAX_TILES)
    along = max(side, math.ceil(2 * length / (n + 1)))  # n windows overlapping by half cover it
    for k in range(n):
        start = round(k * (length - along) / (n - 1))
        out.append((start, 0, along, side) if width > height else (0, start, side, along))
    return out


def inner_edge_cut(
    box: np.ndarray, window: tuple[int, int, int, int], size: tuple[int, int]
) -> np.ndarray:
    """(N,) bool: the (N, 4) pixel boxes that touch an edge of `window` inside the image."""
    x, y, w, h = window
    width, height = size
    margin = EDGE_MARGIN * max(w, h)
    cut = np.zeros(len(box), dtype=bool)
    if x > 0:
        cut |= box[:, 0] <= x + margin
    if y > 0:
        cut |= box[:, 1] <= y + margin
    if x + w < width:
        cut |= box[:, 2] >= x + w - margin
    if y + h < height:
        cut |= box[:, 3] >= y + h - margin
    return cut


def default_path() -> Path | None:
    """Where the detector's TFLite file is: $LLMI3D_DETECTOR_PATH, else `make setup`'s copy
    under the environment (`.venv/npm/objectron/`); None when the variable is set empty."""
    if (env := os.environ.get(ENV_PATH)) is not None:
        return Path(env) if env.strip() else None
    return Path(sys.prefix) / "npm" / "objectron" / MODEL_FILE


class Detector:
    """The Objectron SSD-MobileNetV2 (Open Images V4) on CPU; `detect` is thread-safe.

    `parallel` > 1 keeps that many interpreters (one thread each) and reads one image's
    windows on that many threads at once (the interpreter releases the GIL while it runs), so
    one request's passes use a machine's idle cores; the boxes are the same as with 1."""

    @staticmethod
    def categories() -> frozenset[str]:
        """The project categories this detector has a class for."""
        return frozenset(c for label in LABELS if (c := project_category(label)) is not None)

    def __init__(
        self,
        path: Path,
        min_score: float = min(MIN_SCORE.values()),
        num_threads: int = 1,
        parallel: int = 1,
    ) -> None:
        from ai_edge_litert.interpreter import Interpreter

        if parallel < 1:
            raise ValueError(f"parallel must be >= 1, got {parallel}")
        digest = sha256_file(path)
        if digest != MODEL_SHA256:
            raise ValueError(
                f"{path} has SHA-256 {digest}, expected {MODEL_SHA256} "
                f"({MODEL_FILE} of npm {PACKAGE}@{PACKAGE_VERSION}): refusing an unknown model"
            )
        self.path = path
        self.min_score = min_score
        self.parallel = parallel
        interpreters = [
            Interpreter(model_path=str(path), num_threads=num_threads) for _ in range(parallel)
        ]
        for interpreter in interpreters:
            interpreter.allocate_tensors()
        (inp,) = interpreters[0].get_input_details()
        boxes, classes = interpreters[0].get_output_details()
        if tuple(inp["shape"]) != (1, INPUT_SIDE, INPUT_SIDE, 3):
            raise ValueError(f"{path}: input shape {inp['shape']}, expected (1, 300, 300, 3)")
        self._input, self._boxes, self._classes = inp["index"], boxes["index"], classes["index"]
        self._anchors = ssd_anchors()
        # The interpreters not in use: a pass takes one and puts it back (an interpreter runs
        # one pass at a time).
        self._free: queue.SimpleQueue[Any] = queue.SimpleQueue()
        for interpreter in interpreters:
            self._free.put(interpreter)
        self._threads = (
            ThreadPoolExecutor(parallel, thread_name_prefix="detector") if parallel > 1 else None
        )

    def _read(
        self, image: np.ndarray, window: tuple[int, int, int, int], min_score: float | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One pass over `window` (x, y, w, h) of `image`: the boxes (N, 4) in image pixels,
        classes (N,) and scores (N,) of the detections above `min_score` that no inner window
        edge cuts."""
        x, y, w, h = window
        shrink = w >= INPUT_SIDE and h >= INPUT_SIDE
        pixels = cv2.resize(
            image[y : y + h, x : x + w],
            (INPUT_SIDE, INPUT_SIDE),
            interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR,
        )
        tensor = pixels.astype(np.float32)[None] / 127.5 - 1.0  # (1, 300, 300, 3) in [-1, 1]
        interpreter = self._free.get()
        try:
            interpreter.set_tensor(self._input, tensor)
            interpreter.invoke()
            raw = interpreter.get_tensor(self._boxes)[0]  # (1917, 4)
            logits = interpreter.get_tensor(self._classes)[0]  # (1917, 24)
        finally:
            self._free.put(interpreter)
        classes, scores = best_class(logits)
        keep = scores >= (self.min_score if min_score is None else min_score)
        boxes = decode_boxes(raw[keep], self._anchors[keep]) * (w, h, w, h) + (x, y, x, y)
        whole = ~inner_edge_cut(boxes, window, (image.shape[1], image.shape[0]))
        return boxes[whole], classes[keep][whole], scores[keep][whole]

    def detect(self, image: np.ndarray, min_score: float | None = None) -> list[Detection]:
        """Objects in an (H, W, 3) uint8 RGB image, highest score first; `min_score` below
        the detector's own gives class-agnostic proposals (any box the model half sees)."""
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise ValueError(f"image must be (H, W, 3) uint8 RGB, got {image.dtype} {image.shape}")
        height, width = image.shape[:2]
        windows = tiles(width, height)
        if self._threads is None or len(windows) == 1:
            passes = [self._read(image, window, min_score) for window in windows]
        else:  # in order: the merge below is the same as one thread's
            passes = list(
                self._threads.map(lambda window: self._read(image, window, min_score), windows)
            )
        boxes, classes, scores = (np.concatenate(parts) for parts in zip(*passes, strict=True))
        boxes = np.clip(boxes, 0, (width, height, width, height))
        seen = np.all(boxes[:, 2:] - boxes[:, :2] >= 1.0, axis=1)  # (N,) at least a pixel inside
        boxes, classes, scores = boxes[seen], classes[seen], scores[seen]
        return [
            _detection(boxes[i], int(classes[i]), float(scores[i]))
            for i in non_max_suppression(boxes, scores)
        ]

    def refine(self, image: np.ndarray, found: Detection) -> Detection:
        """`found` read again in a square window REFINE_ZOOM times its longest side around it,
        where a small object fills a quarter of the model's input: the box of the window's
        detection of the same class that overlaps `found` most (IoU ≥ NMS_IOU) at the highest
        score; `found` itself when there is none. The score stays `found`'s."""
        if found.label not in LABELS:  # a composed one (`riders`) or another's: as it is
            return found
        height, width = image.shape[:2]
        x1, y1, x2, y2 = found.box
        side = max(1, min(round(REFINE_ZOOM * max(x2 - x1, y2 - y1)), width, height))
        x = int(np.clip(round((x1 + x2 - side) / 2), 0, width - side))
        y = int(np.clip(round((y1 + y2 - side) / 2), 0, height - side))
        boxes, classes, scores = self._read(image, (x, y, side, side))
        same = classes == LABELS.index(found.label)  # (N,)
        overlap = box_iou_2d(
            torch.from_numpy(boxes.astype(np.float64)),
            torch.tensor(found.box, dtype=torch.float64),
        ).numpy()  # (N,)
        candidates = np.flatnonzero(same & (overlap >= NMS_IOU))
        if len(candidates) == 0:
            return found
        best = candidates[np.argmax(scores[candidates])]
        box = np.clip(boxes[best], 0, (width, height, width, height))
        if np.any(box[2:] - box[:2] < 1.0):
            return found
        return _detection(box, LABELS.index(found.label), found.score)


def _detection(box: np.ndarray, label_index: int, score: float) -> Detection:
    label = LABELS[label_index]
    return Detection(
        box=(float(box[0]), float(box[1]), float(box[2]), float(box[3])),
        label=label,
        category=project_category(label),
        score=score,
    )


def load_openimages_detector(path: Path | None = None, parallel: int = 1) -> Detector | None:
    """The Open Images detector at `path` (default `default_path()`), reading `parallel`
    windows at once, or None with one log line saying why (then captions and points are
    grounded without a 2D box). $LLMI3D_DETECTOR_PATH set empty turns it off. The served
    model's choice between this one and the COCO one is `model.pipeline.detectors`."""
    path = path or default_path()
    if path is None:
        logger.info("2D detector off (%s is empty): captions and points get no 2D box", ENV_PATH)
        return None
    if not path.is_file():
        logger.warning(
            "2D detector not found at %s (`make setup` fetches npm %s@%s; or set %s): "
            "captions and points are grounded without a 2D box",
            path,
            PACKAGE,
            PACKAGE_VERSION,
            ENV_PATH,
        )
        return None
    try:
        return Detector(path, parallel=parallel)
    except (ValueError, ImportError, RuntimeError) as err:
        logger.warning("2D detector not loaded (%s): captions and points get no 2D box", err)
        return None


def batch_detection() -> bool:
    """Whether a detector that reads in batches runs over each grounding batch (the default)
    or, with $LLMI3D_BATCH_DETECTION=0, one prompt at a time in `prepare`."""
    return os.environ.get(ENV_BATCH, "1").strip() != "0"


def choose_detection(
    detections: Sequence[Detection], caption: str, point: Sequence[float] | None = None
) -> Detection | None:
    """The detection a caption or a point prompt means, or None.

    A caption: the highest-scoring detection of the caption's category. A point: the smallest
    detection that contains it (a point on a car in front of a bus is on the car), the highest
    score among equals; of the caption's category first when the caption names one, else of
    any class (issue 23: the point says which object; the detector may not know its class)."""
    category = prompt_category(caption)
    if point is None:
        matching = [d for d in detections if d.matches(category)]
        return max(matching, key=lambda d: d.score, default=None)
    around = [d for d in detections if d.contains(point)]
    named = [d for d in around if d.matches(category)]
    return min(named or around, key=lambda d: (d.area, -d.score), default=None)


def prompted_box(
    detector: Detector,
    image: np.ndarray,
    caption: str,
    point: Sequence[float] | None = None,
    detections: Sequence[Detection] | None = None,
) -> Detection | None:
    """The 2D box a caption or point prompt means: detect (or take the image's `detections`),
    choose (`prompt_choice`), refine."""
    found_in = detector.detect(image) if detections is None else detections
    found = prompt_choice(detector, found_in, caption, point)
    return None if found is None else detector.refine(image, found)


def refine_pairs(detector: Any, pairs: Sequence[tuple[np.ndarray, Detection]]) -> list[Detection]:
    """Each (image, detection) read again zoomed (`refine`): all in one `refine_batch` where
    the detector reads in batches (the COCO one), else one by one."""
    if not pairs:
        return []
    if hasattr(detector, "refine_batch"):
        return list(detector.refine_batch(pairs))
    return [detector.refine(image, d) for image, d in pairs]


def prompt_least_score(detector: Any, kind: str) -> float:
    """The least score a detection needs for a prompt `kind` ("caption" or "point"): the
    detector's own `prompt_min_score`, else `MIN_SCORE` (chosen for the Objectron detector)."""
    return getattr(detector, "prompt_min_score", MIN_SCORE)[kind]


def prompt_choice(
    detector: Any, detections: Sequence[Detection], caption: str, point: Sequence[float] | None
) -> Detection | None:
    """Of an image's detections, the one a caption or point prompt means among those scoring
    at least the prompt kind's least score (the detector's `prompt_min_score`, else
    `MIN_SCORE`), or None (`choose_detection`)."""
    least = prompt_least_score(detector, "caption" if point is None else "point")
    return choose_detection([d for d in detections if d.score >= least], caption, point)


def unpack(package: Path, out: Path) -> Path:
    """Write the TFLite model out of the npm package's asset bundle into `out` (SHA-256 checked,
    the label map checked against `LABELS`); the path of the model file."""
    toc = (package / ASSETS_LOADER).read_text()
    entries = {
        Path(name).name: (int(start), int(end))
        for name, start, end in re.findall(
            r'"filename":\s*"([^"]+)",\s*"start":\s*(\d+),\s*"end":\s*(\d+)', toc
        )
    }
    if MODEL_FILE not in entries or LABELMAP_FILE not in entries:
        raise ValueError(f"{package / ASSETS_LOADER} lists {sorted(entries)}, not {MODEL_FILE}")
    bundle = (package / ASSETS_FILE).read_bytes()
    start, end = entries[LABELMAP_FILE]
    labels = tuple(bundle[start:end].decode("utf-8").splitlines())
    if labels != LABELS:
        raise ValueError(f"the package's label map {labels} is not the one this code decodes")
    start, end = entries[MODEL_FILE]
    out.mkdir(parents=True, exist_ok=True)
    target = out / MODEL_FILE
    target.write_bytes(bundle[start:end])
    if (digest := sha256_file(target)) != MODEL_SHA256:
        target.unlink()
        raise ValueError(f"{MODEL_FILE} from {package} has SHA-256 {digest}, not {MODEL_SHA256}")
    return target


def main(argv: list[str] | None = None) -> int:
    """`python -m model.pipeline.detector unpack PACKAGE_DIR OUT_DIR` (a `make setup` step)."""
    parser = argparse.ArgumentParser(prog="python -m model.pipeline.detector")
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("unpack", help="write the TFLite model out of the unpacked npm package")
    p.add_argument("package", type=Path, help="the npm package folder (package/)")
    p.add_argument("out", type=Path)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        logger.info("wrote %s", unpack(args.package, args.out))
    except (OSError, ValueError) as err:
        logger.error("%s", err)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())


# Detector labels too mixed to give the ground from a height: Open Images' "Vehicle" (a car, a
# bus or a tram: 1.5 to 3.5 m) and COCO's "truck" (a pickup to a semi-trailer: 1.8 to 4 m).
MIXED_HEIGHT_LABELS = frozenset({"Vehicle", "truck"})


def ground_from_detections(
    detections: Sequence[Detection],
    K: np.ndarray,
    image_height: int,
    least_score: float,
    given: Sequence[tuple[Sequence[float], str]] = (),
    known_height: float | None = None,
) -> GroundEstimate | None:
    """The camera's ground plane (`model.geometry.ground_plane.estimate_ground`) from the
    detections that score at least `least_score`; labels whose objects' heights differ by a
    factor two are left out (`MIXED_HEIGHT_LABELS`). `given`: the image's prompt boxes and the
    categories their captions name, each standing in for the detections it overlaps (2D IoU
    >= NMS_IOU: the same object, the client's box the better measurement of it);
    `known_height` as `estimate_ground`'s."""
    kept = [
        d
        for d in detections
        if d.score >= least_score and d.category is not None and d.label not in MIXED_HEIGHT_LABELS
    ]
    if given and kept:
        prompts = torch.tensor([tuple(b) for b, _ in given], dtype=torch.float64)  # (P, 4)
        boxes = torch.tensor([d.box for d in kept], dtype=torch.float64)  # (D, 4)
        same = box_iou_2d(boxes[:, None], prompts[None]) >= NMS_IOU  # (D, P)
        kept = [d for d, covered in zip(kept, same.any(-1).tolist(), strict=True) if not covered]
    boxes_ = [d.box for d in kept] + [tuple(b) for b, _ in given]
    categories = [d.category for d in kept if d.category is not None] + [c for _, c in given]
    return estimate_ground(boxes_, categories, K, image_height, known_height)


def ground_least_score(detector: Any) -> float:
    """The least score a detection needs to stand for the ground (`ground_from_detections`):
    the detector's caption threshold (its `prompt_min_score`, else `MIN_SCORE`)."""
    return prompt_least_score(detector, "caption")


RIDER_LABEL = "cyclist"  # a person on a bicycle or motorcycle (`riders`), no detector class


def riders(detections: Sequence[Detection], riding: Sequence[Detection] = ()) -> list[Detection]:
    """Cyclists composed from the detections: no detector here has a cyclist class, and a
    KITTI-style cyclist box holds the rider and the bicycle. Each bicycle or motorcycle and the
    person riding it (`rides`): their union, labelled "cyclist", at the vehicle's score (the
    person only says it is ridden). A person riding is the cyclist, not a pedestrian: the COCO
    detector no longer reports the rider's own box, and the structured VQA counts it a cyclist."""
    return [cyclist(bike, person) for bike, person in rides(detections, riding)]


def rides(
    detections: Sequence[Detection], riding: Sequence[Detection] = ()
) -> list[tuple[Detection, Detection]]:
    """Each bicycle or motorcycle of `detections` with its rider: the highest-scoring person
    (of `detections`, or of `riding`: people too weak to stand alone, the COCO detector's
    `RIDER_SCORE_SHARE`) whose box's bottom lies within the vehicle's height and whose centre
    lies over its width. A
    person beside the bicycle (centre off its width) or above it (feet over its top) rides
    nothing."""
    people = [d for d in (*detections, *riding) if d.category == "pedestrian"]
    out = []
    for bike in (d for d in detections if d.category in ("bicycle", "motorcycle")):
        bx1, by1, bx2, by2 = bike.box
        on = [
            p for p in people
            if bx1 <= (p.box[0] + p.box[2]) / 2 <= bx2 and by1 <= p.box[3] <= by2
        ]  # fmt: skip
        if on:
            out.append((bike, max(on, key=lambda p: p.score)))
    return out


def cyclist(bike: Detection, rider: Detection) -> Detection:
    """The cyclist's box: the union of the vehicle's and its rider's, at the vehicle's score."""
    bx1, by1, bx2, by2 = bike.box
    box = (min(bx1, rider.box[0]), min(by1, rider.box[1]), max(bx2, rider.box[2]), by2)
    return Detection(box, RIDER_LABEL, canonical_category(RIDER_LABEL), bike.score)
