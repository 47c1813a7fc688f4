"""Real photographs with 3D boxes in the `real_dev` JSON format (DESIGN section 8; issue 14).

`{"images": [{file, width, height, K, source_key, objects: [{category, center,
size {length, width, height}, rotation, bbox_2d, category_count_in_image?}]}]}` in the project's
conventions (geometric centre, R object → camera). `bbox_2d` is the dataset's own 2D box: what a
user would draw as the box prompt, kept as the annotation's `bbox_2d`. Scenes carry their source
(`kitti`, `sunrgbd`, ...) as `image_id` prefix `source/file` so reports can split per source.

For measuring only: these datasets' terms forbid training shipped weights on them (see the data's
README), and nothing in training reads this format.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from model import geometry
from model.data.omni3d import load_image, read_json, require
from model.data.types import ObjectAnnotation, Scene


def is_real(data: Any) -> bool:
    """Whether a parsed JSON is in the real_dev format (images with nested objects and K)."""
    images = data.get("images") if isinstance(data, dict) else None
    return (
        isinstance(images, list)
        and bool(images)
        and isinstance(images[0], dict)
        and "objects" in images[0]
        and "K" in images[0]
    )


def _object(entry: dict[str, Any], K: np.ndarray, where: str) -> ObjectAnnotation:
    size = require(entry, "size", where)
    try:
        lhw = np.array([size["length"], size["height"], size["width"]], dtype=np.float64)
        center = np.array(require(entry, "center", where), dtype=np.float64).reshape(3)
        rotation = np.array(require(entry, "rotation", where), dtype=np.float64).reshape(3, 3)
        box = np.array(require(entry, "bbox_2d", where), dtype=np.float64).reshape(4)
    except (KeyError, TypeError, ValueError) as err:
        raise ValueError(f"{where}: malformed box ({err})") from None
    if not (np.all(np.isfinite(lhw)) and np.all(lhw > 0) and center[2] > 0):
        raise ValueError(f"{where}: need positive sizes and a centre in front of the camera")
    uv = geometry.project_points(torch.from_numpy(center)[None], torch.from_numpy(K)).numpy()[0]
    category = str(require(entry, "category", where)).replace("_", " ")
    return ObjectAnnotation(category, center, lhw, rotation, box, uv)


def load_real(path: str | Path) -> list[Scene]:
    """Scenes of a real_dev-format annotation file (images read beside it)."""
    path = Path(path)
    data = read_json(path)
    if not is_real(data):
        raise ValueError(f"{path}: not the real_dev format (images[].objects and images[].K)")
    scenes = []
    for i, image in enumerate(data["images"]):
        where = f"{path}: images[{i}]"
        K = np.array(require(image, "K", where), dtype=np.float64).reshape(3, 3)
        width, height = int(require(image, "width", where)), int(require(image, "height", where))
        objects = [
            _object(o, K, f"{where}.objects[{j}]") for j, o in enumerate(image.get("objects", []))
        ]
        file = str(require(image, "file", where))
        source = str(image.get("source_key", "unknown"))
        scenes.append(
            Scene(
                image=load_image(path.parent, file, width, height),
                K=K,
                objects=objects,
                image_id=f"{source}/{file}",
            )
        )
    return scenes


def scene_source(scene: Scene) -> str:
    """The source key a `load_real` scene came from (`kitti`, `kitti_tracking`, `sunrgbd`)."""
    return scene.image_id.split("/", 1)[0] if "/" in scene.image_id else "unknown"
