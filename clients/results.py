"""Typed grounding results for the clients, on top of the service's response models.

A response is parsed into the torch-free wire models of `service/protocol.py`
(`GroundResponse`, `Detection`, ...); this module adds what a client wants on top (DESIGN §3
conventions throughout):

- `GroundingResult`: `.detections`, `.K`, `.corners_2d` / `.corners_3d` (numpy, per detection),
  `.to_omni3d()` (Omni3D-style dict: `center_cam`, `dimensions = [W, H, L]`, `R_cam`,
  `bbox3D_cam`, `bbox2D_proj`, `category_name`), `.draw(image)`.
- `detection_corners_3d` / `detection_corners_2d`: the corners the server computed (the
  SDK asks for them by default; the box geometry lives server-side only), `project_points`
  for drawing clipped edges: they live in `clients/box_geometry.py` (the overlays use them
  too) and are re-exported here.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from clients.box_geometry import (
    camera_matrix,
    detection_corners_2d,
    detection_corners_3d,
    project_points,
)
from clients.images import ColorOrder
from service.protocol import Detection, GroundResponse


def detection_to_omni3d(detection: Detection, K: np.ndarray) -> dict[str, Any]:
    """One detection as an Omni3D annotation (``dimensions`` are ``[W, H, L]``)."""
    box = detection.box_3d
    corners_3d = detection_corners_3d(detection)
    corners_2d = project_points(corners_3d, K)
    if bool((corners_3d[:, 2] > 0).all()):
        # Omni3D's bbox2D_proj is the extent of the projected corners, not clipped.
        x1, y1 = corners_2d.min(axis=0)
        x2, y2 = corners_2d.max(axis=0)
        bbox2d_proj = [float(x1), float(y1), float(x2), float(y2)]
    elif detection.bbox_2d is not None:  # a corner behind the camera has no projection:
        bbox2d_proj = [float(x) for x in detection.bbox_2d]  # fall back to the clipped extent
    else:  # wholly behind the camera
        bbox2d_proj = None
    return {
        "category_name": detection.label,
        "center_cam": [float(x) for x in box.center],
        "dimensions": [float(box.size.width), float(box.size.height), float(box.size.length)],
        "R_cam": [[float(x) for x in row] for row in box.rotation.matrix],
        "bbox3D_cam": corners_3d.tolist(),
        "bbox2D_proj": bbox2d_proj,
        "depth": float(detection.depth),
    }


class GroundingResult:
    """A `/ground` response (``.response``, the service's `GroundResponse`) with helpers."""

    def __init__(self, response: GroundResponse, request_id: str | None = None) -> None:
        self.response = response
        self.request_id = request_id

    def __repr__(self) -> str:
        labels = ", ".join(f"{d.label!r}@{d.depth:.1f}m" for d in self.detections)
        return f"GroundingResult(model={self.response.model!r}, detections=[{labels}])"

    @property
    def detections(self) -> list[Detection]:
        return list(self.response.detections)

    @property
    def answer(self) -> str | None:
        return self.response.answer

    @property
    def K(self) -> np.ndarray:
        """Intrinsics (3, 3) the server used, in pixels of the image as uploaded."""
        return camera_matrix(self.response.camera)

    @property
    def image_size(self) -> tuple[int, int]:
        """``(width, height)`` of the image the server saw."""
        return self.response.image.width, self.response.image.height

    @property
    def corners_3d(self) -> list[np.ndarray]:
        """Per detection, the corners (8, 3) in the camera frame, metres."""
        return [detection_corners_3d(d) for d in self.response.detections]

    @property
    def corners_2d(self) -> list[np.ndarray]:
        """Per detection, the projected corners (8, 2) in pixels (NaN rows for corners that
        are not in front of the camera)."""
        return [detection_corners_2d(d) for d in self.response.detections]

    def to_dict(self) -> dict[str, Any]:
        """The response as JSON-ready data, exactly as the server sent it."""
        return self.response.model_dump(mode="json")

    def to_omni3d(self) -> dict[str, Any]:
        """Omni3D-style ``{"images": [...], "annotations": [...]}`` of this one image."""
        K = self.K
        width, height = self.image_size
        annotations = []
        for index, detection in enumerate(self.response.detections):
            annotation = detection_to_omni3d(detection, K)
            annotation.update(id=index, image_id=0)
            annotations.append(annotation)
        return {
            "images": [{"id": 0, "width": width, "height": height, "K": K.tolist()}],
            "annotations": annotations,
        }

    def draw(self, image: Any, color_order: ColorOrder | None = None) -> np.ndarray:
        """The image (H, W, 3) RGB with every detection's wireframe drawn over it."""
        from clients.drawing import draw

        return draw(image, self.response.detections, self.K, color_order=color_order)
