"""The structured answerer's resolution and conversation (model/pipeline/scene_qa.py) on
hand-made detections and boxes: no model, no image."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from model.pipeline.answers import UNANSWERABLE
from model.pipeline.detector import Detection
from model.pipeline.prediction import Box3DPrediction
from model.pipeline.scene_qa import (
    Candidate,
    Plan,
    SceneQA,
    candidates_of,
    caption_category,
    may_be,
    of_category,
    one_vehicle_per_object,
    resolve_caption,
)

R = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))


def candidate(label: str, category: str, u: float, x: float, z: float, h: float = 1.5, **kw):
    det = Detection(box=(u - 20, 100, u + 20, 140), label=label, category=category, score=0.6)
    box = Box3DPrediction(
        label=category,
        center_2d=(u, 120),
        depth=z,
        center=(x, 1.0, z),
        size=(4.0, h, 1.7),
        rotation=R,
    )
    return Candidate(det, category, box=box, **kw)


CAR_NEAR = candidate("Car", "car", 300, -3.0, 10.0, kinds={"car": 0.9, "van": 0.05})
CAR_FAR = candidate("Car", "car", 700, 2.0, 40.0, kinds={"car": 0.8, "van": 0.1})
CAR_MID = candidate("Car", "car", 500, 0.5, 25.0, kinds={"car": 0.6, "van": 0.3})
VAN = candidate("Car", "van", 900, 6.0, 30.0, h=2.2, kinds={"car": 0.2, "van": 0.7})
PERSON = candidate("Person", "pedestrian", 100, -8.0, 12.0, h=1.7)
STREET = [CAR_NEAR, CAR_FAR, CAR_MID, VAN, PERSON]


@pytest.mark.parametrize(
    ("caption", "expected"),
    [
        ("the nearest car", CAR_NEAR),
        ("the farthest car", CAR_FAR),
        ("the second car from the left", CAR_MID),
        ("the rightmost car", CAR_FAR),
        ("the van", VAN),
        ("the person", PERSON),
        ("the closest object", CAR_NEAR),
        ("the car behind the van", CAR_FAR),
        ("the car in front of the van", CAR_MID),
        ("the fourth car from the left", None),
        ("the bus", None),
    ],
)
def test_captions_resolve_on_the_3d_boxes(caption: str, expected: Candidate | None) -> None:
    assert resolve_caption(caption, STREET) is expected


def test_a_definite_van_is_the_likeliest_vehicle_when_none_reads_as_one() -> None:
    cars = [CAR_NEAR, CAR_FAR, CAR_MID]
    assert resolve_caption("the van", cars) is CAR_MID  # p(van) 0.3, the highest, >= 0.1
    assert resolve_caption("the bus", cars) is None  # no kind says bus


def test_a_person_on_a_detected_bicycle_is_a_cyclist() -> None:
    person = Detection((100, 50, 140, 150), "Person", "pedestrian", 0.7)
    bike = Detection((95, 90, 150, 155), "Bicycle", "bicycle", 0.6)
    walker = Detection((400, 50, 440, 150), "Person", "pedestrian", 0.7)
    got = candidates_of([person, bike, walker])
    assert [c.category for c in got] == ["cyclist", "bicycle", "pedestrian"]


def test_caption_categories() -> None:
    assert caption_category("the second car from the left") == "car"
    assert caption_category("the nearest object") is None
    assert caption_category(None) is None


def plan_for(questions: list[str], candidates: list[Candidate]) -> Plan:
    return Plan(
        turns=tuple(SceneQA.turns(questions)),
        candidates=tuple(dataclasses.replace(c, box=None) for c in candidates),
        inputs=(),
        image_size=(1242, 375),
    )


def finish(questions: list[str], candidates: list[Candidate] = STREET):
    qa = SceneQA.__new__(SceneQA)  # finish needs no grounder
    plan = plan_for(questions, candidates)
    return qa.finish(plan, [c.box for c in candidates])


def test_follow_ups_refer_to_the_earlier_turns_objects() -> None:
    a = finish(["How far away is the nearest car?", "And how tall is it?"])
    assert a.text == "The car is about 1.5 m tall." and a.used[0].center == CAR_NEAR.box.center
    b = finish(["How far away is the nearest car?", "What about the one behind it?"])
    assert b.text.startswith("The car is about") and b.used[0].center == CAR_MID.box.center
    c = finish(["Is the van closer than the farthest car?", "How tall is the other one?"])
    assert c.used[0].center == CAR_FAR.box.center
    d = finish(["Is there a van?", "How far away is it?"])
    assert d.used[0].center == VAN.box.center


def test_an_answer_with_nothing_to_refer_to_says_so() -> None:
    assert finish(["How tall is it?"]).text.startswith("I do not know which object you mean")
    assert finish(["How far is the bus?"]).text == "I could not find a bus in the image."
    assert (
        finish(["How many cars are there?"]).text == "There are 3 cars in the image."
    )  # the van is a van


def test_the_plan_and_the_boxes_must_agree() -> None:
    qa = SceneQA.__new__(SceneQA)
    with pytest.raises(ValueError, match="boxes for"):
        qa.finish(plan_for(["How far is the van?"], STREET), [])


def test_a_plan_with_a_reason_answers_it() -> None:
    qa = SceneQA.__new__(SceneQA)
    plan = dataclasses.replace(plan_for(["thanks"], []), reason=UNANSWERABLE)
    assert qa.finish(plan, []).text == UNANSWERABLE


def test_one_vehicle_the_detector_named_twice_is_one_candidate() -> None:
    """A car and a truck box over one vehicle (per-class suppression) count once, the
    higher-scoring kept; a person overlapping a vehicle is no second vehicle."""
    car = candidate("car", "car", 500, 0.5, 25.0)
    truck = dataclasses.replace(
        car,
        detection=dataclasses.replace(car.detection, label="truck", category="truck", score=0.5),
    )
    rider = dataclasses.replace(
        PERSON, detection=dataclasses.replace(car.detection, label="person", category="pedestrian")
    )
    assert one_vehicle_per_object([truck, car, rider]) == [car, rider]
    assert one_vehicle_per_object([CAR_NEAR, CAR_FAR]) == [CAR_NEAR, CAR_FAR]


def test_a_named_category_is_found_as_the_caption_resolver_reads_it() -> None:
    """ "The van" is the vehicle read as a van; "the car" then excludes it."""
    assert of_category(STREET, "van") == [VAN]
    assert VAN not in of_category(STREET, "car") and CAR_MID in of_category(STREET, "car")
    assert of_category(STREET, "pedestrian") == [PERSON]
    assert of_category(STREET, None) == STREET


def test_a_car_measured_too_tall_to_be_one_is_found_as_a_van() -> None:
    """A candidate's height standing on the ground (`Candidate.height`, set by `plan`) reads
    its kind as a caption's does (`kind_categories`): a detected car 3 m tall is no "car"."""
    car = candidate("car", "car", 300, -3.0, 10.0, height=(1.5, 0.05))
    tall = candidate("car", "car", 600, 2.0, 9.0, height=(3.0, 0.05))
    assert of_category([car, tall], "car") == [car]
    assert of_category([car, tall], "van") == [tall]
    assert resolve_caption("the nearest car", [car, tall]) is car
    unmeasured = dataclasses.replace(tall, height=None)
    assert resolve_caption("the nearest car", [car, unmeasured]) is unmeasured


