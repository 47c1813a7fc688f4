"""What the network reads for one prompt: `PreparedInput` (letterboxed canvases, canvas K, token
ids, the prompt's geometry) and, for training, its `TrainingTargets`. The pipeline's processor
(`model/pipeline/processor.py`) makes them for serving, `model/training/targets.py` for
training; `LLMI3D.collate` (model/network/llmi3d.py) batches them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from model.geometry.ground_plane import GroundEstimate

Task = Literal["ground", "vqa"]


@dataclass(frozen=True, eq=False)
class PendingDetection:
    """A caption or point prompt whose 2D box the batch's detection step will look for
    (`model/pipeline/processor.py` `detect_pending`, run by `Grounder.ground`): the original
    image and the prompt."""

    image: np.ndarray  # (H, W, 3) uint8 RGB
    text: str
    point_2d: tuple[float, float] | None
    # False: a box prompt that only wants the image's ground plane from the detections
    find_box: bool = True


@dataclass(frozen=True, eq=False)
class TrainingTargets:
    """What `LLMI3D.loss` compares against, for one prepared input."""

    head: dict[str, np.ndarray]  # {key: (dim,)} head space (model/network/heads.py)
    depth_map: np.ndarray | None  # (h, w) float32 log virtual depth, NaN where no object
    text_labels: np.ndarray  # (T,) int64: next-token target per position, IGNORE_INDEX elsewhere
    # config.dense_heads: the cells (h·w indices) that objects own (`config.dense_assign`), the
    # owners' head-space targets there, and which of those cells the prompted object owns.
    dense_cells: np.ndarray | None = None  # (M,) int64
    dense_head: dict[str, np.ndarray] | None = None  # {key: (M, dim)}
    dense_target: np.ndarray | None = None  # (M,) bool


@dataclass(frozen=True, eq=False)
class PreparedInput:
    """Model-ready inputs for one prompt: letterboxed canvases, canvas K, token ids."""

    hr_image: np.ndarray  # (S_hr, S_hr, 3) uint8, letterboxed (visual prompt drawn)
    lr_image: np.ndarray  # (S_lr, S_lr, 3) uint8, letterboxed
    K: np.ndarray  # (3, 3) float64 intrinsics of the HR canvas
    K_image: np.ndarray  # (3, 3) float64 intrinsics of the original image
    image_size: tuple[int, int]  # (width, height) of the original image
    letterbox: tuple[float, float, float, float]  # (sx, sy, pad_x, pad_y): canvas = s·image + pad
    token_ids: np.ndarray  # (T,) int64
    task: Task
    label: str  # the caption (ground) or the question (vqa)
    targets: TrainingTargets | None = None
    ground_plane: np.ndarray | None = None  # (4,) float64, as `GroundingInput.ground_plane`
    # The prompt's geometry as numbers (image pixels) and, for a box prompt, the region crop of
    # the original image (model/pipeline/region_reader.py) with its box numbers; `size_prior` is
    # the size table's
    # (L, H, W) for the category the caption names, None when it names none.
    box_2d: tuple[float, float, float, float] | None = None
    point_2d: tuple[float, float] | None = None
    region_crop: np.ndarray | None = None  # (CROP, CROP, 3) uint8
    region_numbers: np.ndarray | None = None  # (N_BOX_NUMBERS,) float32
    size_prior: tuple[float, float, float] | None = None
    # box_2d is the 2D detector's box for a caption or point prompt (model/pipeline/detector.py):
    # the
    # box pipeline fits it as a box prompt's, the canvas keeps the caption / point prompt.
    detected: bool = False
    # box_2d is no detection but a region read around a point prompt that no detection contains
    # (model/pipeline/processor.py `point_region`); `detected` is set too.
    point_region: bool = False
    # The camera's ground plane estimated from the 2D detector's ground-standing objects when the
    # request gave none (model/geometry/ground_plane.py `estimate_ground`); used as
    # `ground_plane` is, weighed by its own uncertainty.
    ground_estimate: GroundEstimate | None = None
    # Set when the detector runs batched over a batch's prompts (`Grounder.ground`), not here.
    pending: PendingDetection | None = None
    # A digest of the uploaded image (`model.pipeline.processor.image_digest`): the prompts of
    # one image in a batch share its detector read and its ground plane.
    image_key: str | None = None
    # A caption's candidates (model/pipeline/referring.py `ReferringPlan`: the detections of its
    # categories, one box-prompt read of each); None for every other prompt. Typed loosely: the
    # network room knows nothing of the pipeline's detector.
    referring: Any = None

    def to_image_pixels(self, uv_canvas: np.ndarray) -> np.ndarray:
        """(..., 2) HR-canvas pixels → original image pixels."""
        sx, sy, pad_x, pad_y = self.letterbox
        return (np.asarray(uv_canvas, dtype=np.float64) - (pad_x, pad_y)) / (sx, sy)
