"""The ground-plane depth refinement (model/geometry/ground_plane.py), checked on real synthetic
geometry."""

from __future__ import annotations

import pytest
import torch

from model import geometry
from model.data.synthetic import generate_scene
from model.geometry.ground_plane import (
    ground_contact_scale,
    lowest_corners,
    normalise_plane,
    scale_boxes,
)
from model.training.evaluate import BoxArrays


def scene_boxes(seed: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The true boxes of a synthetic scene (N, ...) and its ground plane (4,), float64."""
    scene = generate_scene(seed)
    assert scene.ground_plane is not None
    boxes = BoxArrays.from_annotations(scene.objects)
    center, size, rotation = (
        torch.from_numpy(a) for a in (boxes.center, boxes.size, boxes.rotation)
    )
    return center, size, rotation, torch.from_numpy(scene.ground_plane)


def test_normalise_plane_gives_the_normal_towards_the_ground() -> None:
    kitti = torch.tensor([0.0, -1.0, 0.0, 1.65])  # KITTI's road plane: Y = 1.65 m below
    for plane in (kitti, -2.0 * kitti):  # any scale and sign mean the same plane
        normal, distance = normalise_plane(plane)
        torch.testing.assert_close(normal, torch.tensor([0.0, 1.0, 0.0]))
        assert float(distance) == pytest.approx(1.65)
    batch = torch.stack([kitti, torch.tensor([0.0, 0.0, 2.0, -10.0])])  # and a wall at Z = 5
    normal, distance = normalise_plane(batch)
    assert normal.shape == (2, 3) and distance.tolist() == pytest.approx([1.65, 5.0])


@pytest.mark.parametrize(
    ("plane", "message"),
    [
        ([0.0, 0.0, 0.0, 1.0], "non-zero normal"),
        ([0.0, 1.0, 0.0, 0.0], "through the camera"),
        ([0.0, float("nan"), 0.0, 1.0], "finite"),
        ([0.0, 1.0, 1.65], r"\(a, b, c, d\)"),
    ],
)
def test_normalise_plane_rejects_degenerate_planes(plane: list[float], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        normalise_plane(torch.tensor(plane))


def test_the_synthetic_ground_plane_is_where_the_boxes_stand() -> None:
    for seed in range(5):
        center, size, rotation, plane = scene_boxes(seed)
        normal, distance = normalise_plane(plane)
        height_above = distance - lowest_corners(center, size, rotation, normal) @ normal  # (N,)
        assert height_above.abs().max() < 1e-9, (seed, height_above)  # tilted ones too
        assert normal[1] > 0.95  # the camera is pitched by at most 10°: "down" is mostly +y


def test_exact_contact_puts_a_misplaced_box_back_on_the_ground() -> None:
    center, size, rotation, plane = scene_boxes(4)
    wrong = torch.tensor([0.7, 1.3, 0.85, 1.2, 0.75, 1.45])[: len(center)]
    c, s = scale_boxes(center, size, wrong)  # the same image, wrong depths
    scale = ground_contact_scale(c, s, rotation, plane, sigma_angle=0.0)
    fixed_c, _ = scale_boxes(c, s, scale)
    rel = (fixed_c[:, 2] / center[:, 2] - 1).abs()
    assert rel.max() < 1e-9, rel  # from errors of 15-45 % to none
    # the rescaled box projects exactly where the model saw it
    before = geometry.project_points(geometry.box_corners(c, s, rotation), torch.eye(3))
    after = geometry.project_points(
        geometry.box_corners(fixed_c, s * scale[:, None], rotation), torch.eye(3)
    )
    torch.testing.assert_close(before, after)


def test_uncertain_contact_leans_on_the_model_and_far_objects_more() -> None:
    center, size, rotation, plane = scene_boxes(4)
    c, s = scale_boxes(center, size, torch.full((len(center),), 1.25))
    exact = ground_contact_scale(c, s, rotation, plane, sigma_angle=0.0)
    vague = ground_contact_scale(c, s, rotation, plane, sigma_angle=0.05)
    assert (vague.log().abs() < exact.log().abs()).all()  # pulled towards λ = 1
    # the more grazing the bottom ray (the farther the object), the less the contact counts
    kept = vague.log() / exact.log()  # fraction of the correction applied
    order = torch.argsort(center[:, 2])
    assert kept[order[0]] > kept[order[-1]]


def test_boxes_that_do_not_stand_on_the_plane_keep_the_model_depth() -> None:
    center, size, rotation, plane = scene_boxes(4)
    c, s = scale_boxes(center, size, torch.full((len(center),), 2.5))  # 2.5x: beyond the gate
    torch.testing.assert_close(
        ground_contact_scale(c, s, rotation, plane), torch.ones(len(c), dtype=c.dtype)
    )
    # a box above the horizon: its bottom ray never meets a ground plane below the camera
    up = ground_contact_scale(
        torch.tensor([0.0, -3.0, 10.0]), torch.ones(3), torch.eye(3), torch.tensor([0, -1, 0, 1.5])
    )
    assert float(up) == 1.0


def test_ground_contact_scale_batches_and_keeps_float32() -> None:
    center, size, rotation, plane = scene_boxes(4)
    wrong = torch.linspace(0.8, 1.3, len(center))
    c, s = scale_boxes(center, size, wrong)
    each = torch.stack(
        [ground_contact_scale(c[i], s[i], rotation[i], plane) for i in range(len(c))]
    )
    torch.testing.assert_close(ground_contact_scale(c, s, rotation, plane), each)
    f32 = ground_contact_scale(c.float(), s.float(), rotation.float(), plane.float())
    assert f32.dtype == torch.float32
    torch.testing.assert_close(f32.double(), each, rtol=1e-4, atol=1e-5)
