"""Questions about a photograph answered from 3D boxes of its objects (DESIGN section 9, issue 25).

The shipped default's LLM was never taught to answer questions, so its VQA answers come from this
structured answerer instead (the model card's `vqa_answers: "structured"`; a checkpoint trained
for VQA says `"generated"` and keeps the LLM's own words). Three steps, split so that a server
runs the middle one on its inference worker, batched with other requests:

    plan(item)            CPU: the question (and the conversation's earlier questions) parsed
                          (model/language/questions.py), a need matched to categories
                          (model/language/needs.py), the 2D detector run, and every detection
                          of a category the conversation names prepared as a box prompt
    Grounder.ground(...)  one 3D box per prepared detection (the box-prompt pipeline)
    finish(plan, boxes)   CPU: each object the question names resolved among those boxes,
                          "it" / "the other one" / "the one behind it" to the earlier turns'
                          objects, and the answer written (model/pipeline/answers.py)

`answer(item)` runs the three in one thread (the CLI, benches, tests). The same question with the
same history gets the same answer through every transport: the history is plain text turns, and
the earlier turns' objects are found again by resolving the earlier questions on this image.

Captions are resolved by `resolve_caption` below with the caption resolver of
model/pipeline/referring.py (issue 23), the one /ground's captions use: the category, colour,
relation to another object and to the camera or the image, over the grounded candidates.
"""

from __future__ import annotations

import dataclasses
import inspect
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from model.language.questions import ObjectRef, Question, parse_question
from model.language.referring import ReferringExpression, parse_caption
from model.language.vocabulary import find_nouns, same_category, words_of
from model.network.inputs import PreparedInput
from model.pipeline.answers import (
    UNANSWERABLE,
    Answer,
    Found,
    NotFound,
    Referent,
    compose,
    distance,
    not_found,
)
from model.pipeline.detector import (
    ANY_VEHICLE,
    VEHICLES,
    Detection,
    Detector,
    is_vehicle,
    prompt_least_score,
    refine_pairs,
    rides,
)
from model.pipeline.imagenet_kinds import INDOOR_CLASSES, kind_of, kinds
from model.pipeline.prediction import Box3DPrediction
from model.pipeline.processor import (
    GroundingInput,
    check_K,
    detected_read,
    image_ground,
    looks_closer_for,
    moved_to,
)
from model.pipeline.referring import (
    MAX_CANDIDATES,
    READ_KINDS_FOR,
    SAME_OBJECT_IOU,
    box_overlap,
    counted_side,
    detection_categories,
    kind_categories,
    lands_on_another,
    placed,
    resolve,
    standing_heights,
)
from model.pipeline.referring import Candidate as ReferringCandidate

if TYPE_CHECKING:
    from model.language.needs import NeedMatcher
    from model.pipeline.grounder import Grounder

# Open Images labels that name a road vehicle of any kind (the COCO detector names the kind).
_ANY_VEHICLE = ANY_VEHICLE
# Class-agnostic proposals for categories the detector does not know (`_Proposals`): its boxes
# down to this score, at most this many (a priori choices, not tuned).
PROPOSAL_SCORE = 0.05
MAX_PROPOSALS = 40


@dataclass(frozen=True)
class Candidate:
    """A detected object: its 2D detection, its project category, and (once grounded) its box."""

    detection: Detection
    category: str | None
    box: Box3DPrediction | None = None
    # a road vehicle's ImageNet kinds (model/pipeline/imagenet_kinds.py), when they were read
    kinds: dict[str, float] | None = None
    # a road vehicle's height (metres, log sd) standing on the image's ground, where measured
    # (`model.pipeline.referring.standing_heights`)
    height: tuple[float, float] | None = None

    @property
    def vehicle(self) -> bool:
        return is_vehicle(self.detection)

    @property
    def u(self) -> float:
        """Horizontal centre of the 2D box, image pixels."""
        return (self.detection.box[0] + self.detection.box[2]) / 2


@dataclass(frozen=True)
class Turn:
    """One question of the conversation, parsed, with the categories its objects name."""

    question: Question
    categories: tuple[str | None, ...]  # what its named objects may be (None: any object)


