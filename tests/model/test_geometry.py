"""Tests for model/geometry/camera.py: real KITTI boxes, round trips and gradchecks in float64."""

from __future__ import annotations

import math

import pytest
import torch
from torch.autograd import gradcheck

from model import geometry as g

F64 = torch.float64


def _gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _random_rotation(n: int, seed: int = 0, dtype: torch.dtype = F64) -> torch.Tensor:
    q = torch.randn(n, 4, generator=_gen(seed), dtype=F64)
    return g.quaternion_to_matrix(q).to(dtype)  # (n, 3, 3)


def _t(*values: float) -> torch.Tensor:
    return torch.tensor(values if len(values) > 1 else values[0], dtype=F64)


def _kitti_K(dtype: torch.dtype = F64) -> torch.Tensor:
    return torch.tensor([[721.5377, 0, 609.5593], [0, 721.5377, 172.854], [0, 0, 1]], dtype=dtype)


# ------------------------------------------------------------------------------ real data


def test_kitti_boxes_reproduce_annotated_2d_boxes(kitti_frame):
    assert len(kitti_frame.objects) == 4
    for obj in kitti_frame.objects:
        x, y, z, length, height, width, ry = obj.bbox_cam3d
        center = torch.tensor([x, y, z], dtype=F64)
        size = torch.tensor([length, height, width], dtype=F64)
        corners = g.box_corners(center, size, g.yaw_to_matrix(torch.tensor(ry, dtype=F64)))
        uv = g.project_points(corners, kitti_frame.K)  # (8, 2)
        x1, y1, x2, y2 = g.bbox_2d_from_corners(uv, kitti_frame.width, kitti_frame.height)
        bx, by, bw, bh = obj.bbox
        expected = torch.tensor([bx, by, bx + bw, by + bh], dtype=F64)
        got = torch.stack((x1, y1, x2, y2))
        assert (got - expected).abs().max() <= 0.5, (obj.category, got, expected)
        # The near-plane-aware variant agrees for boxes wholly in front.
        clipped = g.bbox_2d_from_box(
            center, size, g.yaw_to_matrix(ry), kitti_frame.K, kitti_frame.width, kitti_frame.height
        )
        torch.testing.assert_close(clipped, got)
        assert g.corners_in_front(corners).all()


def test_kitti_back_project_recovers_centres(kitti_frame):
    for obj in kitti_frame.objects:
        x, y, z = obj.bbox_cam3d[:3]
        uv = torch.tensor(obj.center2d, dtype=F64)
        xyz = g.back_project(uv, torch.tensor(z, dtype=F64), kitti_frame.K)
        # center2d was made with the full 3x4 P2 (2 mm offsets), hence the 1 cm tolerance.
        assert (xyz - torch.tensor([x, y, z], dtype=F64)).abs().max() < 0.01, xyz


def test_kitti_wrong_intrinsics_miss_the_boxes(kitti_frame):
    # Twin of the real-data check: a 5% focal error moves the boxes well past 0.5 px.
    K = g.scale_intrinsics(kitti_frame.K, 1.05, 1.05)
    obj = kitti_frame.objects[0]
    x, y, z, length, height, width, ry = obj.bbox_cam3d
    corners = g.box_corners(
        torch.tensor([x, y, z], dtype=F64),
        torch.tensor([length, height, width], dtype=F64),
        g.yaw_to_matrix(ry),
    )
    box = g.bbox_2d_from_corners(
        g.project_points(corners, K), kitti_frame.width, kitti_frame.height
    )
    bx, by, bw, bh = obj.bbox
    assert (box - torch.tensor([bx, by, bx + bw, by + bh], dtype=F64)).abs().max() > 5


# ------------------------------------------------------------------------------ boxes


