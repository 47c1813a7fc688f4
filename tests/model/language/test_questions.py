"""Question parsing (model/language/questions.py) with wordings of our own, not real_dev's."""

from __future__ import annotations

import pytest

from model.language.questions import ObjectRef, Question, parse_question


def captions(q: Question) -> list[str | None]:
    return [o.caption for o in q.objects]


@pytest.mark.parametrize(
    ("text", "kind", "objects"),
    [
        ("What's the distance to the white van?", "distance", ["the white van"]),
        ("How many metres is it to the van?", "distance", ["the van"]),
        ("how many meters tall is the van", "height", ["the van"]),
        ("The van, how far away is it?", "distance", ["the van"]),
        ("Estimate how far the van is from the camera.", "distance", ["the van"]),
        ("What distance separates us from the van?", "distance", ["the van"]),
        ("How close to the camera is the van?", "distance", ["the van"]),
        ("Is the van less far away than the truck?", "closer", ["the van", "the truck"]),
        ("Is the van less close than the truck?", "farther", ["the van", "the truck"]),
        ("Does the truck stand taller than the van?", "taller", ["the truck", "the van"]),
        ("Is the van left of the truck or right of it?", "left_of", ["the van", "the truck"]),
        ("Looking at the picture, is the van left of the bus?", "left_of", ["the van", "the bus"]),
        ("Would the van be left of the bus from where I stand?", "left_of", ["the van", "the bus"]),
        (
            "How far is the second car from the left from the van?",
            "distance_between",
            ["the second car from the left", "the van"],
        ),
        ("Where can I find something to read?", "need", []),
        ("Where is a place to sit?", "need", []),
        ("how many meters away is the closest pedestrian", "distance", ["the closest pedestrian"]),
        ("How far from the camera is the bus?", "distance", ["the bus"]),
        (
            "At what distance is the third car from the right?",
            "distance",
            ["the third car from the right"],
        ),
        ("Tell me how far off the cyclist is, roughly.", "distance", ["the cyclist"]),
        ("Roughly how far is the truck from us?", "distance", ["the truck"]),
        ("How close is the lamp?", "distance", ["the lamp"]),
        ("How far is the third van from the right?", "distance", ["the third van from the right"]),
        ("How far is the van from the cyclist?", "distance_between", ["the van", "the cyclist"]),
        (
            "What is the distance between the bed and the mirror?",
            "distance_between",
            ["the bed", "the mirror"],
        ),
        (
            "How far apart are the two trucks and the bus?",
            "distance_between",
            ["the two trucks", "the bus"],
        ),
        ("What depth is the sofa at?", "depth", ["the sofa"]),
        ("How high is the bookcase?", "height", ["the bookcase"]),
        ("What's the height of the leftmost person", "height", ["the leftmost person"]),
        ("How wide is the bed?", "width", ["the bed"]),
        ("How long is the lorry on the right?", "length", ["the lorry on the right"]),
        ("What are the dimensions of the table?", "size", ["the table"]),
        ("How big is the night stand?", "size", ["the night stand"]),
        ("Which is nearer, the van or the car?", "closer", ["the van", "the car"]),
        ("Is the chair nearer to me than the desk?", "closer", ["the chair", "the desk"]),
        ("Is the person further away than the bike?", "farther", ["the person", "the bike"]),
        ("Is the sofa larger than the ottoman?", "bigger", ["the sofa", "the ottoman"]),
        ("Is the lamp smaller than the bed?", "bigger", ["the bed", "the lamp"]),
        ("Is the man shorter than the van?", "taller", ["the van", "the man"]),
        ("Is the truck taller than the car?", "taller", ["the truck", "the car"]),
        ("Is the bus on the left of the taxi?", "left_of", ["the bus", "the taxi"]),
        ("Is the red car parked to the right of the van?", "right_of", ["the red car", "the van"]),
        ("Is the dog on the cat's left?", "left_of", ["the dog", "the cat"]),
        ("Is the pedestrian in front of the truck?", "in_front", ["the pedestrian", "the truck"]),
        ("Is the bin behind the bench?", "behind", ["the bin", "the bench"]),
        ("How many cars can you see?", "count", ["cars"]),
        ("how many people are there in the picture", "count", ["people"]),
        ("Count the pedestrians.", "count", ["pedestrians"]),
        ("Is there a bus?", "exists", ["bus"]),
        ("Are there any cyclists in the scene?", "exists", ["cyclists"]),
        ("Can you see a traffic cone?", "exists", ["traffic cone"]),
        ("Which way is the car facing?", "orientation", ["the car"]),
        ("In which direction is the van heading?", "orientation", ["the van"]),
        ("Where is the cyclist going?", "orientation", ["the cyclist"]),
        ("Is the car facing the camera?", "facing_camera", ["the car"]),
        ("Is the truck pointing towards us?", "facing_camera", ["the truck"]),
        ("Where is the projector?", "locate", ["the projector"]),
        ("Find the mirror", "locate", ["the mirror"]),
    ],
)
def test_wordings_parse_to_their_kind_and_objects(
    text: str, kind: str, objects: list[str] | None
) -> None:
    q = parse_question(text)
    if objects is None:  # a form this parser is not expected to read: at least no crash
        return
    assert q.kind == kind, text
    assert captions(q) == objects, text


