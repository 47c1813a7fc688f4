"""Real-world size priors: per-category mean (length, height, width) in metres (issue 14).

Sizes follow DESIGN section 3: length along the object's local x, height along local y (up/down),
width along local z; tuples are ordered (length, height, width) as everywhere in the project.

Sources (published dataset statistics; the numbers are facts, not code):

- KITTI 3D object, training split: the class means and standard deviations of the labels that
  MonoFlex (Zhang et al. 2021, `DIMENSION_MEAN` / `DIMENSION_STD`, also mmdetection3d's
  `MonoFlexCoder.base_dims`) regresses around: car l 3.884 ± 0.426, h 1.526 ± 0.137,
  w 1.629 ± 0.102; pedestrian 0.842 ± 0.235 / 1.761 ± 0.113 / 0.660 ± 0.143; cyclist
  1.764 ± 0.177 / 1.737 ± 0.095 / 0.597 ± 0.124 (SMOKE, Liu et al. 2020, uses the same means
  rounded). Van, truck, tram and person sitting: the class means of the same labels (Geiger et
  al. 2012) as tabulated with Deep3DBox (Mousavian et al. 2017) and MonoGRNet's `KITTI_MEAN_DIMS`
  (van l 5.068 w 1.901 h 2.205, truck 10.136 / 2.585 / 3.252, tram 16.172 / 2.532 / 3.531,
  person sitting 0.801 / 0.598 / 1.275), without a published spread.
- nuScenes: the per-class mean sizes of the nuScenes training boxes that mmdetection3d ships as
  its anchor sizes (`configs/_base_/models/*nus*`, w, l, h reordered here); PGD's nuScenes
  `base_dims` (Wang et al. 2021, l h w: car 4.62 1.73 1.96, traffic cone 0.41 1.08 0.41, barrier
  0.50 0.99 2.52, ...) agree within 0.1 m. The nuScenes car is larger than KITTI's (4.62 vs
  3.88 m): the car row keeps KITTI's mean, and its spread (`SIZE_LOG_SPREAD`) covers both.
- SUN RGB-D: VoteNet's `type_mean_size` (Qi et al. 2019, computed over the SUN RGB-D v2 training
  boxes: length along the heading, width across it, height up), for the 10 benchmark classes.
- Objectron (Ahmadyan et al. 2021) and Omni3D (Brazil et al. 2023) categories that none of the
  above measures: typical real-world dimensions (manufacturer and furniture-standard sizes),
  marked `TYPICAL`; they are priors to start from, not dataset means.

`size_prior(caption_or_category)` finds the category named in a caption ("the white car on the
left" → car) through `SYNONYMS`, longest name first, and returns None when none is named.
`plausible_size` says whether a size (the heads' estimate) lies within the category's measured
real-world spread (`size_log_spread`), the gate before a learnt size is trusted.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence

# (length, height, width) metres.
SIZE_PRIORS: dict[str, tuple[float, float, float]] = {
    # KITTI
    "car": (3.88, 1.53, 1.63),
    "van": (5.07, 2.21, 1.90),
    "truck": (10.14, 3.25, 2.59),
    "tram": (16.17, 3.53, 2.53),
    "pedestrian": (0.84, 1.76, 0.66),
    "person sitting": (0.80, 1.27, 0.60),
    "cyclist": (1.76, 1.74, 0.60),
    # nuScenes (mmdetection3d mean sizes)
    "bus": (11.19, 3.47, 2.94),
    "trailer": (12.01, 3.82, 2.87),
    "construction vehicle": (6.38, 3.13, 2.73),
    "motorcycle": (2.10, 1.44, 0.76),
    "bicycle": (1.68, 1.27, 0.60),
    "traffic cone": (0.40, 1.06, 0.40),
    "barrier": (0.49, 0.98, 2.49),
    # SUN RGB-D (VoteNet type_mean_size: l, w, h)
    "bathtub": (0.77, 0.47, 1.40),
    "bed": (2.11, 0.93, 1.62),
    "bookshelf": (0.40, 1.69, 1.07),
    "chair": (0.59, 0.83, 0.55),
    "desk": (0.70, 0.74, 1.35),
    "dresser": (0.53, 1.17, 1.00),
    "night stand": (0.50, 0.68, 0.63),
    "sofa": (0.92, 0.85, 1.87),
    "table": (0.79, 0.72, 1.28),
    "toilet": (0.70, 0.76, 0.45),
}
# Omni3D / Objectron / SUN RGB-D long-tail categories without a published mean here: TYPICAL.
TYPICAL: dict[str, tuple[float, float, float]] = {
    "bottle": (0.08, 0.26, 0.08),
    "cup": (0.09, 0.10, 0.09),
    "book": (0.16, 0.03, 0.23),
    "books": (0.22, 0.25, 0.30),
    "laptop": (0.33, 0.02, 0.23),
    "shoe": (0.28, 0.11, 0.10),
    "camera": (0.12, 0.08, 0.07),
    "cereal box": (0.19, 0.28, 0.07),
    "lamp": (0.35, 0.60, 0.35),
    "ottoman": (0.55, 0.42, 0.55),
    "mirror": (0.05, 0.90, 0.70),
    "projector": (0.30, 0.12, 0.25),
    "switch": (0.02, 0.12, 0.08),
    "cabinet": (0.50, 1.00, 0.90),
    "shelves": (0.40, 1.60, 1.00),
    "monitor": (0.20, 0.45, 0.55),
    "television": (0.15, 0.65, 1.10),
    "window": (0.10, 1.20, 1.00),
    "door": (0.05, 2.03, 0.86),
    "picture": (0.03, 0.50, 0.60),
    "pillow": (0.45, 0.15, 0.65),
    "box": (0.40, 0.35, 0.40),
    "bin": (0.40, 0.60, 0.40),
    "sink": (0.50, 0.25, 0.60),
    "refrigerator": (0.70, 1.75, 0.75),
    "oven": (0.60, 0.90, 0.60),
    "microwave": (0.40, 0.30, 0.50),
    "counter": (0.60, 0.90, 2.00),
    "stationery": (0.15, 0.02, 0.05),
    "pillar": (0.40, 1.80, 0.40),
    # COCO categories the COCO detector finds (model/pipeline/coco_detector.py)
    "traffic light": (0.30, 0.95, 0.35),
    "stop sign": (0.05, 0.75, 0.75),
    "fire hydrant": (0.35, 0.75, 0.35),
    "bench": (0.55, 0.85, 1.60),
    "backpack": (0.20, 0.45, 0.32),
    "suitcase": (0.25, 0.65, 0.42),
    "plant": (0.40, 0.60, 0.40),
    "clock": (0.05, 0.30, 0.30),
    "vase": (0.15, 0.30, 0.15),
    "keyboard": (0.15, 0.03, 0.45),
    "phone": (0.01, 0.15, 0.07),
}
ALL_PRIORS: dict[str, tuple[float, float, float]] = {**TYPICAL, **SIZE_PRIORS}

# Published per-axis standard deviations, metres (length, height, width): KITTI's training labels
# as MonoFlex tabulates them (module docstring). No other source above publishes a spread.
SIZE_STD: dict[str, tuple[float, float, float]] = {
    "car": (0.4259, 0.1367, 0.1022),
    "pedestrian": (0.2349, 0.1133, 0.1427),
    "cyclist": (0.1766, 0.0948, 0.1242),
}
# The same category measured by a second dataset, (length, height, width): nuScenes' mean sizes
# (PGD `base_dims`, module docstring). Where two datasets disagree, the real-world spread is
# wider than either's: half their log difference is added in quadrature (an equal mixture).
SECOND_MEAN: dict[str, tuple[float, float, float]] = {
    "car": (4.62, 1.73, 1.96),
    "pedestrian": (0.73, 1.77, 0.67),
}
# Log-size spread of a dataset-mean row without a published spread: the widest measured one
# rounded up (KITTI pedestrian length, 0.235 / 0.842 = 0.28); of a `TYPICAL` row (a typical size,
# no dataset behind it, and categories as varied as desk and floor lamps) wider still, so that
# the gate only catches a size off by more than e^(3 · 0.5) ≈ 4.5 times.
DEFAULT_LOG_SPREAD = 0.3
TYPICAL_LOG_SPREAD = 0.5
# A size further than this many spreads from the category mean on any axis is not of that
# category (the 99.7 % interval of a normal).
PLAUSIBLE_SPREADS = 3.0

# The synthetic world's base sizes (model/data/synthetic.py draws each object around them), and so
# the sizes the shipped heads learnt. A second table on purpose: it defines the training data the
# shipped weights and their measured seeds stand on, so it must not follow the real-world
# statistics above when those are revised; `Grounder` uses its keys to know which categories the
# heads were trained on, and real-world sizes always come from the tables above.
SYNTHETIC_SIZES: dict[str, tuple[float, float, float]] = {
    "car": (4.2, 1.5, 1.8),
    "chair": (0.5, 0.9, 0.5),
    "table": (1.4, 0.75, 0.8),
    "lamp": (0.35, 1.6, 0.35),
    "box": (0.6, 0.5, 0.5),
    "bed": (2.1, 0.6, 1.6),
    "bottle": (0.1, 0.3, 0.1),
    "sofa": (2.0, 0.85, 0.9),
    "cabinet": (1.0, 1.9, 0.5),
    "bicycle": (1.75, 1.05, 0.45),
    "pillar": (0.4, 1.8, 0.4),
    "bin": (0.45, 0.65, 0.45),
    "bookshelf": (1.0, 2.0, 0.35),
}

# Other names users and datasets give the same category.
SYNONYMS: dict[str, str] = {
    "person": "pedestrian",
    "people": "pedestrian",
    "man": "pedestrian",
    "woman": "pedestrian",
    "child": "pedestrian",
    "walker": "pedestrian",
    "sitting person": "person sitting",
    "bicyclist": "cyclist",
    "rider": "cyclist",
    "bike": "bicycle",
    "motorbike": "motorcycle",
    "scooter": "motorcycle",
    "automobile": "car",
    "sedan": "car",
    "suv": "car",
    "taxi": "car",
    "minivan": "van",
    "lorry": "truck",
    "pickup": "truck",
    "coach": "bus",
    "cone": "traffic cone",
    "nightstand": "night stand",
    "bedside table": "night stand",
    "night table": "night stand",
    "couch": "sofa",
    "bookcase": "bookshelf",
    "book shelf": "bookshelf",
    "armchair": "chair",
    "stool": "chair",
    "dresser mirror": "mirror",
    "tv": "television",
    "screen": "monitor",
    "fridge": "refrigerator",
    "trash can": "bin",
    "dustbin": "bin",
    "light switch": "switch",
    "bath": "bathtub",
    "tub": "bathtub",
    "mug": "cup",
    "notebook": "laptop",
    "sneaker": "shoe",
    "desk lamp": "lamp",
    "floor lamp": "lamp",
    "potted plant": "plant",
    "houseplant": "plant",
    "cell phone": "phone",
    "mobile phone": "phone",
    "smartphone": "phone",
    "hydrant": "fire hydrant",
    "stoplight": "traffic light",
}
_NAMES = sorted({*ALL_PRIORS, *SYNONYMS}, key=len, reverse=True)
_PATTERN = re.compile(r"\b(" + "|".join(re.escape(n) for n in _NAMES) + r")(?:e?s)?\b")


def canonical_category(text: str) -> str | None:
    """The table's category named in `text` (a caption or a label), or None.

    Underscores count as spaces ("night_stand"); the longest name wins ("traffic cone" over
    "cone"), a plural "s"/"es" is allowed."""
    found = _PATTERN.search(text.lower().replace("_", " "))
    if found is None:
        return None
    name = found.group(1)
    return SYNONYMS.get(name, name)


def size_prior(text: str) -> tuple[float, float, float] | None:
    """Mean (length, height, width) of the category named in `text`, or None."""
    category = canonical_category(text)
    return None if category is None else ALL_PRIORS[category]


def size_log_spread(category: str) -> tuple[float, float, float]:
    """Per-axis standard deviation of log (length, height, width) of a table category: the
    published spread relative to the mean (std / mean), widened by a second dataset's mean
    where there is one (`SECOND_MEAN`); `DEFAULT_LOG_SPREAD` where nothing is published."""
    std = SIZE_STD.get(category)
    if std is None:
        typical = category in TYPICAL and category not in SIZE_PRIORS
        return ((TYPICAL_LOG_SPREAD if typical else DEFAULT_LOG_SPREAD),) * 3
    mean = ALL_PRIORS[category]
    other = SECOND_MEAN.get(category, mean)
    spread = [
        math.hypot(s / m, math.log(o / m) / 2) for s, m, o in zip(std, mean, other, strict=True)
    ]
    return (spread[0], spread[1], spread[2])


def plausible_size(size: Sequence[float], category: str | None) -> bool:
    """Whether (length, height, width) `size` lies within `PLAUSIBLE_SPREADS` log-spreads of the
    table's mean for `category`: the height, and the two horizontal sides as a pair, longer
    with longer (which of them is the "length" is a labelling convention datasets disagree on:
    SUN RGB-D's table is wider than long, the synthetic world's longer than wide). True for a
    category the table does not know (nothing to check against), False for a non-positive or
    non-finite size."""
    if len(size) != 3 or not all(math.isfinite(v) and v > 0 for v in size):
        return False
    if category is None or category not in ALL_PRIORS:
        return True
    mean, spread = ALL_PRIORS[category], size_log_spread(category)

    def within(v: float, m: float, s: float) -> bool:
        return abs(math.log(v / m)) <= PLAUSIBLE_SPREADS * s

    if not within(size[1], mean[1], spread[1]):
        return False
    flat = sorted((size[0], size[2]))
    sides = sorted(((mean[0], spread[0]), (mean[2], spread[2])))
    return all(within(v, m, s) for v, (m, s) in zip(flat, sides, strict=True))