def test_box_corners_order_and_extents():
    center = torch.tensor([1.0, 2.0, 10.0], dtype=F64)
    size = torch.tensor([4.0, 1.5, 2.0], dtype=F64)  # length (x), height (y), width (z)
    corners = g.box_corners(center, size, torch.eye(3, dtype=F64))
    signs = torch.tensor(g.CORNER_SIGNS, dtype=F64)
    torch.testing.assert_close(corners, center + signs * size / 2)
    torch.testing.assert_close(corners[1] - corners[0], torch.tensor([4.0, 0, 0], dtype=F64))
    torch.testing.assert_close(corners[3] - corners[0], torch.tensor([0, 1.5, 0], dtype=F64))
    torch.testing.assert_close(corners[4] - corners[0], torch.tensor([0, 0, 2.0], dtype=F64))
    # Yaw by +90° about +y turns local +x (length) into camera −z.
    yawed = g.box_corners(center, size, g.yaw_to_matrix(_t(math.pi / 2)))
    torch.testing.assert_close(
        yawed[1] - yawed[0], torch.tensor([0, 0, -4.0], dtype=F64), atol=1e-12, rtol=0
    )


def test_box_corners_batched_and_float32():
    R = _random_rotation(6, dtype=torch.float32).reshape(2, 3, 3, 3)
    center = torch.randn(2, 3, 3, generator=_gen(1))
    size = torch.rand(2, 3, 3, generator=_gen(2)) + 0.5
    corners = g.box_corners(center, size, R)
    assert corners.shape == (2, 3, 8, 3) and corners.dtype == torch.float32
    torch.testing.assert_close(corners.mean(dim=-2), center, atol=1e-6, rtol=0)
    torch.testing.assert_close(g.box3d_volume(corners), size.prod(-1), atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize(
    ("center", "size", "rotation"),
    [
        (torch.zeros(2), torch.ones(3), torch.eye(3)),
        (torch.zeros(3), torch.ones(4), torch.eye(3)),
        (torch.zeros(3), torch.ones(3), torch.eye(4)),
        (torch.zeros(2, 3), torch.ones(3, 3), torch.eye(3)),
        (torch.zeros(3, dtype=torch.long), torch.ones(3), torch.eye(3)),
    ],
)
def test_box_corners_bad_shapes(center, size, rotation):
    with pytest.raises(ValueError, match=r"shape|dtype|floating|broadcast"):
        g.box_corners(center, size, rotation)


def test_project_back_project_round_trip():
    gen = _gen(3)
    K = _kitti_K().expand(5, 3, 3).clone()
    K[:, 0, 1] = torch.rand(5, generator=gen, dtype=F64)  # some skew, to exercise it
    points = torch.randn(5, 7, 3, generator=gen, dtype=F64)
    points[..., 2] = points[..., 2].abs() + 1
    uv = g.project_points(points, K)  # (5, 7, 2)
    assert uv.shape == (5, 7, 2)
    back = g.back_project(uv, points[..., 2], K[:, None])  # (5, 7, 3)
    torch.testing.assert_close(back, points)
    # u = fx X / Z + s Y / Z + cx spelled out.
    u = (
        K[:, None, 0, 0] * points[..., 0] / points[..., 2]
        + K[:, None, 0, 1] * points[..., 1] / points[..., 2]
    )
    torch.testing.assert_close(uv[..., 0], u + K[:, None, 0, 2])


def test_project_bad_shapes():
    with pytest.raises(ValueError, match=r"\(\.\.\., N, 3\)"):
        g.project_points(torch.ones(4, 2), _kitti_K())
    with pytest.raises(ValueError, match=r"\(\.\.\., 3, 3\)"):
        g.project_points(torch.ones(4, 3, dtype=F64), torch.eye(4, dtype=F64))
    with pytest.raises(ValueError, match="broadcast"):
        g.project_points(torch.ones(2, 4, 3, dtype=F64), _kitti_K().expand(3, 3, 3))
    with pytest.raises(ValueError, match=r"\(\.\.\., 2\)"):
        g.back_project(torch.ones(3), torch.ones(()), _kitti_K())
    with pytest.raises(ValueError, match="depth"):
        g.back_project(torch.ones(2, dtype=F64), 5.0, _kitti_K())


def test_gradcheck_boxes_and_projection():
    gen = _gen(4)
    center = torch.tensor([0.3, -0.2, 8.0], dtype=F64, requires_grad=True)
    size = torch.tensor([3.0, 1.5, 1.7], dtype=F64, requires_grad=True)
    R = _random_rotation(1, seed=5)[0].requires_grad_()
    assert gradcheck(g.box_corners, (center, size, R))
    points = torch.randn(4, 3, generator=gen, dtype=F64) + torch.tensor([0, 0, 6.0], dtype=F64)
    K = _kitti_K().requires_grad_()
    assert gradcheck(g.project_points, (points.requires_grad_(), K))
    uv = torch.tensor([[500.0, 100.0], [700.0, 250.0]], dtype=F64, requires_grad=True)
    depth = torch.tensor([5.0, 20.0], dtype=F64, requires_grad=True)
    assert gradcheck(g.back_project, (uv, depth, K))


# ------------------------------------------------------------------------------ 2D boxes


def test_bbox_2d_clipping_to_image():
    uv = torch.tensor([[-10.0, 5.0], [50.0, 400.0], [20.0, 30.0]])
    torch.testing.assert_close(
        g.bbox_2d_from_corners(uv, 100, 300), torch.tensor([0.0, 5.0, 50.0, 300.0])
    )
    with pytest.raises(ValueError, match="positive"):
        g.bbox_2d_from_corners(uv, 0, 300)
    with pytest.raises(ValueError, match=r"\(\.\.\., N, 2\)"):
        g.bbox_2d_from_corners(torch.ones(8, 3), 100, 300)


def test_bbox_2d_from_box_crossing_the_camera_plane():
    # A long box from z = -2 to z = 8 straight ahead: its image is the near face's outline
    # seen at z = near, which fills the whole image, while the naive corner extent does not.
    K = g.default_intrinsics(640, 480)
    center = torch.tensor([0.0, 0.0, 3.0], dtype=F64)
    size = torch.tensor([2.0, 1.0, 10.0], dtype=F64)
    R = torch.eye(3, dtype=F64)
    corners = g.box_corners(center, size, R)
    in_front = g.corners_in_front(corners)
    assert in_front.tolist() == [False] * 4 + [True] * 4
    box = g.bbox_2d_from_box(center, size, R, K, 640, 480)
    torch.testing.assert_close(box, torch.tensor([0.0, 0.0, 640.0, 480.0], dtype=F64))
    naive = g.bbox_2d_from_corners(g.project_points(corners, K), 640, 480)
    assert not torch.allclose(naive, box)
    # Box off to the right, crossing the plane: left edge from the far face, right clipped.
    off = torch.tensor([3.0, 0.0, 3.0], dtype=F64)
    box = g.bbox_2d_from_box(off, size, R, K, 640, 480)
    far_left = g.project_points(torch.tensor([[2.0, 0.0, 8.0]], dtype=F64), K)[0, 0]
    torch.testing.assert_close(box[0], far_left)
    assert box[2] == 640.0


def test_bbox_2d_from_box_behind_camera_is_nan_and_batched():
    K = g.default_intrinsics(640, 480)
    center = torch.tensor([[0.0, 0.0, -5.0], [0.0, 0.0, 5.0]], dtype=F64)
    size = torch.ones(2, 3, dtype=F64)
    box = g.bbox_2d_from_box(center, size, torch.eye(3, dtype=F64).expand(2, 3, 3), K, 640, 480)
    assert box.shape == (2, 4)
    assert torch.isnan(box[0]).all() and torch.isfinite(box[1]).all()
    with pytest.raises(ValueError, match="near"):
        g.bbox_2d_from_box(center, size, torch.eye(3, dtype=F64), K, 640, 480, near=0.0)


# ------------------------------------------------------------------------------ depth


def test_virtual_depth_round_trip_and_formula():
    gen = _gen(6)
    d_v = torch.rand(10, generator=gen, dtype=F64) * 50 + 1
    fx = torch.rand(10, generator=gen, dtype=F64) * 1000 + 200
    z1 = g.virtual_to_real_depth(d_v, fx, 1242, 500.0, 640)
    torch.testing.assert_close(z1, d_v * fx / 500.0 * 640 / 1242)
    torch.testing.assert_close(g.real_to_virtual_depth(z1, fx, 1242, 500.0, 640), d_v)
    # Same camera as the virtual one: depth unchanged; numbers in, number out.
    assert g.virtual_to_real_depth(12.5, 500.0, 640, 500.0, 640) == pytest.approx(12.5)
    # Doubling the image width at fixed fx halves the field of view's metric scale.
    assert g.virtual_to_real_depth(10.0, 500.0, 1280, 500.0, 640) == pytest.approx(5.0)


def test_height_depth_matches_projection():
    # A 1.5 m tall object at 20 m seen with fy = 720 is 54 px tall.
    assert g.height_depth(1.5, 54.0, 720.0) == pytest.approx(20.0)
    h = torch.tensor([54.0, 27.0], dtype=F64)
    torch.testing.assert_close(g.height_depth(1.5, h, 720.0), torch.tensor([20.0, 40.0], dtype=F64))


def test_depth_bad_broadcast():
    with pytest.raises(ValueError, match="broadcast"):
        g.virtual_to_real_depth(torch.ones(3), torch.ones(2), 1242, 500.0, 640)
    with pytest.raises(ValueError, match="broadcast"):
        g.height_depth(torch.ones(3), torch.ones(4), 720.0)


# ------------------------------------------------------------------------------ rotations


def test_rotation_6d_round_trip_and_gram_schmidt():
    R = _random_rotation(32, seed=7)
    d6 = g.matrix_to_rotation_6d(R)
    assert d6.shape == (32, 6)
    torch.testing.assert_close(d6[:, :3], R[:, 0])  # rows, not columns
    torch.testing.assert_close(g.rotation_6d_to_matrix(d6), R)
    # Arbitrary 6D vectors map to proper rotations.
    M = g.rotation_6d_to_matrix(torch.randn(4, 5, 6, generator=_gen(8), dtype=F64))
    assert M.shape == (4, 5, 3, 3)
    torch.testing.assert_close(M @ M.transpose(-1, -2), torch.eye(3, dtype=F64).expand(4, 5, 3, 3))
    torch.testing.assert_close(torch.linalg.det(M), torch.ones(4, 5, dtype=F64))
    with pytest.raises(ValueError, match=r"\(\.\.\., 6\)"):
        g.rotation_6d_to_matrix(torch.randn(3, 9))
    with pytest.raises(ValueError, match=r"\(\.\.\., 3, 3\)"):
        g.matrix_to_rotation_6d(torch.randn(3, 6))


def test_gradcheck_rotation_6d():
    d6 = torch.randn(3, 6, generator=_gen(9), dtype=F64, requires_grad=True)
    assert gradcheck(g.rotation_6d_to_matrix, (d6,))


def test_allocentric_egocentric_round_trip():
    R = _random_rotation(16, seed=10)
    uv = torch.rand(16, 2, generator=_gen(11), dtype=F64) * torch.tensor([1242.0, 375.0], dtype=F64)
    K = _kitti_K()
    ego = g.allocentric_to_egocentric(R, uv, K)
    torch.testing.assert_close(g.egocentric_to_allocentric(ego, uv, K), R)
    # The ray rotation takes the optical axis to the ray through (u, v).
    ray_rot = g.allocentric_to_egocentric(torch.eye(3, dtype=F64).expand(16, 3, 3), uv, K)
    ray = g.back_project(uv, torch.ones(16, dtype=F64), K)
    torch.testing.assert_close(ray_rot[..., :, 2], ray / ray.norm(dim=-1, keepdim=True))
    torch.testing.assert_close(torch.linalg.det(ray_rot), torch.ones(16, dtype=F64))


def test_allocentric_yaw_for_a_ray_in_the_horizontal_plane():
    # Centre on the principal row: the ray rotation is a yaw by atan2(X, Z).
    K = _kitti_K()
    uv = torch.tensor([900.0, 172.854], dtype=F64)
    ray_yaw = math.atan2((900.0 - 609.5593) / 721.5377, 1.0)
    ego = g.allocentric_to_egocentric(g.yaw_to_matrix(_t(0.3)), uv, K)
    torch.testing.assert_close(ego, g.yaw_to_matrix(_t(0.3 + ray_yaw)))


def test_allocentric_on_the_optical_axis_has_no_nan():
    K = _kitti_K()
    uv = K[:2, 2].clone().requires_grad_()  # the principal point: ray parallel to the axis
    R = _random_rotation(1, seed=12)[0].requires_grad_()
    ego = g.allocentric_to_egocentric(R, uv, K)
    torch.testing.assert_close(ego, R.detach())
    ego.sum().backward()
    assert torch.isfinite(uv.grad).all() and torch.isfinite(R.grad).all()
    assert gradcheck(g.allocentric_to_egocentric, (R, uv, K))


def test_gradcheck_allocentric_to_egocentric():
    R = _random_rotation(2, seed=13).requires_grad_()
    uv = torch.tensor([[100.0, 50.0], [1000.0, 300.0]], dtype=F64, requires_grad=True)
    K = _kitti_K().requires_grad_()
    assert gradcheck(g.allocentric_to_egocentric, (R, uv, K))


def test_allocentric_bad_shapes():
    with pytest.raises(ValueError, match=r"\(\.\.\., 3, 3\)"):
        g.allocentric_to_egocentric(torch.eye(4, dtype=F64), torch.zeros(2, dtype=F64), _kitti_K())
    with pytest.raises(ValueError, match=r"\(\.\.\., 2\)"):
        g.egocentric_to_allocentric(torch.eye(3, dtype=F64), torch.zeros(3, dtype=F64), _kitti_K())


def test_quaternion_round_trip_and_canonical_sign():
    R = _random_rotation(64, seed=14)
    q = g.matrix_to_quaternion(R)
    assert (q[:, 0] >= 0).all()
    torch.testing.assert_close(q.norm(dim=-1), torch.ones(64, dtype=F64))
    torch.testing.assert_close(g.quaternion_to_matrix(q), R)
    # Near-180° rotations (w ≈ 0) are where a single formula breaks down.
    axis = torch.nn.functional.normalize(torch.randn(8, 3, generator=_gen(15), dtype=F64), dim=-1)
    q_half = torch.cat((torch.full((8, 1), 1e-9, dtype=F64), axis), dim=-1)
    R_half = g.quaternion_to_matrix(q_half)
    torch.testing.assert_close(g.quaternion_to_matrix(g.matrix_to_quaternion(R_half)), R_half)
    # Known value: 90° about +z.
    Rz = torch.tensor([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]], dtype=F64)
    s = math.sqrt(0.5)
    torch.testing.assert_close(g.matrix_to_quaternion(Rz), torch.tensor([s, 0, 0, s], dtype=F64))
    with pytest.raises(ValueError, match=r"\(\.\.\., 4\)"):
        g.quaternion_to_matrix(torch.ones(3))
    with pytest.raises(ValueError, match=r"\(\.\.\., 3, 3\)"):
        g.matrix_to_quaternion(torch.ones(4, 4))


