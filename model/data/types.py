"""Annotation types shared by the data generators, loaders, training and evaluation.

Conventions are DESIGN section 3: camera frame +x right, +y down, +z forward (metres); sizes
ordered (length, height, width) = extents along the object's local (x, y, z); `rotation` maps
object axes to camera axes (corner = R @ local + center); pixels (u, v) from the top-left corner.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

PromptKind = Literal["caption", "box", "point", "vqa"]


@dataclass
class ObjectAnnotation:
    """One object's ground truth in one image."""

    category: str
    center: np.ndarray  # (3,) geometric centre, camera frame, metres
    size: np.ndarray  # (3,) (length, height, width), metres
    rotation: np.ndarray  # (3, 3) object axes -> camera axes
    bbox_2d: np.ndarray  # (4,) x1, y1, x2, y2: projected corners' extent clipped to the image
    center_2d: np.ndarray  # (2,) projection of `center`, pixels
    colour: str | None = None
    caption: str | None = None  # a dataset-provided referring expression, if any
    visible_fraction: float = 1.0  # 1 - occlusion/truncation, when known


@dataclass
class Scene:
    """One RGB image, its intrinsics and its annotated objects."""

    image: np.ndarray  # (H, W, 3) uint8 RGB
    K: np.ndarray  # (3, 3) float64 intrinsics of `image`
    objects: list[ObjectAnnotation]
    depth_map: np.ndarray | None = None  # (H, W) float32 object-level depth, 0 = no object
    # (H, W) uint8: 1 + index of the object seen at each pixel, 0 = none (synthetic scenes only)
    instance_mask: np.ndarray | None = None
    image_id: str = ""
    # (4,) a X + b Y + c Z + d = 0 in the camera frame: the ground the objects stand on, when
    # known (synthetic scenes; KITTI ships it per frame). Only an input option, never a target.
    ground_plane: np.ndarray | None = None


@dataclass
class GroundingSample:
    """One prompt about one object of a scene: what a training step or an evaluation sees."""

    scene: Scene
    target: int  # index into scene.objects
    kind: PromptKind
    text: str  # caption (kinds caption/box/point) or question (kind vqa)
    box_2d: tuple[float, float, float, float] | None = None  # visual prompt, image pixels
    point_2d: tuple[float, float] | None = None  # visual prompt, image pixels
    answer: str | None = None  # VQA answer text (e.g. "the chair")
    meta: dict[str, str] = field(default_factory=dict)  # e.g. {"relation": "leftmost"}

    @property
    def object(self) -> ObjectAnnotation:
        return self.scene.objects[self.target]
