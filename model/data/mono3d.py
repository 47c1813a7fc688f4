"""mmdetection3d's mono3d COCO JSON (e.g. KITTI) into Scenes, for evaluation (LLMI3D
"Experiments": KITTI / Omni3D-style monocular 3D grounding).

Format: ``images`` entries ``{id, file_name, width, height, cam_intrinsic}`` (``cam_intrinsic``
is 3×3, 3×4 or 4×4; its top-left 3×3 is K), ``annotations`` entries ``{image_id,
category_name | category_id, bbox_cam3d, bbox, center2d, ...}`` and ``categories``.
``bbox_cam3d = [x, y, z, l, h, w, ry]``: ``(x, y, z)`` the box's geometric centre in the camera
frame (mmdetection3d's converter already moved KITTI's bottom centre up by h/2 and into the
colour camera), ``(l, h, w)`` our ``(length, height, width)``, ``ry`` the yaw about camera +y:
``R = yaw_to_matrix(ry)`` (DESIGN §8). ``bbox`` (COCO ``[x, y, w, h]``) is not read:
``bbox_2d`` is recomputed from the 3D box, which reproduces it to within 0.5 px.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from model import geometry
from model.data.omni3d import annotate, annotations_by_image, load_image, read_json, require
from model.data.types import Scene

__all__ = ["is_mono3d", "load_mono3d"]


def is_mono3d(data: Mapping[str, Any]) -> bool:
    """Whether a parsed JSON looks like mono3d COCO (``bbox_cam3d`` / ``cam_intrinsic``)."""
    images, annotations = data.get("images"), data.get("annotations")
    if not isinstance(images, list) or not isinstance(annotations, list):
        return False
    if annotations and isinstance(annotations[0], Mapping):
        return "bbox_cam3d" in annotations[0]
    return bool(images) and isinstance(images[0], Mapping) and "cam_intrinsic" in images[0]


def _intrinsics(value: Any, where: str) -> np.ndarray:
    try:
        P = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{where}.cam_intrinsic must be a numeric matrix, got {value!r}") from err
    if P.ndim != 2 or P.shape[0] not in (3, 4) or P.shape[1] not in (3, 4):
        raise ValueError(f"{where}.cam_intrinsic must be 3x3, 3x4 or 4x4, got {P.shape}")
    K = P[:3, :3].copy()
    if not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(f"{where}.cam_intrinsic must have positive finite focals, got {K}")
    return K


def load_mono3d(
    source: str | Path | Mapping[str, Any], image_root: str | Path | None = None
) -> list[Scene]:
    """Scenes of a mono3d COCO JSON (a path, or the parsed object with ``image_root`` given).

    Annotations with ``ignore`` set, a centre at ``z <= 0`` or non-positive sizes are skipped;
    images left without objects are dropped. Images load from ``image_root`` (default: the
    JSON's folder), at ``file_name`` or, failing that, at its base name.
    """
    if isinstance(source, Mapping):
        if image_root is None:
            raise ValueError("image_root is required when the annotations are passed parsed")
        data: Mapping[str, Any] = source
    else:
        data = read_json(source)
        image_root = image_root if image_root is not None else Path(source).parent
    root = Path(image_root)
    images = require(data, "images", "mono3d JSON")
    annotations = require(data, "annotations", "mono3d JSON")
    if not isinstance(images, list) or not isinstance(annotations, list):
        raise ValueError("mono3d JSON keys 'images' and 'annotations' must be lists")
    names = {}
    for k, cat in enumerate(data.get("categories", [])):
        names[require(cat, "id", f"categories[{k}]")] = require(cat, "name", f"categories[{k}]")

    by_image = annotations_by_image(images, annotations)

    scenes = []
    for k, img in enumerate(images):
        where = f"images[{k}]"
        width = int(require(img, "width", where))
        height = int(require(img, "height", where))
        K = _intrinsics(require(img, "cam_intrinsic", where), where)
        objects = []
        for j, ann in by_image.get(img["id"], []):
            where_a = f"annotations[{j}]"
            box = require(ann, "bbox_cam3d", where_a)
            try:
                x, y, z, length, h, w, ry = (float(v) for v in box)
            except (TypeError, ValueError) as err:
                raise ValueError(f"{where_a}.bbox_cam3d must be 7 numbers, got {box!r}") from err
            if ann.get("ignore", False) or z <= 0 or min(length, h, w) <= 0:
                continue
            if "category_name" in ann:
                category = str(ann["category_name"])
            else:
                cid = require(ann, "category_id", where_a)
                if cid not in names:
                    raise ValueError(f"{where_a}.category_id {cid!r} is not in categories")
                category = str(names[cid])
            rotation = geometry.yaw_to_matrix(torch.tensor(ry, dtype=torch.float64)).numpy()
            objects.append(
                annotate(
                    category,
                    np.array([x, y, z]),
                    np.array([length, h, w]),
                    rotation,
                    K,
                    width,
                    height,
                    caption=ann.get("caption"),
                )
            )
        if objects:
            image = load_image(root, str(require(img, "file_name", where)), width, height)
            scenes.append(Scene(image, K, objects, image_id=str(img["id"])))
    return scenes
