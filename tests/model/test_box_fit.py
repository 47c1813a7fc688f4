"""The 2D–3D consistency fit (model/geometry/box_fit.py) on known geometry."""

from __future__ import annotations

import math

import pytest
import torch

from model import geometry
from model.geometry.box_fit import allocentric_yaw, box_iou_2d, fit_box, projected_extent

K1 = torch.tensor([[721.5, 0, 609.6], [0, 721.5, 172.9], [0, 0, 1]], dtype=torch.float64)


def random_cars(n: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    u = lambda lo, hi: lo + (hi - lo) * torch.rand(n, generator=g, dtype=torch.float64)  # noqa: E731
    center = torch.stack([u(-8, 8), u(0.5, 1.8), u(6, 40)], 1)
    size = torch.tensor([3.9, 1.53, 1.63], dtype=torch.float64).expand(n, 3)
    rotation = geometry.yaw_to_matrix(u(-math.pi, math.pi))
    return center, size, rotation, K1.expand(n, 3, 3)


def test_allocentric_yaw_is_the_yaw_relative_to_the_ray() -> None:
    center = torch.tensor([[5.0, 1.0, 5.0]], dtype=torch.float64)  # 45° to the right
    R = geometry.yaw_to_matrix(torch.tensor([math.pi / 4 + 0.3], dtype=torch.float64))
    assert float(allocentric_yaw(R, center)) == pytest.approx(0.3)


def test_true_size_and_yaw_give_back_the_true_centre() -> None:
    center, size, R, K = random_cars(64)
    box = projected_extent(center, size, R, K)
    fit = fit_box(size, box, K, allocentric_yaw(R, center), fit_yaw=False)
    torch.testing.assert_close(fit.center, center, atol=1e-6, rtol=0)
    assert fit.box_iou.min() > 0.999


def test_a_box_clipped_at_the_image_border_still_fits() -> None:
    center = torch.tensor([[-9.0, 1.2, 9.0]], dtype=torch.float64)  # half out on the left
    size = torch.tensor([[3.9, 1.53, 1.63]], dtype=torch.float64)
    R = geometry.yaw_to_matrix(torch.tensor([0.4], dtype=torch.float64))
    K = K1[None]
    full = projected_extent(center, size, R, K)
    assert full[0, 0] < 0  # truncated
    clipped = full.clone()
    clipped[:, 0] = 0.0
    wh = torch.tensor([[1242.0, 375.0]], dtype=torch.float64)
    a = allocentric_yaw(R, center)
    fit = fit_box(size, clipped, K, a, image_size=wh, fit_yaw=False)
    assert (fit.center - center).norm() < 0.05
    unbounded = fit_box(size, clipped, K, a, fit_yaw=False)  # without the clip: pulled off
    assert (unbounded.center - center).norm() > 0.5


def test_the_model_depth_pulls_only_as_much_as_it_is_trusted() -> None:
    center, size, R, K = random_cars(16, seed=1)
    box = projected_extent(center, size, R, K)
    a = allocentric_yaw(R, center)
    wrong = center[:, 2] * 1.5
    weak = fit_box(size, box, K, a, depth=wrong, sigma_depth=10.0)
    strong = fit_box(size, box, K, a, depth=wrong, sigma_depth=1e-4)
    assert (weak.center[:, 2] / center[:, 2] - 1).abs().max() < 0.02
    assert (strong.center[:, 2] / wrong - 1).abs().max() < 0.05


def test_a_wrong_yaw_still_keeps_the_projection_on_the_prompt_box() -> None:
    center, size, R, K = random_cars(64, seed=2)
    box = projected_extent(center, size, R, K)
    fit = fit_box(size, box, K, allocentric_yaw(R, center) + 0.6)
    assert fit.box_iou.min() > 0.5


def test_bad_boxes_are_refused() -> None:
    size = torch.ones(1, 3, dtype=torch.float64)
    with pytest.raises(ValueError, match="x2 > x1"):
        fit_box(size, torch.tensor([[10.0, 10, 5, 20]]), K1[None], torch.zeros(1))
    with pytest.raises(ValueError, match="box must be"):
        fit_box(size, torch.zeros(4), K1[None], torch.zeros(1))


def test_box_iou_2d() -> None:
    a = torch.tensor([[0.0, 0, 2, 2]])
    assert float(box_iou_2d(a, torch.tensor([[1.0, 0, 3, 2]]))) == pytest.approx(1 / 3)
    assert float(box_iou_2d(a, torch.tensor([[5.0, 5, 6, 6]]))) == 0.0


def test_a_fit_of_some_rows_equals_those_rows_of_the_whole_fit() -> None:
    """Each row's fit is independent (its own damping), so the grounder may refit a subset."""
    from model.geometry.box_fit import fit_box

    K = torch.tensor([[721.5, 0, 609.6], [0, 721.5, 172.9], [0, 0, 1.0]]).expand(3, 3, 3)
    size = torch.tensor([[3.9, 1.5, 1.6], [0.9, 1.7, 0.7], [5.1, 2.2, 1.9]])
    box = torch.tensor([[500.0, 160, 640, 230], [700, 150, 730, 220], [100, 150, 300, 260]])
    alpha = torch.tensor([1.5, 0.3, 2.0])
    whole = fit_box(size, box, K, alpha)
    rows = torch.tensor([0, 2])
    part = fit_box(size[rows], box[rows], K[rows], alpha[rows])
    merged = whole.scatter(rows, part)
    torch.testing.assert_close(merged.center, whole.center)
    torch.testing.assert_close(merged.rotation, whole.rotation)
