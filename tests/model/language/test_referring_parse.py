"""Captions → referring expressions (model/language/referring.py), on wordings that are not
real_dev's templates ("the nearest car", "the second car from the left")."""

from __future__ import annotations

import json

import pytest

from model.language.referring import (
    ANCHOR_RELATIONS,
    RELATIONS,
    ReferringExpression,
    parse_caption,
)
from model.language.vocabulary import category_of
from tests.shared_data import shared_data_dir

# caption → (category, relation, ordinal)
PARAPHRASES: dict[str, tuple[str | None, str | None, int]] = {
    # depth
    "the car closest to the camera": ("car", "nearest", 1),
    "the car that is closest to us": ("car", "nearest", 1),
    "the closest automobile to the viewer": ("car", "nearest", 1),
    "the car in front": ("car", "nearest", 1),
    "the car right in front of us": ("car", "nearest", 1),
    "the sedan in the foreground": ("car", "nearest", 1),
    "the vehicle nearest to me": ("car", "nearest", 1),
    "the bus ahead": ("bus", "nearest", 1),
    "the car furthest away": ("car", "farthest", 1),
    "the most distant lorry": ("truck", "farthest", 1),
    "the SUV in the distance": ("car", "farthest", 1),
    "the hatchback far away from the camera": ("car", "farthest", 1),
    "the person in the background": ("pedestrian", "farthest", 1),
    "which car is farthest from us": ("car", "farthest", 1),
    "the person walking furthest away": ("pedestrian", "farthest", 1),
    "the second closest person": ("pedestrian", "nearest", 2),
    "the 3rd nearest automobile": ("car", "nearest", 3),
    # sides
    "the car on the far left": ("car", "left", 1),
    "the car furthest to the left": ("car", "left", 1),
    "the left-most car": ("car", "left", 1),
    "the car at the very left of the picture": ("car", "left", 1),
    "the car on the right-hand side": ("car", "right", 1),
    "the right car": ("car", "right", 1),
    "the kid furthest to the right": ("pedestrian", "right", 1),
    "the person standing on the far right": ("pedestrian", "right", 1),
    "the car parked on the right side of the road": ("car", "right", 1),
    "the 2nd car from left": ("car", "left", 2),
    "the third one from the right": (None, "right", 3),
    "the car second from the right": ("car", "right", 2),
    "the pedestrian second from the left": ("pedestrian", "left", 2),
    "counting from the left, the third car": ("car", "left", 3),
    "from the right, the second car": ("car", "right", 2),
    "the fourth car counting from the left": ("car", "left", 4),
    "the car, 3rd from the right": ("car", "right", 3),
    "the second leftmost pedestrian": ("pedestrian", "left", 2),
    "the first woman on the right": ("pedestrian", "right", 1),
    # middle, size, image rows
    "the car in the middle": ("car", "middle", 1),
    "the central car": ("car", "middle", 1),
    "the biggest truck": ("truck", "largest", 1),
    "the smallest lamp": ("lamp", "smallest", 1),
    "the tiny box": ("box", "smallest", 1),
    "the tallest man": ("pedestrian", "tallest", 1),
    "the top shelf": ("shelves", "top", 1),
    "the lowest book": ("book", "bottom", 1),
    # nouns
    "a guy on a bike": ("cyclist", None, 1),
    "the bike rider on the left": ("cyclist", "left", 1),
    "a person riding a bicycle": ("cyclist", None, 1),
    "the nightstand closest to the camera": ("night stand", "nearest", 1),
    "the bookcase on the right": ("bookshelf", "right", 1),
    "cars on the left": ("car", "left", 1),
    "car": ("car", None, 1),
    "the one furthest away": (None, "farthest", 1),
    "the orange on the table": ("orange", None, 1),
    "the taxicab on the left": ("car", "left", 1),  # by the encoder
    # counted from the end: the other side when said "from" a side, that side when "on" it
    "the second-to-last car from the left": ("car", "right", 2),
    "the penultimate car on the right": ("car", "right", 2),
    "the next-to-last pedestrian on the left": ("pedestrian", "left", 2),
    "the last car from the right": ("car", "left", 1),
    # a driver's words for depth, and "between" for the middle
    "the car ahead of us": ("car", "nearest", 1),
    "the lead vehicle": ("car", "nearest", 1),
    "the front car": ("car", "nearest", 1),
    "the rear car": ("car", "farthest", 1),
    "the pedestrian in the back": ("pedestrian", "farthest", 1),
    "the car between the other two": ("car", "middle", 1),
    # depth said as a distance, counts in words and reading orders, a queue's first and last
    "the car at the greatest distance": ("car", "farthest", 1),
    "the car at the shortest distance": ("car", "nearest", 1),
    "the vehicle closest to the ego vehicle": ("car", "nearest", 1),
    "the car two from the left": ("car", "left", 2),
    "reading left to right, the third person": ("pedestrian", "left", 3),
    "from right to left, the second car": ("car", "right", 2),
    "the first car": ("car", "nearest", 1),
    "the second pedestrian": ("pedestrian", "nearest", 2),
    "the last car": ("car", "farthest", 1),
    "the second to last car": ("car", "farthest", 2),
    # nuScenes' road users in everyday words
    "the excavator": ("construction vehicle", None, 1),
    "the nearest digger": ("construction vehicle", "nearest", 1),
    "the man riding a scooter": ("motorcycle", None, 1),
    "the motorcyclist on the left": ("motorcycle", "left", 1),
}


