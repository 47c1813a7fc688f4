"""A point prompt no detection contains: a box prompt around the point, the category's prior
size at its ground-plane depth (model/pipeline/processor.py `point_region`,
model/geometry/ground_plane.py `depth_at_height`)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from model.geometry.ground_plane import depth_at_height
from model.geometry.size_priors import size_prior
from model.pipeline.grounder import Grounder
from model.pipeline.processor import GroundingInput, point_region
from tests.model.pipeline.test_referring_kinds import found
from tests.model.pipeline.test_referring_pipeline import BatchDetector, FixedDetector
from tests.model.test_inference import image, intrinsics

K = intrinsics(1242, 375, 721.5)
WH = (1242, 375)
KITTI_PLANE = (0.0, -1.0, 0.0, 1.65)  # the road 1.65 m under the camera (y down)


def test_depth_at_height_meets_the_plane_under_the_camera() -> None:
    uv = torch.tensor([[600.0, 250.0], [900.0, 300.0], [600.0, 100.0]], dtype=torch.float64)
    Kt = torch.from_numpy(K).expand(3, 3, 3)
    plane = torch.tensor(KITTI_PLANE, dtype=torch.float64).expand(3, 4)
    z = depth_at_height(uv, Kt, plane, torch.full((3,), 0.75, dtype=torch.float64))
    ray_y = (uv[:, 1] - K[1, 2]) / K[1, 1]
    np.testing.assert_allclose(z[:2], (1.65 - 0.75) / ray_y[:2])  # Y of the centre: 0.9 m down
    assert math.isnan(float(z[2]))  # above the horizon: never 0.75 m above the road


def test_the_region_is_centred_on_the_point_and_scales_with_depth_and_prior() -> None:
    near, far = (600.0, 280.0), (600.0, 230.0)  # lower in the frame: nearer
    car_near = point_region(near, K, "the car", WH, KITTI_PLANE)
    car_far = point_region(far, K, "the car", WH, KITTI_PLANE)
    assert car_near is not None and car_far is not None
    for box, (u, v) in ((car_near, near), (car_far, far)):
        assert (box[0] + box[2]) / 2 == pytest.approx(u)
        assert (box[1] + box[3]) / 2 == pytest.approx(v)
    length, height, width = size_prior("the car")  # type: ignore[misc]
    z = (1.65 - height / 2) / ((near[1] - K[1, 2]) / K[1, 1])
    assert car_near[3] - car_near[1] == pytest.approx(K[1, 1] * height / z)
    assert car_near[2] - car_near[0] == pytest.approx(K[0, 0] * (length + width) / 2 / z)
    assert car_near[3] - car_near[1] > car_far[3] - car_far[1]  # nearer: larger
    person = point_region(near, K, "the pedestrian", WH, KITTI_PLANE)
    assert person is not None and person[2] - person[0] < car_near[2] - car_near[0]
    assert point_region((600.0, 100.0), K, "the car", WH, KITTI_PLANE) is None  # in the sky
    assert point_region(near, K, "the car", WH, None) is None  # no plane: no depth for it


def test_the_region_is_clipped_to_the_image_and_none_when_ill_posed() -> None:
    edge = point_region((2.0, 300.0), K, "the car", WH, KITTI_PLANE)
    inside = point_region((600.0, 300.0), K, "the car", WH, KITTI_PLANE)  # the same row
    assert edge is not None and inside is not None
    assert edge[0] == 0.0 and edge[2] == pytest.approx(2.0 + (inside[2] - inside[0]) / 2)
    assert edge[3] == inside[3] == 375.0  # its bottom is cut by the frame's
    assert point_region((600.0, 374.0), K, "the bus", WH, KITTI_PLANE) is None  # taller than it


CAR = (100.0, 150.0, 300.0, 260.0)


@pytest.mark.parametrize("batched", [False, True])
def test_a_point_no_detection_contains_reads_the_region_and_says_so(batched: bool) -> None:
    grounder = Grounder.from_pretrained("tiny")
    detections = [found(CAR, "car", 0.9)]
    grounder.detector = (BatchDetector if batched else FixedDetector)(detections)  # type: ignore[assignment]
    frame = image(375, 1242, 3)
    on_car, off = (200.0, 200.0), (800.0, 300.0)
    items = [
        grounder.prepare(GroundingInput(frame, K, "the car", point_2d=p, ground_plane=KITTI_PLANE))
        for p in (on_car, off, (800.0, 100.0))
    ]
    items = grounder.detect_pending(items)
    car, region, sky = items
    assert car.box_2d == CAR and car.detected and not car.point_region
    assert region.point_region and region.detected
    assert region.box_2d == point_region(off, K, "the car", WH, KITTI_PLANE)
    assert sky.box_2d is None and not sky.point_region  # the heads read the point alone
    (planeless,) = grounder.detect_pending(
        [grounder.prepare(GroundingInput(frame, K, "the car", point_2d=off))]
    )  # the tiny frame's detections give no plane either
    assert planeless.box_2d is None and not planeless.point_region
    preds = grounder.ground(items)
    assert "point_region" in preds[1].depth_sources and "detector" not in preds[1].depth_sources
    assert "detector" in preds[0].depth_sources and "point_region" not in preds[0].depth_sources
    assert all(np.isfinite(p.center).all() for p in preds)