def test_a_kinds_candidates_are_the_likeliest_vehicles_as_a_captions_are() -> None:
    """ "The van" on a street of many cars: its candidates are the MAX_CANDIDATES highest-scoring
    vehicles that may be one (a caption's `keep_candidates`), not a faint far car whose small
    crop the classifier happened to call a van; among them the van is the one read likeliest."""
    from model.pipeline.referring import MAX_CANDIDATES

    def scored(c: Candidate, score: float, kinds: dict[str, float], label: str = "car"):
        detection = dataclasses.replace(c.detection, score=score, label=label, category=label)
        return dataclasses.replace(c, detection=detection, category=label, kinds=kinds)

    cars = [
        scored(
            candidate("car", "car", 60 * i, 0.0, 20.0), 0.9 - 0.02 * i, {"car": 0.05, "van": 0.02}
        )
        for i in range(MAX_CANDIDATES - 1)
    ]
    truck = scored(candidate("truck", "truck", 800, 3.0, 30.0), 0.6, {"van": 0.12}, "truck")
    faint = scored(candidate("car", "car", 1000, 5.0, 80.0), 0.36, {"van": 0.22})
    street = [*cars, truck, faint]
    pool = may_be(street, "van", read_kinds=True)
    assert truck in pool and faint not in pool and len(pool) == MAX_CANDIDATES
    assert of_category(pool, "van") == [truck]
    assert may_be(street, "pedestrian", read_kinds=True) == of_category(street, "pedestrian")
    assert may_be(street, "van", read_kinds=False) == of_category(street, "van")


