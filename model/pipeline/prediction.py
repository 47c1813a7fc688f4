"""What grounding returns for one prompt: `Box3DPrediction`, the 3D box in the camera frame of
the image as uploaded, with how its depth was set and, for a caption, how it was chosen."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class Box3DPrediction:
    label: str
    center_2d: tuple[float, float]  # (u, v) image pixels
    depth: float  # Z, metres
    center: tuple[float, float, float]  # (X, Y, Z) camera frame, metres
    size: tuple[float, float, float]  # (length, height, width) metres
    rotation: tuple[tuple[float, float, float], ...]  # (3, 3) R: object axes -> camera axes
    # What set the depth: "model" (the heads' geometry projection), "box_fit" (the translation
    # that fits the prompt box, model/geometry/box_fit.py), "ground_plane"
    # (model/geometry/ground_plane.py);
    # "detector": the box fitted was the 2D detector's for a caption or point
    # (model/pipeline/detector.py); "point_region": no detection contained the point, the box
    # fitted was a region read around it (model/pipeline/processor.py `point_region`).
    depth_sources: tuple[str, ...] = ("model",)
    # A caption resolved among its candidates (model/pipeline/referring.py): how it was chosen
    # (`Resolution.as_dict()`: category, relation, n_candidates, reason / note) and the other
    # candidates of the category, grounded the same way, after this one. `found` False: the
    # caption's object was not found (the resolution says why) and this box must not be shown.
    resolution: dict[str, Any] | None = None
    alternatives: tuple[Box3DPrediction, ...] = ()
    found: bool = True
    # The camera's ground plane (a, b, c, d) estimated from the image's detections that moved
    # this box (depth source "ground_plane_estimated"), else None.
    estimated_plane: tuple[float, float, float, float] | None = None
