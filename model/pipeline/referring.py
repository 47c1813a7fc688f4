"""Which grounded candidate a caption means, resolved in 3D (issue 23, DESIGN section 9).

`resolve(expression, candidates)` takes a parsed caption (`model/language/referring.py`) and the
objects found in the image, each grounded in 3D (`Candidate`: its 2D box, 3D centre and size,
detector score, the categories it may be and optionally its crop colour), and returns the index
of the one meant with an explanation (`Resolution`) that the response carries:

1. the candidates of the caption's category (`same_category`: a "Vehicle" detection may be any
   road vehicle, a "book" one stands for "books");
2. the colour, when the caption names one and the candidates' crops were read: those of that
   colour, else the one nearest it in CIELAB (`model/language/colour.py`);
3. a relation to another object ("left of the bus"): the anchor is resolved first, among all
   candidates, then the candidates on that side of it are kept (left/right by the image column
   of the 2D box centre, in front / behind by the depth Z, above / below by the image row),
   the one nearest the anchor in 3D first;
4. the relation to the camera or the image: nearest / farthest by the depth Z of the 3D centre
   (the k-th with an ordinal), left / right by the image column u of the 2D box centre (the k-th
   from that side), middle by the column nearest the group's median, largest / smallest by 3D
   volume L·H·W, tallest / shortest by 3D height, top / bottom by the image row; a side said
   beside a depth or size relation ("the nearest car on the left") first keeps the candidates
   on that side of the image's middle column;
5. no relation: the only candidate, or the highest-scoring one with a note that the caption did
   not single it out.

Nothing of the category, an anchor not found, or a k-th beyond the candidates: no index and a
`reason` — never a box from nowhere.

In the pipeline (`plan_caption`, `resolve_plan`): the processor turns a caption into a
`ReferringPlan` (the parsed caption, the detections of its categories and one box-prompt read
of each, the detection's box as the prompt box); `Grounder.ground` grounds every read in the
same batch as the other requests, resolves, and returns the chosen box with the others of the
category after it and the explanation.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
import torch

from model.geometry.box_fit import box_iou_2d
from model.geometry.ground_plane import standing_height
from model.geometry.size_priors import ALL_PRIORS, size_log_spread
from model.language.colour import ColourReading, colour_distance, crop_colour
from model.language.referring import ReferringExpression, ordinal_word
from model.language.vocabulary import category_of, same_category
from model.network.inputs import PreparedInput
from model.pipeline.detector import ALSO_MATCHES, VEHICLES, Detection, is_vehicle
from model.pipeline.imagenet_kinds import PRESUPPOSED_KIND, VEHICLE_CLASSES, kind_crops, kind_of


class Grounded(Protocol):
    """What resolution reads of a grounded read (`Box3DPrediction` has it)."""

    @property
    def center(self) -> tuple[float, float, float]: ...

    @property
    def size(self) -> tuple[float, float, float]: ...


# The most candidates one caption grounds (its categories' highest-scoring detections): each is
# a box-prompt row of the model's batch.
MAX_CANDIDATES = 12
# A detection overlapping a higher-scoring candidate this much is the same object under another
# label (a detector that suppresses overlaps per class may call one vehicle "car" and "truck"):
# it would count twice in "the second from the left".
SAME_OBJECT_IOU = 0.7
# The vehicle kinds the ImageNet head reads (model/pipeline/imagenet_kinds.py): a caption naming
# one of them has its vehicle candidates' kinds read, since the 2D detector cannot tell them
# apart (COCO has no van; a van is detected as a car or a truck), "car" included: a person does
# not call a van "the car".
READ_KINDS_FOR = frozenset(VEHICLE_CLASSES)
# A vehicle is of the kind the ImageNet head reads only where the head gives that kind at least
# this probability: more than every other class of its 1000 together (a priori, not tuned; a far
# car's small crop gets almost none on any vehicle class, so its argmax says nothing).
KIND_CONFIDENCE = 0.5
# A kind no detector class names, and the detector class it most resembles: COCO has no van,
# and a boxy, tall van is what its "truck" (large goods vehicles, delivery vans) stands
# nearest to, so where the ImageNet head names no van, "the van" looks first among trucks.
NEAREST_DETECTOR_CLASS = {"van": "truck"}
# How often a road vehicle is each kind, a priori: the KITTI 3D object benchmark's training
# labels (Car 28 742, Van 2 914, Truck 1 094). A detected "car" is a van or a truck only where
# its height, measured standing on the image's ground (`height_kinds`), outweighs these odds.
KIND_PRIOR = {"car": 28742, "van": 2914, "truck": 1094}
# The least objects an estimated ground must stand on to measure heights with: two fit it
# exactly, and their plane's covariance then knows nothing of its own error (a priori).
MEASURING_CONTACTS = 3
# What a resolution's note says of candidates found by the detector's close read.
CLOSER_NOTE = "found in a second, closer read of the image (its tiles)"


@dataclass(frozen=True)
class Candidate:
    """One object found in the image, grounded in 3D."""

    box_2d: tuple[float, float, float, float]  # x1, y1, x2, y2, image pixels
    center: tuple[float, float, float]  # X, Y, Z camera frame, metres
    size: tuple[float, float, float] | None = None  # (length, height, width) metres
    score: float = 1.0  # the detector's
    categories: frozenset[str] = field(default_factory=frozenset)  # what it may be
    colour: ColourReading | None = None

    @property
    def u(self) -> float:
        return (self.box_2d[0] + self.box_2d[2]) / 2

    @property
    def v(self) -> float:
        return (self.box_2d[1] + self.box_2d[3]) / 2

    @property
    def depth(self) -> float:
        return self.center[2]

    def volume(self) -> float:
        """3D volume, or the 2D box area when no size was grounded."""
        if self.size is not None:
            return self.size[0] * self.size[1] * self.size[2]
        x1, y1, x2, y2 = self.box_2d
        return (x2 - x1) * (y2 - y1)

    def height(self) -> float:
        return self.size[1] if self.size is not None else self.box_2d[3] - self.box_2d[1]

    def is_a(self, category: str) -> bool:
        return any(same_category(c, category) for c in self.categories)


@dataclass(frozen=True)
class Resolution:
    """How a caption was resolved: the chosen candidate's index (None: nothing chosen, and then
    `reason` says why), the caption's category and relation in words, how many candidates of
    the category there were, and a note on how a tie or a missing colour was settled."""

    index: int | None
    category: str | None
    relation: str
    n_candidates: int
    reason: str | None = None
    note: str | None = None
    anchor_index: int | None = None

    def as_dict(self) -> dict[str, object]:
        """The explanation a response carries (no None fields)."""
        out = {
            "category": self.category,
            "relation": self.relation,
            "n_candidates": self.n_candidates,
            "reason": self.reason,
            "note": self.note,
        }
        return {k: v for k, v in out.items() if v is not None}


def _rank(
    relation: str, ordinal: int, group: list[int], candidates: Sequence[Candidate]
) -> int | None:
    """The index of the `ordinal`-th of `group` by `relation` (None: fewer than that many)."""
    if ordinal > len(group):
        return None
    c = candidates
    keys = {
        "nearest": lambda i: c[i].depth,
        "farthest": lambda i: -c[i].depth,
        "left": lambda i: c[i].u,
        "right": lambda i: -c[i].u,
        "largest": lambda i: -c[i].volume(),
        "smallest": lambda i: c[i].volume(),
        "tallest": lambda i: -c[i].height(),
        "shortest": lambda i: c[i].height(),
        "top": lambda i: c[i].v,
        "bottom": lambda i: -c[i].v,
    }
    if relation == "middle":
        median = float(np.median([c[i].u for i in group]))
        return min(group, key=lambda i: (abs(c[i].u - median), -c[i].score))
    if relation not in keys:
        raise ValueError(f"unknown relation {relation!r}")
    return sorted(group, key=lambda i: (keys[relation](i), -c[i].score))[ordinal - 1]


def _distance(a: Candidate, b: Candidate) -> float:
    return math.dist(a.center, b.center)


def _beside(relation: str, anchor: Candidate, other: Candidate) -> bool:
    """Whether `other` stands in `relation` (ANCHOR_RELATIONS) to `anchor`."""
    if relation == "left_of":
        return other.u < anchor.u
    if relation == "right_of":
        return other.u > anchor.u
    if relation == "in_front_of":
        return other.depth < anchor.depth
    if relation == "behind":
        return other.depth > anchor.depth
    if relation == "above":
        return other.v < anchor.v
    if relation == "below":
        return other.v > anchor.v
    if relation in ("next_to", "far_from"):
        return True
    raise ValueError(f"unknown relation to another object {relation!r}")


def _by_colour(
    colour: str, group: list[int], candidates: Sequence[Candidate], name: str
) -> tuple[list[int], str | None]:
    """The candidates of `group` read as `colour`, else the one nearest it; a note when the
    colour did not decide as asked."""
    readings = {i: r for i in group if (r := candidates[i].colour) is not None}
    if not readings:
        return group, f"the colour ({colour}) was not read; ignored"
    same = [i for i, r in readings.items() if r.name == colour]
    if same:
        return same, None
    nearest = min(readings, key=lambda i: colour_distance(readings[i], colour))
    return [nearest], f"no {colour} {name}: the one nearest {colour} ({readings[nearest].name})"


def _halfway(
    side: str, group: list[int], candidates: Sequence[Candidate], image_width: float | None
) -> list[int]:
    """The candidates of `group` on `side` of the image's middle column (of the group's middle
    column when the width is not known)."""
    if not group:
        return []
    c = candidates
    middle = image_width / 2 if image_width else float(np.median([c[i].u for i in group]))
    return [i for i in group if (c[i].u < middle if side == "left" else c[i].u > middle)]


def _on_side(
    side: str, group: list[int], candidates: Sequence[Candidate], image_width: float | None
) -> tuple[list[int], str | None]:
    """`_halfway`; all of `group`, with a note, when none is on that side."""
    kept = _halfway(side, group, candidates, image_width)
    if kept:
        return kept, None
    return group, f"none on the {side}: all of them counted"


def resolve(
    expression: ReferringExpression,
    candidates: Sequence[Candidate],
    image_width: float | None = None,
) -> Resolution:
    """The candidate `expression` means (see the module docstring); `image_width` (pixels) sets
    the middle column a side ("the nearest car on the left") is counted from."""
    relation = expression.describe()
    category = expression.category
    if category is None and expression.relation is None and expression.colour is None:
        return Resolution(None, None, relation, 0, reason="the caption names no object I know")
    group = [i for i, c in enumerate(candidates) if category is None or c.is_a(category)]
    n = len(group)
    name = category or "object"
    if not group:
        return Resolution(None, category, relation, 0, reason=f"no {name} was found")

    note = None
    if expression.colour is not None:
        group, note = _by_colour(expression.colour, group, candidates, name)
    if expression.side is not None:
        group, side_note = _on_side(expression.side, group, candidates, image_width)
        note = note or side_note

    anchor_index = None
    if expression.anchor_relation == "between":
        return _between(expression, candidates, group, image_width, note, n)
    if expression.anchor is not None and expression.anchor_relation is not None:
        anchored = resolve(expression.anchor, candidates, image_width)
        if anchored.index is None:
            what = expression.anchor.category or "object"
            return Resolution(
                None,
                category,
                relation,
                n,
                reason=f"the {what} it is relative to: {anchored.reason}",
            )
        anchor_index = anchored.index
        anchor = candidates[anchor_index]
        group = [
            i
            for i in group
            if i != anchor_index and _beside(expression.anchor_relation, anchor, candidates[i])
        ]
        where = expression.anchor_relation.replace("_", " ")
        if not group:
            return Resolution(
                None,
                category,
                relation,
                n,
                reason=f"no {name} {where} the {expression.anchor.category or 'object'}",
                anchor_index=anchor_index,
            )
        if expression.relation is None:
            far = expression.anchor_relation == "far_from"
            pick = (max if far else min)(group, key=lambda i: _distance(candidates[i], anchor))
            return Resolution(pick, category, relation, n, note=note, anchor_index=anchor_index)

    if expression.relation is None:
        if len(group) == 1:
            return Resolution(group[0], category, relation, n, note=note)
        best = max(group, key=lambda i: candidates[i].score)
        note = note or f"{len(group)} of the {name} fit the caption: the highest-scoring one"
        return Resolution(best, category, relation, n, note=note, anchor_index=anchor_index)

    pick = _rank(expression.relation, expression.ordinal, group, candidates)
    if pick is None:
        k = ordinal_word(expression.ordinal)
        reason = f"a {k} {name} was asked for, {len(group)} found"
        return Resolution(None, category, relation, n, reason=reason, anchor_index=anchor_index)
    return Resolution(pick, category, relation, n, note=note, anchor_index=anchor_index)


def counted_side(expression: ReferringExpression) -> str | None:
    """The half of the image a count is said over: its side, or a side said as its relation
    ("how many people are on the left": that half, not the leftmost one)."""
    if expression.side is None and expression.relation in ("left", "right"):
        return expression.relation if expression.ordinal == 1 else None
    return expression.side


def placed(
    expression: ReferringExpression,
    candidates: Sequence[Candidate],
    group: list[int],
    image_width: float | None = None,
) -> tuple[list[int], str | None]:
    """Of `group` (indices of `candidates`), every one where the caption places its object, for
    a count ("how many cars are left of the van", "how many people are on the left"): on its
    `side` of the image's middle column (a side said as the relation, "on the left", counts as
    that half here), and in its relation to another object (resolved among all candidates).
    (kept, None), or ([], why) when the other object is not found."""
    side = counted_side(expression)
    kept = list(group) if side is None else _halfway(side, group, candidates, image_width)
    other, relation = expression.anchor, expression.anchor_relation
    if other is not None and relation is not None and relation != "between":
        anchored = resolve(other, candidates, image_width)
        if anchored.index is None:
            return [], anchored.reason
        anchor = candidates[anchored.index]
        kept = [i for i in kept if i != anchored.index and _beside(relation, anchor, candidates[i])]
    return kept, None


def _between(
    expression: ReferringExpression,
    candidates: Sequence[Candidate],
    group: list[int],
    image_width: float | None,
    note: str | None,
    n: int,
) -> Resolution:
    """ "The car between the van and the truck": both objects resolved, then the candidates whose
    image column lies between theirs; the one nearest the midpoint of the two in 3D, or the one
    the caption's own relation picks."""
    assert expression.anchor is not None and expression.anchor2 is not None
    category, relation = expression.category, expression.describe()
    ends = []
    for other in (expression.anchor, expression.anchor2):
        found = resolve(other, candidates, image_width)
        if found.index is None:
            what = other.category or "object"
            reason = f"the {what} it is between: {found.reason}"
            return Resolution(None, category, relation, n, reason=reason)
        ends.append(found.index)
    a, b = (candidates[i] for i in ends)
    if ends[0] == ends[1]:
        reason = "the two objects it is between are the same one"
        return Resolution(None, category, relation, n, reason=reason, anchor_index=ends[0])
    low, high = sorted((a.u, b.u))
    inside = [i for i in group if i not in ends and low < candidates[i].u < high]
    if not inside:
        name = category or "object"
        reason = f"no {name} {relation}"
        return Resolution(None, category, relation, n, reason=reason, anchor_index=ends[0])
    if expression.relation is not None:
        pick = _rank(expression.relation, expression.ordinal, inside, candidates)
        if pick is not None:
            return Resolution(pick, category, relation, n, note=note, anchor_index=ends[0])
    middle = tuple((p + q) / 2 for p, q in zip(a.center, b.center, strict=True))
    pick = min(inside, key=lambda i: math.dist(candidates[i].center, middle))
    return Resolution(pick, category, relation, n, note=note, anchor_index=ends[0])


