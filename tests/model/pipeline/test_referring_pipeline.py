"""Captions through the pipeline: every candidate of the category grounded as a box prompt in
one batch, then resolved (model/pipeline/processor.py, grounder.py, referring.py)."""

from __future__ import annotations

import numpy as np
import pytest

from model.pipeline.detector import Detection, project_category
from model.pipeline.grounder import Grounder
from model.pipeline.processor import GroundingInput, detected_read
from model.pipeline.referring import CLOSER_NOTE, MAX_CANDIDATES
from tests.model.test_inference import image, intrinsics, projected_box_iou


class FixedDetector:
    """Stands in for `Detector`: the same detections for every image."""

    def __init__(self, detections: list[Detection]) -> None:
        self.detections = detections
        self.refined = 0

    def detect(self, image: np.ndarray) -> list[Detection]:
        height, width = image.shape[:2]  # a real detector's boxes lie inside the image
        return [d for d in self.detections if d.box[2] <= width and d.box[3] <= height]

    def refine(self, image: np.ndarray, found: Detection) -> Detection:
        self.refined += 1
        return found


def found(box: tuple, label: str, score: float) -> Detection:
    return Detection(box=box, label=label, category=project_category(label), score=score)


# Three cars left to right, near (large, low) to far (small, high); a person; a chair.
LEFT, MIDDLE, RIGHT = (
    (40.0, 200.0, 240.0, 330.0),
    (300.0, 180.0, 380.0, 230.0),
    (480.0, 170.0, 520.0, 195.0),
)
PERSON = (400.0, 150.0, 440.0, 300.0)
DETECTIONS = [
    found(MIDDLE, "Car", 0.9),
    found(LEFT, "Car", 0.7),
    found(RIGHT, "Vehicle", 0.6),
    found(PERSON, "Person", 0.8),
    found((0.0, 0.0, 30.0, 30.0), "Chair", 0.3),  # below the caption score: never a candidate
]
K = intrinsics(640, 480, 500.0)
WH = (640, 480)


@pytest.fixture(scope="module")
def grounder() -> Grounder:
    g = Grounder.from_pretrained("tiny")
    g.detector = FixedDetector(DETECTIONS)  # type: ignore[assignment]
    return g


def ground(grounder: Grounder, caption: str):  # type: ignore[no-untyped-def]
    item = grounder.prepare(GroundingInput(image(480, 640, 1), K, caption))
    (pred,) = grounder.ground([item])
    return item, pred


def test_every_candidate_is_read_as_a_box_prompt(grounder: Grounder) -> None:
    item, _ = ground(grounder, "the car on the far left")
    plan = item.referring
    assert [d.box for d in plan.detections] == [MIDDLE, LEFT, RIGHT]  # by score; no person
    boxed = grounder.prepare(GroundingInput(image(480, 640, 1), K, "the car", box_2d=LEFT))
    read = plan.reads[1]
    assert read.detected and read.box_2d == LEFT
    np.testing.assert_array_equal(read.hr_image, boxed.hr_image)  # the box prompt drawn
    np.testing.assert_array_equal(read.token_ids, boxed.token_ids)
    assert item.box_2d == MIDDLE  # the caption's own input keeps today's rule (top score)


@pytest.mark.parametrize(
    ("caption", "box", "relation"),
    [
        ("the car on the far left", LEFT, "leftmost"),
        ("the rightmost car", RIGHT, "rightmost"),
        ("the second vehicle from the left", MIDDLE, "2nd from the left"),
        ("the person", PERSON, "the only one named"),
    ],
)
def test_the_chosen_candidate_comes_first(
    grounder: Grounder, caption: str, box: tuple, relation: str
) -> None:
    _, pred = ground(grounder, caption)
    assert pred.found and pred.label == caption
    overlaps = {b: projected_box_iou(pred, K, b, WH) for b in (LEFT, MIDDLE, RIGHT, PERSON)}
    assert max(overlaps, key=overlaps.__getitem__) == box  # the chosen box's own read
    assert pred.resolution["relation"] == relation
    n = 1 if caption == "the person" else 3
    assert pred.resolution["n_candidates"] == n and len(pred.alternatives) == n - 1
    assert "detector" in pred.depth_sources and "box_fit" in pred.depth_sources


