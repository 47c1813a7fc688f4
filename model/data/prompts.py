"""Prompts for grounding samples, as the paper's IG3D data has them (LLMI3D, "IG3D dataset").

Four kinds (DESIGN §2.4): a caption that singles out one object; caption + a 2D box; caption +
a 2D point inside the object's visible part; a VQA question answered from world knowledge
("Where can I sleep?" -> "the bed").

A caption is a ``Reference`` (category, optional colour, optional relation) rendered as a noun
phrase: "the chair", "the red chair", "the chair on the left", "the leftmost red chair", "the
nearest box", "the largest table", "the lamp behind the sofa". The generator picks, among the
references with the fewest attributes, one that ``resolve`` maps to exactly the target and whose
relation holds by a clear margin; ``parse_caption`` reads the text back, so a caption can be
checked against its scene. Everything random takes a ``numpy.random.Generator``.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np

from model.data.types import GroundingSample, ObjectAnnotation, PromptKind, Scene

__all__ = [
    "INTENTS",
    "Intent",
    "Reference",
    "dataset_samples",
    "describe",
    "jitter_box",
    "make_sample",
    "parse_caption",
    "point_in_target",
    "resolve",
    "resolve_caption",
    "sample_grounding",
]

Relation = Literal[
    "left",
    "right",
    "leftmost",
    "rightmost",
    "nearest",
    "farthest",
    "largest",
    "smallest",
    "behind",
    "in_front",
]
_PREFIX_RELATIONS = ("leftmost", "rightmost", "nearest", "farthest", "largest", "smallest")
_SUFFIXES = {"left": "on the left", "right": "on the right"}

# Clear-margin rules: a relation is only used when the target wins it by this much.
_MIN_U_GAP = 0.04  # fraction of the image width between the two leftmost (rightmost) objects
_MIN_DEPTH_GAP = 0.15  # relative Z difference for nearest / farthest / behind / in front
_MIN_VOLUME_RATIO = 1.3  # for largest / smallest


@dataclass(frozen=True)
class Reference:
    """A structured referring expression. ``anchor`` is the other object's category."""

    category: str
    colour: str | None = None
    relation: Relation | None = None
    anchor: str | None = None

    @property
    def text(self) -> str:
        noun = " ".join(w for w in (self.colour, self.category) if w)
        if self.relation in _PREFIX_RELATIONS:
            return f"the {self.relation} {noun}"
        if self.relation in _SUFFIXES:
            return f"the {noun} {_SUFFIXES[self.relation]}"
        if self.relation == "behind":
            return f"the {noun} behind the {self.anchor}"
        if self.relation == "in_front":
            return f"the {noun} in front of the {self.anchor}"
        return f"the {noun}"


@dataclass(frozen=True)
class Intent:
    """A need that objects of some categories satisfy, and ways to ask about it."""

    name: str
    categories: tuple[str, ...]
    questions: tuple[str, ...]


INTENTS: tuple[Intent, ...] = (
    Intent(
        "sit",
        ("chair", "sofa"),
        (
            "I want to sit down. What can I use?",
            "Where can I sit?",
            "My feet hurt from standing. What could I sit on?",
        ),
    ),
    Intent(
        "put_cup",
        ("table",),
        ("Where can I put my cup?", "Where could I put my laptop down to work?"),
    ),
    Intent(
        "light",
        ("lamp",),
        ("I need more light. What should I switch on?", "It is too dark to read. What helps?"),
    ),
    Intent(
        "ride",
        ("bicycle", "car"),
        ("I want to go for a ride. What can I use?", "How could I get to town from here?"),
    ),
    Intent(
        "sleep",
        ("bed",),
        ("Where can I sleep?", "I am exhausted and want to lie down. Where should I go?"),
    ),
    Intent("drink", ("bottle",), ("I am thirsty. What could I drink from?",)),
    Intent(
        "store_clothes",
        ("cabinet",),
        ("Where can I store my clothes?", "Where could I keep my things out of sight?"),
    ),
    Intent(
        "pack",
        ("box",),
        ("I need something to pack my things in. What can I use?",),
    ),
    Intent(
        "rubbish",
        ("bin",),
        ("Where can I throw away this wrapper?", "Where does the rubbish go?"),
    ),
    Intent("read", ("bookshelf",), ("Where can I find a book to read?",)),
    Intent("support", ("pillar",), ("What is holding up the roof here?",)),
)