def test_euler_round_trip_and_convention():
    gen = _gen(16)
    yaw = (torch.rand(50, generator=gen, dtype=F64) * 2 - 1) * math.pi * 0.999
    pitch = (torch.rand(50, generator=gen, dtype=F64) * 2 - 1) * math.pi / 2 * 0.999
    roll = (torch.rand(50, generator=gen, dtype=F64) * 2 - 1) * math.pi * 0.999
    R = g.euler_to_matrix(yaw, pitch, roll)
    for got, want in zip(g.matrix_to_euler(R), (yaw, pitch, roll), strict=True):
        torch.testing.assert_close(got, want)
    # Any rotation survives matrix -> euler -> matrix, gimbal lock included.
    Rs = torch.cat(
        (_random_rotation(20, seed=17), g.euler_to_matrix(_t(0.4), _t(math.pi / 2), _t(0.3))[None])
    )
    torch.testing.assert_close(g.euler_to_matrix(*g.matrix_to_euler(Rs)), Rs)
    # Yaw only is KITTI's Ry; order is Ry @ Rx @ Rz.
    torch.testing.assert_close(g.euler_to_matrix(_t(0.7), 0.0, 0.0), g.yaw_to_matrix(_t(0.7)))
    assert g.euler_to_matrix(0.7, 0.0, 0.0).dtype == torch.get_default_dtype()
    c, s = math.cos(0.7), math.sin(0.7)
    torch.testing.assert_close(
        g.yaw_to_matrix(torch.tensor(0.7, dtype=F64)),
        torch.tensor([[c, 0, s], [0, 1, 0], [-s, 0, c]], dtype=F64),
    )
    Rx = g.euler_to_matrix(0.0, _t(0.5), 0.0)
    Rz = g.euler_to_matrix(0.0, 0.0, _t(-0.2))
    torch.testing.assert_close(
        g.euler_to_matrix(_t(0.7), _t(0.5), _t(-0.2)), g.yaw_to_matrix(_t(0.7)) @ Rx @ Rz
    )
    with pytest.raises(ValueError, match="broadcast"):
        g.euler_to_matrix(torch.zeros(3), torch.zeros(2), 0.0)
    with pytest.raises(ValueError, match=r"\(\.\.\., 3, 3\)"):
        g.matrix_to_euler(torch.zeros(3, 2))