def test_depth_relations_use_the_grounded_boxes(grounder: Grounder) -> None:
    _, nearest = ground(grounder, "the closest car to the camera")
    _, farthest = ground(grounder, "the car furthest away")
    depths = [nearest.depth, *(a.depth for a in nearest.alternatives)]
    assert nearest.depth == min(depths) and farthest.depth == max(depths)


def test_an_object_not_found_is_marked_with_a_reason(grounder: Grounder) -> None:
    _, pred = ground(grounder, "the truck")  # a "Vehicle" may be a truck: found
    assert pred.found
    _, pred = ground(grounder, "the dog")
    assert not pred.found and pred.resolution["reason"] == "no dog was found"
    _, pred = ground(grounder, "the fourth car from the left")
    assert not pred.found and "4th car was asked for, 3 found" in pred.resolution["reason"]


def test_a_batch_with_captions_equals_single_calls(grounder: Grounder) -> None:
    inputs = [
        GroundingInput(image(480, 640, 1), K, "the car on the right"),
        GroundingInput(image(480, 640, 2), K, "the chair", box_2d=(10.0, 10.0, 90.0, 120.0)),
        GroundingInput(image(480, 640, 1), K, "the nearest car"),
    ]
    prepared = [grounder.prepare(x) for x in inputs]
    batched = grounder.ground(prepared)
    singles = [grounder.ground([p])[0] for p in prepared]
    for b, s in zip(batched, singles, strict=True):
        np.testing.assert_allclose(b.center, s.center, atol=1e-4)
        assert b.resolution == s.resolution
    assert batched[1].resolution is None and not batched[1].alternatives


def test_candidates_are_capped() -> None:
    many = [found((10.0 * i, 100.0, 10.0 * i + 30, 140.0), "Car", 0.9 - i / 100) for i in range(20)]
    g = Grounder.from_pretrained("tiny")
    g.detector = FixedDetector(many)  # type: ignore[assignment]
    item = g.prepare(GroundingInput(image(480, 640, 1), K, "the leftmost car"))
    assert len(item.referring.reads) == MAX_CANDIDATES
    assert g.detector.refined == 0  # no candidate is read again before the caption is resolved
    g.ground([item])
    assert g.detector.refined == 1  # the chosen one alone


class ZoomingDetector(FixedDetector):
    """Its zoomed read finds each object's box 10 px narrower on each side."""

    def refine(self, image: np.ndarray, found: Detection) -> Detection:
        self.refined += 1
        x1, y1, x2, y2 = found.box
        return Detection(
            (x1 + 10, y1 + 5, x2 - 10, y2 - 5), found.label, found.category, found.score
        )


def test_only_the_chosen_candidate_is_read_again_and_its_box_is_that_reads() -> None:
    g = Grounder.from_pretrained("tiny")
    g.detector = ZoomingDetector(DETECTIONS)  # type: ignore[assignment]
    item = g.prepare(GroundingInput(image(480, 640, 1), K, "the car on the far left"))
    (pred,) = g.ground([item])
    assert g.detector.refined == 1
    assert pred.resolution["relation"] == "leftmost" and len(pred.alternatives) == 2
    zoomed = (LEFT[0] + 10, LEFT[1] + 5, LEFT[2] - 10, LEFT[3] - 5)
    caption = GroundingInput(image(480, 640, 1), K, "the car on the far left")
    read = detected_read(caption, zoomed, "the car", g.config, g.tokenizer, item.ground_estimate)
    (alone,) = g.ground([read])  # the zoomed box read from scratch, as a candidate is
    # The heads' read of the whole image's box, fitted to the zoomed box: within a millimetre.
    np.testing.assert_allclose(pred.center, alone.center, atol=1e-3)
    np.testing.assert_allclose(pred.size, alone.size, atol=1e-3)
    assert pred.resolution["box_2d"] == zoomed
    first = g.ground(list(item.referring.reads))  # every candidate as the whole image's read
    assert not np.allclose(first[1].center, pred.center)  # LEFT, moved by the re-read
    assert [a.center for a in pred.alternatives] == [first[0].center, first[2].center]