def _norm(word: str | None) -> str:
    return (word or "").strip().lower()


def _volume(obj: ObjectAnnotation) -> float:
    return float(np.prod(obj.size))


def _members(ref: Reference, objects: Sequence[ObjectAnnotation]) -> list[int]:
    return [
        i
        for i, o in enumerate(objects)
        if _norm(o.category) == _norm(ref.category)
        and (ref.colour is None or _norm(o.colour) == _norm(ref.colour))
    ]


def _key(relation: str, obj: ObjectAnnotation) -> float:
    """The quantity a superlative relation minimises."""
    if relation in ("left", "leftmost"):
        return float(obj.center_2d[0])
    if relation in ("right", "rightmost"):
        return -float(obj.center_2d[0])
    if relation == "nearest":
        return float(obj.center[2])
    if relation == "farthest":
        return -float(obj.center[2])
    if relation == "smallest":
        return _volume(obj)
    assert relation == "largest", relation
    return -_volume(obj)


def resolve(ref: Reference, objects: Sequence[ObjectAnnotation]) -> list[int]:
    """Indices of the objects ``ref`` refers to (exactly one when it is a unique reference)."""
    members = _members(ref, objects)
    if ref.relation is None or not members:
        return members
    if ref.relation in ("behind", "in_front"):
        anchors = [i for i, o in enumerate(objects) if _norm(o.category) == _norm(ref.anchor)]
        if len(anchors) != 1 or _norm(ref.anchor) == _norm(ref.category):
            return []
        z_anchor = float(objects[anchors[0]].center[2])
        sign = 1.0 if ref.relation == "behind" else -1.0
        return [i for i in members if sign * (float(objects[i].center[2]) - z_anchor) > 0]
    keys = [_key(ref.relation, objects[i]) for i in members]
    best = min(keys)
    return [i for i, k in zip(members, keys, strict=True) if k == best]


def _is_clear(ref: Reference, target: int, scene: Scene) -> bool:
    """Whether ``ref``'s relation holds for ``target`` by a clear margin (not a near tie)."""
    objects = scene.objects
    members = _members(ref, objects)
    others = [i for i in members if i != target]
    if ref.relation is None or not others:
        return ref.relation is None  # a relation over a single object is not minimal
    if ref.relation in ("behind", "in_front"):
        (anchor,) = [i for i, o in enumerate(objects) if _norm(o.category) == _norm(ref.anchor)]
        z_anchor = float(objects[anchor].center[2])
        gap = _MIN_DEPTH_GAP * z_anchor
        return all(abs(float(objects[i].center[2]) - z_anchor) >= gap for i in members)
    mine = _key(ref.relation, objects[target])
    runner_up = min(_key(ref.relation, objects[i]) for i in others)
    if ref.relation in ("left", "right", "leftmost", "rightmost"):
        return runner_up - mine >= _MIN_U_GAP * scene.image.shape[1]
    if ref.relation in ("nearest", "farthest"):
        return abs(runner_up - mine) >= _MIN_DEPTH_GAP * min(abs(runner_up), abs(mine))
    return abs(runner_up) >= _MIN_VOLUME_RATIO * abs(mine) or abs(mine) >= (
        _MIN_VOLUME_RATIO * abs(runner_up)
    )


def _candidates(scene: Scene, target: int, colour: str | None) -> list[Reference]:
    obj = scene.objects[target]
    category = _norm(obj.category)
    n_members = len(_members(Reference(category, colour), scene.objects))
    sides: tuple[Relation, ...] = ("left", "right") if n_members == 2 else ("leftmost", "rightmost")
    relations: tuple[Relation, ...] = (*sides, "nearest", "farthest", "largest", "smallest")
    refs = [Reference(category, colour, r) for r in relations]
    counts: dict[str, int] = {}
    for o in scene.objects:
        counts[_norm(o.category)] = counts.get(_norm(o.category), 0) + 1
    for anchor, count in sorted(counts.items()):
        if count == 1 and anchor != category:
            refs += [Reference(category, colour, "behind", anchor)]
            refs += [Reference(category, colour, "in_front", anchor)]
    return refs