# ------------------------------------------------------------------------------ intrinsics


def test_default_intrinsics():
    K = g.default_intrinsics(1242, 375, fov_deg=90.0)
    torch.testing.assert_close(
        K, torch.tensor([[621.0, 0, 621.0], [0, 621.0, 187.5], [0, 0, 1]], dtype=F64)
    )
    # The image's left and right edges are at ±fov/2.
    K60 = g.default_intrinsics(640, 480)
    edge = g.project_points(torch.tensor([[math.tan(math.radians(30)), 0.0, 1.0]], dtype=F64), K60)
    torch.testing.assert_close(edge[0, 0], torch.tensor(640.0, dtype=F64))
    for bad in ((0, 480, 60.0), (640, 480, 0.0), (640, 480, 180.0)):
        with pytest.raises(ValueError):
            g.default_intrinsics(*bad)


def test_scale_and_letterbox_intrinsics_move_pixels_like_the_image():
    K = _kitti_K()
    points = torch.tensor([[1.0, -0.5, 10.0], [-3.0, 1.0, 30.0]], dtype=F64)
    uv = g.project_points(points, K)
    scaled = g.project_points(points, g.scale_intrinsics(K, 0.5, 0.25))
    torch.testing.assert_close(scaled, uv * torch.tensor([0.5, 0.25], dtype=F64))
    # The image centre maps to the resized image's centre exactly.
    centre = g.scale_intrinsics(g.default_intrinsics(1242, 375), 640 / 1242, 193 / 375)[:2, 2]
    torch.testing.assert_close(centre, torch.tensor([320.0, 96.5], dtype=F64))
    boxed = g.project_points(points, g.letterbox_intrinsics(K, 0.5, 0.0, 30.0))
    torch.testing.assert_close(boxed, uv * 0.5 + torch.tensor([0.0, 30.0], dtype=F64))
    # Batched factors.
    Ks = g.scale_intrinsics(
        K, torch.tensor([1.0, 2.0], dtype=F64), torch.tensor([1.0, 2.0], dtype=F64)
    )
    assert Ks.shape == (2, 3, 3)
    torch.testing.assert_close(Ks[1, :2], 2 * K[:2])
    with pytest.raises(ValueError, match="positive"):
        g.scale_intrinsics(K, 0.0, 1.0)
    with pytest.raises(ValueError, match=r"\(\.\.\., 3, 3\)"):
        g.letterbox_intrinsics(torch.eye(4, dtype=F64), 0.5, 0, 0)