@pytest.mark.parametrize(("caption", "expected"), PARAPHRASES.items())
def test_paraphrases(caption: str, expected: tuple[str | None, str | None, int]) -> None:
    e = parse_caption(caption)
    assert (e.category, e.relation, e.ordinal) == expected
    assert e.relation is None or e.relation in RELATIONS


# caption → (category, colour)
COLOURED = {
    "the orange car": ("car", "orange"),
    "the light blue car": ("car", "blue"),
    "the silver car on the right": ("car", "grey"),
    "a dark red sedan": ("car", "red"),
    "the grey-coloured van": ("van", "grey"),
    "the navy SUV": ("car", "blue"),
    "the white one": (None, "white"),
}


@pytest.mark.parametrize(("caption", "expected"), COLOURED.items())
def test_colours(caption: str, expected: tuple[str | None, str]) -> None:
    e = parse_caption(caption)
    assert (e.category, e.colour) == expected


# caption → (category, anchor relation, anchor category, anchor relation, anchor ordinal)
ANCHORED = {
    "the white van right of the lorry": ("van", "right_of", "truck", None, 1),
    "the red car to the left of the bus": ("car", "left_of", "bus", None, 1),
    "the man next to the red car": ("pedestrian", "next_to", "car", None, 1),
    "the person behind the truck": ("pedestrian", "behind", "truck", None, 1),
    "the car in front of the bus": ("car", "in_front_of", "bus", None, 1),
    "the woman with the dog": ("pedestrian", "next_to", "dog", None, 1),
    "the lamp beside the bed": ("lamp", "next_to", "bed", None, 1),
    "the car closest to the bus": ("car", "next_to", "bus", None, 1),
    "the car right next to the van": ("car", "next_to", "van", None, 1),
    "the car just behind the van": ("car", "behind", "van", None, 1),
    "the car nearer to the camera than the van": ("car", "in_front_of", "van", None, 1),
    "the lamp above the night table": ("lamp", "above", "night stand", None, 1),
    "the car to the left of the second truck from the right": (
        "car",
        "left_of",
        "truck",
        "right",
        2,
    ),
}


@pytest.mark.parametrize(("caption", "expected"), ANCHORED.items())
def test_relations_to_another_object(caption: str, expected: tuple) -> None:  # type: ignore[type-arg]
    e = parse_caption(caption)
    assert e.anchor is not None and e.anchor_relation in ANCHOR_RELATIONS
    got = (e.category, e.anchor_relation, e.anchor.category, e.anchor.relation, e.anchor.ordinal)
    assert got == expected
    assert e.relation is None  # "right next to": no side relation


def test_the_camera_is_no_anchor() -> None:
    for caption in ("the car nearest to the camera", "the person in front of us"):
        e = parse_caption(caption)
        assert e.anchor is None and e.relation == "nearest", caption
    assert parse_caption("the car farthest from the camera").relation == "farthest"


def test_real_dev_captions_parse_to_their_relation() -> None:
    path = shared_data_dir() / "real_dev" / "referring.json"
    if not path.is_file():
        pytest.skip(f"{path} not found")
    superlative = {"nearest": "nearest", "farthest": "farthest", "leftmost": "left"}
    superlative["rightmost"] = "right"
    for caption in json.loads(path.read_text())["captions"]:
        text = caption["canonical"]
        e = parse_caption(text)
        assert e.category == category_of(caption["category"]), caption
        words = text.split()
        if words[1] in superlative:  # "the nearest car"
            assert (e.relation, e.ordinal) == (superlative[words[1]], 1), caption
        elif words[1] == "second":  # "the second car from the left"
            assert (e.relation, e.ordinal) == (words[-1], 2), caption
        else:  # "the night stand"
            assert e.relation is None, caption


