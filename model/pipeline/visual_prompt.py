"""Visual prompts: a 2D box or point drawn onto the image (DESIGN section 2.4).

LLMI3D takes "caption + 2D box" and "caption + 2D point" prompts by drawing the box or point onto
the image the encoder sees. Lines and markers scale with the image size so they survive the
letterbox downscaling, and a white outline around the red mark keeps it visible on any
background (red on white, white on red). Both functions validate geometry and return a copy.

Coordinates are image pixels with the origin at the top-left corner of the top-left pixel
(DESIGN section 3); a box may stick out of the image by at most `box_margin(image)` pixels (the
part outside is clipped when drawn), a point must lie inside [0, W] × [0, H].
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import cv2
import numpy as np

PROMPT_COLOUR = (255, 32, 32)  # RGB red
OUTLINE_COLOUR = (255, 255, 255)


def _check_image(image: np.ndarray) -> tuple[int, int]:
    if not isinstance(image, np.ndarray) or image.ndim != 3 or image.shape[2] != 3:
        shape = getattr(image, "shape", type(image).__name__)
        raise ValueError(f"image must be an (H, W, 3) array, got {shape}")
    if image.dtype != np.uint8:
        raise ValueError(f"image must be uint8 RGB, got {image.dtype}")
    height, width = image.shape[:2]
    if height < 1 or width < 1:
        raise ValueError(f"image must be non-empty, got {width}x{height}")
    return width, height


def box_margin(image: np.ndarray) -> float:
    """How far (px) a box may stick out of the image: 2 px or 1 % of the longer side."""
    return max(2.0, 0.01 * max(image.shape[:2]))


def _line_thickness(width: int, height: int) -> int:
    return max(1, round(max(width, height) / 200))


def _finite_numbers(values: Sequence[float], n: int, what: str) -> list[float]:
    try:
        numbers = [float(v) for v in values]
    except (TypeError, ValueError):
        raise ValueError(f"{what} must be {n} numbers, got {values!r}") from None
    if len(numbers) != n or not all(math.isfinite(v) for v in numbers):
        raise ValueError(f"{what} must be {n} finite numbers, got {values!r}")
    return numbers


def check_box(image: np.ndarray, box: Sequence[float]) -> tuple[float, float, float, float]:
    """Validate an (x1, y1, x2, y2) box against the image; returns it as floats."""
    width, height = _check_image(image)
    x1, y1, x2, y2 = _finite_numbers(box, 4, "box_2d (x1, y1, x2, y2)")
    if x2 <= x1 or y2 <= y1:
        raise ValueError(f"box_2d needs x2 > x1 and y2 > y1, got ({x1}, {y1}, {x2}, {y2})")
    m = box_margin(image)
    if x1 < -m or y1 < -m or x2 > width + m or y2 > height + m:
        raise ValueError(
            f"box_2d ({x1}, {y1}, {x2}, {y2}) lies outside the {width}x{height} image "
            f"(by more than {m:g} px)"
        )
    return x1, y1, x2, y2


def check_point(image: np.ndarray, point: Sequence[float]) -> tuple[float, float]:
    """Validate an (x, y) point against the image; returns it as floats."""
    width, height = _check_image(image)
    x, y = _finite_numbers(point, 2, "point_2d (x, y)")
    if not (0.0 <= x <= width and 0.0 <= y <= height):
        raise ValueError(f"point_2d ({x}, {y}) lies outside the {width}x{height} image")
    return x, y


def draw_box_prompt(image: np.ndarray, box: Sequence[float]) -> np.ndarray:
    """A copy of `image` (H, W, 3) uint8 RGB with the box drawn as an outlined red rectangle."""
    x1, y1, x2, y2 = check_box(image, box)
    width, height = image.shape[1], image.shape[0]
    out = np.ascontiguousarray(image).copy()
    t = _line_thickness(width, height)
    # Pixel (i, j) covers [i, i+1): the box edge x1 runs through pixel floor(x1).
    p1 = (int(np.clip(math.floor(x1), 0, width - 1)), int(np.clip(math.floor(y1), 0, height - 1)))
    p2 = (
        int(np.clip(math.ceil(x2) - 1, 0, width - 1)),
        int(np.clip(math.ceil(y2) - 1, 0, height - 1)),
    )
    outline = t + 2 * max(1, round(t / 2))
    cv2.rectangle(out, p1, p2, OUTLINE_COLOUR, thickness=outline, lineType=cv2.LINE_8)
    cv2.rectangle(out, p1, p2, PROMPT_COLOUR, thickness=t, lineType=cv2.LINE_8)
    return out


def draw_point_prompt(image: np.ndarray, point: Sequence[float]) -> np.ndarray:
    """A copy of `image` (H, W, 3) uint8 RGB with the point drawn as an outlined red dot."""
    x, y = check_point(image, point)
    width, height = image.shape[1], image.shape[0]
    out = np.ascontiguousarray(image).copy()
    radius = max(2, round(max(width, height) / 100))
    centre = (int(min(math.floor(x), width - 1)), int(min(math.floor(y), height - 1)))
    cv2.circle(out, centre, radius + max(1, radius // 3), OUTLINE_COLOUR, thickness=-1)
    cv2.circle(out, centre, radius, PROMPT_COLOUR, thickness=-1)
    return out
