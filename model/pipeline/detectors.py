"""Which 2D detector a served model's captions and points use (`load_detector`).

The COCO-80 detector (model/pipeline/coco_detector.py: NanoDet, batched) when `make setup` put
its files in place; else MediaPipe Objectron's Open Images detector (model/pipeline/detector.py).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from model.pipeline.coco_detector import load_coco_detector
from model.pipeline.detector import default_path, load_openimages_detector


def load_detector(path: Path | None = None, parallel: int = 1) -> Any:
    """The 2D detector for caption and point prompts, or None with one log line saying why.

    With no `path`: the COCO-80 detector (its forward on `parallel` torch threads) when its files
    are in place, else the Open Images one at `default_path()`; $LLMI3D_DETECTOR_PATH set empty
    turns both off. With a `path`: the Open Images detector there, reading `parallel` windows at
    once."""
    coco = None
    if path is None and default_path() is not None:
        coco = load_coco_detector(parallel=parallel)
    if coco is not None:
        return coco
    return load_openimages_detector(path, parallel=parallel)
