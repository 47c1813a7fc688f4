"""Omni3D JSON annotations: load into Scenes, and write Scenes back (the paper evaluates on
Omni3D-style data, LLMI3D "Experiments").

Format (Omni3D's ``cubercnn/data``): ``images`` entries ``{id, file_path, width, height, K}``,
``annotations`` entries ``{image_id, category_name | category_id, center_cam, dimensions,
R_cam, bbox2D_proj, bbox2D_tight, bbox2D_trunc, valid3D, behind_camera, ...}`` and
``categories`` ``{id, name}``. Omni3D's ``dimensions`` are ``[W, H, L]``: our sizes are
``(length, height, width)`` (DESIGN §3), so the order is reversed on the way in and out.
``R_cam`` maps object axes to camera axes, as our ``rotation``.

We add two optional annotation keys of our own, ``caption`` and ``colour``; a loaded object's
caption is its ``caption`` when present (else the evaluation prompt is its category name). An
image entry may carry ``ground_plane`` ``[a, b, c, d]`` (``a X + b Y + c Z + d = 0``, camera
frame), the ground its objects stand on (`llmi3d eval --ground-plane`).
``bbox_2d`` and ``center_2d`` are recomputed from the 3D box with ``model.geometry`` so that
they follow our definitions exactly (projected corners' extent clipped to the image).
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from model import geometry
from model.data.types import ObjectAnnotation, Scene

__all__ = ["is_omni3d", "load_omni3d", "read_json", "require", "write_omni3d"]


def read_json(path: str | Path) -> dict[str, Any]:
    """A JSON object from a file; ValueError (naming the file) when it is not one."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError as err:
        raise ValueError(f"annotation file not found: {path}") from err
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{path} is not valid JSON: {err}") from err
    if not isinstance(data, dict):
        raise ValueError(f"{path} must hold a JSON object, got {type(data).__name__}")
    return data


def require(entry: Mapping[str, Any], key: str, where: str) -> Any:
    """``entry[key]``, or a ValueError naming the missing key and where it was expected."""
    if not isinstance(entry, Mapping):
        raise ValueError(f"{where} must be a JSON object, got {type(entry).__name__}")
    if key not in entry:
        raise ValueError(f"{where} is missing key {key!r}")
    return entry[key]


def annotations_by_image(
    images: Sequence[Mapping[str, Any]], annotations: Sequence[Mapping[str, Any]]
) -> dict[Any, list[tuple[int, Mapping[str, Any]]]]:
    """{image id: [(index, annotation), ...]}, refusing annotations of unknown images."""
    by_image: dict[Any, list[tuple[int, Mapping[str, Any]]]] = {}
    for k, ann in enumerate(annotations):
        image_id = require(ann, "image_id", f"annotations[{k}]")
        by_image.setdefault(image_id, []).append((k, ann))
    known = {require(img, "id", f"images[{k}]") for k, img in enumerate(images)}
    if unknown := set(by_image) - known:
        raise ValueError(f"annotations refer to unknown image ids {sorted(unknown)[:5]}")
    return by_image


def _array(value: Any, shape: tuple[int, ...], what: str) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{what} must be numbers of shape {shape}, got {value!r}") from err
    if a.shape != shape or not np.isfinite(a).all():
        raise ValueError(f"{what} must be finite numbers of shape {shape}, got {value!r}")
    return a


def _list(data: Mapping[str, Any], key: str, where: str) -> list[Any]:
    value = require(data, key, where)
    if not isinstance(value, list):
        raise ValueError(f"{where} key {key!r} must be a list, got {type(value).__name__}")
    return value