# --- the pipeline's plan ------------------------------------------------------------------------


def detection_categories(detection: Detection) -> frozenset[str]:
    """The categories a detection may be: its own, its label's in the caption vocabulary, any
    road vehicle for Open Images' "Vehicle", and those no detector has a label for
    (`ALSO_MATCHES`: a van is detected as a car or a truck), as `Detection.matches` reads it."""
    names = {detection.category, category_of(detection.label, use_encoder=False)}
    if detection.label == "Vehicle":
        names |= VEHICLES
    names |= ALSO_MATCHES.get(detection.category or "", frozenset())
    return frozenset(n for n in names if n is not None)


def _categories_named(expression: ReferringExpression) -> list[str | None]:
    """The caption's category and its anchors' (None: any)."""
    return [e.category for e in expression.expressions()]


def _colour_named(expression: ReferringExpression) -> bool:
    return any(e.colour is not None for e in expression.expressions())


@dataclass(frozen=True, eq=False)
class ReferringPlan:
    """A caption's candidates: detection i is grounded by `reads[i]` (a box-prompt input)."""

    expression: ReferringExpression
    detections: tuple[Detection, ...]
    reads: tuple[PreparedInput, ...]
    colours: tuple[ColourReading | None, ...]
    # Where the caption names a vehicle kind (`READ_KINDS_FOR`): the ImageNet crop of each
    # vehicle detection (None for the others), until `Grounder.read_kinds` classifies them
    # into `kinds` (each category's probability, model/pipeline/imagenet_kinds.py).
    kind_crops: tuple[np.ndarray | None, ...] = ()
    kinds: tuple[dict[str, float] | None, ...] = ()
    image_width: float | None = None  # pixels: the middle column a side is counted from
    # Each vehicle detection's height (metres, log standard deviation) standing on the image's
    # estimated ground (`standing_heights`); None where it cannot be measured or is no vehicle.
    heights: tuple[tuple[float, float] | None, ...] = ()
    # The candidates come from the detector's close read (`processor._look_closer`): the whole
    # image's read had none of the caption's category; the resolution says so (CLOSER_NOTE).
    looked_closer: bool = False
    # The (H, W, 3) uint8 RGB image, where the chosen candidate is read again zoomed once the
    # caption is resolved (`Grounder._choose`); None: the candidates' boxes stand as they are.
    image: np.ndarray | None = None


