"""Answers written from hand-made 3D boxes (model/pipeline/answers.py)."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from model.language.questions import parse_question
from model.pipeline.answers import UNANSWERABLE, Found, NotFound, compose, heading, not_found
from model.pipeline.prediction import Box3DPrediction


def box(x: float, y: float, z: float, size=(3.9, 1.5, 1.6), yaw: float = 0.0, label="car"):
    c, s = math.cos(yaw), math.sin(yaw)
    R = ((c, 0.0, s), (0.0, 1.0, 0.0), (-s, 0.0, c))  # about camera y
    return Box3DPrediction(
        label=label, center_2d=(0.0, 0.0), depth=z, center=(x, y, z), size=size, rotation=R
    )


NEAR = box(-2.0, 1.0, 10.0)  # |c| = 10.25
FAR = box(3.0, 1.0, 30.0, size=(5.0, 2.2, 1.9), label="van")


def answer(text: str, *refs, **kw):
    return compose(parse_question(text), refs, **kw)


def first_number(text: str) -> float:
    return float(re.search(r"\d+(?:\.\d+)?", text).group())


def test_distance_is_the_centre_distance_in_metres_with_one_decimal() -> None:
    a = answer("How far is the nearest car?", Found("the nearest car", NEAR))
    assert a.text == "The nearest car is about 10.2 m away."
    assert first_number(a.text) == pytest.approx(np.linalg.norm(NEAR.center), abs=0.05)
    assert a.used == (NEAR,)


def test_sizes_come_from_the_box() -> None:
    assert first_number(answer("how tall is the van", Found("the van", FAR)).text) == 2.2
    assert first_number(answer("how wide is the van", Found("the van", FAR)).text) == 1.9
    assert first_number(answer("how long is the van", Found("the van", FAR)).text) == 5.0
    text = answer("what size is the van", Found("the van", FAR)).text
    assert re.findall(r"\d+\.\d m", text) == ["5.0 m", "1.9 m", "2.2 m"]
    assert first_number(answer("what depth is the van at", Found("the van", FAR)).text) == 30.0


def test_distance_between_two_objects() -> None:
    a = answer("how far is the car from the van", Found("the car", NEAR), Found("the van", FAR))
    want = np.linalg.norm(np.subtract(NEAR.center, FAR.center))
    assert first_number(a.text) == pytest.approx(want, abs=0.05)
    assert a.used == (NEAR, FAR)


@pytest.mark.parametrize(
    ("text", "yes"),
    [
        ("Is the car closer to the camera than the van?", True),
        ("Is the van nearer than the car?", False),
        ("Is the van farther away than the car?", True),
        ("Is the car to the left of the van?", True),
        ("Is the van left of the car?", False),
        ("Is the van to the right of the car?", True),
        ("Is the car in front of the van?", True),
        ("Is the van in front of the car?", False),
        ("Is the van behind the car?", True),
        ("Is the van bigger than the car?", True),
        ("Is the van smaller than the car?", False),
        ("Is the car taller than the van?", False),
    ],
)
def test_yes_no_answers_start_with_yes_or_no_and_follow_the_boxes(text: str, yes: bool) -> None:
    names = {"car": Found("the car", NEAR), "van": Found("the van", FAR)}
    q = parse_question(text)
    refs = [names[o.caption.split()[-1]] for o in q.objects]
    a = compose(q, refs)
    assert a.text.startswith("Yes" if yes else "No"), a.text


def test_a_which_question_names_the_object() -> None:
    q = parse_question("Which is closer, the van or the car?")
    a = compose(q, [Found("the van", FAR), Found("the car", NEAR)])
    assert a.text.startswith("The car is closer than the van")


@pytest.mark.parametrize(
    ("text", "first"),
    [
        ("Which is more to the left, the van or the car?", "The car is further to the left"),
        ("Which is further right: the car or the van?", "The van is further to the right"),
        ("Which is in front, the van or the car?", "The car is further forward"),
        ("Which one is further back, the car or the van?", "The van is further back"),
    ],
)
def test_a_which_question_about_sides_names_the_object(text: str, first: str) -> None:
    q = parse_question(text)
    names = {"car": Found("the car", NEAR), "van": Found("the van", FAR)}
    a = compose(q, [names[o.caption.split()[-1]] for o in q.objects])
    assert a.text.startswith(first), a.text


def test_an_alternative_of_sides_is_answered_with_the_side() -> None:
    names = {"car": Found("the car", NEAR), "van": Found("the van", FAR)}
    for text, first in (
        ("Is the van on the left or the right of the car?", "The van is to the right of the car"),
        ("Which side of the van is the car on?", "The car is to the left of the van"),
    ):
        q = parse_question(text)
        a = compose(q, [names[o.caption.split()[-1]] for o in q.objects])
        assert a.text.startswith(first), a.text


def test_count_is_digits_and_uses_every_box() -> None:
    q = parse_question("How many cars are there?")
    a = compose(q, [], group=[FAR, NEAR, NEAR], noun="cars")
    assert a.text == "There are 3 cars in the image."
    assert a.used[0] is NEAR  # nearest first
    assert compose(q, [], group=[NEAR], noun="cars").text == "There is 1 car in the image."
    assert compose(q, [], group=[], noun="people").text == "There are 0 people in the image."


def test_existence() -> None:
    q = parse_question("Is there a bus?")
    assert compose(q, [], group=[], noun="bus").text == "No, I could not find a bus in the image."
    assert compose(q, [], group=[], noun="buses").text.startswith("No, I could not find a bus")
    yes = compose(q, [], group=[FAR], noun="bus")
    assert yes.text.startswith("Yes") and "30.2 m" in yes.text  # |(3, 1, 30)|


def test_an_object_not_found_is_said_instead_of_a_number() -> None:
    a = answer("How far away is the bus?", NotFound("the bus", not_found("bus")))
    assert a.text == "I could not find a bus in the image." and a.used == ()
    assert not re.search(r"\d", a.text)
    b = answer(
        "Is the bus left of the car?", NotFound("the bus", not_found("bus")), Found("the car", NEAR)
    )
    assert b.text.startswith("I could not find a bus") and "cannot say" in b.text
    assert not_found("ottoman") == "I could not find an ottoman in the image."


def test_orientation_from_the_heading() -> None:
    assert heading(box(0.0, 1.0, 20.0)) == "right"  # yaw 0: local +x is the camera's +x
    facing_us = box(0.0, 1.0, 20.0, yaw=math.pi / 2)  # R[:,0] = (cos, 0, -sin) = (0, 0, -1)
    assert heading(facing_us) == "towards the camera"
    assert heading(box(0.0, 1.0, 20.0, yaw=-math.pi / 2)) == "away from the camera"
    assert heading(box(0.0, 1.0, 20.0, yaw=math.pi)) == "left"  # +x to -x: left
    a = answer("Is the car facing the camera?", Found("the car", facing_us))
    assert a.text.startswith("Yes")
    a = answer("which way is the car facing?", Found("the car", box(0, 1, 20, yaw=math.pi)))
    assert "left" in a.text


def test_open_and_need_name_the_category() -> None:
    q = parse_question("What is the nearest object?")
    a = compose(q, [Found("the nearest object", NEAR, category="car")])
    assert a.text.startswith("The nearest object is a car") and "10.2 m" in a.text
    need = compose(
        parse_question("where can I sleep"),
        [Found("the bed", NEAR, category="bed")],
        use="a bed to lie down and sleep on",
    )
    assert need.text.startswith("The bed is about 10.2 m away")


def test_nothing_to_answer_about_says_what_can_be_asked() -> None:
    assert compose(parse_question("what colour is the sky"), []).text == UNANSWERABLE
