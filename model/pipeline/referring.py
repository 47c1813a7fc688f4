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
   volume L·H·W, tallest / shortest by 3D height, top / bottom by the image row;
5. no relation: the only candidate, or the highest-scoring one with a note that the caption did
   not single it out.

Nothing of the category, an anchor not found, or a k-th beyond the candidates: no index and a
`reason` — never a box from nowhere.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from model.language.colour import ColourReading, colour_distance
from model.language.referring import ReferringExpression, ordinal_word
from model.language.vocabulary import same_category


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


def resolve(expression: ReferringExpression, candidates: Sequence[Candidate]) -> Resolution:
    """The candidate `expression` means (see the module docstring)."""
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

    anchor_index = None
    if expression.anchor is not None and expression.anchor_relation is not None:
        anchored = resolve(expression.anchor, candidates)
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