def load_image(root: Path, file_path: str, width: int, height: int) -> np.ndarray:
    """An RGB image from ``root / file_path`` (or ``root / basename`` when the dataset's folder
    layout was flattened), checked against the annotated size. -> (H, W, 3) uint8"""
    candidates = [root / file_path, root / Path(file_path).name]
    path = next((p for p in candidates if p.is_file()), None)
    if path is None:
        raise ValueError(f"image {file_path!r} not found under {root}")
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError(f"cannot decode image {path}")
    if bgr.shape[:2] != (height, width):
        raise ValueError(
            f"image {path} is {bgr.shape[1]}x{bgr.shape[0]}, annotations say {width}x{height}"
        )
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def annotate(
    category: str,
    center: np.ndarray,
    size: np.ndarray,
    rotation: np.ndarray,
    K: np.ndarray,
    width: int,
    height: int,
    **extra: Any,
) -> ObjectAnnotation:
    """An ObjectAnnotation with ``bbox_2d`` / ``center_2d`` computed from the 3D box."""
    t = [torch.from_numpy(np.array(a, dtype=np.float64)) for a in (center, size, rotation, K)]
    box = geometry.bbox_2d_from_box(*t, width, height).numpy()  # (4,)
    uv = geometry.project_points(t[0][None], t[3]).numpy()[0]  # (2,)
    return ObjectAnnotation(category, center, size, rotation, box, uv, **extra)


def is_omni3d(data: Mapping[str, Any]) -> bool:
    """Whether a parsed JSON looks like Omni3D (images carry ``K``; boxes ``center_cam``)."""
    images, annotations = data.get("images"), data.get("annotations")
    if not isinstance(images, list) or not isinstance(annotations, list):
        return False
    if annotations and isinstance(annotations[0], Mapping):
        return "center_cam" in annotations[0] or "R_cam" in annotations[0]
    return bool(images) and isinstance(images[0], Mapping) and "K" in images[0]


def load_omni3d(
    source: str | Path | Mapping[str, Any], image_root: str | Path | None = None
) -> list[Scene]:
    """Scenes of an Omni3D JSON (a path, or the parsed object with ``image_root`` given).

    Annotations with ``valid3D`` false, ``behind_camera`` true or non-positive dimensions are
    skipped; images left without objects are dropped. Images load from ``image_root`` (default:
    the JSON's folder).
    """
    if isinstance(source, Mapping):
        if image_root is None:
            raise ValueError("image_root is required when the annotations are passed parsed")
        data: Mapping[str, Any] = source
    else:
        data = read_json(source)
        image_root = image_root if image_root is not None else Path(source).parent
    root = Path(image_root)
    images = _list(data, "images", "Omni3D JSON")
    annotations = _list(data, "annotations", "Omni3D JSON")
    names = {}
    for k, cat in enumerate(data.get("categories", [])):
        names[require(cat, "id", f"categories[{k}]")] = require(cat, "name", f"categories[{k}]")

    by_image = annotations_by_image(images, annotations)

    scenes = []
    for k, img in enumerate(images):
        where = f"images[{k}]"
        width = int(require(img, "width", where))
        height = int(require(img, "height", where))
        K = _array(require(img, "K", where), (3, 3), f"{where}.K")
        objects = []
        for j, ann in by_image.get(img["id"], []):
            if not ann.get("valid3D", True) or ann.get("behind_camera", False):
                continue
            where_a = f"annotations[{j}]"
            center = _array(require(ann, "center_cam", where_a), (3,), f"{where_a}.center_cam")
            w, h, length = _array(
                require(ann, "dimensions", where_a), (3,), f"{where_a}.dimensions"
            )
            if min(w, h, length) <= 0:
                continue
            rotation = _array(require(ann, "R_cam", where_a), (3, 3), f"{where_a}.R_cam")
            if "category_name" in ann:
                category = str(ann["category_name"])
            else:
                cid = require(ann, "category_id", where_a)
                if cid not in names:
                    raise ValueError(f"{where_a}.category_id {cid!r} is not in categories")
                category = str(names[cid])
            visibility = float(ann.get("visibility", -1))
            objects.append(
                annotate(
                    category,
                    center,
                    np.array([length, h, w]),
                    rotation,
                    K,
                    width,
                    height,
                    colour=ann.get("colour"),
                    caption=ann.get("caption"),
                    visible_fraction=visibility if 0 <= visibility <= 1 else 1.0,
                )
            )
        if objects:
            image = load_image(root, str(require(img, "file_path", where)), width, height)
            plane = img.get("ground_plane")
            scenes.append(
                Scene(
                    image,
                    K,
                    objects,
                    image_id=str(img.get("name", img["id"])),
                    ground_plane=None
                    if plane is None
                    else _array(plane, (4,), f"{where}.ground_plane"),
                )
            )
    return scenes