@dataclass(frozen=True, eq=False)
class Plan:
    """What `plan` found: the conversation's questions, the candidates to ground and their
    prepared box prompts (one per candidate, in order)."""

    turns: tuple[Turn, ...]  # the earlier questions, then this one
    candidates: tuple[Candidate, ...]
    inputs: tuple[PreparedInput, ...]
    image_size: tuple[int, int]  # (width, height)
    need_use: str | None = None  # for a need: what the chosen category is for
    need_category: str | None = None
    reason: str | None = None  # set when the question cannot be answered at all
    # The (H, W, 3) uint8 RGB image, where the objects an answer used are read again zoomed
    # once it is written (`SceneQA.read_again`); None: the candidates stand as read.
    image: np.ndarray | None = None

    @property
    def question(self) -> Question:
        return self.turns[-1].question


def caption_category(caption: str | None) -> str | None:
    """The category a caption names ("the second car from the left" → car); None for "object"
    or no caption (model/language/referring.py `parse_caption`)."""
    return None if caption is None else parse_caption(caption).category


def noun_as_said(caption: str | None) -> str:
    """The caption's noun phrase as the user said it ("any buses" → "buses")."""
    if caption is None:
        return "object"
    nouns = find_nouns(words_of(caption))
    return nouns[0].text if nouns else caption.removeprefix("the ").strip() or "object"


def is_category(candidate: Candidate, category: str | None) -> bool:
    """Whether a detected candidate can be an object of `category` (None: any object)."""
    if category is None:
        return True
    if candidate.category == category:
        return True
    if (
        candidate.detection.label in _ANY_VEHICLE
        and candidate.kinds is None
        and category in VEHICLES
    ):
        return True  # with no kinds read, the detector does not tell a car from a van or a bus
    return same_category(candidate.category, category)


def _looked_closer(
    detector: Any,
    image: np.ndarray,
    detections: list[Detection],
    wanted: set[str | None],
    least: float,
) -> list[Detection]:
    """`detections`, or the detector's close read of `image` where a named category the
    detector may find (`looks_closer_for`) has no candidate at `least` among them and the close
    read has one: a question's objects are looked for again as a caption's are."""

    def lacks(found: Sequence[Detection], category: str | None) -> bool:
        return not of_category(candidates_of([d for d in found if d.score >= least]), category)

    missing = [c for c in wanted if looks_closer_for(detector, c) and lacks(detections, c)]
    if not missing:
        return detections
    closer = detector.detect_closely([image])[0]
    return closer if any(not lacks(closer, c) for c in missing) else detections


def _used(answer: Answer, boxes: Sequence[Box3DPrediction]) -> list[int]:
    """The indices of the candidates' `boxes` that `answer` used (`Answer.used` holds them,
    relabelled), in order."""
    centres = {tuple(b.center) for b in answer.used}
    return [i for i, b in enumerate(boxes) if tuple(b.center) in centres]


def candidates_of(detections: Sequence[Detection]) -> list[Candidate]:
    """The detections as candidates; a person riding a detected bicycle (`rides`, the rule the
    COCO detector composes its cyclists by) is a cyclist."""
    riding = {id(person) for _, person in rides(detections)}
    return [Candidate(d, "cyclist" if id(d) in riding else d.category) for d in detections]


def with_kinds(
    candidates: Sequence[Candidate], vehicle_kinds: Sequence[dict[str, float]]
) -> list[Candidate]:
    """`candidates` with each road vehicle's ImageNet kinds (`vehicle_kinds`, one per vehicle,
    in order); a vehicle whose detector names no kind is of its most likely one."""
    read = iter(vehicle_kinds)
    out = []
    for c in candidates:
        if c.vehicle:
            scores = next(read)
            category = kind_of(scores) if c.detection.label in _ANY_VEHICLE else c.category
            c = dataclasses.replace(c, category=category, kinds=scores)
        out.append(c)
    return out


def resolve_caption(
    caption: str, candidates: Sequence[Candidate], image_width: float | None = None
) -> Candidate | None:
    """The grounded candidate a caption names (see the module docstring), or None."""
    return resolve_expression(parse_caption(caption), candidates, image_width)