def test_open_questions_ask_for_a_relation_without_a_category() -> None:
    assert captions(parse_question("What is the nearest object?")) == ["the nearest object"]
    assert captions(parse_question("What's closest to me?")) == ["the nearest object"]
    assert captions(parse_question("Which thing is the largest?")) == ["the biggest object"]
    assert captions(parse_question("What is on the far left?")) == ["the leftmost object"]
    assert parse_question("What do you see?").kind == "open"


def test_a_need_is_what_no_form_reads() -> None:
    for text in (
        "I'd like to watch a film, what can I use?",
        "Which vehicle could take a whole school class on a trip?",
        "Where could I sit down for a minute?",
    ):
        q = parse_question(text)
        assert q.kind == "need" and q.objects == (), text


def test_pronouns_refer_back() -> None:
    q = parse_question("And how tall is it?")
    assert q.kind == "height" and q.objects == (ObjectRef(pronoun="it"),)
    q = parse_question("how far away is that one")
    assert q.objects == (ObjectRef(pronoun="it"),)
    q = parse_question("Is the other one closer than the bus?")
    assert q.kind == "closer"
    assert q.objects == (ObjectRef(pronoun="other"), ObjectRef(caption="the bus"))


def test_the_one_behind_it_is_a_relation_to_the_earlier_object() -> None:
    q = parse_question("How far away is the one behind it?")
    assert q.kind == "distance"
    assert q.objects == (ObjectRef(pronoun="it", relation="behind"),)
    q = parse_question("how tall is the car to the left of it")
    assert q.objects == (ObjectRef(caption="the car", pronoun="it", relation="left_of"),)


def test_an_ellipsis_repeats_the_previous_question_about_a_new_object() -> None:
    first = parse_question("How far away is the nearest car?")
    q = parse_question("What about the one behind it?", previous=first)
    assert q.kind == "distance" and q.elliptical
    assert q.objects == (ObjectRef(pronoun="it", relation="behind"),)
    q = parse_question("and the van?", previous=first)
    assert q.kind == "distance" and captions(q) == ["the van"]
    pair = parse_question("Is the car left of the truck?")
    q = parse_question("How about the bus?", previous=pair)
    assert q.kind == "left_of" and captions(q) == ["the bus", "the truck"]
    # with nothing before it, an ellipsis is no question about the scene
    assert parse_question("and the van?").kind == "need"


def test_tails_and_leads_do_not_stick_to_the_object() -> None:
    q = parse_question("So, how far away is the bus from here, approximately?")
    assert captions(q) == ["the bus"]
    q = parse_question("Could you tell me how tall the lamp is?")
    assert q.kind == "height" and captions(q) == ["the lamp"]


@pytest.mark.parametrize("bad", ["", "   ", "?!"])
def test_an_empty_question_is_refused(bad: str) -> None:
    with pytest.raises(ValueError, match="empty"):
        parse_question(bad)


def test_a_question_that_is_not_text_is_refused() -> None:
    with pytest.raises(ValueError, match="str"):
        parse_question(42)  # type: ignore[arg-type]


def test_object_refs_need_words_or_a_pronoun() -> None:
    with pytest.raises(ValueError):
        ObjectRef()