def _tight_box(mask: np.ndarray | None, index: int) -> list[float]:
    if mask is None:
        return [-1.0] * 4
    ys, xs = np.nonzero(mask == index + 1)
    if len(xs) == 0:
        return [-1.0] * 4
    return [float(xs.min()), float(ys.min()), float(xs.max() + 1), float(ys.max() + 1)]


def write_omni3d(
    scenes: Iterable[Scene], out_dir: str | Path, json_name: str = "annotations.json"
) -> Path:
    """Write ``out_dir/images/NNNNNN.png`` and an Omni3D JSON that ``load_omni3d`` reads back.

    ``visibility`` holds our ``visible_fraction`` (which already counts truncation, so
    ``truncation`` is written as unknown, -1). Returns the JSON path.
    """
    out = Path(out_dir)
    (out / "images").mkdir(parents=True, exist_ok=True)
    images: list[dict[str, Any]] = []
    annotations: list[dict[str, Any]] = []
    category_ids: dict[str, int] = {}
    for k, scene in enumerate(scenes):
        height, width = scene.image.shape[:2]
        file_path = f"images/{k:06d}.png"
        if not cv2.imwrite(str(out / file_path), cv2.cvtColor(scene.image, cv2.COLOR_RGB2BGR)):
            raise OSError(f"could not write {out / file_path}")
        images.append(
            {
                "id": k,
                "file_path": file_path,
                "width": width,
                "height": height,
                "K": np.asarray(scene.K, dtype=np.float64).tolist(),
                "name": scene.image_id,
                "dataset_id": 0,
                "src_90_rotate": 0,
                "src_flagged": False,
            }
            | (
                {}
                if scene.ground_plane is None
                else {"ground_plane": np.asarray(scene.ground_plane, dtype=np.float64).tolist()}
            )
        )
        for j, obj in enumerate(scene.objects):
            t = [
                torch.from_numpy(np.asarray(a, dtype=np.float64))
                for a in (obj.center, obj.size, obj.rotation)
            ]
            corners = geometry.box_corners(*t)  # (8, 3)
            uv = geometry.project_points(corners, torch.from_numpy(np.asarray(scene.K, np.float64)))
            lo, hi = uv.amin(0).tolist(), uv.amax(0).tolist()  # unclipped extent
            length, h, w = (float(s) for s in obj.size)
            annotations.append(
                {
                    "id": len(annotations),
                    "image_id": k,
                    "category_id": category_ids.setdefault(obj.category, len(category_ids)),
                    "category_name": obj.category,
                    "valid3D": True,
                    "behind_camera": False,
                    "center_cam": [float(c) for c in obj.center],
                    "dimensions": [w, h, length],  # Omni3D order [W, H, L]
                    "R_cam": np.asarray(obj.rotation, dtype=np.float64).tolist(),
                    "bbox3D_cam": corners.tolist(),
                    "bbox2D_proj": [lo[0], lo[1], hi[0], hi[1]],
                    "bbox2D_trunc": [float(b) for b in obj.bbox_2d],
                    "bbox2D_tight": _tight_box(scene.instance_mask, j),
                    "visibility": float(obj.visible_fraction),
                    "truncation": -1.0,
                    "depth_error": -1.0,
                    "lidar_pts": -1,
                    "segmentation_pts": -1,
                    "colour": obj.colour,
                    "caption": obj.caption,
                }
            )
    categories = [{"id": i, "name": name} for name, i in category_ids.items()]
    info = {"id": 0, "source": "llmi3d synthetic", "name": "synthetic", "split": "export"}
    path = out / json_name
    doc = {"info": info, "images": images, "annotations": annotations, "categories": categories}
    path.write_text(json.dumps(doc), encoding="utf-8")
    return path
