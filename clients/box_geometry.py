"""The numpy geometry of a response's boxes, shared by the results and the overlays.

The box geometry itself is the server's (`model/geometry/`): a client reads the corners the
server computed (the SDK asks for them by default) and only projects points to clip drawn edges
(DESIGN §3 conventions: camera frame X right, Y down, Z forward; pixels from the top-left).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from service.protocol import CameraOut, Detection


def camera_matrix(camera: CameraOut | Sequence[Sequence[float]] | np.ndarray) -> np.ndarray:
    """Intrinsics ``K`` (3, 3) float64 from a response's camera or a 3×3 array-like."""
    if isinstance(camera, CameraOut):
        return np.array(
            [[camera.fx, 0.0, camera.cx], [0.0, camera.fy, camera.cy], [0.0, 0.0, 1.0]],
            dtype=np.float64,
        )
    K = np.asarray(camera, dtype=np.float64)
    if K.shape != (3, 3) or not np.isfinite(K).all():
        raise ValueError(f"K must be a finite (3, 3) matrix, got shape {K.shape}")
    return K


def project_points(points: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pinhole projection ``(N, 3) → (N, 2)``: ``u = fx·X/Z + cx``, ``v = fy·Y/Z + cy``."""
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {points.shape}")
    homogeneous = points @ K.T  # (N, 3)
    return homogeneous[:, :2] / homogeneous[:, 2:3]  # (N, 2)


def _missing(field: str) -> ValueError:
    return ValueError(
        f"the response has no {field}: ask with include=['corners_2d', 'corners_3d'] (the "
        "SDK's default); the box geometry is the server's"
    )


def detection_corners_3d(detection: Detection) -> np.ndarray:
    """The detection's corners (8, 3) in the camera frame, as the server computed them."""
    if detection.corners_3d is None:
        raise _missing("corners_3d")
    return np.asarray(detection.corners_3d, dtype=np.float64)


def detection_corners_2d(detection: Detection) -> np.ndarray:
    """The detection's projected corners (8, 2) in pixels, as the server computed them; NaN
    rows for corners at or behind the camera plane, which have no projection."""
    if detection.corners_2d is None:
        raise _missing("corners_2d")
    nan = (float("nan"), float("nan"))
    return np.array([nan if p is None else p for p in detection.corners_2d], dtype=np.float64)
