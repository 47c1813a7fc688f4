"""The indoor finder (model/pipeline/indoor_finder.py): activation regions where the activation
was planted, the verification threshold, the not-found path, and its wiring into captions."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from model.language.needs import NeedMatch
from model.language.referring import parse_caption
from model.pipeline.detector import Detection
from model.pipeline.grounder import Grounder
from model.pipeline.imagenet_kinds import INDOOR_CLASSES
from model.pipeline.indoor_finder import (
    STRIDE,
    VERIFY_MIN,
    FindRequest,
    IndoorFinder,
    activation_maps,
    missing_categories,
    regions,
    verified,
)
from model.pipeline.processor import GroundingInput
from model.pipeline.scene_qa import SceneQA
from tests.model.pipeline.test_referring_pipeline import (
    DETECTIONS,
    BatchDetector,
    FixedDetector,
)
from tests.model.test_inference import image, intrinsics

TABLE_LAMP = INDOOR_CLASSES["lamp"][0]


class BrightIsLamp(nn.Module):
    """Stands in for EfficientNet-Lite0: a cell's one feature is the mean brightness of its
    32×32 pixels, and the classifier reads brightness as "table lamp" (logit 12 per unit)."""

    def __init__(self) -> None:
        super().__init__()
        self._fc = nn.Linear(1, 1000)
        with torch.no_grad():
            self._fc.weight.zero_()
            self._fc.bias.zero_()
            self._fc.weight[TABLE_LAMP, 0] = 12.0

    def forward_features(self, rgb: Tensor) -> tuple[Tensor, Tensor]:
        cells = F.avg_pool2d(rgb.mean(1, keepdim=True), STRIDE)  # (B, 1, H/32, W/32)
        return cells, cells

    def classify(self, rgb: Tensor) -> Tensor:
        return self._fc(self.forward_features(rgb)[1].mean(dim=(2, 3)))


def lamp_image(box: tuple[int, int, int, int], size: tuple[int, int] = (640, 480)) -> np.ndarray:
    out = np.zeros((size[1], size[0], 3), dtype=np.uint8)
    x1, y1, x2, y2 = box
    out[y1:y2, x1:x2] = 255
    return out


def iou(a, b) -> float:  # type: ignore[no-untyped-def]
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - ix * iy
    return ix * iy / union


def test_a_planted_activation_gives_a_region_where_it_was_planted() -> None:
    cam = np.zeros((12, 16), dtype=np.float32)  # cells of 40 px over a 640 × 480 image
    cam[3:6, 10:13] = 0.9  # cells x 10..12, y 3..5 → pixels (400, 120) to (520, 240)
    cam[9, 2] = 0.3  # a weaker second object
    boxes = regions(cam, (640, 480))
    # the strongest object's regions first: at 20 % of the peak (a little wider), at 50 %
    assert iou(boxes[0], (400, 120, 520, 240)) > 0.6
    assert max(iou(b, (400, 120, 520, 240)) for b in boxes[:2]) > 0.9
    assert any(iou(b, (80, 360, 120, 400)) > 0.3 for b in boxes[1:])
    assert all(0 <= b[0] < b[2] <= 640 and 0 <= b[1] < b[3] <= 480 for b in boxes)


def test_an_empty_or_broken_map_gives_no_region() -> None:
    assert regions(np.zeros((4, 4), dtype=np.float32), (128, 128)) == []
    assert regions(np.full((4, 4), np.nan, dtype=np.float32), (128, 128)) == []


def test_the_activation_map_peaks_at_the_object() -> None:
    picture = lamp_image((384, 160, 512, 288))
    (cam,) = activation_maps(BrightIsLamp(), picture, ["lamp"], side=640).values()
    assert cam.shape == (480 // STRIDE, 640 // STRIDE)
    row, col = np.unravel_index(int(cam.argmax()), cam.shape)
    assert 384 <= (col + 0.5) * STRIDE <= 512 and 160 <= (row + 0.5) * STRIDE <= 288


def test_verification_keeps_what_reaches_the_threshold_once() -> None:
    boxes = [(0, 0, 10, 10), (1, 1, 10, 10), (50, 50, 60, 60), (80, 80, 90, 90)]
    kept = verified([0.5, 0.6, VERIFY_MIN, VERIFY_MIN - 0.01], boxes)
    assert kept == [1, 2]  # the overlapping pair's better one; the one below the least out
    assert verified([0.1, 0.2], boxes[:2]) == []


def test_the_finder_finds_a_lamp_where_it_is() -> None:
    truth = (384, 160, 512, 288)
    (found,) = IndoorFinder(BrightIsLamp()).find(lamp_image(truth), ["lamp"])
    assert found.category == "lamp" and found.score >= VERIFY_MIN
    assert iou(found.box, truth) >= 0.5


def test_nothing_there_finds_nothing() -> None:
    finder = IndoorFinder(BrightIsLamp())
    assert finder.find(np.zeros((480, 640, 3), dtype=np.uint8), ["lamp"]) == []
    # a category with no ImageNet class is never proposed
    assert finder.find(lamp_image((384, 160, 512, 288)), ["ottoman"]) == []


def test_a_batch_of_requests_is_answered_in_order() -> None:
    finder = IndoorFinder(BrightIsLamp())
    lit, dark = lamp_image((64, 64, 192, 192)), np.zeros((480, 640, 3), dtype=np.uint8)
    out = finder.find_batch([FindRequest(dark, ("lamp",)), FindRequest(lit, ("lamp",))])
    assert out[0] == [] and len(out[1]) == 1


@pytest.mark.parametrize(
    ("caption", "missing"),
    [
        ("the lamp", ("lamp",)),
        ("the car left of the lamp", ("lamp",)),
        ("the ottoman", ()),  # no ImageNet class
        ("the car", ()),  # not an indoor category
    ],
)
def test_what_the_finder_is_asked_for(caption: str, missing: tuple[str, ...]) -> None:
    assert missing_categories(parse_caption(caption), []) == missing


def test_a_detected_category_is_not_looked_for_again() -> None:
    lamp = Detection((0.0, 0.0, 9.0, 9.0), "lamp", "lamp", 0.9)
    assert missing_categories(parse_caption("the lamp"), [lamp]) == ()


class RecordingFinder:
    """Stands in for `IndoorFinder`: the given lamps, and a record of what it was asked."""

    def __init__(self, lamps: list[tuple[float, float, float, float]]) -> None:
        self.lamps = lamps
        self.asked: list[tuple[str, ...]] = []

    def find(self, img: np.ndarray, categories, extra_boxes=()):  # type: ignore[no-untyped-def]
        return self.find_batch([FindRequest(img, tuple(categories))])[0]

    def find_batch(self, requests):  # type: ignore[no-untyped-def]
        self.asked += [r.categories for r in requests]
        return [
            [Detection(b, "lamp", "lamp", 0.5) for b in self.lamps]
            if "lamp" in r.categories
            else []
            for r in requests
        ]


K = intrinsics(640, 480, 500.0)
LAMPS = [(100.0, 100.0, 160.0, 200.0), (420.0, 120.0, 470.0, 210.0)]


@pytest.fixture(params=["inline", "batched"])
def grounder(request: pytest.FixtureRequest) -> Grounder:
    g = Grounder.from_pretrained("tiny")
    detector = FixedDetector if request.param == "inline" else BatchDetector
    g.detector = detector(DETECTIONS)  # type: ignore[assignment]
    g.finder = RecordingFinder(LAMPS)  # type: ignore[assignment]
    return g


def ground(grounder: Grounder, **prompt):  # type: ignore[no-untyped-def]
    item = grounder.prepare(GroundingInput(image(480, 640, 1), K, **prompt))
    (pred,) = grounder.ground([item])
    return pred


def test_a_caption_naming_a_lamp_resolves_over_the_finders_boxes(grounder: Grounder) -> None:
    pred = ground(grounder, text="the rightmost lamp")
    assert grounder.finder.asked == [("lamp",)]  # type: ignore[union-attr]
    assert pred.found and pred.resolution["n_candidates"] == 2
    assert 420 <= pred.center_2d[0] <= 470  # the right lamp's box was the prompt box


def test_box_prompts_and_covered_captions_do_not_run_the_finder(grounder: Grounder) -> None:
    ground(grounder, text="the lamp", box_2d=(100.0, 100.0, 160.0, 200.0))
    ground(grounder, text="the leftmost car")
    assert grounder.finder.asked == []  # type: ignore[union-attr]


def test_a_lamp_the_finder_does_not_find_is_not_found(grounder: Grounder) -> None:
    grounder.finder.lamps = []  # type: ignore[union-attr]
    pred = ground(grounder, text="the lamp")
    assert not pred.found and pred.resolution["reason"] == "no lamp was found"


class LampNeeds:
    """Stands in for `NeedMatcher`: every need is met by a lamp."""

    def match(self, question: str) -> list[NeedMatch]:
        return [NeedMatch("lamp", 0.9, "a lamp gives light to read by")]


def test_a_need_for_a_lamp_is_answered_with_the_finders_lamp(grounder: Grounder) -> None:
    qa = SceneQA(grounder, needs=LampNeeds())  # type: ignore[arg-type]
    question = "I want to read but it is too dark. What should I switch on?"
    item = GroundingInput(image(480, 640, 1), K, question, task="vqa")
    plan = qa.plan(item)
    assert grounder.finder.asked == [("lamp",)]  # type: ignore[union-attr]
    assert [c.category for c in plan.candidates] == ["lamp"]
    assert plan.candidates[0].detection.box in LAMPS
    answer = qa.finish(plan, grounder.ground(list(plan.inputs)))
    assert "lamp" in answer.text and len(answer.used) == 1


def test_a_need_the_finder_cannot_meet_says_so(grounder: Grounder) -> None:
    grounder.finder.lamps = []  # type: ignore[union-attr]
    qa = SceneQA(grounder, needs=LampNeeds())  # type: ignore[arg-type]
    item = GroundingInput(image(480, 640, 1), K, "What should I switch on to read?", task="vqa")
    answer = qa.answer(item)
    assert grounder.finder.asked == [("lamp",)]  # type: ignore[union-attr]
    assert "could not find a lamp" in answer.text and answer.used == ()


def test_the_finder_leaves_to_the_detector_the_categories_it_has_a_class_for() -> None:
    """A bed the COCO detector did not find is not looked for by the ImageNet head; a lamp,
    which COCO has no class for, is; a detector that says nothing of its classes leaves all."""
    from model.pipeline.coco_detector import CocoDetector
    from model.pipeline.indoor_finder import finder_classes

    coco = finder_classes(CocoDetector)
    assert "lamp" in coco and "switch" in coco and "bed" not in coco and "sofa" not in coco
    assert finder_classes(object()) == dict(INDOOR_CLASSES)
    assert missing_categories(parse_caption("the bed"), [], coco) == ()
    assert missing_categories(parse_caption("the bed"), []) == ("bed",)