def resolve_expression(
    expression: ReferringExpression,
    candidates: Sequence[Candidate],
    image_width: float | None = None,
) -> Candidate | None:
    """The grounded candidate a parsed caption names, resolved by the caption resolver
    (model/pipeline/referring.py `resolve`, as captions over /ground are): each candidate's
    categories are its detection's with its vehicle kind read (`kind_categories`), and where
    this module gave it another category than its detector's (a person riding a bicycle is a
    cyclist; the indoor finder's lamp), that one in place of the detector's."""
    grounded, read = as_referring(expression, candidates)
    if not grounded:
        return None
    resolved = resolve(expression, read, image_width)
    return None if resolved.index is None else grounded[resolved.index]


def as_referring(
    expression: ReferringExpression, candidates: Sequence[Candidate]
) -> tuple[list[Candidate], list[ReferringCandidate]]:
    """The grounded ones of `candidates` and each as the caption resolver reads it (its
    categories with its vehicle kind read for `expression`, `kind_categories`)."""
    grounded = [c for c in candidates if c.box is not None]
    read = _kind_categories(expression, grounded)
    return grounded, [
        ReferringCandidate(
            box_2d=c.detection.box,
            center=c.box.center,  # type: ignore[union-attr]
            size=c.box.size,  # type: ignore[union-attr]
            score=c.detection.score,
            categories=_own_category(c, categories),
        )
        for c, categories in zip(grounded, read, strict=True)
    ]


def counted(
    caption: str | None, members: Sequence[Candidate], grounded: Sequence[Candidate], width: float
) -> tuple[list[Candidate], str | None, str | None]:
    """Of a count's `members` (its category's candidates), those where its caption places them
    ("cars left of the van", "people on the left": `referring.placed`), the place in words for
    the answer, and the reason when the object they are placed by is not found."""
    if caption is None:
        return list(members), None, None
    expression = parse_caption(caption)
    side = counted_side(expression)
    if expression.anchor_relation in (None, "between") and side is None:
        return list(members), None, None
    everyone, read = as_referring(expression, grounded)
    index = {id(c): i for i, c in enumerate(everyone)}
    group = [index[id(c)] for c in members if id(c) in index]
    kept, reason = placed(expression, read, group, width)
    if reason is not None:
        return [], None, reason
    where = [f"on the {side}"] if side else []
    if expression.anchor is not None and expression.anchor_relation not in (None, "between"):
        where.append(f"{expression.anchor_relation.replace('_', ' ')} {expression.anchor.said()}")
    return [everyone[i] for i in kept], " and ".join(where), None


def _kind_categories(
    expression: ReferringExpression, candidates: Sequence[Candidate]
) -> list[frozenset[str]]:
    """`kind_categories` of the candidates' detections, with their kinds and heights."""
    kinds = tuple(c.kinds for c in candidates)
    return kind_categories(
        expression,
        [c.detection for c in candidates],
        kinds if any(k is not None for k in kinds) else (),
        tuple(c.height for c in candidates),
    )


def _own_category(candidate: Candidate, categories: frozenset[str]) -> frozenset[str]:
    """`categories` with this module's category for the candidate in place of its detector's,
    where they differ and it is no vehicle kind (those `kind_categories` has read)."""
    own = candidate.category
    if own is None or own == candidate.detection.category or own in VEHICLES:
        return categories
    return (categories - {candidate.detection.category}) | {own}


def of_category(candidates: Sequence[Candidate], category: str | None) -> list[Candidate]:
    """The candidates that may be of `category` (None: all) as the caption resolver reads them
    (`kind_categories`: a van is the vehicle read as one, else the likeliest, else a "truck",
    ...), in order."""
    if category is None:
        return list(candidates)
    expression = ReferringExpression(text=f"the {category}", category=category, noun=category)
    read = _kind_categories(expression, candidates)
    return [
        c
        for c, categories in zip(candidates, read, strict=True)
        if any(same_category(n, category) for n in _own_category(c, categories))
    ]


