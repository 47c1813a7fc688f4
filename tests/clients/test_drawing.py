"""Overlay drawing and the client-side box geometry (clients/drawing.py, clients/results.py)."""

from __future__ import annotations

import numpy as np
import pytest
from client_helpers import kitti_detections, make_detection

from clients import drawing
from clients.drawing import EDGES, PALETTE, clip_segment_near, draw, visible_faces
from clients.images import to_rgb_array
from clients.results import detection_corners_2d, detection_corners_3d, project_points

K = np.array([[700.0, 0.0, 320.0], [0.0, 700.0, 240.0], [0.0, 0.0, 1.0]])


def _black(height: int = 480, width: int = 640) -> np.ndarray:
    return np.zeros((height, width, 3), dtype=np.uint8)


def test_corners_reproduce_kitti_2d_boxes(kitti_frame):
    """Corner order + projection in numpy match the annotations' projected boxes (< 0.5 px)."""
    K_kitti = kitti_frame.K.numpy()
    detections = kitti_detections(kitti_frame)
    for obj, detection in zip(kitti_frame.objects, detections, strict=True):
        uv = project_points(detection_corners_3d(detection), K_kitti)  # (8, 2)
        x1, y1 = np.maximum(uv.min(axis=0), 0)
        x2 = min(uv[:, 0].max(), kitti_frame.width)
        y2 = min(uv[:, 1].max(), kitti_frame.height)
        bx, by, bw, bh = obj.bbox
        np.testing.assert_allclose([x1, y1, x2, y2], [bx, by, bx + bw, by + bh], atol=0.5)


def test_the_servers_corners_follow_the_design_order():
    detection = make_detection((0.0, 0.0, 10.0), (4.0, 2.0, 1.0))  # L, H, W
    corners = detection_corners_3d(detection)
    local = corners - np.array([0.0, 0.0, 10.0])
    np.testing.assert_allclose(local[0], [-2.0, -1.0, -0.5])  # v0 = (-, -, -)
    np.testing.assert_allclose(local[6], [2.0, 1.0, 0.5])  # v6 = (+, +, +)
    np.testing.assert_allclose(local[3], [-2.0, 1.0, -0.5])  # v3 = (-, +, -)
    np.testing.assert_allclose(detection_corners_2d(detection), project_points(corners, K))


def test_a_response_without_corners_says_how_to_ask_for_them():
    detection = make_detection((0.0, 0.0, 10.0), (4.0, 2.0, 1.0))
    bare = detection.model_copy(update={"corners_3d": None, "corners_2d": None})
    for corners in (detection_corners_3d, detection_corners_2d):
        with pytest.raises(ValueError, match="include="):
            corners(bare)


def test_project_points_rejects_bad_shape():
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        project_points(np.zeros((8, 2)), K)


def test_draw_changes_pixels_along_projected_edges(kitti_frame):
    image = kitti_frame.image
    detections = kitti_detections(kitti_frame)
    out = draw(kitti_frame.image_path, detections, kitti_frame.K.numpy())
    assert out.shape == image.shape and out.dtype == np.uint8
    assert np.array_equal(to_rgb_array(kitti_frame.image_path), image)
    # a numpy input is copied, never drawn on
    before = image.copy()
    draw(image, detections, kitti_frame.K.numpy(), color_order="rgb")
    assert np.array_equal(image, before), "the input array must not be modified"
    corners = detection_corners_3d(detections[0])
    uv = project_points(corners, kitti_frame.K.numpy())
    changed = 0
    for i, j in EDGES:
        u, v = np.round((uv[i] + uv[j]) / 2).astype(int)
        changed += int(np.abs(out[v, u].astype(int) - image[v, u].astype(int)).sum() > 30)
    assert changed >= 10, f"only {changed}/12 edge midpoints changed colour"
    # far from every box (top-left sky corner) nothing is drawn
    assert np.array_equal(out[:40, :200], image[:40, :200])


def test_draw_rejects_unstated_color_order():
    with pytest.raises(ValueError, match="color_order"):
        draw(_black(), [make_detection((0, 0, 10), (4, 1.5, 1.8))], K)


def test_nearest_faces_are_emphasised():
    detection = make_detection((0.0, 0.0, 10.0), (4.0, 2.0, 2.0))
    corners = detection_corners_3d(detection)
    # head-on: only the z- face (towards the camera) is visible
    assert visible_faces(corners).tolist() == [False, False, False, False, True, False]
    out = draw(_black(), detection, K, color_order="rgb")
    uv = project_points(corners, K)
    color = np.array(PALETTE[0])

    def at_midpoint(i: int, j: int) -> np.ndarray:
        u, v = np.round((uv[i] + uv[j]) / 2).astype(int)
        return out[v - 1 : v + 2, u - 1 : u + 2].reshape(-1, 3).max(axis=0).astype(int)

    front = at_midpoint(0, 1)  # an edge of the z- face
    back = at_midpoint(4, 5)  # an edge of the hidden z+ face
    np.testing.assert_allclose(front, color, atol=10)
    assert back.sum() > 0, "hidden edges are still drawn"
    assert back.sum() < 0.75 * front.sum(), (front, back)


def test_visible_faces_off_axis():
    # right of and above the optical axis (+y is down): the camera sees its x- side (towards
    # the axis), its underside y+ and its front z-
    corners = detection_corners_3d(make_detection((3.0, -2.0, 10.0), (2.0, 1.0, 2.0)))
    seen = visible_faces(corners)
    assert seen.sum() == 3  # a box beside and above the axis shows three faces
    assert seen.tolist() == [True, False, False, True, True, False]


def test_clip_segment_near():
    a, b = np.array([0.0, 0.0, -1.0]), np.array([0.0, 0.0, 1.0])
    clipped = clip_segment_near(a, b)
    assert clipped is not None
    np.testing.assert_allclose(clipped[0], [0.0, 0.0, drawing.NEAR])
    np.testing.assert_allclose(clipped[1], b)
    assert clip_segment_near(-b, a) is None  # wholly behind


def test_box_behind_the_camera_draws_nothing():
    out = draw(_black(), make_detection((0.0, 0.0, -8.0), (4.0, 1.5, 1.8)), K, color_order="bgr")
    assert not out.any()


def test_box_around_the_camera_is_clipped_not_crashing():
    # straddles Z = 0: corners behind the camera, edges cross the near plane
    detection = make_detection((0.5, 0.0, 0.5), (6.0, 2.0, 4.0), ry=0.3)
    assert (detection_corners_3d(detection)[:, 2] < 0).any()
    out = draw(_black(), detection, K, color_order="rgb")
    assert out.any(), "the part in front of the camera is drawn"


def test_draw_rejects_non_finite_box():
    detection = make_detection((0.0, 0.0, 10.0), (4.0, 1.5, 1.8))
    detection.corners_3d = [(float("nan"), 0.0, 1.0)] * 8
    with pytest.raises(ValueError, match="finite"):
        draw(_black(), detection, K, color_order="rgb")
    with pytest.raises(ValueError, match=r"\(3, 3\)"):
        draw(_black(), detection, np.eye(2), color_order="rgb")
