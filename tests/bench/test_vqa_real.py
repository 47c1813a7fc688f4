"""bench/vqa_real.py: the answers' numbers and yes / no read back, and questions in our words."""

from __future__ import annotations

import pytest

from bench.vqa_real import OWN_TEMPLATES, first_metres, first_yes_no, own_wording
from model.language.questions import parse_question

CANONICAL = {
    "distance": "How far away is the second car from the left?",
    "height": "How tall is the nearest pedestrian?",
    "closer": "Is the leftmost car closer to the camera than the farthest car?",
    "left": "Is the rightmost car to the left of the nearest pedestrian?",
}
KIND = {"distance": "distance", "height": "height", "closer": "closer", "left": "left_of"}


@pytest.mark.parametrize("kind", sorted(CANONICAL))
def test_own_wording_asks_the_same_kind_about_the_same_objects(kind: str) -> None:
    """Over many frames every template of the kind is used, each parses to the kind, and its
    objects read as the canonical question's (same category, relation and ordinal)."""
    from model.language.referring import parse_caption

    canonical = parse_question(CANONICAL[kind])
    said = {
        own_wording({"image": f"frame_{i}.png", "kind": kind, "canonical": CANONICAL[kind]})
        for i in range(40)
    }
    assert len(said) >= len(OWN_TEMPLATES[kind])  # every template, some nouns said otherwise
    for text in said:
        q = parse_question(text)
        assert q.kind == KIND[kind], text
        for mine, theirs in zip(q.objects, canonical.objects, strict=True):
            a, b = parse_caption(mine.caption), parse_caption(theirs.caption)
            assert (a.category, a.relation, a.ordinal) == (b.category, b.relation, b.ordinal), text


def test_answers_are_read_for_their_number_or_yes_no() -> None:
    assert first_metres("The car is about 13.9 m away.") == pytest.approx(13.9)
    assert first_metres("It is 150 cm tall.") == pytest.approx(1.5)
    assert first_metres("I could not find a lamp.") is None
    assert first_yes_no("No, the van is not closer than the car.") == "no"
    assert first_yes_no("The car is closer than the van.") is None