def may_be(
    candidates: Sequence[Candidate], category: str | None, read_kinds: bool
) -> list[Candidate]:
    """The candidates to ground for `category`: for a vehicle kind whose candidates' kinds are
    to be read (`read_kinds`), the MAX_CANDIDATES highest-scoring vehicles whose detection may
    be one (`detection_categories`: a van is detected as a car or a truck), as a caption's are
    (`keep_candidates`); else those `of_category` gives. In order."""
    if not read_kinds or category not in READ_KINDS_FOR:
        return of_category(candidates, category)
    vehicles = [
        c for c in candidates if c.vehicle and category in detection_categories(c.detection)
    ]
    if not vehicles:
        return of_category(candidates, category)
    likeliest = {id(c) for c in sorted(vehicles, key=lambda c: -c.detection.score)[:MAX_CANDIDATES]}
    return [c for c in candidates if id(c) in likeliest]


def one_vehicle_per_object(candidates: Sequence[Candidate]) -> list[Candidate]:
    """`candidates` less each road vehicle overlapping a higher-scoring one at SAME_OBJECT_IOU:
    one vehicle the detector called both "car" and "truck" (as a caption's candidates are kept,
    `keep_candidates`), in order."""
    kept: list[Candidate] = []
    for c in sorted(candidates, key=lambda c: -c.detection.score):
        if c.vehicle and any(
            k.vehicle and box_overlap(c.detection.box, k.detection.box) >= SAME_OBJECT_IOU
            for k in kept
        ):
            continue
        kept.append(c)
    keep = {id(c) for c in kept}
    return [c for c in candidates if id(c) in keep]


def _name(candidate: Candidate) -> str:
    return f"the {candidate.category or candidate.detection.label.lower()}"


class _Proposals:
    """Objects of the categories the detector does not know (a lamp, a projector, a switch),
    found by the grounder's indoor finder (model/pipeline/indoor_finder.py: class activation
    regions verified by the ImageNet classifier), with the detector's boxes at any class (its
    scores down to PROPOSAL_SCORE, the likeliest MAX_PROPOSALS) verified beside them; each
    category looked for once, on first use; its best verified box is taken. A detector that
    gives no low-score boxes (the COCO one) lends the detections the plan read instead."""

    def __init__(
        self,
        grounder: Grounder,
        detector: Detector,
        image: np.ndarray,
        seen: Sequence[Detection] = (),
    ) -> None:
        self.grounder, self.detector, self.image = grounder, detector, image
        self.seen = seen  # the image's detections already read, any class
        self._boxes: list[tuple[float, float, float, float]] | None = None
        self._found: dict[str, list[Detection]] = {}

    def best(self, category: str) -> list[Candidate]:
        finder = self.grounder.finder
        if finder is None or category not in getattr(finder, "classes", INDOOR_CLASSES):
            return []
        if self._boxes is None:
            low = "min_score" in inspect.signature(self.detector.detect).parameters
            found = self.detector.detect(self.image, min_score=PROPOSAL_SCORE) if low else []
            found = found or sorted(self.seen, key=lambda d: -d.score)
            self._boxes = [d.box for d in found[:MAX_PROPOSALS]]
        if category not in self._found:
            self._found[category] = finder.find(self.image, [category], self._boxes)
        return [Candidate(d, category) for d in self._found[category][:1]]