def keep_candidates(
    expression: ReferringExpression, detections: Sequence[Detection]
) -> list[tuple[Detection, str]]:
    """The detections of the caption's categories (and its anchors'), at most MAX_CANDIDATES by
    score, one per object (`SAME_OBJECT_IOU`), each with the category it was kept for."""
    named = _categories_named(expression)
    says = expression.relation or expression.colour or expression.anchor
    if expression.category is None and not says:  # "friendship": nothing to look for
        named = []
    kept: list[tuple[Detection, str]] = []
    for d in sorted(detections, key=lambda d: -d.score):
        categories = detection_categories(d)
        if not categories or any(box_overlap(d.box, k.box) >= SAME_OBJECT_IOU for k, _ in kept):
            continue
        for name in named:
            if name is None or any(same_category(c, name) for c in categories):
                kept.append((d, name or d.category or sorted(categories)[0]))
                break
        if len(kept) == MAX_CANDIDATES:
            break
    return kept


def plan_caption(
    expression: ReferringExpression,
    detections: Sequence[Detection],
    image: np.ndarray,
    read: Callable[[Detection, str], PreparedInput],
    looked_closer: bool = False,
) -> ReferringPlan:
    """The caption's candidates (`keep_candidates`), each crop's colour read when the caption
    names a colour, and grounded by `read(detection, text)`: a box prompt on the detection's
    box as the whole image's read found it, with the text "the <category>" it was kept for.
    Only the candidate the caption resolves to is read again zoomed (`Grounder._choose`)."""
    kept = keep_candidates(expression, detections)  # one per object (SAME_OBJECT_IOU)
    colours = tuple(
        crop_colour(image, d.box) if _colour_named(expression) else None for d, _ in kept
    )
    found = tuple(d for d, _ in kept)
    crops: tuple[np.ndarray | None, ...] = ()
    if reads_kinds(expression) and any(is_vehicle(d) for d in found):
        vehicles = iter(kind_crops(image, [d.box for d in found if is_vehicle(d)]))
        crops = tuple(next(vehicles) if is_vehicle(d) else None for d in found)
    reads = tuple(read(d, f"the {name}") for d, name in kept)
    return ReferringPlan(
        expression=expression,
        detections=found,
        reads=reads,
        colours=colours,
        kind_crops=crops,
        image_width=float(image.shape[1]),
        image=image,
        heights=standing_heights(found, reads),
        looked_closer=looked_closer,
    )


