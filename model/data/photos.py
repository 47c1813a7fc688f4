"""Real photographs that ship inside PyPI packages, as textures for domain randomisation.

The region reader (model/pipeline/region_reader.py) trains on synthetic crops; real pixels around
and on the
objects (backgrounds, surface texture, occluders) are what the renders lack. These files are
read from the installed wheel (PyPI `scikit-image`, the `train` extra), never downloaded, and
only the ones whose licence places no restriction are listed (from each file's docstring in
`skimage/data/_fetchers.py`):

| file | what | licence |
|---|---|---|
| astronaut.png | portrait of Eileen Collins (NASA) | public domain |
| brick.png, gravel.png | surface textures (CC0Textures) | CC0 |
| grass.png | grass texture (DeviantArt, linolafett) | CC0 |
| chelsea.png | a cat (Stefan van der Walt) | CC0 |
| coffee.png | a cup of coffee (Rachel Michetti) | CC0 |
| rocket.jpg | a rocket launch (SpaceX) | public domain |
"""

from __future__ import annotations

import importlib.util
import logging
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np

logger = logging.getLogger(__name__)

PHOTO_PACKAGE = "skimage"
PHOTO_FILES = (
    "astronaut.png",
    "brick.png",
    "gravel.png",
    "grass.png",
    "chelsea.png",
    "coffee.png",
    "rocket.jpg",
)


def photo_dir() -> Path | None:
    """The folder of the installed package's sample photographs, without importing it."""
    spec = importlib.util.find_spec(PHOTO_PACKAGE)
    if spec is None or not spec.submodule_search_locations:
        return None
    return Path(next(iter(spec.submodule_search_locations))) / "data"


@lru_cache(maxsize=1)
def load_photos() -> tuple[np.ndarray, ...]:
    """The photographs as (H, W, 3) uint8 RGB; empty (with one warning) when not installed."""
    folder = photo_dir()
    photos = []
    for name in PHOTO_FILES:
        bgr = cv2.imread(str(folder / name), cv2.IMREAD_COLOR) if folder else None
        if bgr is not None:
            photos.append(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
    if len(photos) < len(PHOTO_FILES):
        logger.warning(
            "%d of %d texture photos found (pip install 'llmi3d[train]' installs %s)",
            len(photos),
            len(PHOTO_FILES),
            PHOTO_PACKAGE,
        )
    return tuple(photos)


def photo_patch(
    photos: tuple[np.ndarray, ...], rng: np.random.Generator, height: int, width: int
) -> np.ndarray:
    """(height, width, 3) uint8: a random window of a random photo, rescaled, flipped, rotated
    by a multiple of 90° and colour-cast, so a handful of files give many distinct patches."""
    photo = photos[int(rng.integers(len(photos)))]
    H, W = photo.shape[:2]
    side = rng.uniform(0.15, 1.0) * min(H, W)
    aspect = width / max(height, 1)
    h = int(min(H, side / max(aspect, 1e-3) ** 0.5))
    w = int(min(W, side * max(aspect, 1e-3) ** 0.5))
    h, w = max(h, 2), max(w, 2)
    y, x = int(rng.integers(0, H - h + 1)), int(rng.integers(0, W - w + 1))
    window = photo[y : y + h, x : x + w]
    window = np.rot90(window, int(rng.integers(4)))
    if rng.uniform() < 0.5:
        window = window[:, ::-1]
    patch = cv2.resize(np.ascontiguousarray(window), (width, height), interpolation=cv2.INTER_AREA)
    cast = rng.uniform(0.7, 1.3, 3) * rng.uniform(0.6, 1.3)
    return np.clip(patch.astype(np.float32) * cast, 0, 255).astype(np.uint8)
