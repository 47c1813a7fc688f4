"""Vehicle kinds in caption resolution: the ImageNet head tells a van from a car where the 2D
detector cannot (model/pipeline/referring.py `kind_categories`, grounder.py `read_kinds`)."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import torch
from torch import nn

from model.language.referring import parse_caption
from model.pipeline.detector import Detection, project_category
from model.pipeline.grounder import Grounder
from model.pipeline.imagenet_kinds import VEHICLE_CLASSES
from model.pipeline.processor import GroundingInput
from model.pipeline.referring import ReferringPlan, kind_categories, resolve_plan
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


def plan(caption: str, kinds: tuple, detections: tuple = STREET) -> ReferringPlan:
    return ReferringPlan(
        expression=parse_caption(caption),
        detections=detections,
        reads=(None,) * len(detections),  # type: ignore[arg-type]
        colours=(None,) * len(detections),
        kinds=kinds,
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
