"""Shared fixtures: the real KITTI frame in ``../shared/data/kitti_000007``."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from tests.shared_data import shared_data_dir

# Servers under test prepare in their thread pool unless a test asks for processes: a derived
# preprocessing pool (service/settings.py) would spawn processes for every app a test starts.
os.environ.setdefault("LLMI3D_PREPROCESS_PROCESSES", "0")


@dataclass(frozen=True)
class KittiObject:
    category: str
    bbox_cam3d: tuple[float, ...]  # x, y, z (geometric centre, camera frame), l, h, w, ry
    bbox: tuple[float, float, float, float]  # COCO x, y, w, h of the clipped projection
    center2d: tuple[float, float]  # projected 3D centre (u, v)


@dataclass(frozen=True)
class KittiFrame:
    image_path: Path
    image: np.ndarray  # (H, W, 3) uint8 RGB
    width: int
    height: int
    K: torch.Tensor  # (3, 3) float64: left 3x3 of the 3x4 P2 in ``cam_intrinsic``
    P: torch.Tensor  # (3, 4) float64 projection matrix as stored
    objects: tuple[KittiObject, ...]


@pytest.fixture(scope="session")
def kitti_frame() -> KittiFrame:
    folder = shared_data_dir() / "kitti_000007"
    annotations = folder / "annotations_mono3d.json"
    if not annotations.is_file():
        pytest.skip(f"KITTI frame not found at {folder} (set LLMI3D_SHARED_DATA)")
    data = json.loads(annotations.read_text())
    info = data["images"][0]
    P = torch.tensor(info["cam_intrinsic"], dtype=torch.float64)[:3]  # (3, 4)
    image_path = folder / Path(info["file_name"]).name
    bgr = cv2.imread(str(image_path), cv2.IMREAD_COLOR)
    if bgr is None:
        pytest.skip(f"could not read {image_path}")
    objects = tuple(
        KittiObject(
            category=ann["category_name"],
            bbox_cam3d=tuple(ann["bbox_cam3d"]),
            bbox=tuple(ann["bbox"]),
            center2d=tuple(ann["center2d"][:2]),
        )
        for ann in data["annotations"]
    )
    return KittiFrame(
        image_path=image_path,
        image=cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB),
        width=int(info["width"]),
        height=int(info["height"]),
        K=P[:, :3].clone(),
        P=P,
        objects=objects,
    )