def standing_heights(
    detections: Sequence[Detection], reads: Sequence[PreparedInput]
) -> tuple[tuple[float, float] | None, ...]:
    """Each vehicle detection's height standing on the ground its read stands on
    (`PreparedInput.ground_estimate`; `model.geometry.ground_plane.standing_height`), or None
    (no vehicle, no ground, a ground fitted to fewer than MEASURING_CONTACTS objects, or a
    box that cannot be measured)."""
    return tuple(
        None
        if r.ground_estimate is None
        or r.ground_estimate.n_used < MEASURING_CONTACTS
        or not is_vehicle(d)
        else standing_height(d.box, r.K_image, r.ground_estimate, r.image_size[1])
        for d, r in zip(detections, reads, strict=True)
    )


def height_kinds(height: float, log_sd: float) -> dict[str, float]:
    """Each `KIND_PRIOR` kind's probability for a vehicle measured `height` metres tall (with
    a log standard deviation `log_sd`): the size table's log-normal heights (`ALL_PRIORS`,
    `size_log_spread`), each widened by the measurement's error, times the kind's prior."""
    likelihood = {}
    for kind, count in KIND_PRIOR.items():
        spread = math.hypot(size_log_spread(kind)[1], log_sd)
        z = (math.log(height) - math.log(ALL_PRIORS[kind][1])) / spread
        likelihood[kind] = count * math.exp(-0.5 * z * z) / spread
    total = sum(likelihood.values())
    return {kind: value / total for kind, value in likelihood.items()}


