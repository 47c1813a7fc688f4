"""The colour of an object from its pixels, in CIELAB (issue 23: "the white van").

A caption's colour word is checked against the object's crop: the centre of its 2D box (the
middle `CENTRE` of each side, where the object is and the background is least), its pixels in
CIELAB (OpenCV's float conversion: L* 0..100, a*, b* about -128..127, D65), and the largest of
`CLUSTERS` k-means clusters there (the body of a car rather than its windows, shadow or a
highlight). The cluster's centre is named by lightness, chroma C* = √(a*² + b*²) and hue
h = atan2(b*, a*):

    C* < ACHROMATIC        black (L* < 30), white (L* > 85), else grey (silver: L* 78)
    h 345°..20°            pink when light (L* > 60), else red
    h 20°..50°             red; brown when dark and dull
    h 50°..85°             orange; brown when dark (L* < 55) or dull
    h 85°..110°            yellow; brown when dark
    h 110°..200°           green
    h 200°..315°           blue (sRGB blue has h ≈ 306° in CIELAB)
    h 315°..345°           purple

The bounds follow where sRGB's named colours fall in CIELAB (red (255, 0, 0) at h 40°, orange
(255, 165, 0) at 73°, yellow at 103°, green at 136°, cyan at 196°, blue at 306°, purple
(128, 0, 128) at 328°); they are checked on synthetic patches (tests), never fitted to photos.
`colour_distance` compares a crop with a colour's prototype (ΔE*ab), for choosing the object
nearest a colour when none is named that colour.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

CENTRE = 0.5  # the share of the box's width and height read, around its centre
CLUSTERS = 3
ACHROMATIC = 12.0  # C* below this is a grey: a dull colour reads as no colour
MAX_PIXELS = 4096  # the crop is shrunk to at most this many pixels before clustering

# sRGB prototypes of the colour names (for the ΔE* to a named colour).
PROTOTYPES: dict[str, tuple[int, int, int]] = {
    "red": (200, 30, 30),
    "orange": (240, 140, 20),
    "yellow": (240, 220, 30),
    "green": (40, 150, 50),
    "blue": (30, 60, 200),
    "purple": (120, 40, 140),
    "pink": (240, 150, 190),
    "brown": (120, 75, 40),
    "black": (20, 20, 20),
    "white": (240, 240, 240),
    "grey": (128, 128, 128),
}


@dataclass(frozen=True)
class ColourReading:
    name: str  # one of PROTOTYPES
    lab: tuple[float, float, float]  # the dominant cluster's L*, a*, b*
    share: float  # the cluster's share of the centre's pixels


def to_lab(rgb: np.ndarray) -> np.ndarray:
    """(..., 3) uint8 sRGB → (..., 3) float32 CIELAB (L* 0..100)."""
    rgb = np.asarray(rgb)
    if rgb.shape[-1:] != (3,):
        raise ValueError(f"colours must have shape (..., 3), got {rgb.shape}")
    flat = rgb.reshape(-1, 1, 3).astype(np.float32) / 255.0  # (N, 1, 3) in [0, 1]
    return cv2.cvtColor(flat, cv2.COLOR_RGB2Lab).reshape(rgb.shape)


def colour_name(lab: Sequence[float]) -> str:
    """The name of one CIELAB colour (the table in the module docstring)."""
    lightness, a, b = (float(v) for v in lab)
    chroma = math.hypot(a, b)
    if chroma < ACHROMATIC:
        return "black" if lightness < 30 else "white" if lightness > 85 else "grey"
    hue = math.degrees(math.atan2(b, a)) % 360.0
    dull = chroma < 30
    if hue >= 345 or hue < 20:
        return "pink" if lightness > 60 else "red"
    if hue < 50:
        return "brown" if lightness < 45 and dull else "red"
    if hue < 85:
        return "brown" if lightness < 55 or dull else "orange"
    if hue < 110:
        return "brown" if lightness < 50 else "yellow"
    if hue < 200:
        return "green"
    if hue < 315:
        return "blue"
    return "purple"


def centre_pixels(image: np.ndarray, box: Sequence[float]) -> np.ndarray:
    """(N, 3) uint8 pixels of the middle CENTRE of `box` (x1, y1, x2, y2) in an (H, W, 3) image."""
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"image must be (H, W, 3) uint8 RGB, got {image.dtype} {image.shape}")
    x1, y1, x2, y2 = (float(v) for v in box)
    if not all(math.isfinite(v) for v in (x1, y1, x2, y2)) or x2 <= x1 or y2 <= y1:
        raise ValueError(f"box must be finite x1 < x2, y1 < y2, got {tuple(box)}")
    cx, cy, half_w, half_h = (x1 + x2) / 2, (y1 + y2) / 2, (x2 - x1) / 2, (y2 - y1) / 2
    height, width = image.shape[:2]
    left = int(np.clip(math.floor(cx - CENTRE * half_w), 0, width - 1))
    right = int(np.clip(math.ceil(cx + CENTRE * half_w), left + 1, width))
    top = int(np.clip(math.floor(cy - CENTRE * half_h), 0, height - 1))
    bottom = int(np.clip(math.ceil(cy + CENTRE * half_h), top + 1, height))
    crop = image[top:bottom, left:right]  # (h, w, 3)
    if crop.shape[0] * crop.shape[1] > MAX_PIXELS:
        scale = math.sqrt(MAX_PIXELS / (crop.shape[0] * crop.shape[1]))
        size = (max(1, round(crop.shape[1] * scale)), max(1, round(crop.shape[0] * scale)))
        crop = cv2.resize(crop, size, interpolation=cv2.INTER_AREA)
    return crop.reshape(-1, 3)


def crop_colour(image: np.ndarray, box: Sequence[float]) -> ColourReading:
    """The dominant colour of the centre of `box` in an (H, W, 3) uint8 RGB image."""
    lab = to_lab(centre_pixels(image, box))  # (N, 3)
    k = min(CLUSTERS, len(lab))
    if k == 1:
        centre, share = lab.mean(axis=0), 1.0
    else:
        criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 20, 0.5)
        cv2.setRNGSeed(0)  # the same crop always gives the same reading
        _, labels, centres = cv2.kmeans(lab, k, None, criteria, 2, cv2.KMEANS_PP_CENTERS)
        counts = np.bincount(labels.ravel(), minlength=k)  # (k,)
        best = int(np.argmax(counts))
        centre, share = centres[best], float(counts[best] / len(lab))
    values = (float(centre[0]), float(centre[1]), float(centre[2]))
    return ColourReading(name=colour_name(values), lab=values, share=share)


def colour_distance(reading: ColourReading, name: str) -> float:
    """ΔE*ab (CIE76) between a reading and the prototype of colour `name`."""
    if name not in PROTOTYPES:
        raise ValueError(f"unknown colour {name!r}; known: {', '.join(PROTOTYPES)}")
    prototype = to_lab(np.array(PROTOTYPES[name], dtype=np.uint8))  # (3,)
    return float(np.linalg.norm(np.asarray(reading.lab) - prototype))