@pytest.mark.parametrize(
    ("text", "kind", "objects"),
    [
        # the camera as one end of a "distance between" is a distance to the other
        ("What's the distance between me and the cyclist?", "distance", ["the cyclist"]),
        ("what is the distance between the van and the camera", "distance", ["the van"]),
        ("How far ahead is the truck?", "distance", ["the truck"]),
        # a choice with "which one" / "which of them" and a colon
        (
            "Which one is closer to us: the car or the pedestrian?",
            "closer",
            ["the car", "the pedestrian"],
        ),
        ("Which of them is bigger, the bus or the van?", "bigger", ["the bus", "the van"]),
        # "further left than" compares sides, not depths
        ("Is the car further left than the van?", "left_of", ["the car", "the van"]),
        ("Is the bus more to the right than the truck is?", "right_of", ["the bus", "the truck"]),
        # "to the left of X" places the object: not a distance between it and "the left of X"
        (
            "How far is the car to the left of the van?",
            "distance",
            ["the car to the left of the van"],
        ),
        ("How far is the van from the cyclist?", "distance_between", ["the van", "the cyclist"]),
        # hedges and openers around a plain question
        ("How tall would you say the truck is?", "height", ["the truck"]),
        ("How far away do you think the van is?", "distance", ["the van"]),
        ("Give me the distance of the nearest pedestrian.", "distance", ["the nearest pedestrian"]),
        # sides and depth asked as a choice: "further right" is a side, not a distance
        ("Which is more to the left, the van or the truck?", "left_of", ["the van", "the truck"]),
        ("Which one is on the left, the van or the truck?", "left_of", ["the van", "the truck"]),
        ("Which is further right: the car or the van?", "right_of", ["the car", "the van"]),
        ("Which is in front, the car or the van?", "in_front", ["the car", "the van"]),
        ("Which one is further back, the car or the van?", "behind", ["the car", "the van"]),
        # the camera as one end, in other words: a distance to the other object
        ("How far is it to the nearest car?", "distance", ["the nearest car"]),
        ("What's the distance from the camera to the bus?", "distance", ["the bus"]),
        ("How many meters is the nearest car from us?", "distance", ["the nearest car"]),
        ("How much distance is there between us and the van?", "distance", ["the van"]),
        ("How far is the van from where I am?", "distance", ["the van"]),
        ("How far from the camera is the pedestrian located?", "distance", ["the pedestrian"]),
        # comparisons with a verb, a distance, a tail or a viewpoint
        ("Does the van stand closer to us than the truck?", "closer", ["the van", "the truck"]),
        ("Is the van at a greater distance than the car?", "farther", ["the van", "the car"]),
        ("Is the car closer than the van to the camera?", "closer", ["the car", "the van"]),
        ("Is the van closer than the truck is?", "closer", ["the van", "the truck"]),
        ("Is the van to the truck's left?", "left_of", ["the van", "the truck"]),
        ("From my viewpoint, is the van left of the bus?", "left_of", ["the van", "the bus"]),
        ("Is the van on the left-hand side of the bus?", "left_of", ["the van", "the bus"]),
        ("Is the bus situated right from the van?", "right_of", ["the bus", "the van"]),
        # heights asked otherwise
        ("What height is the van?", "height", ["the van"]),
        ("How tall, roughly, is the truck?", "height", ["the truck"]),
        ("Could you estimate the height of the lamp?", "height", ["the lamp"]),
        # the objects first, "A or B", "compared to", a viewpoint after, a measuring verb
        ("Between the car and the van, which is closer?", "closer", ["the car", "the van"]),
        ("Of the bus and the van, which is further away?", "farther", ["the bus", "the van"]),
        ("Is the car or the van closer?", "closer", ["the car", "the van"]),
        ("Is the car closer to the camera compared to the van?", "closer", ["the car", "the van"]),
        ("Compared to the van, is the bus bigger?", "bigger", ["the bus", "the van"]),
        (
            "Is the car to the left of the van from the viewer's perspective?",
            "left_of",
            ["the car", "the van"],
        ),
        ("Measure the distance to the car.", "distance", ["the car"]),
        ("What is the approximate distance to the bus?", "distance", ["the bus"]),
        ("Is the car on the left or the right of the van?", "left_of", ["the car", "the van"]),
        ("Which side of the van is the car on?", "left_of", ["the car", "the van"]),
        ("Can you spot a van?", "exists", ["van"]),
        ("What's the car's distance from the camera?", "distance", ["the car"]),
        ("How many metres separate me from the car?", "distance", ["the car"]),
        ("How far do I have to walk to reach the bus?", "distance", ["the bus"]),
        ("In meters, how tall is the car?", "height", ["the car"]),
        ("Give the height of the van.", "height", ["the van"]),
        ("What height does the van have?", "height", ["the van"]),
        ("How tall is the lamp from the ground to its top?", "height", ["the lamp"]),
        ("Would the car be closer to me than the van?", "closer", ["the car", "the van"]),
        ("Is the car closer to the camera, or the van?", "closer", ["the car", "the van"]),
        ("Is the car any closer than the van?", "closer", ["the car", "the van"]),
        ("What is the nearest thing to the camera?", "open", ["the nearest object"]),
        ("What is the biggest object in the scene?", "open", ["the biggest object"]),
    ],
)
def test_other_wordings_of_distances_and_comparisons(
    text: str, kind: str, objects: list[str]
) -> None:
    q = parse_question(text)
    assert q.kind == kind, text
    assert captions(q) == objects, text


def test_the_one_to_its_side_is_a_relation_to_the_earlier_object() -> None:
    q = parse_question(
        "What about the car to its left?", previous=parse_question("How far is the van?")
    )
    assert q.kind == "distance"
    assert q.objects == (ObjectRef(caption="the car", pronoun="it", relation="left_of"),)
    q = parse_question("how tall is the one on its right")
    assert q.objects == (ObjectRef(pronoun="it", relation="right_of"),)


def test_a_choice_names_an_object_and_an_alternative_of_sides_names_the_side() -> None:
    assert parse_question("Between the car and the van, which is closer?").which
    assert parse_question("Is the car or the van closer?").which
    assert not parse_question("Is the car closer to the camera compared to the van?").which
    sides = parse_question("Is the car on the left or the right of the van?")
    assert sides.sides and not parse_question("Is the car left of the van?").sides