def test_points_and_box_prompts_make_no_plan(grounder: Grounder) -> None:
    point = grounder.prepare(GroundingInput(image(480, 640, 1), K, "that", point_2d=(100, 250)))
    box = grounder.prepare(GroundingInput(image(480, 640, 1), K, "car", box_2d=LEFT))
    assert point.referring is None and box.referring is None


def test_colour_words_read_the_candidates_crops(grounder: Grounder) -> None:
    painted = image(480, 640, 1)
    for box, rgb in ((LEFT, (200, 30, 30)), (MIDDLE, (240, 240, 240)), (RIGHT, (240, 240, 240))):
        x1, y1, x2, y2 = (int(v) for v in box)
        painted[y1:y2, x1:x2] = rgb
    for caption, box in (("the red car", LEFT), ("the white car on the right", RIGHT)):
        item = grounder.prepare(GroundingInput(painted, K, caption))
        assert [c.name for c in item.referring.colours] == ["white", "red", "white"]
        (pred,) = grounder.ground([item])
        overlaps = {b: projected_box_iou(pred, K, b, WH) for b in (LEFT, MIDDLE, RIGHT)}
        assert max(overlaps, key=overlaps.__getitem__) == box, caption
    plain = grounder.prepare(GroundingInput(painted, K, "the nearest car"))
    assert plain.referring.colours == (None, None, None)  # no colour named: none read


def test_one_object_under_two_labels_is_one_candidate() -> None:
    twice = [found(LEFT, "Car", 0.8), found((42.0, 201.0, 241.0, 332.0), "Vehicle", 0.6)]
    g = Grounder.from_pretrained("tiny")
    g.detector = FixedDetector([*twice, found(RIGHT, "Car", 0.7)])  # type: ignore[assignment]
    item = g.prepare(GroundingInput(image(480, 640, 1), K, "the second car from the left"))
    assert [d.box for d in item.referring.detections] == [LEFT, RIGHT]


class ConvergingDetector(FixedDetector):
    """Reads a detection again onto another object (as a zoomed re-read can)."""

    def refine(self, image: np.ndarray, found: Detection) -> Detection:
        self.refined += 1
        if found.box == NEAR_LEFT:
            return Detection(box=LEFT, label="Car", category="car", score=0.5)
        return found


NEAR_LEFT = (100.0, 180.0, 300.0, 320.0)  # IoU 0.45 with LEFT: two objects


def test_a_chosen_candidate_read_again_onto_another_keeps_its_own_box() -> None:
    g = Grounder.from_pretrained("tiny")
    apart = [found(LEFT, "Car", 0.8), found(NEAR_LEFT, "Car", 0.75), found(RIGHT, "Car", 0.7)]
    g.detector = ConvergingDetector(apart)  # type: ignore[assignment]
    item = g.prepare(GroundingInput(image(480, 640, 1), K, "the second car from the left"))
    assert [d.box for d in item.referring.detections] == [LEFT, NEAR_LEFT, RIGHT]
    (pred,) = g.ground([item])
    assert g.detector.refined == 1
    assert pred.resolution["box_2d"] == NEAR_LEFT  # not read onto LEFT, which is the first
    (alone,) = g.ground([item.referring.reads[1]])  # NEAR_LEFT's own read
    np.testing.assert_allclose(pred.center, alone.center, atol=1e-5)


def test_a_caption_that_names_nothing_grounds_no_candidate(grounder: Grounder) -> None:
    item, pred = ground(grounder, "friendship")
    assert item.referring.reads == ()
    assert not pred.found and "names no object" in pred.resolution["reason"]
    item, pred = ground(grounder, "the one on the far left")  # no category, a relation: all
    assert len(item.referring.reads) == 4 and pred.found


class BatchDetector(FixedDetector):
    """A detector that reads whole batches (as the COCO one): `ground` asks it, not `prepare`."""

    def __init__(self, detections: list[Detection]) -> None:
        super().__init__(detections)
        self.prompt_min_score = {"caption": 0.35, "point": 0.35}
        self.batches: list[int] = []

    def detect_batch(self, images: list[np.ndarray]) -> list[list[Detection]]:
        self.batches.append(len(images))
        return [self.detect(image) for image in images]

    def refine_batch(self, found: list[tuple[np.ndarray, Detection]]) -> list[Detection]:
        return [d for _, d in found]