class SceneQA:
    """The structured answerer over one `Grounder` (its 2D detector and box-prompt pipeline)."""

    def __init__(self, grounder: Grounder, needs: NeedMatcher | None = None) -> None:
        if grounder.detector is None:
            raise ValueError("the structured answerer needs the grounder's 2D detector")
        self.grounder = grounder
        self._needs = needs

    @property
    def needs(self) -> NeedMatcher:
        if self._needs is None:
            from model.language.needs import NeedMatcher

            self._needs = NeedMatcher.load()
        return self._needs

    # ---- 1. plan (CPU) ----

    def plan(self, item: GroundingInput) -> Plan:
        """Parse the conversation, detect, prepare every candidate the conversation names."""
        turns = self.turns([q for q, _ in item.history] + [item.text])
        detector = self.grounder.detector
        assert detector is not None
        # Every object of a named category is a candidate, resolved by where it is, as a point
        # prompt says where: the point prompt's least score (chosen on synthetic scenes).
        least = prompt_least_score(detector, "point")
        wanted: set[str | None] = {c for t in turns for c in t.categories}
        detections = _looked_closer(
            detector, item.image, detector.detect(item.image), wanted, least
        )
        found = [d for d in detections if d.score >= least]
        is_need = turns[-1].question.kind == "need"
        region = self.grounder.region
        read_kinds = region is not None and bool(wanted & {None, *VEHICLES} or is_need)
        candidates = candidates_of(found)
        height, width = item.image.shape[:2]
        need_use = need_category = reason = None
        indoor = _Proposals(self.grounder, detector, item.image, found)
        for category in sorted(c for c in wanted if c is not None):
            if not of_category(candidates, category):
                candidates += indoor.best(category)
        if is_need:
            matches = self.needs.match(item.text)
            for match in matches:
                if not of_category(candidates, match.category):
                    candidates += indoor.best(match.category)
                if of_category(candidates, match.category):
                    need_category, need_use = match.category, match.use
                    wanted.add(match.category)
                    break
            else:
                reason = not_found(matches[0].category) if matches else UNANSWERABLE
        # Each candidate stands as the whole image's read found it, as a caption's does: the
        # objects the answer uses are read again zoomed once it is written (`read_again`).
        # Each candidate read as the category the conversation names it by ("the van" detected
        # as a car is read with the van's size), as a caption's candidates are (`plan_caption`).
        # A vehicle kind's candidates are the vehicles that may be one (`may_be`), as a
        # caption's are (`keep_candidates`), their kinds read on those boxes, as a caption's
        # are: which of them is "the van" is decided on those (`finish`).
        named: dict[int, str | None] = {}
        for w in sorted(wanted, key=lambda w: (w is None, w or "")):
            for c in may_be(candidates, w, read_kinds):
                named.setdefault(id(c), w)
        kept = one_vehicle_per_object([c for c in candidates if id(c) in named])
        keep = list(kept)
        if read_kinds and region is not None:
            vehicles = [c.detection.box for c in keep if c.vehicle]
            keep = with_kinds(keep, kinds(region.backbone, item.image, vehicles))
        texts = [
            named[id(k)] or c.category or c.detection.label.lower()
            for k, c in zip(kept, keep, strict=True)
        ]
        # Each candidate read as a caption's is (`detected_read`), on the ground its image's
        # detections give, as a caption's candidates stand on it (`image_ground`).
        scene = GroundingInput(image=item.image, K=item.K, text="", ground_plane=item.ground_plane)
        plane = None if item.ground_plane is None else np.asarray(item.ground_plane, np.float64)
        estimate = image_ground(detections, check_K(item.K), height, plane, detector)
        grounder = self.grounder
        inputs = tuple(
            detected_read(
                scene, c.detection.box, text, grounder.config, grounder.tokenizer, estimate
            )
            for c, text in zip(keep, texts, strict=True)
        )
        heights = standing_heights([c.detection for c in keep], inputs)
        keep = [dataclasses.replace(c, height=h) for c, h in zip(keep, heights, strict=True)]
        return Plan(
            turns=tuple(turns),
            candidates=tuple(keep),
            inputs=inputs,
            image_size=(width, height),
            need_use=need_use,
            need_category=need_category,
            reason=reason,
            image=item.image,
        )

    @staticmethod
    def turns(questions: Sequence[str]) -> list[Turn]:
        """Each question parsed with the one before it (for ellipses), with its categories;
        a pronoun's category is the one its antecedent names."""
        out: list[Turn] = []
        previous: Question | None = None
        for text in questions:
            try:
                question = parse_question(text, previous)
            except ValueError:
                continue
            categories = tuple(
                caption_category(o.caption) for o in question.objects if o.caption is not None
            )
            out.append(Turn(question, categories))
            if question.kind != "need":
                previous = question
        if not out:
            raise ValueError("the question is empty")
        return out

    # ---- 3. finish (CPU) ----

    def finish(self, plan: Plan, boxes: Sequence[Box3DPrediction]) -> Answer:
        """The answer from the candidates' 3D boxes (one per `plan.inputs`, in order)."""
        if len(boxes) != len(plan.candidates):
            raise ValueError(f"{len(boxes)} boxes for {len(plan.candidates)} candidates")
        grounded = [
            dataclasses.replace(c, box=dataclasses.replace(b, label=c.category or b.label))
            for c, b in zip(plan.candidates, boxes, strict=True)
        ]
        if plan.reason is not None:
            return Answer(plan.reason)
        focus: list[Candidate] = []  # the last turn's objects, for "it" / "the other one"
        for turn in plan.turns[:-1]:
            focus = self._focus(turn, plan, grounded, focus)
        question = plan.question
        if question.kind == "need":  # the need's category, resolved as "the <category>" is
            chosen = resolve_caption(f"the {plan.need_category}", grounded, plan.image_size[0])
            if chosen is None:
                return Answer(not_found(plan.need_category or "object"))
            # named as the need's category: the van it was resolved as, though detected as a truck
            found = Found(_name(chosen), chosen.box, plan.need_category)  # type: ignore[arg-type]
            return compose(question, [found], use=plan.need_use)
        if question.kind in ("count", "exists"):
            (ref,) = question.objects
            category = caption_category(ref.caption)
            if ref.caption is None and focus:
                category = focus[0].category
            members, where, reason = counted(
                ref.caption, of_category(grounded, category), grounded, plan.image_size[0]
            )
            if reason is not None:
                return Answer(f"I cannot count them: {reason}.")
            group = [c.box for c in members if c.box is not None]
            return compose(question, [], group=group, noun=noun_as_said(ref.caption), where=where)
        referents: list[Referent] = []
        for ref in question.objects:
            chosen = self._resolve(ref, grounded, focus, plan.image_size[0])
            if chosen is None or chosen.box is None:
                referents.append(self._missing(ref, focus))
                continue
            name = ref.caption if ref.caption and ref.pronoun is None else _name(chosen)
            if question.kind == "open":
                name = ref.caption or "the object"
            referents.append(Found(name, chosen.box, chosen.category))
        return compose(question, referents)

    def _focus(
        self,
        turn: Turn,
        plan: Plan,
        grounded: Sequence[Candidate],
        focus: list[Candidate],
    ) -> list[Candidate]:
        """The objects an earlier turn was about (nearest first for a count), which "it" and
        "the other one" of the next turn refer to; the focus before it when it named none."""
        q = turn.question
        if q.kind == "need":
            return focus
        if q.kind in ("count", "exists"):
            category = turn.categories[0] if turn.categories else None
            group = of_category(grounded, category)
            return sorted(group, key=lambda c: distance(c.box)) or focus  # type: ignore[arg-type]
        resolved = [self._resolve(o, grounded, focus, plan.image_size[0]) for o in q.objects]
        kept = [r for r in resolved if r is not None]
        return kept if len(kept) == len(resolved) and kept else focus

    def _resolve(
        self,
        ref: ObjectRef,
        grounded: Sequence[Candidate],
        focus: Sequence[Candidate],
        image_width: float | None = None,
    ) -> Candidate | None:
        if ref.pronoun is None:
            assert ref.caption is not None
            return resolve_caption(ref.caption, grounded, image_width)
        if not focus:
            return None
        anchor = focus[0]
        if ref.pronoun == "other":
            if len(focus) > 1:
                return focus[1]
            others = [c for c in grounded if c is not anchor and is_category(c, anchor.category)]
            return min(others, key=lambda c: distance(c.box), default=None)  # type: ignore[arg-type]
        if ref.relation is None:
            return anchor
        category = caption_category(ref.caption) if ref.caption else anchor.category
        pool = [c for c in grounded if c is not anchor and is_category(c, category)]
        assert anchor.box is not None
        a = np.asarray(anchor.box.center)
        side = {
            "behind": lambda c: c.box.center[2] > a[2],
            "in_front": lambda c: c.box.center[2] < a[2],
            "left_of": lambda c: c.box.center[0] < a[0],
            "right_of": lambda c: c.box.center[0] > a[0],
            "next_to": lambda c: True,
        }[ref.relation]
        pool = [c for c in pool if c.box is not None and side(c)]
        return min(
            pool, key=lambda c: float(np.linalg.norm(np.subtract(c.box.center, a))), default=None
        )  # type: ignore[union-attr]

    @staticmethod
    def _missing(ref: ObjectRef, focus: Sequence[Candidate]) -> NotFound:
        if ref.pronoun is not None and not focus:
            return NotFound(
                "it", "I do not know which object you mean: ask about an object by name first."
            )
        if ref.pronoun == "other":
            return NotFound("the other one", "I could not find another one in the image.")
        if ref.relation is not None:
            where = ref.relation.replace("_", " ")
            where = {"in front": "in front of", "left of": "left of", "right of": "right of"}.get(
                where, where
            )
            return NotFound("that one", f"I could not find anything {where} it in the image.")
        return NotFound(ref.caption or "it", not_found(noun_as_said(ref.caption)))

    # ---- 4. the used objects read again (the detector, then the batcher) ----

    def read_again(
        self, plan: Plan, answer: Answer, boxes: Sequence[Box3DPrediction]
    ) -> dict[int, PreparedInput]:
        """The candidates `answer` is about (its `used` boxes among `boxes`, one per
        candidate), each read again zoomed (`refine_pairs`, all in one detector call), as a
        caption's chosen candidate is (`Grounder._choose`): candidate index → its input moved
        onto the zoomed box (`processor.moved_to`: the network's inputs as they were), where
        the zoomed read moved it and did not land on another candidate
        (`lands_on_another`). Counts and existence keep their boxes as read."""
        detector = self.grounder.detector
        kept_as_read = plan.question.kind in ("count", "exists")
        if plan.image is None or detector is None or not answer.used or kept_as_read:
            return {}
        used = _used(answer, boxes)
        found = [plan.candidates[i].detection for i in used]
        zoomed = refine_pairs(detector, [(plan.image, d) for d in found])
        everyone = [c.detection for c in plan.candidates]
        return {
            i: moved_to(plan.inputs[i], plan.image, d.box)
            for i, old, d in zip(used, found, zoomed, strict=True)
            if d.box != old.box and not lands_on_another(d, old, everyone)
        }

    def settle(
        self,
        plan: Plan,
        answer: Answer,
        boxes: Sequence[Box3DPrediction],
        again: dict[int, PreparedInput],
        regrounded: Sequence[Box3DPrediction],
    ) -> Answer:
        """The answer written again on the used candidates' boxes read again (`read_again`,
        grounded as `regrounded`, in order), their detections on the zoomed boxes. The choice
        is not revisited: where those boxes would make it about other objects, the first
        answer stands."""
        if not again:
            return answer
        if len(regrounded) != len(again):
            raise ValueError(f"{len(regrounded)} boxes for {len(again)} inputs read again")
        moved = list(boxes)
        candidates = list(plan.candidates)
        for i, box in zip(again, regrounded, strict=True):
            moved[i] = box
            zoomed = again[i].box_2d
            assert zoomed is not None
            detection = dataclasses.replace(candidates[i].detection, box=zoomed)
            candidates[i] = dataclasses.replace(candidates[i], detection=detection)
        settled = self.finish(dataclasses.replace(plan, candidates=tuple(candidates)), moved)
        return settled if _used(settled, moved) == _used(answer, boxes) else answer

    # ---- all four ----

    def answer(self, item: GroundingInput) -> Answer:
        """`plan`, the grounder's batched box prompts, `finish`, the used objects read again
        (`read_again`, `settle`), in this thread."""
        plan = self.plan(item)
        boxes = self.grounder.ground(list(plan.inputs)) if plan.inputs else []
        answer = self.finish(plan, boxes)
        again = self.read_again(plan, answer, boxes)
        regrounded = self.grounder.ground(list(again.values())) if again else []
        return self.settle(plan, answer, boxes, again, regrounded)