def measured_kinds(detection: Detection, height: tuple[float, float] | None) -> frozenset[str]:
    """The taller kinds a detected "car" is where its measured height (`standing_heights`)
    makes it less likely a car than a van or a truck (`height_kinds`): those at
    PRESUPPOSED_KIND or more; empty where the height says nothing against a car."""
    if height is None or detection.category != "car":
        return frozenset()
    posterior = height_kinds(*height)
    if posterior["car"] >= 0.5:
        return frozenset()
    return frozenset(k for k, p in posterior.items() if k != "car" and p >= PRESUPPOSED_KIND)


def reads_kinds(expression: ReferringExpression) -> bool:
    """Whether the caption (or an object it is relative to) names a vehicle kind whose
    candidates' kinds are read (`READ_KINDS_FOR`)."""
    return any(c in READ_KINDS_FOR for c in _categories_named(expression))


def kind_categories(
    expression: ReferringExpression,
    detections: Sequence[Detection],
    kinds: Sequence[dict[str, float] | None],
    heights: Sequence[tuple[float, float] | None] = (),
) -> list[frozenset[str]]:
    """Each detection's categories (`detection_categories`) with its vehicle kind read
    (`kinds`, one per detection, None where unread) and its height measured on the ground
    (`heights`, as `standing_heights` gives them; empty: none measured):

    - a vehicle the ImageNet head reads as one kind with KIND_CONFIDENCE or more is of that
      kind only (a van detected as a car is no "car"; a car is no "van");
    - else a detected car too tall to be one (`measured_kinds`) is of the taller kinds only;
    - any other vehicle is of its detector's own label only ("car"), not of the kinds its label
      may hide (`ALSO_MATCHES`: "van");
    - a kind the caption names that no candidate is then of (no detector names vans): the
      vehicle likeliest to be one among those not read as another kind, where the head gives
      it PRESUPPOSED_KIND or more ("the van" presupposes a van); else those the detector calls
      the class nearest the kind (`NEAREST_DETECTOR_CLASS`: a van's is "truck"); else, as
      without kinds, every vehicle whose label may hide one; and where every such vehicle was
      read as another kind, the one likeliest to be the named kind, at PRESUPPOSED_KIND or
      more (a car read 0.6 car, 0.3 van is "the van" where nothing else can be)."""
    own = [detection_categories(d) for d in detections]
    taller = [
        measured_kinds(d, h)
        for d, h in zip(detections, heights or (None,) * len(detections), strict=True)
    ]
    if not kinds and not any(taller):
        return own
    kinds = kinds or (None,) * len(detections)  # no head: every vehicle as one it left unread
    read: list[frozenset[str]] = []
    unsure: list[int] = []
    for i, (d, k) in enumerate(zip(detections, kinds, strict=True)):
        kind = None if k is None else kind_of(k)
        if k is not None and kind is not None and k[kind] >= KIND_CONFIDENCE:
            read.append((own[i] - VEHICLES) | {kind})
            continue
        if taller[i]:
            read.append((own[i] - VEHICLES) | taller[i])
            continue
        read.append(frozenset(c for c in own[i] if c not in READ_KINDS_FOR or c == d.category))
        unsure.append(i)
    for name in dict.fromkeys(_categories_named(expression)):
        if name not in READ_KINDS_FOR or any(name in r for r in read):
            continue
        pool = [i for i in unsure if name in own[i]]
        scored = [i for i in pool if kinds[i] is not None]
        likeliest = max(scored, key=lambda i: kinds[i][name], default=None)  # type: ignore[index]
        if likeliest is not None and kinds[likeliest][name] >= PRESUPPOSED_KIND:  # type: ignore[index]
            pool = [likeliest]
        elif near := [
            i for i in pool if detections[i].category == NEAREST_DETECTOR_CLASS.get(name)
        ]:
            pool = near
        elif not pool:  # every vehicle that may be one was read as another kind
            other = [i for i, k in enumerate(kinds) if k is not None and name in own[i]]
            best = max(other, key=lambda i: kinds[i].get(name, 0.0), default=None)  # type: ignore[union-attr]
            if best is not None and kinds[best].get(name, 0.0) >= PRESUPPOSED_KIND:  # type: ignore[union-attr]
                pool = [best]
        for i in pool:
            read[i] = read[i] | {name}
    return read


