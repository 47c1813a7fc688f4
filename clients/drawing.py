"""Overlay of 3D boxes on the image: the wireframe of each projected box (DESIGN §3–4).

`draw(image, detections, K)` returns a new ``(H, W, 3)`` uint8 RGB image with, per detection:

- the 12 edges of the box projected with ``K``. Edges of the faces turned towards the camera
  (the nearest faces, at most three) are drawn thick and bright; the hidden ones thin and dim,
  so the box reads in depth;
- the projected 3D centre as a dot, and a label with the depth ``Z`` in metres.

Corners behind the camera have no projection: each edge is clipped in 3D at the near plane
``Z = near`` before it is projected, and in 2D to the image, so a box that surrounds or sits
behind the camera draws what is visible of it (possibly nothing) and never fails.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

from clients.box_geometry import camera_matrix, detection_corners_3d, project_points
from clients.images import ColorOrder, opencv, to_rgb_array
from service.protocol import CameraOut, Detection

# Edges as corner index pairs (DESIGN §3 corner order): the z−, z+ rectangles and 4 links.
EDGES: tuple[tuple[int, int], ...] = (
    (0, 1), (1, 2), (2, 3), (3, 0),
    (4, 5), (5, 6), (6, 7), (7, 4),
    (0, 4), (1, 5), (2, 6), (3, 7),
)  # fmt: skip
# Faces as corner quadruples: x−, x+, y−, y+, z−, z+.
FACES: tuple[tuple[int, int, int, int], ...] = (
    (0, 3, 7, 4), (1, 2, 6, 5),
    (0, 1, 5, 4), (3, 2, 6, 7),
    (0, 1, 2, 3), (4, 5, 6, 7),
)  # fmt: skip
# Distinct, saturated RGB colours, one per detection (cycled).
PALETTE: tuple[tuple[int, int, int], ...] = (
    (0, 230, 118),
    (255, 171, 0),
    (41, 182, 246),
    (255, 82, 82),
    (213, 0, 249),
    (255, 235, 59),
)
NEAR = 0.05  # metres; the near plane edges are clipped at (no projection at or behind Z = 0)


def visible_faces(corners: np.ndarray) -> np.ndarray:
    """Which of the six faces (bool, (6,)) turn their outside to a camera at the origin."""
    center = corners.mean(axis=0)  # (3,)
    face_centers = corners[np.array(FACES)].mean(axis=1)  # (6, 3)
    outward = face_centers - center  # (6, 3) normal directions of a box's faces
    # A face is seen from the origin when the ray to its centre runs against its normal.
    return np.einsum("fi,fi->f", outward, face_centers) < 0  # (6,)


def clip_segment_near(a: np.ndarray, b: np.ndarray, near: float = NEAR) -> np.ndarray | None:
    """The part (2, 3) of segment ``a–b`` with ``Z >= near``, or ``None`` if none is."""
    za, zb = float(a[2]), float(b[2])
    if za < near and zb < near:
        return None
    if za >= near and zb >= near:
        return np.stack([a, b])
    t = (near - za) / (zb - za)  # where the segment crosses Z = near
    crossing = a + t * (b - a)
    return np.stack([crossing, b]) if za < near else np.stack([a, crossing])


def clip_segment_rect(
    p: np.ndarray, q: np.ndarray, width: float, height: float
) -> np.ndarray | None:
    """Liang–Barsky clipping of a 2D segment to ``[0, width] × [0, height]``; ``None`` if out."""
    d = q - p
    t0, t1 = 0.0, 1.0
    for step, distance in (
        (-d[0], p[0]),
        (d[0], width - p[0]),
        (-d[1], p[1]),
        (d[1], height - p[1]),
    ):
        if step == 0:
            if distance < 0:
                return None
            continue
        t = distance / step
        if step < 0:
            t0 = max(t0, t)
        else:
            t1 = min(t1, t)
        if t0 > t1:
            return None
    return np.stack([p + t0 * d, p + t1 * d])


def _as_detections(detections: Detection | Iterable[Detection]) -> list[Detection]:
    if isinstance(detections, Detection):
        return [detections]
    detections = list(detections)
    for detection in detections:
        if not isinstance(detection, Detection):
            raise ValueError(f"expected Detection objects, got {type(detection).__name__}")
    return detections


def _draw_label(canvas: np.ndarray, text: str, anchor: tuple[int, int], color: tuple) -> None:
    cv2 = opencv()
    height, width = canvas.shape[:2]
    scale = max(0.4, min(height, width) / 700)
    thickness = max(1, round(scale * 1.5))
    (text_w, text_h), baseline = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, thickness)
    pad = max(2, round(3 * scale))
    x = int(np.clip(anchor[0], 0, max(0, width - text_w - 2 * pad)))
    y = int(np.clip(anchor[1] - text_h - baseline - 2 * pad, 0, max(0, height - text_h - 2 * pad)))
    box_bottom = y + text_h + baseline + 2 * pad
    overlay = canvas.copy()
    cv2.rectangle(overlay, (x, y), (x + text_w + 2 * pad, box_bottom), (20, 20, 20), cv2.FILLED)
    cv2.addWeighted(overlay, 0.7, canvas, 0.3, 0, dst=canvas)
    cv2.putText(
        canvas,
        text,
        (x + pad, y + pad + text_h),
        cv2.FONT_HERSHEY_SIMPLEX,
        scale,
        color,
        thickness,
        cv2.LINE_AA,
    )


def draw_box(
    canvas: np.ndarray,
    corners_3d: np.ndarray,
    K: np.ndarray,
    color: tuple[int, int, int],
    label: str | None = None,
) -> bool:
    """Draw one box (corners (8, 3), camera frame) onto ``canvas`` (H, W, 3) in place.

    Returns whether any edge was drawn (False for a box wholly behind or beside the view).
    """
    cv2 = opencv()
    corners_3d = np.asarray(corners_3d, dtype=np.float64)
    if corners_3d.shape != (8, 3) or not np.isfinite(corners_3d).all():
        raise ValueError(f"corners_3d must be a finite (8, 3) array, got {corners_3d.shape}")
    height, width = canvas.shape[:2]
    thick = max(2, round(min(height, width) / 180))
    dim = tuple(int(c * 0.55) for c in color)
    seen = visible_faces(corners_3d)  # (6,)
    front_edges = {
        frozenset(pair)
        for face, visible in zip(FACES, seen, strict=True)
        if visible
        for pair in zip(face, face[1:] + face[:1], strict=True)
    }
    segments = []
    for i, j in EDGES:
        clipped = clip_segment_near(corners_3d[i], corners_3d[j])
        if clipped is None:
            continue
        p, q = project_points(clipped, K)  # (2,), (2,)
        on_image = clip_segment_rect(p, q, width - 1, height - 1)
        if on_image is not None:
            segments.append((frozenset((i, j)) in front_edges, on_image))
    # Hidden edges first so the emphasised ones stay on top.
    for emphasised, (p, q) in sorted(segments, key=lambda s: s[0]):
        p_px = tuple(round(float(x)) for x in p)
        q_px = tuple(round(float(x)) for x in q)
        if emphasised:
            cv2.line(canvas, p_px, q_px, color, thick, cv2.LINE_AA)
        else:
            cv2.line(canvas, p_px, q_px, dim, max(1, thick // 2), cv2.LINE_AA)
    center = corners_3d.mean(axis=0)
    if center[2] >= NEAR:
        u, v = project_points(center[None], K)[0]
        if 0 <= u < width and 0 <= v < height:
            dot = (round(float(u)), round(float(v)))
            cv2.circle(canvas, dot, thick + 1, color, cv2.FILLED, cv2.LINE_AA)
    if label and segments:
        top = min(segments, key=lambda s: min(s[1][0][1], s[1][1][1]))[1]  # highest segment
        anchor = top[0] if top[0][1] <= top[1][1] else top[1]
        xs = [x for _, seg in segments for x in (seg[0][0], seg[1][0])]
        _draw_label(canvas, label, (int(min(xs)), int(anchor[1])), color)
    return bool(segments)


def draw(
    image: Any,
    detections: Detection | Sequence[Detection],
    K: CameraOut | Sequence[Sequence[float]] | np.ndarray,
    color_order: ColorOrder | None = None,
) -> np.ndarray:
    """A copy (H, W, 3) uint8 RGB of ``image`` with each detection's 3D box drawn over it.

    ``image`` is anything `clients.images` accepts (a numpy array needs ``color_order``);
    ``K`` is the (3, 3) intrinsics of that image (or the response's ``camera``).
    """
    canvas = to_rgb_array(image, color_order)
    K = camera_matrix(K)
    detections = _as_detections(detections)
    # Far to near, so nearer boxes and their labels end up on top; colours follow the input order.
    order = sorted(range(len(detections)), key=lambda i: -detections[i].depth)
    for index in order:
        detection = detections[index]
        label = f"{detection.label}  {detection.depth:.1f} m"
        draw_box(canvas, detection_corners_3d(detection), K, PALETTE[index % len(PALETTE)], label)
    return canvas