def test_describe_says_the_relation_in_words() -> None:
    assert parse_caption("the second car from the left").describe() == "2nd from the left"
    assert parse_caption("the leftmost car").describe() == "leftmost"
    assert parse_caption("the car").describe() == "the only one named"
    assert parse_caption("the red car behind the bus").describe() == "red, behind the bus"


def test_text_with_no_object_or_bad_input() -> None:
    assert parse_caption("") == ReferringExpression(text="", category=None)
    assert parse_caption("!!! ???").category is None
    assert parse_caption("friendship").category is None
    assert parse_caption("x" * 5000).category is None  # long junk: no crash
    with pytest.raises(TypeError, match="must be a str"):
        parse_caption(None)  # type: ignore[arg-type]


# Wordings of each real_dev relation that its templates never use, over nouns other than the
# dataset's category names: every pair must parse to the same (relation, ordinal).
TEMPLATES: dict[tuple[str, int], tuple[str, ...]] = {
    ("nearest", 1): (
        "the {} closest to the camera",
        "the {} nearest to us",
        "which {} is closest?",
        "the {} in the foreground",
        "the {} right in front of the camera",
        "the closest {}",
    ),
    ("farthest", 1): (
        "the {} furthest away",
        "the most distant {}",
        "the {} farthest from the camera",
        "the {} way in the background",
        "the {} that is furthest from us",
    ),
    ("left", 1): (
        "the {} on the far left",
        "the {} furthest to the left",
        "the left-most {}",
        "the {} at the very left",
        "the {} on the left-hand side",
    ),
    ("right", 1): (
        "the {} on the far right",
        "the {} furthest to the right",
        "the right-most {}",
        "the {} at the right edge of the picture",
    ),
    ("left", 2): (
        "the 2nd {} from the left",
        "the {} second from left",
        "counting from the left, the second {}",
        "the second leftmost {}",
    ),
    ("right", 3): (
        "the 3rd {} from the right",
        "the {} third from the right",
        "starting from the right, the third {}",
    ),
}
NOUNS = {"automobile": "car", "lorry": "truck", "woman": "pedestrian", "minivan": "van"}
NOUNS |= {"bike rider": "cyclist", "bedside table": "night stand", "couch": "sofa"}


@pytest.mark.parametrize(("relation", "templates"), TEMPLATES.items())
def test_relation_wordings_over_other_nouns(relation: tuple[str, int], templates: tuple) -> None:  # type: ignore[type-arg]
    for template in templates:
        for noun, category in NOUNS.items():
            e = parse_caption(template.format(noun))
            assert (e.category, e.relation, e.ordinal) == (category, *relation), template.format(
                noun
            )
            assert e.anchor is None


@pytest.mark.parametrize(
    ("caption", "relation", "ordinal", "side"),
    [
        ("the nearest car on the left", "nearest", 1, "left"),
        ("the second nearest car on the right", "nearest", 2, "right"),
        ("the farthest pedestrian on the right side", "farthest", 1, "right"),
        ("the second car on the left", "left", 2, None),  # a side alone stays the side
        ("the car on the left", "left", 1, None),
        ("the nearest car", "nearest", 1, None),
        ("car number two from the left", "left", 2, None),
        ("the car closest to the right edge", "right", 1, None),  # an edge is a side
    ],
)
def test_a_side_beside_a_depth_relation(
    caption: str, relation: str, ordinal: int, side: str | None
) -> None:
    e = parse_caption(caption)
    assert (e.category, e.relation, e.ordinal, e.side) == (
        "car" if "car" in caption else "pedestrian",
        relation,
        ordinal,
        side,
    )


def test_between_two_objects_names_both() -> None:
    e = parse_caption("the car in between the white van and the bus")
    assert (e.category, e.anchor_relation) == ("car", "between")
    assert e.anchor is not None and e.anchor2 is not None
    assert (e.anchor.category, e.anchor.colour, e.anchor2.category) == ("van", "white", "bus")
    assert [x.category for x in e.expressions()] == ["car", "van", "bus"]
    assert e.describe() == "between the white van and the bus"  # the objects as said
    assert parse_caption("the car left of the nearest van").describe() == "left of the nearest van"
    assert parse_caption("the car left of the van").describe() == "left of the van"
    # "between the others" names no two objects: the middle, as before
    assert parse_caption("the car between the other two").relation == "middle"
