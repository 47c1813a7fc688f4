"""The answer to a question about the scene, written from the grounded 3D boxes (DESIGN section 9).

Every number comes from the boxes (camera frame of DESIGN section 3: +x right, +y down, +z
forward, metres; sizes (length, height, width)), in metres with one decimal and its unit
("The nearest car is about 19.5 m away."); a yes/no question's answer starts with "Yes" or
"No"; a count is digits. An object that was not found is said so instead of a number ("I could
not find a bus in the image."), never answered from nowhere. `compose` returns the text and the
boxes it used, which the transports stream and return as the answer's detections.

    distance            |centre|                     (Euclidean distance from the camera)
    distance_between    |centre_a - centre_b|
    depth               Z of the centre
    height/width/length the box's size
    closer / farther    |centre| compared
    bigger              the box volumes compared; taller: the heights
    left_of / right_of  X of the centres compared (3D, so a near object's offset is in metres)
    in_front / behind   Z of the centres compared
    orientation         the heading (the box's local +x, its length axis) against the ray to it
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from model.language.questions import YES_NO_KINDS, Question
from model.pipeline.prediction import Box3DPrediction

# Within this angle of the ray from the object to the camera, an object faces the camera
# (and within it of the ray away from the camera, faces away); otherwise it faces a side.
FACING_DEG = 45.0


@dataclass(frozen=True)
class Found:
    """An object the question names, found: how to name it and its 3D box."""

    name: str  # "the nearest car" (the question's words, or "the car" for "it")
    box: Box3DPrediction
    category: str | None = None  # "car": for open questions and needs ("a car")


@dataclass(frozen=True)
class NotFound:
    """An object the question names that has no box, and why, said to the user."""

    name: str
    reason: str  # "I could not find a bus in the image."


Referent = Found | NotFound


@dataclass(frozen=True)
class Answer:
    text: str
    used: tuple[Box3DPrediction, ...] = ()  # the detections the answer used, in order


def metres(value: float) -> str:
    """One decimal and its unit: 19.46 → "19.5 m"."""
    return f"{value:.1f} m"


def distance(box: Box3DPrediction) -> float:
    """Euclidean distance of the box centre from the camera, metres."""
    return float(np.linalg.norm(box.center))


def volume(box: Box3DPrediction) -> float:
    length, height, width = box.size
    return float(length * height * width)


def heading(box: Box3DPrediction) -> str:
    """Which way the box faces in the view: "towards the camera", "away from the camera",
    "left" or "right", from its local +x axis (R's first column) on the ground (x, z) against
    the ray from the camera to it."""
    R = np.asarray(box.rotation, dtype=np.float64)  # (3, 3) object → camera
    forward = R[[0, 2], 0]  # (2,) the heading's (x, z)
    ray = np.asarray(box.center, dtype=np.float64)[[0, 2]]  # (2,)
    if np.linalg.norm(forward) < 1e-9 or np.linalg.norm(ray) < 1e-9:
        return "straight up or down"
    forward, ray = forward / np.linalg.norm(forward), ray / np.linalg.norm(ray)
    along = float(forward @ ray)  # +1: away from the camera, -1: towards it
    limit = math.cos(math.radians(FACING_DEG))
    if along <= -limit:
        return "towards the camera"
    if along >= limit:
        return "away from the camera"
    across = ray[0] * forward[1] - ray[1] * forward[0]  # (ray × forward) on the ground plane
    return "right" if across < 0 else "left"


def not_found(noun: str) -> str:
    """ "I could not find a bus in the image." for the noun as the user said it."""
    article = "an" if noun[:1] in "aeiou" else "a"
    return f"I could not find {article} {noun} in the image."


UNANSWERABLE = (
    "I did not understand the question. I can tell how far away objects are, how big they "
    "are, where they are (left, right, in front, behind), how many there are and which way "
    "they face, and find the object that meets a need."
)


def _cap(text: str) -> str:
    return text[:1].upper() + text[1:]


def compose(
    question: Question,
    referents: Sequence[Referent],
    group: Sequence[Box3DPrediction] = (),
    noun: str | None = None,
    use: str | None = None,
    where: str | None = None,
) -> Answer:
    """The answer to `question` about its `referents` (one per object it names, in its order).

    `group`: for count / exists, every object of the category named (`noun` as the user said
    it, plural for a count) and `where` they were counted ("left of the van"; None: the whole
    image); `use`: for a need, what the object is for (model/language/needs.py).
    """
    kind = question.kind
    if kind in ("count", "exists"):
        return _group(question, group, noun or "object", where)
    missing = [r for r in referents if isinstance(r, NotFound)]
    if missing:
        text = " ".join(dict.fromkeys(r.reason for r in missing))
        if kind in YES_NO_KINDS:
            text += " So I cannot say."
        return Answer(text, tuple(r.box for r in referents if isinstance(r, Found)))
    found = [r for r in referents if isinstance(r, Found)]
    if not found:
        return Answer(UNANSWERABLE)
    if len(found) >= 2:
        return _pair(question, found[0], found[1])
    return _one(question, found[0], use)


def _one(question: Question, a: Found, use: str | None) -> Answer:
    box, name, kind = a.box, a.name, question.kind
    length, height, width = box.size
    if kind == "distance":
        text = f"{_cap(name)} is about {metres(distance(box))} away."
    elif kind == "depth":
        text = f"{_cap(name)} is at a depth of about {metres(box.center[2])}."
    elif kind == "height":
        text = f"{_cap(name)} is about {metres(height)} tall."
    elif kind == "width":
        text = f"{_cap(name)} is about {metres(width)} wide."
    elif kind == "length":
        text = f"{_cap(name)} is about {metres(length)} long."
    elif kind == "size":
        text = (
            f"{_cap(name)} is about {metres(length)} long, {metres(width)} wide and "
            f"{metres(height)} tall."
        )
    elif kind == "orientation":
        way = heading(box)
        text = f"{_cap(name)} is facing {way}" + ("." if "camera" in way else ", across the view.")
    elif kind == "facing_camera":
        way = heading(box)
        yes = way == "towards the camera"
        text = f"{'Yes' if yes else 'No'}, {name} is facing {way}."
    elif kind == "locate":
        x, _, z = box.center
        side = "left" if x < 0 else "right"
        text = (
            f"{_cap(name)} is about {metres(distance(box))} away: {metres(abs(x))} to the "
            f"{side} of the camera's axis and {metres(z)} ahead."
        )
    elif kind == "open":
        what = a.category or box.label
        article = "an" if what[:1] in "aeiou" else "a"
        text = f"{_cap(name)} is {article} {what}, about {metres(distance(box))} away."
    elif kind == "need":
        what = a.category or box.label
        text = f"The {what} is about {metres(distance(box))} away"
        text += f": {use}." if use else "."
    else:  # a pair kind given one object: nothing to compare it with
        return Answer(UNANSWERABLE, (box,))
    return Answer(text, (box,))


def _pair(question: Question, a: Found, b: Found) -> Answer:
    kind, which = question.kind, question.which
    used = (a.box, b.box)
    if kind == "distance_between":
        gap = float(np.linalg.norm(np.subtract(a.box.center, b.box.center)))
        return Answer(f"{_cap(a.name)} is about {metres(gap)} from {b.name}.", used)
    if kind in ("closer", "farther"):
        da, db = distance(a.box), distance(b.box)
        word = "closer" if kind == "closer" else "farther"
        yes = da < db if kind == "closer" else da > db
        return _comparison(a, b, yes, which, word, f"about {metres(da)} away against {metres(db)}")
    if kind in ("bigger", "taller"):
        if kind == "bigger":
            va, vb = volume(a.box), volume(b.box)
            detail = f"about {va:.1f} m³ against {vb:.1f} m³"
            yes = va > vb
        else:
            ha, hb = a.box.size[1], b.box.size[1]
            detail = f"about {metres(ha)} tall against {metres(hb)}"
            yes = ha > hb
        return _comparison(a, b, yes, which, kind, detail)
    if kind in ("left_of", "right_of"):
        dx = b.box.center[0] - a.box.center[0]  # > 0: a is left of b
        side = "left" if dx > 0 else "right"
        yes = (side == "left") == (kind == "left_of")
        if question.sides:  # "is A on the left or the right of B?"
            return Answer(
                f"{_cap(a.name)} is to the {side} of {b.name} (about {metres(abs(dx))} across).",
                used,
            )
        if which:
            word = f"further to the {'left' if kind == 'left_of' else 'right'}"
            return _comparison(a, b, yes, which, word, f"about {metres(abs(dx))} apart across")
        return Answer(
            f"{'Yes' if yes else 'No'}, {a.name} is about {metres(abs(dx))} to the {side} of "
            f"{b.name}.",
            used,
        )
    if kind in ("in_front", "behind"):
        dz = b.box.center[2] - a.box.center[2]  # > 0: a is in front of b
        where = "in front of" if dz > 0 else "behind"
        yes = (where == "in front of") == (kind == "in_front")
        if which:
            word = "further forward" if kind == "in_front" else "further back"
            return _comparison(a, b, yes, which, word, f"about {metres(abs(dz))} apart in depth")
        return Answer(
            f"{'Yes' if yes else 'No'}, {a.name} is about {metres(abs(dz))} {where} {b.name}.",
            used,
        )
    return _one(question, a, None)


def _comparison(a: Found, b: Found, yes: bool, which: bool, word: str, detail: str) -> Answer:
    used = (a.box, b.box)
    if which:
        winner, loser = (a, b) if yes else (b, a)
        return Answer(f"{_cap(winner.name)} is {word} than {loser.name} ({detail}).", used)
    verdict = "Yes" if yes else "No"
    return Answer(
        f"{verdict}, {a.name} is {'' if yes else 'not '}{word} than {b.name} ({detail}).", used
    )


def _group(
    question: Question, group: Sequence[Box3DPrediction], noun: str, where: str | None = None
) -> Answer:
    n = len(group)
    boxes = tuple(sorted(group, key=distance))
    at = f" {where}" if where else ""
    if question.kind == "count":
        verb = "is" if n == 1 else "are"
        return Answer(f"There {verb} {n} {_number(noun, n)}{at or ' in the image'}.", boxes)
    if n == 0:
        if where:
            return Answer(f"No, I could not find a {_number(noun, 1)}{at}.", ())
        return Answer("No, " + not_found(_number(noun, 1)), ())
    nearest = metres(distance(boxes[0]))
    if n == 1:
        return Answer(f"Yes, there is one {_number(noun, 1)}{at}, about {nearest} away.", boxes)
    return Answer(
        f"Yes, there are {n} {_number(noun, n)}{at}; the nearest is about {nearest} away.", boxes
    )


_PLURALS = {"person": "people", "man": "men", "woman": "women", "child": "children"}
_SINGULARS = {v: k for k, v in _PLURALS.items()}


def _number(noun: str, n: int) -> str:
    """`noun` in the singular for 1, the plural otherwise (simple English rules)."""
    words = noun.split()
    if not words:
        return noun
    last = words[-1]
    if n == 1:
        if last in _SINGULARS:
            last = _SINGULARS[last]
        elif last.endswith(("ches", "shes", "sses", "xes", "uses")):
            last = last[:-2]
        elif last.endswith("s") and not last.endswith(("ss", "us", "is")):
            last = last[:-1]
    elif last in _PLURALS:
        last = _PLURALS[last]
    elif not last.endswith("s") and last not in _SINGULARS:
        last += "es" if last.endswith(("ch", "sh", "x")) else "s"
    return " ".join([*words[:-1], last])