def box_overlap(a: Sequence[float], b: Sequence[float]) -> float:
    """The 2D IoU of two (x1, y1, x2, y2) boxes."""
    return float(
        box_iou_2d(torch.tensor(a, dtype=torch.float64), torch.tensor(b, dtype=torch.float64))
    )


def lands_on_another(refined: Detection, found: Detection, candidates: Sequence[Detection]) -> bool:
    """Whether `found` read again as `refined` lies on another of `candidates` (the same
    object by SAME_OBJECT_IOU): the zoomed read found a neighbour, not this object."""
    return any(
        c is not found and box_overlap(refined.box, c.box) >= SAME_OBJECT_IOU for c in candidates
    )


def resolve_plan(
    plan: ReferringPlan, predictions: Sequence[Grounded]
) -> tuple[Resolution, list[int]]:
    """The resolution of a plan whose reads were grounded as `predictions`, and the order of
    the caption's category's candidates to return: the chosen first (empty when none is)."""
    if len(predictions) != len(plan.reads):
        raise ValueError(f"{len(predictions)} predictions for {len(plan.reads)} reads")
    categories = kind_categories(plan.expression, plan.detections, plan.kinds, plan.heights)
    candidates = [
        Candidate(
            box_2d=d.box,
            center=p.center,
            size=p.size,
            score=d.score,
            categories=kinds,
            colour=colour,
        )
        for d, p, colour, kinds in zip(
            plan.detections, predictions, plan.colours, categories, strict=True
        )
    ]
    resolution = resolve(plan.expression, candidates, plan.image_width)
    if plan.looked_closer:
        note = "; ".join(n for n in (resolution.note, CLOSER_NOTE) if n)
        resolution = dataclasses.replace(resolution, note=note)
    if resolution.index is None:
        return resolution, []
    category = plan.expression.category
    others = [
        i
        for i, c in enumerate(candidates)
        if i != resolution.index and (category is None or c.is_a(category))
    ]
    return resolution, [resolution.index, *sorted(others, key=lambda i: -candidates[i].score)]
