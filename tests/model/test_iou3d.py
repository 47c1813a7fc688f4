"""Tests for model/geometry/iou3d.py: exact oriented 3D IoU against an independent Monte-Carlo
estimate
and closed-form cases (identical, nested, touching, disjoint, rotated cubes)."""

from __future__ import annotations

import math

import pytest
import torch
from torch.autograd import gradcheck

from model import geometry
from model.geometry import box_corners, euler_to_matrix, quaternion_to_matrix
from model.geometry.iou3d import box3d_iou, box3d_iou_axis_aligned, box3d_volume

F64 = torch.float64


def _t(*values: float, dtype: torch.dtype = F64) -> torch.Tensor:
    return torch.tensor(values, dtype=dtype)


def _rotz(angle: float, dtype: torch.dtype = F64) -> torch.Tensor:
    return euler_to_matrix(torch.tensor(0.0, dtype=dtype), 0.0, torch.tensor(angle, dtype=dtype))


def _cube(center=(0.0, 0.0, 0.0), side=1.0, R=None, dtype=F64) -> torch.Tensor:
    R = torch.eye(3, dtype=dtype) if R is None else R.to(dtype)
    return box_corners(_t(*center, dtype=dtype), _t(side, side, side, dtype=dtype), R)


def _random_boxes(n: int, seed: int, spread: float = 0.4):
    gen = torch.Generator().manual_seed(seed)
    center = torch.randn(n, 3, generator=gen, dtype=F64) * spread
    size = torch.rand(n, 3, generator=gen, dtype=F64) * 1.5 + 0.5
    R = quaternion_to_matrix(torch.randn(n, 4, generator=gen, dtype=F64))
    return center, size, R


def _monte_carlo_iou(params_a, params_b, samples: int, seed: int) -> tuple[float, float]:
    """IoU and its standard error from uniform samples inside box A (independent of corners)."""
    (ca, sa, Ra), (cb, sb, Rb) = params_a, params_b
    gen = torch.Generator().manual_seed(seed)
    local = (torch.rand(samples, 3, generator=gen, dtype=F64) - 0.5) * sa  # A's local frame
    world = local @ Ra.T + ca
    in_b = (((world - cb) @ Rb).abs() <= sb / 2).all(dim=-1)  # B's local frame: Rbᵀ (p − cb)
    frac = in_b.double().mean().item()
    va, vb = sa.prod().item(), sb.prod().item()
    inter = frac * va
    iou = inter / (va + vb - inter)
    # d IoU / d inter = (va + vb) / union², and se(inter) = va · sqrt(f (1 − f) / n).
    se = (va + vb) / (va + vb - inter) ** 2 * va * math.sqrt(frac * (1 - frac) / samples)
    return iou, se


def test_matches_monte_carlo_on_random_oriented_pairs():
    ca, sa, Ra = _random_boxes(6, seed=0, spread=0.2)
    cb, sb, Rb = _random_boxes(6, seed=1, spread=0.2)
    iou = box3d_iou(box_corners(ca, sa, Ra), box_corners(cb, sb, Rb))  # (6,)
    overlapping = 0
    for i in range(6):
        mc, se = _monte_carlo_iou(
            (ca[i], sa[i], Ra[i]), (cb[i], sb[i], Rb[i]), 200_000, seed=10 + i
        )
        assert abs(iou[i].item() - mc) <= 5 * se + 1e-9, (i, iou[i].item(), mc, se)
        overlapping += mc > 0.05
    assert overlapping >= 4  # the check is not vacuous


def test_monte_carlo_would_catch_a_wrong_answer():
    # Twin: the same estimate rejects the AABB shortcut on a rotated pair.
    params_a = (_t(0, 0, 0), _t(2.0, 1.0, 1.0), _rotz(0.0))
    params_b = (_t(0.3, 0.2, 0.0), _t(2.0, 1.0, 1.0), _rotz(0.6))
    a, b = box_corners(*params_a), box_corners(*params_b)
    mc, se = _monte_carlo_iou(params_a, params_b, 200_000, seed=3)
    assert abs(box3d_iou(a, b).item() - mc) <= 5 * se
    assert abs(box3d_iou_axis_aligned(a, b).item() - mc) > 20 * se


