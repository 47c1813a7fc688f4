"""Helpers of the client tests: detections and response bodies built from known boxes."""

from __future__ import annotations

import math

import numpy as np

from model.pipeline.prediction import Box3DPrediction
from service.protocol import Detection, GroundResponse
from service.responses import detection_from_prediction


def yaw_rotation(ry: float) -> tuple[tuple[float, float, float], ...]:
    """R (3, 3) of a yaw ``ry`` about the camera y axis (KITTI's rotation_y)."""
    c, s = math.cos(ry), math.sin(ry)
    return ((c, 0.0, s), (0.0, 1.0, 0.0), (-s, 0.0, c))


def make_detection(
    center: tuple[float, float, float],
    size_lhw: tuple[float, float, float],
    ry: float = 0.0,
    label: str = "car",
    K: list[list[float]] | None = None,
) -> Detection:
    """A response detection as the server sends it with ``include=["corners_2d",
    "corners_3d"]`` (the SDK's default): the geometry is the server's own."""
    fx, cx = (K[0][0], K[0][2]) if K else (700.0, 320.0)
    fy, cy = (K[1][1], K[1][2]) if K else (700.0, 240.0)
    x, y, z = center
    center_2d = (fx * x / z + cx, fy * y / z + cy) if z > 0 else (cx, cy)
    box = Box3DPrediction(label, center_2d, z, center, size_lhw, yaw_rotation(ry))
    matrix = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    return detection_from_prediction(box, matrix, 640, 480, {"corners_2d", "corners_3d"})


def kitti_detections(frame) -> list[Detection]:
    """The annotated boxes of the KITTI frame (``tests/conftest.py:kitti_frame``)."""
    K = np.asarray(frame.K).tolist()
    detections = []
    for obj in frame.objects:
        x, y, z, length, height, width, ry = obj.bbox_cam3d
        detections.append(make_detection((x, y, z), (length, height, width), ry, obj.category, K))
    return detections


def response_body(detections: list[Detection], width: int = 640, height: int = 480) -> dict:
    """A valid ``/ground`` 200 body around ``detections``."""
    response = GroundResponse(
        id="test",
        model="llmi3d-test",
        image={"width": width, "height": height},
        camera={"fx": 700.0, "fy": 700.0, "cx": 320.0, "cy": 240.0, "source": "provided"},
        answer=None,
        detections=detections,
        timing_ms={"queue": 0.1, "preprocess": 0.2, "model": 1.0, "total": 1.5},
        batch_size=1,
    )
    return response.model_dump(mode="json")