def test_a_vehicle_is_read_as_the_kind_the_question_names_it_by() -> None:
    """ "How far away is the van?" with a car and a truck detected and no kind read: the truck
    is the van (`NEAREST_DETECTOR_CLASS`), and its box prompt is read with the van's size."""
    from model.pipeline.grounder import Grounder
    from model.pipeline.processor import GroundingInput
    from tests.model.pipeline.test_referring_pipeline import FixedDetector
    from tests.model.test_inference import image, intrinsics

    grounder = Grounder.from_pretrained("tiny")
    car = Detection(box=(100, 200, 220, 280), label="car", category="car", score=0.9)
    truck = Detection(box=(400, 180, 520, 290), label="truck", category="truck", score=0.5)
    grounder.detector = FixedDetector([car, truck])  # type: ignore[assignment]
    qa = SceneQA(grounder)
    item = GroundingInput(
        image(480, 640, 1), intrinsics(640, 480, 500.0), "How far away is the van?", task="vqa"
    )
    plan = qa.plan(item)
    assert [i.label for i in plan.inputs] == ["van", "van"]
    assert [c.detection.label for c in plan.candidates] == ["car", "truck"]
    answer = qa.finish(plan, grounder.ground(list(plan.inputs)))
    assert answer.text.startswith("The van is about") and answer.used
    # a need for a van is answered with the vehicle it resolves to, named as the van
    need = dataclasses.replace(item, text="Which vehicle could move a family's furniture?")
    plan = qa.plan(need)
    assert plan.need_category == "van"
    answer = qa.finish(plan, grounder.ground(list(plan.inputs)))
    assert answer.text.startswith("The van is about") and answer.used, answer.text


def test_a_question_whose_object_the_read_missed_is_looked_for_closely() -> None:
    """ "How far away is the car?" where the whole image's read has no car: the close read's
    car answers it, as a caption's is found (`looks_closer_for`); an object the read found is
    not looked for again."""
    from model.pipeline.grounder import Grounder
    from model.pipeline.processor import GroundingInput
    from tests.model.pipeline.test_referring_pipeline import CloseDetector
    from tests.model.test_inference import image, intrinsics

    person = Detection(box=(400, 150, 440, 300), label="person", category="pedestrian", score=0.8)
    car = Detection(box=(100, 200, 220, 280), label="car", category="car", score=0.5)
    detector = CloseDetector([person], [person, car])
    grounder = Grounder.from_pretrained("tiny")
    grounder.detector = detector  # type: ignore[assignment]
    qa = SceneQA(grounder)

    def ask(question: str) -> str:
        item = GroundingInput(image(480, 640, 1), intrinsics(640, 480, 500.0), question, task="vqa")
        plan = qa.plan(item)
        return qa.finish(plan, grounder.ground(list(plan.inputs))).text

    assert ask("How far away is the car?").startswith("The car is about")
    assert detector.close_calls == [1]
    assert ask("How far away is the person?").startswith("The person is about")
    assert detector.close_calls == [1]