def _unique(ref: Reference, target: int, scene: Scene) -> bool:
    return resolve(ref, scene.objects) == [target] and _is_clear(ref, target, scene)


def describe(scene: Scene, target: int, rng: np.random.Generator) -> Reference | None:
    """A minimal unique reference to ``scene.objects[target]``, or None when none exists.

    Levels, fewest attributes first: category; category + colour or one relation; category +
    colour + relation. A random valid reference of the first non-empty level is returned.
    """
    if not 0 <= target < len(scene.objects):
        raise ValueError(f"target {target} out of range for {len(scene.objects)} objects")
    obj = scene.objects[target]
    category, colour = _norm(obj.category), _norm(obj.colour) or None
    levels = [[Reference(category)], _candidates(scene, target, None)]
    if colour is not None:
        levels[1] = [Reference(category, colour), *levels[1]]
        levels.append(_candidates(scene, target, colour))
    for level in levels:
        valid = [r for r in level if _unique(r, target, scene)]
        if valid:
            return valid[int(rng.integers(len(valid)))]
    return None


def parse_caption(text: str, categories: Iterable[str], colours: Iterable[str]) -> Reference:
    """Read a caption written by ``Reference.text`` back; ValueError if it does not parse."""

    def alternation(words: Iterable[str]) -> str:
        words = sorted({_norm(w) for w in words if _norm(w)}, key=len, reverse=True)
        return "|".join(re.escape(w) for w in words) or r"(?!)"

    cats, cols = alternation(categories), alternation(colours)
    pattern = (
        rf"the (?:(?P<prefix>{'|'.join(_PREFIX_RELATIONS)}) )?(?:(?P<colour>{cols}) )?"
        rf"(?P<category>{cats})"
        rf"(?: (?P<side>on the left|on the right)| behind the (?P<behind>{cats})"
        rf"| in front of the (?P<front>{cats}))?"
    )
    match = re.fullmatch(pattern, _norm(text))
    if match is None:
        raise ValueError(f"caption does not parse: {text!r}")
    relation: str | None = match["prefix"]
    anchor = match["behind"] or match["front"]
    if match["side"]:
        relation = "left" if match["side"].endswith("left") else "right"
    elif match["behind"]:
        relation = "behind"
    elif match["front"]:
        relation = "in_front"
    return Reference(match["category"], match["colour"], relation, anchor)  # type: ignore[arg-type]


def resolve_caption(text: str, scene: Scene) -> list[int]:
    """The objects of ``scene`` a caption refers to, with the scene's own vocabulary."""
    categories = [o.category for o in scene.objects]
    colours = [o.colour for o in scene.objects if o.colour]
    return resolve(parse_caption(text, categories, colours), scene.objects)


def jitter_box(
    box: np.ndarray, width: int, height: int, rng: np.random.Generator, scale: float = 0.05
) -> tuple[float, float, float, float]:
    """A visual-prompt box: each side moved by up to ``scale`` of the box size, inside the image."""
    x1, y1, x2, y2 = (float(b) for b in box)
    w, h = x2 - x1, y2 - y1
    d = rng.uniform(-scale, scale, 4) * np.array([w, h, w, h])
    j = np.clip(np.array([x1, y1, x2, y2]) + d, 0, [width, height, width, height])
    if j[2] - j[0] < 1 or j[3] - j[1] < 1:  # a sliver: keep the exact box
        return x1, y1, x2, y2
    return float(j[0]), float(j[1]), float(j[2]), float(j[3])


def point_in_target(
    scene: Scene, target: int, rng: np.random.Generator
) -> tuple[float, float] | None:
    """A point on the target's visible pixels (away from their border where possible).

    Without an instance mask (real data) it is the projected centre if that lies in the 2D box,
    else the box centre. None when the target has no visible pixel.
    """
    obj = scene.objects[target]
    if scene.instance_mask is None:
        x1, y1, x2, y2 = (float(b) for b in obj.bbox_2d)
        u, v = (float(c) for c in obj.center_2d)
        if x1 <= u < x2 and y1 <= v < y2:
            return u, v
        return (x1 + x2) / 2, (y1 + y2) / 2
    mask = (scene.instance_mask == target + 1).astype(np.uint8)  # (H, W)
    inner = cv2.erode(mask, np.ones((3, 3), np.uint8))
    ys, xs = np.nonzero(inner if inner.any() else mask)
    if len(xs) == 0:
        return None
    k = int(rng.integers(len(xs)))
    return float(xs[k] + rng.uniform(0.2, 0.8)), float(ys[k] + rng.uniform(0.2, 0.8))


