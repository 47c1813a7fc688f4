"""Boxes to JSON, for every transport (DESIGN sections 3 and 4): the model's
``Box3DPrediction`` becomes the wire ``Detection`` (corners, projections, clipped 2D box,
quaternion, all from ``model/geometry/camera.py``) and a prepared request's result the ``/ground``
response body. ``POST /ground``, the WebSocket ``ground.request`` and ``chat.message``, the
OpenAI-compatible endpoint and ``llmi3d ground`` all answer through ``GroundingService``, which
calls these.

Torch and the model's geometry load on the first box, not on import: the routes import the
pipeline that calls this, and a server has loaded them with its model by then.
"""

from __future__ import annotations

import uuid
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from service.errors import ProblemError
from service.protocol import (
    Box3D,
    CameraOut,
    Detection,
    GroundResponse,
    ImageInfo,
    Resolution,
    Rotation,
    Size3D,
    Timing,
)

if TYPE_CHECKING:
    import torch

    from model.pipeline.prediction import Box3DPrediction
    from service.preparation import Prepared, Result


def _finite_or_none(values: torch.Tensor) -> list[float] | None:
    return values.tolist() if bool(values.isfinite().all()) else None


def detection_from_prediction(
    pred: Box3DPrediction, K: np.ndarray, width: int, height: int, include: set[str]
) -> Detection:
    """The response object for one predicted box, all geometry from ``model/geometry/camera.py``.

    K: (3, 3) intrinsics of the uploaded ``width x height`` image. ``include`` may hold
    ``"corners_2d"`` (with ``corners_in_front``) and ``"corners_3d"``. Raises ``ProblemError``
    422 if the box is not finite (only possible with extreme intrinsics).
    """
    import torch

    from model import geometry

    center = torch.tensor(pred.center, dtype=torch.float64)  # (3,)
    size = torch.tensor(pred.size, dtype=torch.float64)  # (3,) length, height, width
    R = torch.tensor(pred.rotation, dtype=torch.float64)  # (3, 3)
    Kt = torch.as_tensor(K, dtype=torch.float64)  # (3, 3)
    values = (center, size, R, torch.tensor((*pred.center_2d, pred.depth), dtype=torch.float64))
    if not all(bool(torch.isfinite(v).all()) for v in values):
        raise ProblemError(422, detail="the predicted box is not finite for these intrinsics")
    bbox = _finite_or_none(geometry.bbox_2d_from_box(center, size, R, Kt, width, height))  # (4,)
    quaternion = geometry.matrix_to_quaternion(R)  # (4,) w, x, y, z
    length, box_height, box_width = size.tolist()
    extra: dict[str, Any] = {}
    if include:  # the corners only when asked for: most requests are spared one box_corners
        corners = geometry.box_corners(center, size, R)  # (8, 3)
    if "corners_3d" in include:
        extra["corners_3d"] = corners.tolist()
    if "corners_2d" in include:
        uv = geometry.project_points(corners, Kt)  # (8, 2)
        finite = torch.isfinite(uv).all(dim=-1)  # (8,)
        extra["corners_2d"] = [
            point if ok else None for point, ok in zip(uv.tolist(), finite.tolist(), strict=True)
        ]
        extra["corners_in_front"] = geometry.corners_in_front(corners).tolist()
    return Detection(
        label=pred.label,
        center_2d=pred.center_2d,
        depth=pred.depth,
        box_3d=Box3D(
            center=pred.center,
            size=Size3D(length=length, width=box_width, height=box_height),
            rotation=Rotation(matrix=R.tolist(), quaternion_wxyz=quaternion.tolist()),
        ),
        bbox_2d=bbox,
        depth_sources=list(pred.depth_sources),
        **extra,
    )


def camera_with_estimate(camera: CameraOut, predictions: Sequence[Any]) -> CameraOut:
    """`camera` with the ground plane the model estimated for a request that gave none (the
    first `Box3DPrediction.estimated_plane` among `predictions`), as [n, -d] (the estimate's
    normal is already the unit one towards the ground) with source "estimated"."""
    if camera.ground_plane is not None:
        return camera
    for p in predictions:
        plane = getattr(p, "estimated_plane", None)
        if plane is not None:
            a, b, c, d = (float(v) for v in plane)
            return camera.model_copy(
                update={"ground_plane": (a, b, c, d), "ground_plane_source": "estimated"}
            )
    return camera


def ground_response(
    model: str,
    ready: Prepared,
    result: Result,
    detections: list[Detection],
    total_s: float,
    resolution: dict[str, Any] | None = None,
) -> GroundResponse:
    """The ``/ground`` response body of one request, its timings in milliseconds;
    ``detections``: its boxes through ``detection_from_prediction``; ``resolution``: how a
    caption's first box was chosen (``Box3DPrediction.resolution``), or why there is none."""
    return GroundResponse(
        id=uuid.uuid4().hex,
        model=model,
        image=ImageInfo(width=ready.width, height=ready.height),
        camera=camera_with_estimate(ready.camera, result.predictions),
        answer=result.answer,
        detections=detections,
        timing_ms=Timing(
            queue=1000 * result.queue_s,
            preprocess=1000 * ready.preprocess_s,
            model=1000 * result.model_s,
            total=1000 * total_s,
        ),
        batch_size=result.batch_size,
        resolution=None if resolution is None else Resolution(**resolution),
    )
