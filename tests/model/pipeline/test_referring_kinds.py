"""Vehicle kinds in caption resolution: the ImageNet head tells a van from a car where the 2D
detector cannot (model/pipeline/referring.py `kind_categories`, grounder.py `read_kinds`)."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import pytest
import torch
from torch import nn

from model.language.referring import parse_caption
from model.pipeline.detector import Detection, project_category
from model.pipeline.grounder import Grounder
from model.pipeline.imagenet_kinds import VEHICLE_CLASSES
from model.pipeline.processor import GroundingInput
from model.pipeline.referring import (
    ReferringPlan,
    height_kinds,
    kind_categories,
    resolve_plan,
)
from tests.model.pipeline.test_referring_pipeline import FixedDetector
from tests.model.test_inference import intrinsics


@dataclass(frozen=True)
class Box:
    center: tuple[float, float, float]
    size: tuple[float, float, float] = (4.0, 1.6, 1.8)


def found(box: tuple, label: str, score: float) -> Detection:
    return Detection(box=box, label=label, category=project_category(label), score=score)


def read(**p: float) -> dict[str, float]:
    """A kinds reading: the named kinds' probabilities, the rest 0."""
    return {name: p.get(name, 0.0) for name in VEHICLE_CLASSES}


# Left to right: a car, a car-labelled van, a truck-labelled van, a far car; by score.
CAR = found((10, 100, 110, 160), "car", 0.9)
VAN_AS_CAR = found((200, 100, 300, 170), "car", 0.8)
VAN_AS_TRUCK = found((400, 100, 480, 170), "truck", 0.5)
FAR_CAR = found((600, 120, 620, 132), "car", 0.6)
STREET = (CAR, VAN_AS_CAR, VAN_AS_TRUCK, FAR_CAR)
BOXES = tuple(Box((-6.0 + 4 * i, 1.0, 10.0 + i)) for i in range(4))


def plan(
    caption: str, kinds: tuple, detections: tuple = STREET, heights: tuple = ()
) -> ReferringPlan:
    return ReferringPlan(
        expression=parse_caption(caption),
        detections=detections,
        reads=(None,) * len(detections),  # type: ignore[arg-type]
        colours=(None,) * len(detections),
        kinds=kinds,
        heights=heights,
    )


def chosen(caption: str, kinds: tuple) -> Detection | None:
    _, order = resolve_plan(plan(caption, kinds), BOXES)
    return STREET[order[0]] if order else None


def test_a_van_read_outranks_a_higher_scoring_car() -> None:
    kinds = (read(car=0.8), read(van=0.7), read(truck=0.6), read(car=0.01))
    assert chosen("the van", ()) is CAR  # without kinds: the highest-scoring vehicle
    assert chosen("the van", kinds) is VAN_AS_CAR
    assert chosen("the rightmost van", kinds) is VAN_AS_CAR  # the truck is read as a truck
    assert chosen("the truck", kinds) is VAN_AS_TRUCK


def test_a_van_read_is_no_car_and_an_unsure_read_keeps_the_detectors_label() -> None:
    kinds = (read(car=0.8), read(van=0.7), read(van=0.6), read(car=0.01, van=0.02))
    assert chosen("the second car from the left", ()) is VAN_AS_CAR
    assert chosen("the second car from the left", kinds) is FAR_CAR  # the far car stays a car
    resolution, order = resolve_plan(plan("the car", kinds), BOXES)
    assert resolution.n_candidates == 2 and {STREET[i] for i in order} == {CAR, FAR_CAR}


def test_no_van_read_takes_the_likeliest_van_then_the_trucks_then_every_vehicle() -> None:
    weak = (read(car=0.3), read(van=0.05), read(van=0.2, truck=0.1), read())
    assert chosen("the van", weak) is VAN_AS_TRUCK  # likeliest, at PRESUPPOSED_KIND or more
    weak = (read(car=0.3), read(van=0.2), read(van=0.05), read())
    assert chosen("the van", weak) is VAN_AS_CAR  # the likeliest before the truck
    none = (read(car=0.3), read(van=0.05), read(van=0.02), read())
    categories = kind_categories(parse_caption("the van"), STREET, none)
    assert ["van" in c for c in categories] == [False, False, True, False]  # the truck only
    assert chosen("the van", none) is VAN_AS_TRUCK
    cars = (CAR, VAN_AS_CAR, FAR_CAR)  # no truck: as without kinds, every vehicle
    categories = kind_categories(parse_caption("the van"), cars, none[:2] + none[3:])
    assert ["van" in c for c in categories] == [True, True, True]
    confident = (read(car=0.9), read(car=0.9), read(truck=0.9), read(car=0.9))
    resolution, order = resolve_plan(plan("the van", confident), BOXES)
    assert order == [] and resolution.reason == "no van was found"