def _vqa(scene: Scene, target: int, rng: np.random.Generator) -> tuple[str, str, str] | None:
    """(question, answer, intent) for the target, or None when no intent singles it out."""
    category = _norm(scene.objects[target].category)
    intents = [it for it in INTENTS if category in it.categories]
    for k in rng.permutation(len(intents)):
        intent = intents[int(k)]
        able = [i for i, o in enumerate(scene.objects) if _norm(o.category) in intent.categories]
        if able == [target]:
            answer = f"the {category}"
        else:  # several objects would do: the answer names the target uniquely
            ref = describe(scene, target, rng)
            if ref is None:
                continue
            answer = ref.text
        question = intent.questions[int(rng.integers(len(intent.questions)))]
        return question, answer, intent.name
    return None


def make_sample(
    scene: Scene, target: int, kind: PromptKind, rng: np.random.Generator
) -> GroundingSample | None:
    """One prompt of ``kind`` about ``target``, or None when that kind cannot single it out.

    Box and point prompts disambiguate visually, so their text falls back to the bare category.
    """
    if not 0 <= target < len(scene.objects):
        raise ValueError(f"target {target} out of range for {len(scene.objects)} objects")
    obj = scene.objects[target]
    height, width = scene.image.shape[:2]
    if kind == "vqa":
        qa = _vqa(scene, target, rng)
        if qa is None:
            return None
        question, answer, intent = qa
        return GroundingSample(
            scene, target, "vqa", question, answer=answer, meta={"intent": intent}
        )
    ref = describe(scene, target, rng)
    text = ref.text if ref is not None else f"the {_norm(obj.category)}"
    meta = {
        "relation": (ref.relation or "") if ref is not None else "",
        "unique": str(ref is not None),
    }
    if kind == "caption":
        return None if ref is None else GroundingSample(scene, target, "caption", text, meta=meta)
    if kind == "box":
        box = jitter_box(obj.bbox_2d, width, height, rng)
        return GroundingSample(scene, target, "box", text, box_2d=box, meta=meta)
    if kind == "point":
        point = point_in_target(scene, target, rng)
        if point is None:
            return None
        return GroundingSample(scene, target, "point", text, point_2d=point, meta=meta)
    raise ValueError(f"kind must be caption, box, point or vqa, got {kind!r}")


def sample_grounding(
    scene: Scene,
    rng: np.random.Generator,
    kinds: Sequence[PromptKind] = ("caption", "box", "point", "vqa"),
    min_visible: float = 0.3,
) -> GroundingSample | None:
    """A random prompt about a random, reasonably visible object; None if no kind works.

    The kind is drawn first; if no object admits it, the remaining kinds are tried in turn.
    """
    if not kinds:
        raise ValueError("kinds must not be empty")
    if not scene.objects:
        return None
    targets = [i for i, o in enumerate(scene.objects) if o.visible_fraction >= min_visible]
    if not targets:
        targets = [int(np.argmax([o.visible_fraction for o in scene.objects]))]
    targets = [targets[int(k)] for k in rng.permutation(len(targets))]
    first = int(rng.integers(len(kinds)))
    for kind in (kinds[first], *kinds[:first], *kinds[first + 1 :]):
        for target in targets:
            sample = make_sample(scene, target, kind, rng)
            if sample is not None:
                return sample
    return None


def dataset_samples(scenes: Iterable[Scene]) -> list[GroundingSample]:
    """One caption sample per object for evaluation: its dataset caption, else its category."""
    return [
        GroundingSample(scene, k, "caption", obj.caption or _norm(obj.category))
        for scene in scenes
        for k, obj in enumerate(scene.objects)
    ]