def test_a_batched_detector_gives_the_same_resolution_in_ground() -> None:
    batched = Grounder.from_pretrained("tiny")
    batched.detector = BatchDetector(DETECTIONS)  # type: ignore[assignment]
    assert batched.detects_in_batches
    inline = Grounder.from_pretrained("tiny")
    inline.detector = FixedDetector(DETECTIONS)  # type: ignore[assignment]
    captions = ["the car on the far left", "the second car from the right", "the dog", "a van"]
    inputs = [GroundingInput(image(480, 640, 1), K, c) for c in captions]
    items = [batched.prepare(x) for x in inputs]
    assert all(i.pending is not None and i.referring is None for i in items)
    out = batched.ground(items)
    assert batched.detector.batches == [1]  # one read of the batch's one image
    for caption, got in zip(captions, out, strict=True):
        (want,) = inline.ground([inline.prepare(GroundingInput(image(480, 640, 1), K, caption))])
        assert got.resolution == want.resolution and got.found == want.found, caption
        np.testing.assert_allclose(got.center, want.center, atol=1e-4)
    assert out[3].found and out[3].resolution["n_candidates"] == 3  # a car may be a van


class CloseDetector(FixedDetector):
    """A detector whose whole-image read misses what its close read finds."""

    def __init__(self, native: list[Detection], close: list[Detection]) -> None:
        super().__init__(native)
        self.prompt_min_score = {"caption": 0.35, "point": 0.35}
        self.close = close
        self.close_calls: list[int] = []

    @staticmethod
    def categories() -> frozenset[str]:
        return frozenset({"car", "pedestrian", "truck"})

    def detect_closely(self, images: list[np.ndarray]) -> list[list[Detection]]:
        self.close_calls.append(len(images))
        return [list(self.close) for _ in images]


class BatchCloseDetector(CloseDetector, BatchDetector):
    """The same, reading whole batches."""

    def __init__(self, native: list[Detection], close: list[Detection]) -> None:
        CloseDetector.__init__(self, native, close)
        self.batches = []


def test_a_caption_whose_object_the_read_missed_is_looked_for_closely() -> None:
    """No car in the whole image's read: the close read's car is the caption's, one close read
    per image for the batch; a category the detector has no class for, or one already found,
    is not looked for again; a close read that finds nothing leaves the caption not found."""
    person = found(PERSON, "Person", 0.8)
    far_car = found(RIGHT, "Car", 0.5)
    detector = BatchCloseDetector([person], [person, far_car])
    grounder = Grounder.from_pretrained("tiny")
    grounder.detector = detector  # type: ignore[assignment]
    frame = image(480, 640, 1)

    def ground_all(*captions: str):  # type: ignore[no-untyped-def]
        return grounder.ground([grounder.prepare(GroundingInput(frame, K, c)) for c in captions])

    car, leftmost = ground_all("the car", "the leftmost car")
    assert detector.close_calls == [1]
    assert car.found and car.resolution["box_2d"] == RIGHT and leftmost.found
    assert car.resolution["note"] == CLOSER_NOTE  # the response says where it was found
    detector.close_calls.clear()
    (lamp,) = ground_all("the lamp")  # no detector class: the indoor finder's, not a close read
    (someone,) = ground_all("the person")
    assert detector.close_calls == [] and not lamp.found and someone.found
    assert "note" not in someone.resolution
    detector.close = [person]
    (truck,) = ground_all("the truck")
    assert detector.close_calls == [1] and not truck.found
    assert truck.resolution["reason"] == "no truck was found"
    inline = Grounder.from_pretrained("tiny")  # detected in `prepare`: the same second look
    inline.detector = CloseDetector([person], [person, far_car])  # type: ignore[assignment]
    assert not inline.detects_in_batches
    item = inline.prepare(GroundingInput(frame, K, "the car"))
    assert item.pending is None and item.referring is not None
    assert [d.box for d in item.referring.detections] == [RIGHT]
    assert item.referring.looked_closer
