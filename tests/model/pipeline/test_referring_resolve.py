"""Resolving a caption among grounded candidates in 3D (model/pipeline/referring.py)."""

from __future__ import annotations

import numpy as np
import pytest

from model.language.colour import ColourReading, to_lab
from model.language.referring import parse_caption
from model.pipeline.referring import Candidate, Resolution, resolve


def car(
    u: float, z: float, x: float | None = None, *, score: float = 0.8, size=(3.9, 1.5, 1.6), v=200.0
) -> Candidate:  # type: ignore[no-untyped-def]
    """A car whose 2D box is centred at column u, row v, its 3D centre at depth z."""
    x = (u - 600.0) * z / 720.0 if x is None else x
    return Candidate(
        box_2d=(u - 30, v - 20, u + 30, v + 20),
        center=(x, 1.0, z),
        size=size,
        score=score,
        categories=frozenset({"car"}),
    )


def painted(c: Candidate, rgb: tuple[int, int, int], name: str) -> Candidate:
    lab = tuple(float(v) for v in to_lab(np.array(rgb, dtype=np.uint8)))
    return Candidate(c.box_2d, c.center, c.size, c.score, c.categories, ColourReading(name, lab, 1))


def person(u: float, z: float) -> Candidate:
    return Candidate(
        box_2d=(u - 10, 150, u + 10, 250),
        center=((u - 600.0) * z / 720.0, 0.9, z),
        size=(0.9, 1.7, 0.7),
        score=0.7,
        categories=frozenset({"pedestrian"}),
    )


# A street: four cars left to right, at depths 20, 8, 30, 14 m; a bus; a pedestrian.
STREET = [
    car(100, 20.0),
    car(400, 8.0, score=0.9),
    car(700, 30.0),
    car(1000, 14.0, size=(4.8, 1.9, 1.9)),
    Candidate((820, 120, 960, 260), (6.0, 0.0, 25.0), (11.0, 3.4, 2.9), 0.6, frozenset({"bus"})),
    person(950, 12.0),
]


def chosen(caption: str, candidates=STREET) -> int | None:  # type: ignore[no-untyped-def]
    return resolve(parse_caption(caption), candidates).index


@pytest.mark.parametrize(
    ("caption", "index"),
    [
        ("the nearest car", 1),
        ("the car closest to the camera", 1),
        ("the car furthest away", 2),
        ("the second closest car", 3),
        ("the leftmost car", 0),
        ("the car on the far right", 3),
        ("the second car from the left", 1),
        ("the third car from the right", 1),
        ("the third one from the right", 4),  # no category: the 3rd of all, the bus
        ("the biggest car", 3),
        ("the bus", 4),
        ("the person", 5),
        ("the car left of the bus", 2),  # left of the bus (u 890) and nearest it in 3D
        ("the car right of the bus", 3),
        ("the car behind the person", 3),  # of those behind it, the nearest to the person
        ("the car in front of the bus", 3),
        ("the car next to the pedestrian", 3),
        ("the leftmost car behind the person", 0),
    ],
)
def test_relations_choose_the_object(caption: str, index: int) -> None:
    assert chosen(caption) == index


def test_the_explanation_says_how() -> None:
    r = resolve(parse_caption("the second car from the left"), STREET)
    assert r == Resolution(1, "car", "2nd from the left", 4)
    assert r.as_dict() == {"category": "car", "relation": "2nd from the left", "n_candidates": 4}


def test_middle_is_the_median_column() -> None:
    three = [car(100, 10), car(500, 30), car(900, 12)]
    assert chosen("the car in the middle", three) == 1


def test_vehicle_detections_may_be_any_road_vehicle() -> None:
    van = Candidate((0, 0, 50, 50), (0, 0, 10), None, 0.6, frozenset({"car", "van", "truck"}))
    assert chosen("the van", [van]) == 0


def test_colour_filters_and_falls_back_to_the_nearest_colour() -> None:
    street = [
        painted(car(100, 10), (200, 30, 30), "red"),
        painted(car(500, 20), (240, 240, 240), "white"),
        painted(car(900, 30), (240, 240, 240), "white"),
    ]
    assert chosen("the red car", street) == 0
    assert chosen("the nearest white car", street) == 1
    assert chosen("the white car on the right", street) == 2
    r = resolve(parse_caption("the orange car"), street)
    assert r.index == 0 and "nearest orange" in (r.note or "")
    r = resolve(parse_caption("the red car"), STREET)  # colours not read: ignored, said so
    assert r.note is not None and "not read" in r.note


def test_ambiguous_caption_takes_the_best_score_and_says_so() -> None:
    r = resolve(parse_caption("the car"), STREET)
    assert r.index == 1 and r.n_candidates == 4 and "highest-scoring" in (r.note or "")


@pytest.mark.parametrize(
    ("caption", "reason"),
    [
        ("the truck", "no truck was found"),
        ("the fifth car from the left", "5th car was asked for, 4 found"),
        ("the car left of the truck", "the truck it is relative to: no truck was found"),
        ("the car behind the leftmost car", "no car behind the car"),
        ("friendship", "names no object"),
        ("", "names no object"),
    ],
)
def test_nothing_found_gives_a_reason_not_a_box(caption: str, reason: str) -> None:
    two_cars = caption == "the car behind the leftmost car"  # the nearer car is not behind
    r = resolve(parse_caption(caption), STREET[:2] if two_cars else STREET)
    assert r.index is None and r.reason is not None and reason in r.reason


def test_no_candidates_at_all() -> None:
    r = resolve(parse_caption("the nearest car"), [])
    assert r.index is None and r.n_candidates == 0 and r.reason == "no car was found"


@pytest.mark.parametrize(
    ("caption", "index"),
    [
        ("the nearest car on the left", 1),  # columns 100, 400 left of 600: 8 m before 20 m
        ("the nearest car on the right", 3),  # columns 700, 1000: 14 m before 30 m
        ("the car on the right closest to us", 3),
        ("the farthest car on the left", 0),
        ("the second nearest car on the right", 2),
    ],
)
def test_a_side_beside_a_depth_relation_counts_within_that_half(caption: str, index: int) -> None:
    expression = parse_caption(caption)
    assert expression.side in ("left", "right")
    assert resolve(expression, STREET, image_width=1200.0).index == index


def test_a_side_with_nothing_on_it_counts_every_candidate_and_says_so() -> None:
    right_only = [car(700, 30.0), car(1000, 14.0)]
    r = resolve(parse_caption("the nearest car on the left"), right_only, image_width=1200.0)
    assert r.index == 1
    assert r.note is not None and "none on the left" in r.note
    assert "on the left" in r.relation


def test_between_two_objects_takes_the_one_nearest_their_midpoint() -> None:
    # the leftmost car (u 100, 20 m) and the bus (u 890, 25 m): cars at u 400 (8 m) and 700
    # (30 m) lie between; the 700 one is nearer the two's 3D midpoint, the 400 one the nearest
    assert chosen("the car between the leftmost car and the bus") == 2
    assert chosen("the nearest car between the leftmost car and the bus") == 1
    r = resolve(parse_caption("the car between the bus and the person"), STREET)
    assert r.index is None and r.reason == "no car between the bus and the pedestrian"
    r = resolve(parse_caption("the car between the van and the bus"), STREET)
    assert r.index is None and r.reason is not None and "between" in r.reason