def test_a_car_too_tall_to_be_one_is_a_van_or_a_truck() -> None:
    """A detected car whose height standing on the ground (`standing_heights`) is a van's is no
    "car": "the nearest car" passes it by and "the van" takes it. A car-sized one, or one the
    ImageNet head reads confidently as a car, stays a car; a van's height that a car could
    still have, given the odds of cars over vans (`KIND_PRIOR`), decides nothing."""
    street = (CAR, VAN_AS_CAR, FAR_CAR)
    nearest_first = (Box((-6.0, 1.0, 20.0)), Box((-2.0, 1.0, 12.0)), Box((2.0, 1.0, 40.0)))
    tall = ((1.55, 0.05), (3.0, 0.05), None)

    def chosen_here(caption: str, kinds: tuple = (), heights: tuple = tall) -> Detection:
        _, order = resolve_plan(plan(caption, kinds, street, heights), nearest_first)
        return street[order[0]]

    assert chosen_here("the nearest car", heights=()) is VAN_AS_CAR
    assert chosen_here("the nearest car") is CAR
    assert chosen_here("the van") is VAN_AS_CAR
    assert (
        chosen_here("the van", kinds=(read(car=0.8), read(car=0.2), read(car=0.01))) is VAN_AS_CAR
    )
    categories = kind_categories(parse_caption("the car"), street, (), tall)
    assert categories[1] == {"van", "truck"} and "car" in categories[0] and "car" in categories[2]
    confident = (read(car=0.8), read(car=0.7), read(car=0.01))
    assert chosen_here("the nearest car", kinds=confident) is VAN_AS_CAR  # the head decides
    unsure = ((1.55, 0.05), (1.9, 0.05), None)  # a tall car: the odds keep it one
    assert chosen_here("the nearest car", heights=unsure) is VAN_AS_CAR
    posterior = height_kinds(3.0, 0.05)
    assert sum(posterior.values()) == pytest.approx(1.0) and posterior["car"] < 1e-3
    assert height_kinds(1.53, 0.05)["car"] > 0.9


class ColourBackbone(nn.Module):
    """Stands in for the EfficientNet: a red crop is a minivan, any other a sports car."""

    def __init__(self) -> None:
        super().__init__()
        self.scale = nn.Parameter(torch.ones(()))
        self.calls: list[int] = []

    def classify(self, rgb: torch.Tensor) -> torch.Tensor:
        self.calls.append(len(rgb))
        red = rgb[:, 0].mean((1, 2)) - rgb[:, 1:].mean((1, 2, 3))  # (B,)
        logits = torch.zeros(len(rgb), 1000)
        logits[:, 656] = 20 * (red > 0.3).float()  # minivan
        logits[:, 817] = 20 * (red <= 0.3).float()  # sports car
        return logits * self.scale


@dataclass
class Region:
    backbone: ColourBackbone


def test_read_kinds_classifies_every_captions_vehicles_in_one_forward() -> None:
    frame = np.full((240, 640, 3), 90, dtype=np.uint8)
    frame[100:170, 200:300] = (230, 20, 20)  # the car-labelled detection is a red van
    person = found((500, 60, 530, 200), "person", 0.9)
    grounder = Grounder.from_pretrained("tiny")
    grounder.detector = FixedDetector([CAR, VAN_AS_CAR, person])  # type: ignore[assignment]
    K = intrinsics(640, 240, 500.0)
    items = [
        grounder.prepare(GroundingInput(frame, K, caption))
        for caption in ("the van", "the leftmost car", "the pedestrian")
    ]
    assert [len(i.referring.kind_crops) for i in items] == [2, 2, 0]  # only vehicle kinds
    backbone = ColourBackbone()
    grounder.region = Region(backbone)  # type: ignore[assignment]
    van, car, walker = grounder.read_kinds(items)
    assert backbone.calls == [4] and walker is items[2]
    assert van.referring.kind_crops == () and len(van.referring.kinds) == 2
    assert van.referring.kinds[1]["van"] > 0.9 and van.referring.kinds[0]["car"] > 0.9
    assert car.referring.kinds == van.referring.kinds  # the same image's detections
    assert grounder.read_kinds([van]) == [van]  # read once
    grounder.region = None  # the box fit without the region reader
    (pred,) = grounder.ground([van])
    assert pred.found and pred.resolution["n_candidates"] == 1
    assert grounder.ground([replace(van, referring=items[0].referring)])[0].found


def test_a_captions_vehicles_are_measured_on_the_ground_their_image_gives() -> None:
    """A street of cars, people and a van the detector calls a car, 1.5 m camera: the caption's plan
    measures each vehicle's height on the ground the detections give (`standing_heights`), so
    "the nearest car" is the nearest car, not the nearer van, and "the van" is the van."""
    from tests.model.test_ground_estimate import H, K, W, standing_box

    def seen(category: str, x: float, z: float) -> tuple[float, ...]:
        return tuple(float(v) for v in standing_box(category, x, z, 0.3, 1.5, 0.0))

    cars = [seen("car", x, z) for x, z in ((-3.0, 12.0), (3.0, 20.0), (-2.0, 30.0))]
    van = seen("van", 2.5, 9.0)
    people = [seen("pedestrian", x, z) for x, z in ((-5.0, 8.0), (4.0, 15.0), (6.0, 25.0))]
    detections = [found(b, "car", 0.9 - 0.1 * i) for i, b in enumerate([*cars, van])]
    detections += [found(b, "person", 0.8) for b in people]
    grounder = Grounder.from_pretrained("tiny")
    grounder.detector = FixedDetector(detections)  # type: ignore[assignment]
    rgb = np.zeros((H, W, 3), np.uint8)

    def caption(text: str) -> tuple[ReferringPlan, tuple[float, ...]]:
        item = grounder.prepare(GroundingInput(rgb, K, text))
        (pred,) = grounder.ground([item])
        assert item.referring is not None and pred.found
        return item.referring, tuple(pred.resolution["box_2d"])

    plan, box = caption("the nearest car")
    assert box == cars[0]
    heights = [h[0] for h in plan.heights if h is not None]
    assert len(heights) == 4 and heights[3] > 2.0 > max(heights[:3])
    assert caption("the van")[1] == van
    # A ground two objects stand on fits them exactly: it measures nothing (MEASURING_CONTACTS).
    grounder.detector = FixedDetector(detections[:1] + detections[3:4])  # type: ignore[assignment]
    plan, _ = caption("the nearest car")
    estimate = plan.reads[0].ground_estimate
    assert estimate is not None and estimate.n_used == 2 and plan.heights == (None, None)