@pytest.mark.parametrize("dtype", [torch.float32, F64])
def test_identical_boxes(dtype):
    c, s, R = _random_boxes(5, seed=4)
    corners = box_corners(c, s, R).to(dtype)
    iou = box3d_iou(corners, corners)
    assert iou.dtype == dtype
    torch.testing.assert_close(iou, torch.ones(5, dtype=dtype), atol=1e-5, rtol=0)
    # Same box, far from the camera.
    far = corners + torch.tensor([20.0, 1.0, 60.0], dtype=dtype)
    torch.testing.assert_close(box3d_iou(far, far), torch.ones(5, dtype=dtype), atol=1e-4, rtol=0)


@pytest.mark.parametrize("dtype", [torch.float32, F64])
def test_cube_rotated_by_90_degrees_is_the_same_cube(dtype):
    # Corners relabelled, every face coplanar with one of the other box's faces.
    a = _cube(dtype=dtype)
    for R in (
        _rotz(math.pi / 2, dtype),
        euler_to_matrix(_t(math.pi / 2)[0], _t(math.pi / 2)[0], 0.0),
    ):
        b = _cube(R=R, dtype=dtype)
        torch.testing.assert_close(
            box3d_iou(a, b), torch.tensor(1.0, dtype=dtype), atol=1e-5, rtol=0
        )
        torch.testing.assert_close(
            box3d_iou(b, a), torch.tensor(1.0, dtype=dtype), atol=1e-5, rtol=0
        )


def test_cube_rotated_by_45_degrees_closed_form():
    # Square ∩ square rotated 45° = regular octagon of area 2(√2 − 1); IoU = 1/√2.
    iou = box3d_iou(_cube(), _cube(R=_rotz(math.pi / 4)))
    torch.testing.assert_close(iou, torch.tensor(1 / math.sqrt(2), dtype=F64))


def test_nested_box_gives_volume_ratio():
    outer = box_corners(_t(1, 2, 10), _t(4.0, 2.0, 3.0), _rotz(0.3))
    inner = box_corners(_t(1.2, 2.1, 10), _t(1.0, 0.5, 0.7), _rotz(-1.1))
    expected = torch.tensor(1.0 * 0.5 * 0.7 / 24.0, dtype=F64)
    torch.testing.assert_close(box3d_iou(outer, inner), expected)
    torch.testing.assert_close(box3d_iou(inner, outer), expected)
    # Nested with a shared face (same normal): still the volume ratio.
    flush = box_corners(_t(0.25, 0.0, 0.0), _t(0.5, 1.0, 1.0), torch.eye(3, dtype=F64))
    torch.testing.assert_close(box3d_iou(_cube(), flush), torch.tensor(0.5, dtype=F64))


@pytest.mark.parametrize("dtype", [torch.float32, F64])
def test_face_touching_boxes_have_zero_iou(dtype):
    a = _cube(dtype=dtype)
    for center in ((1.0, 0.0, 0.0), (0.0, -1.0, 0.0), (1.0, 0.3, 0.2), (0.0, 0.0, 1.0)):
        b = _cube(center=center, dtype=dtype)
        assert box3d_iou(a, b).abs().item() < 1e-5, center
        assert box3d_iou(b, a).abs().item() < 1e-5, center
    # Touching along an edge of a rotated box.
    b = _cube(center=(0.5 + math.sqrt(0.5), 0.0, 0.0), R=_rotz(math.pi / 4), dtype=dtype)
    assert box3d_iou(a, b).abs().item() < 1e-5


def test_partial_overlap_axis_aligned_closed_form():
    b = _cube(center=(0.5, 0.25, 0.0))
    inter = 0.5 * 0.75
    torch.testing.assert_close(box3d_iou(_cube(), b), torch.tensor(inter / (2 - inter), dtype=F64))
    # For axis-aligned boxes the AABB shortcut is exact too.
    torch.testing.assert_close(box3d_iou_axis_aligned(_cube(), b), box3d_iou(_cube(), b))


