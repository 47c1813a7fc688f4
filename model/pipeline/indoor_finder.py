"""Boxes of indoor objects the 2D detectors have no class for, by the ImageNet head (issue 25).

The COCO-80 and Open Images detectors (model/pipeline/detectors.py) know no lamp, bookshelf,
projector or switch, so a caption or a need naming one had nothing to resolve. The region
reader's EfficientNet-Lite0 (model/network/efficientnet.py) keeps its ImageNet-1000 classifier,
whose classes name many of them (`INDOOR_CLASSES`, model/pipeline/imagenet_kinds.py). Two
steps, only for the categories a caption or a need names and the detector did not find:

1. **Propose** with class activation maps (Zhou et al. 2016, "Learning Deep Features for
   Discriminative Localization", CAM): the trunk runs fully-convolutionally on the whole image
   (long side `CAM_SIDE`), the classifier `_fc` is applied to every cell of the head map as a
   1×1 convolution (global average pooling and a linear layer commute, so these are the
   image logits before the average), a softmax per cell gives each cell's probability of the
   category's ImageNet classes, the map is upsampled to the image (bilinear) and thresholded
   at `FRACTIONS` of its peak (CAM's paper: 20 % of the max); each connected region's extent
   is a proposal (`regions`, the strongest `MAX_REGIONS`).
2. **Verify** each proposal as `kinds` reads a detected box: crop (224 px, the region reader's
   context), classify, sum the category's softmax; all crops of a batch in one classifier
   call. A proposal stands at `VERIFY_MIN` or more (see the constant), overlapping ones are
   suppressed (NMS), and each becomes a `Detection` whose score is that probability.

Nothing passes: no detection, and the caption answers "no <category> was found" as before
(never a box from nowhere). Categories with no ImageNet class (mirror, night stand, ottoman) are
never proposed.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from model.language.referring import ReferringExpression
from model.language.vocabulary import same_category
from model.network.efficientnet import EfficientNetLite
from model.pipeline.detector import Detection, non_max_suppression
from model.pipeline.imagenet_kinds import INDOOR_CLASSES, classify, kind_crops
from model.pipeline.referring import _categories_named, detection_categories

CAM_SIDE = 448  # the whole-image pass's long side, px (2x the classifier's 224: 14 cells)
STRIDE = 32  # the head map's stride
# A region of the upsampled map is the cells at these fractions of its peak or more: CAM's
# published 20 %, and a tighter 50 % that splits two neighbouring objects the 20 % joins.
FRACTIONS = (0.2, 0.5)
MAX_REGIONS = 8  # proposals per category and image (the strongest regions), each one crop
# The least summed ImageNet probability a proposal needs to stand. Chosen off real_dev: on
# images holding none of these objects (shared/data/kitti_000007 and the scikit-image
# photographs, bench/indoor_finder.py --negatives) the highest any category's verified
# proposal reached was 0.35 (a television in the gravel texture; the next, 0.075): rounded up.
VERIFY_MIN = 0.4
SAME_REGION_IOU = 0.9  # two proposals this alike are one crop
UPSAMPLE = 4  # the map is upsampled to the image's pixels / this (enough for a box's edge)


@dataclass(frozen=True)
class FindRequest:
    """One image's search: the categories to look for, and boxes from elsewhere to verify
    beside the activation regions (a detector's low-score boxes of any class)."""

    image: np.ndarray  # (H, W, 3) uint8 RGB
    categories: tuple[str, ...]
    extra_boxes: tuple[tuple[float, float, float, float], ...] = field(default=())


def activation_maps(
    backbone: EfficientNetLite,
    image: np.ndarray,
    categories: Sequence[str],
    side: int = CAM_SIDE,
    classes: Mapping[str, tuple[int, ...]] = INDOOR_CLASSES,
) -> dict[str, np.ndarray]:
    """Per category, its (h, w) map of per-cell probability (summed over its ImageNet classes
    in `classes`) of the whole `image` read at long side `side` (sides multiples of STRIDE)."""
    height, width = image.shape[:2]
    scale = side / max(height, width)
    w = max(STRIDE, round(width * scale / STRIDE) * STRIDE)
    h = max(STRIDE, round(height * scale / STRIDE) * STRIDE)
    shrink = w <= width and h <= height
    pixels = cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
    fc = backbone._fc
    x = torch.from_numpy(pixels).permute(2, 0, 1)[None].to(fc.weight.device) / 255.0  # (1, 3, h, w)
    with torch.inference_mode():
        head = backbone.forward_features(x.contiguous(memory_format=torch.channels_last))[1]
        logits = F.conv2d(head, fc.weight[:, :, None, None], fc.bias)  # (1, 1000, h/32, w/32)
        probs = logits[0].softmax(0)  # (1000, h/32, w/32)
    return {c: probs[list(classes[c])].sum(0).cpu().numpy() for c in categories}


def regions(
    cam: np.ndarray,
    image_size: tuple[int, int],
    fractions: Sequence[float] = FRACTIONS,
    limit: int = MAX_REGIONS,
) -> list[tuple[float, float, float, float]]:
    """The (x1, y1, x2, y2) image-pixel extents of the connected regions of `cam` ((h, w),
    spread evenly over an image `image_size` = (width, height)) at each fraction of its peak or
    more, strongest region first (by its own peak), at most `limit`, near-duplicates once."""
    width, height = image_size
    if cam.size == 0 or not np.isfinite(cam).all() or float(cam.max()) <= 0:
        return []
    gw, gh = max(1, round(width / UPSAMPLE)), max(1, round(height / UPSAMPLE))
    fine = cv2.resize(cam.astype(np.float32), (gw, gh), interpolation=cv2.INTER_LINEAR)
    sx, sy = width / gw, height / gh
    peak = float(fine.max())
    found: list[tuple[float, tuple[float, float, float, float]]] = []
    for fraction in fractions:
        mask = (fine >= fraction * peak).astype(np.uint8)
        n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
        for k in range(1, n):
            x, y, w, h = (int(v) for v in stats[k, :4])
            strongest = float(fine[labels == k].max())
            box = (x * sx, y * sy, (x + w) * sx, (y + h) * sy)
            found.append((strongest, box))
    found.sort(key=lambda f: -f[0])
    kept: list[tuple[float, float, float, float]] = []
    for _, box in found:
        if all(_iou(box, k) < SAME_REGION_IOU for k in kept):
            kept.append(box)
        if len(kept) == limit:
            break
    return kept


def verified(
    scores: Sequence[float], boxes: Sequence[Sequence[float]], least: float = VERIFY_MIN
) -> list[int]:
    """Indices of the boxes whose verification score is at least `least`, overlapping ones
    suppressed (the higher score stays), highest first."""
    keep = [i for i, s in enumerate(scores) if s >= least]
    if not keep:
        return []
    order = non_max_suppression(
        np.asarray([boxes[i] for i in keep], dtype=np.float64),
        np.asarray([scores[i] for i in keep], dtype=np.float64),
    )
    return [keep[int(j)] for j in order]


def finder_classes(detector: object) -> dict[str, tuple[int, ...]]:
    """`INDOOR_CLASSES` less the categories `detector` has a class of its own for (its
    `categories()`): a bed the COCO detector did not find is not looked for again by the
    ImageNet head, which on rendered scenes took two synthetic beds of 26 from the heads."""
    known = getattr(detector, "categories", lambda: frozenset())()
    return {
        c: ids for c, ids in INDOOR_CLASSES.items() if not any(same_category(c, k) for k in known)
    }


def missing_categories(
    expression: ReferringExpression,
    detections: Sequence[Detection],
    classes: Mapping[str, tuple[int, ...]] | None = None,
) -> tuple[str, ...]:
    """The categories a caption names (its own and its anchors') that the finder knows
    (`classes`, default `INDOOR_CLASSES`) and none of `detections` may be: what
    `IndoorFinder` looks for."""
    known = INDOOR_CLASSES if classes is None else classes
    named = [c for c in _categories_named(expression) if c is not None and c in known]
    return tuple(
        dict.fromkeys(
            c
            for c in named
            if not any(same_category(d_c, c) for d in detections for d_c in detection_categories(d))
        )
    )


class IndoorFinder:
    """Proposals by class activation maps, verified by crop classification (module docstring),
    over the region reader's EfficientNet-Lite0 (its ImageNet head); `classes` maps each
    category it looks for to its ImageNet-1k classes."""

    def __init__(
        self,
        backbone: EfficientNetLite,
        least: float = VERIFY_MIN,
        classes: Mapping[str, tuple[int, ...]] = INDOOR_CLASSES,
    ) -> None:
        self.backbone = backbone
        self.least = least
        self.classes = dict(classes)
        self.categories = frozenset(self.classes)

    def find(
        self,
        image: np.ndarray,
        categories: Sequence[str],
        extra_boxes: Sequence[tuple[float, float, float, float]] = (),
    ) -> list[Detection]:
        """The verified detections of `categories` in `image` (`find_batch` of one)."""
        return self.find_batch([FindRequest(image, tuple(categories), tuple(extra_boxes))])[0]

    def find_batch(self, requests: Sequence[FindRequest]) -> list[list[Detection]]:
        """Each request's verified detections, highest score first: one whole-image pass per
        image that asks for a known category, then every proposal crop of every request in one
        classifier call."""
        wanted = [tuple(c for c in r.categories if c in self.classes) for r in requests]
        proposals: list[list[tuple[int, str, tuple[float, float, float, float]]]] = []
        for k, (request, cats) in enumerate(zip(requests, wanted, strict=True)):
            mine: list[tuple[int, str, tuple[float, float, float, float]]] = []
            if cats:
                height, width = request.image.shape[:2]
                maps = activation_maps(self.backbone, request.image, cats, classes=self.classes)
                for c in cats:
                    boxes = regions(maps[c], (width, height))
                    boxes += [b for b in request.extra_boxes if all(_iou(b, o) < SAME_REGION_IOU
                                                                    for o in boxes)]  # fmt: skip
                    mine += [(k, c, b) for b in boxes]
            proposals.append(mine)
        flat = [p for mine in proposals for p in mine]
        out: list[list[Detection]] = [[] for _ in requests]
        if not flat:
            return out
        crops = [crop for k, _, b in flat for crop in kind_crops(requests[k].image, [b])]
        scores = [
            read[c]
            for (_, c, _), read in zip(
                flat, classify(self.backbone, crops, self.classes), strict=True
            )
        ]
        for k in range(len(requests)):
            for c in wanted[k]:
                idx = [i for i, (j, cat, _) in enumerate(flat) if j == k and cat == c]
                boxes = [flat[i][2] for i in idx]
                for j in verified([scores[i] for i in idx], boxes, self.least):
                    box = tuple(float(v) for v in boxes[j])
                    out[k].append(Detection(box, c, c, float(scores[idx[j]])))  # type: ignore[arg-type]
            out[k].sort(key=lambda d: -d.score)
        return out


def _iou(a: Sequence[float], b: Sequence[float]) -> float:
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = ix * iy
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0