@pytest.mark.parametrize(
    ("question", "answer"),
    [
        # the cars at columns 300, 500, 700 of a 1242-wide frame; the van at 900, 30 m
        ("How many cars are there?", "There are 3 cars in the image."),
        ("How many cars are on the left?", "There are 2 cars on the left."),
        ("How many cars are to the left of the van?", "There are 3 cars left of the van."),
        ("How many cars are behind the van?", "There is 1 car behind the van."),
        (
            "How many cars are right of the nearest car?",
            "There are 2 cars right of the nearest car.",
        ),
        ("Is there a car in front of the van?", "Yes, there are 2 cars in front of the van;"),
        ("Are there any cars right of the van?", "No, I could not find a car right of the van."),
        ("How many cars are left of the bus?", "I cannot count them: no bus was found."),
    ],
)
def test_a_count_counts_where_its_caption_places_the_objects(question: str, answer: str) -> None:
    got = finish([question])
    assert got.text.startswith(answer) or answer in got.text, got.text


def test_only_the_objects_an_answer_uses_are_read_again() -> None:
    """ "How far away is the leftmost car?" with three cars: the plan reads none again; the
    answer's car alone is read again zoomed (`read_again`) and the answer is the caption's box
    for it, the zoomed box's; a count reads none again."""
    from model.pipeline.grounder import Grounder
    from model.pipeline.processor import GroundingInput
    from tests.model.pipeline.test_referring_pipeline import (
        DETECTIONS,
        LEFT,
        ZoomingDetector,
    )
    from tests.model.test_inference import image, intrinsics

    grounder = Grounder.from_pretrained("tiny")
    detector = ZoomingDetector(DETECTIONS)
    grounder.detector = detector  # type: ignore[assignment]
    qa = SceneQA(grounder)
    K = intrinsics(640, 480, 500.0)
    frame = image(480, 640, 1)
    question = GroundingInput(frame, K, "How far away is the leftmost car?", task="vqa")
    plan = qa.plan(question)
    assert detector.refined == 0 and len(plan.candidates) == 3
    answer = qa.answer(question)
    assert detector.refined == 1 and answer.text.startswith("The leftmost car is about")
    (caption,) = grounder.ground([grounder.prepare(GroundingInput(frame, K, "the leftmost car"))])
    assert caption.resolution["box_2d"] == (LEFT[0] + 10, LEFT[1] + 5, LEFT[2] - 10, LEFT[3] - 5)
    (used,) = answer.used
    np.testing.assert_allclose(used.center, caption.center, atol=1e-3)  # batch-size numerics
    detector.refined = 0
    counted = qa.answer(dataclasses.replace(question, text="How many cars are there?"))
    assert counted.text.startswith("There are 3") and detector.refined == 0


def test_an_answer_read_again_onto_other_objects_stands_as_first_written() -> None:
    """Two cars at nearly one depth: "the nearest car" is the one in front; its zoomed read
    (10 px shorter) would put it behind the other. The choice is not revisited (`settle`):
    the first answer stands, as a caption keeps its choice."""
    from model.pipeline.grounder import Grounder
    from model.pipeline.processor import GroundingInput
    from tests.model.pipeline.test_referring_pipeline import ZoomingDetector, found
    from tests.model.test_inference import image, intrinsics

    near = found((100.0, 200.0, 200.0, 262.0), "car", 0.9)
    other = found((400.0, 200.0, 498.0, 260.0), "car", 0.8)
    grounder = Grounder.from_pretrained("tiny")
    grounder.detector = ZoomingDetector([near, other])  # type: ignore[assignment]
    qa = SceneQA(grounder)
    item = GroundingInput(
        image(480, 640, 1),
        intrinsics(640, 480, 500.0),
        "How far away is the nearest car?",
        task="vqa",
    )
    plan = qa.plan(item)
    boxes = grounder.ground(list(plan.inputs))
    first = qa.finish(plan, boxes)
    assert [c.detection for c in plan.candidates] == [near, other]
    assert first.used[0].center == boxes[0].center  # the near car
    again = qa.read_again(plan, first, boxes)
    assert list(again) == [0]
    regrounded = grounder.ground(list(again.values()))
    assert regrounded[0].center[2] > boxes[1].center[2]  # read again, it stands behind
    assert qa.settle(plan, first, boxes, again, regrounded) is first