def test_disjoint_boxes():
    a = _cube()
    for center in ((3.0, 0, 0), (0.0, 0.0, -1.01), (1.3, 1.3, 0.0)):
        assert box3d_iou(a, _cube(center=center, R=_rotz(0.05))).item() == 0.0
    # Bounding spheres overlap, boxes do not.
    assert box3d_iou(a, _cube(center=(1.1, 0.0, 0.0), R=_rotz(0.0))).item() == 0.0


def test_near_degenerate_boxes():
    a = _cube()
    thin = box_corners(_t(0.1, 0, 0), _t(1e-6, 0.5, 0.5), _rotz(0.2))
    iou = box3d_iou(a, thin)
    torch.testing.assert_close(iou, torch.tensor(1e-6 * 0.25, dtype=F64), atol=1e-12, rtol=1e-3)
    flat = box_corners(_t(0.1, 0, 0), _t(0.0, 0.5, 0.5), _rotz(0.2))
    assert box3d_iou(a, flat).item() == 0.0
    # Offsets just off coplanar: a hair of overlap or a hair of gap.
    for gap, expected in ((1e-9, 0.0), (-1e-9, 1e-9 / (2 - 1e-9))):
        b = _cube(center=(1.0 + gap, 0.0, 0.0))
        assert abs(box3d_iou(a, b).item() - expected) < 1e-8


def test_batch_shapes_and_broadcasting():
    ca, sa, Ra = _random_boxes(12, seed=5)
    cb, sb, Rb = _random_boxes(12, seed=6)
    a, b = box_corners(ca, sa, Ra), box_corners(cb, sb, Rb)  # (12, 8, 3)
    flat = box3d_iou(a, b)
    grid = box3d_iou(a.reshape(3, 4, 8, 3), b.reshape(3, 4, 8, 3))
    assert grid.shape == (3, 4)
    torch.testing.assert_close(grid.flatten(), flat)
    # Each pair on its own gives the same answer as in the batch.
    torch.testing.assert_close(torch.stack([box3d_iou(a[i], b[i]) for i in range(12)]), flat)
    # One box against many.
    one_vs_all = box3d_iou(a[:1], b)
    assert one_vs_all.shape == (12,)
    torch.testing.assert_close(one_vs_all[3], box3d_iou(a[0], b[3]))
    assert box3d_iou(a[:0], b[:0]).shape == (0,)
    torch.testing.assert_close(box3d_iou(a, b), box3d_iou(b, a))
    assert ((flat >= 0) & (flat <= 1)).all()


def test_bad_inputs_raise():
    a = _cube()
    with pytest.raises(ValueError, match=r"\(\.\.\., 8, 3\)"):
        box3d_iou(a[:6], a)
    with pytest.raises(ValueError, match=r"\(\.\.\., 8, 3\)"):
        box3d_iou(a, a[..., :2])
    with pytest.raises(ValueError, match="broadcast"):
        box3d_iou(a.expand(3, 8, 3), a.expand(2, 8, 3))
    with pytest.raises(ValueError, match="floating"):
        box3d_iou(a.long(), a.long())
    with pytest.raises(ValueError, match="Tensor"):
        box3d_iou(a.tolist(), a)
    with pytest.raises(ValueError, match=r"\(\.\.\., 8, 3\)"):
        box3d_volume(torch.ones(4, 3))
    with pytest.raises(ValueError, match=r"\(\.\.\., 8, 3\)"):
        box3d_iou_axis_aligned(a, torch.ones(8, 2))


def test_volume_and_reexport():
    c, s, R = _random_boxes(4, seed=7)
    torch.testing.assert_close(box3d_volume(box_corners(c, s, R)), s.prod(-1))
    assert geometry.box3d_iou is box3d_iou


def test_gradcheck_generic_pair():
    a = box_corners(_t(0.0, 0.0, 0.0), _t(2.0, 1.0, 1.5), _rotz(0.3)).requires_grad_()
    b = box_corners(
        _t(0.4, 0.2, 0.1), _t(1.5, 1.2, 1.0), euler_to_matrix(_t(0.2)[0], _t(0.1)[0], 0.0)
    )
    assert gradcheck(box3d_iou, (a, b.requires_grad_()))
