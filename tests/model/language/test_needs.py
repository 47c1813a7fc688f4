"""Needs to categories (model/language/needs.py) on our own need phrasings, not real_dev's."""

from __future__ import annotations

import numpy as np
import pytest

from model.geometry.size_priors import ALL_PRIORS
from model.language.needs import MIN_SIMILARITY, USES, NeedMatcher

STREET = ("car", "van", "truck", "bus", "pedestrian", "cyclist", "bicycle", "traffic cone")
BEDROOM = ("bed", "night stand", "lamp", "ottoman", "mirror", "chair", "sofa", "switch", "books")
OFFICE = ("desk", "chair", "projector", "monitor", "laptop", "bookshelf", "switch", "bin", "cup")
KITCHEN = ("table", "chair", "oven", "refrigerator", "microwave", "sink", "cup", "box")


@pytest.fixture(scope="module")
def matcher() -> NeedMatcher:
    return NeedMatcher.load()


@pytest.mark.parametrize(
    ("question", "present", "category"),
    [
        ("It's getting dark and I want to finish my novel, what do I turn on?", BEDROOM, "lamp"),
        ("Where can I take a nap?", BEDROOM, "bed"),
        ("My legs ache, where do I put my feet up while sitting?", BEDROOM, "ottoman"),
        ("Where should I leave my glasses before sleeping?", BEDROOM, "night stand"),
        ("I need to present my slides to the team. What can I use?", OFFICE, "projector"),
        ("The room is pitch black, how do I get the ceiling light on?", OFFICE, "switch"),
        ("I'm thirsty, what could I drink my coffee from?", OFFICE, "cup"),
        ("Where do I throw away this wrapper?", OFFICE, "bin"),
        ("Which vehicle would haul a shipping container?", STREET, "truck"),
        ("We are moving flat tomorrow, what would carry the sofa and the boxes?", STREET, "van"),
        ("Which vehicle could take fifty tourists on a tour?", STREET, "bus"),
        ("Who is pedalling along the street?", STREET, "cyclist"),
        ("Which vehicle would fit eight people and their luggage?", STREET, "van"),
        ("Who might be crossing the road?", STREET, "pedestrian"),
        ("Where can I sit at the dinner table?", KITCHEN, "chair"),
        ("Where can I keep my milk cold?", KITCHEN, "refrigerator"),
        ("I want to heat up my leftovers quickly.", KITCHEN, "microwave"),
        ("I'd like to put my feet up.", (*BEDROOM, "shoe"), "ottoman"),
        ("What could deliver a pallet of bricks?", (*STREET, "box"), "truck"),
        ("The room is dark; what should I flip?", (*OFFICE, "lamp"), "switch"),
        ("What could transport a lot of goods?", (*STREET, "box"), "truck"),
        ("Is anyone cycling?", (*STREET, "bicycle"), "cyclist"),
    ],
)
def test_a_need_finds_the_object_that_meets_it(
    matcher: NeedMatcher, question: str, present: tuple[str, ...], category: str
) -> None:
    chosen = matcher.choose(question, present)
    assert chosen is not None and chosen.category == category, matcher.scores(question)[:3]
    assert chosen.similarity >= MIN_SIMILARITY


@pytest.mark.parametrize(
    "question",
    [
        "What colour is the sky?",
        "Tell me a joke.",
        "Who won the election?",
        "thanks!",
        "Can you write me a poem?",
        "What is two plus two?",
    ],
)
def test_a_question_with_no_need_matches_nothing(matcher: NeedMatcher, question: str) -> None:
    assert matcher.match(question) == []


def test_a_need_with_no_such_object_in_the_image_chooses_nothing(matcher: NeedMatcher) -> None:
    assert matcher.choose("Where can I take a nap?", STREET) is None


def test_every_size_category_has_uses_and_every_use_category_is_known() -> None:
    assert set(USES) >= set(ALL_PRIORS) - {
        "person sitting",
        "stationery",
        "pillar",
        "counter",
        "cereal box",
        "picture",
        "shelves",
    }
    assert set(USES) <= set(ALL_PRIORS)


class _Fake:
    """A bag-of-letters encoder: enough to check the matching arithmetic."""

    def encode(self, texts: list[str]) -> np.ndarray:
        rows = np.array([[t.count(c) for c in "abcdefghijklmnopqrstuvwxyz"] for t in texts], float)
        return rows / np.maximum(np.linalg.norm(rows, axis=1, keepdims=True), 1e-9)


def test_scores_rank_every_category_once_by_its_best_sentence() -> None:
    m = NeedMatcher(_Fake(), {"zz": ("zzz", "abc"), "aa": ("aaa",)}, min_similarity=0.5)
    ranked = m.scores("zzzz")
    assert [r.category for r in ranked] == ["zz", "aa"]
    assert ranked[0].use == "zzz" and ranked[0].similarity == pytest.approx(1.0)
    assert m.match("zzzz") == ranked[:1]
    assert m.scores("   ") == [] and m.choose("   ", ["zz"]) is None


def test_a_question_asking_who_is_answered_with_a_person(matcher: NeedMatcher) -> None:
    """ "Who is riding a bicycle?" names the bicycle but asks for its rider; a need with no
    "who" may still be met by the bicycle itself."""
    chosen = matcher.choose("Who here is riding a bicycle?", STREET)
    assert chosen is not None and chosen.category == "cyclist"
    chosen = matcher.choose("So, who is walking along the road?", STREET)
    assert chosen is not None and chosen.category == "pedestrian"
    assert all(m.category in ("pedestrian", "cyclist") for m in matcher.match("Who is here?"))
    chosen = matcher.choose("Where can I park my bicycle?", ("bicycle", "bench", "cyclist"))
    assert chosen is not None and chosen.category != "cyclist"
