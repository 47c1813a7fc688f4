"""Crop colours in CIELAB (model/language/colour.py) on synthetic patches."""

from __future__ import annotations

import numpy as np
import pytest

from model.language.colour import (
    PROTOTYPES,
    ColourReading,
    colour_distance,
    colour_name,
    crop_colour,
    to_lab,
)
from model.language.referring import COLOURS

# sRGB colours people would name so (CSS names and car paints), none of them a prototype.
NAMED = {
    (255, 0, 0): "red",
    (139, 0, 0): "red",  # dark red
    (220, 20, 60): "red",  # crimson
    (255, 165, 0): "orange",
    (255, 215, 0): "yellow",  # gold
    (255, 255, 0): "yellow",
    (0, 128, 0): "green",
    (34, 139, 34): "green",
    (0, 0, 255): "blue",
    (0, 0, 128): "blue",  # navy
    (135, 206, 235): "blue",  # sky blue
    (128, 0, 128): "purple",
    (255, 105, 180): "pink",
    (255, 192, 203): "pink",
    (139, 69, 19): "brown",  # saddle brown
    (0, 0, 0): "black",
    (35, 35, 38): "black",
    (255, 255, 255): "white",
    (235, 235, 230): "white",
    (192, 192, 192): "grey",  # silver
    (110, 110, 115): "grey",
}


@pytest.mark.parametrize(("rgb", "name"), NAMED.items())
def test_named_colours(rgb: tuple[int, int, int], name: str) -> None:
    assert colour_name(to_lab(np.array(rgb, dtype=np.uint8))) == name


def test_prototypes_name_themselves_and_cover_the_caption_colours() -> None:
    assert set(PROTOTYPES) == set(COLOURS)
    for name, rgb in PROTOTYPES.items():
        assert colour_name(to_lab(np.array(rgb, dtype=np.uint8))) == name


def _scene(body: tuple[int, int, int], rng: np.random.Generator, noise: float) -> np.ndarray:
    """A 120×200 image: a noisy body colour inside a box on a differently coloured, textured
    background, with a dark window band and a highlight on the body."""
    image = rng.integers(0, 256, (120, 200, 3)).astype(np.float64)  # textured background
    image[30:90, 50:150] = body
    image[35:45, 60:140] = (25, 25, 30)  # a window band: dark, not the body's colour
    image[70:74, 90:110] = 250  # a specular highlight
    image += rng.normal(0.0, noise, image.shape)
    return np.clip(image, 0, 255).astype(np.uint8)


@pytest.mark.parametrize("body", [(200, 30, 30), (30, 60, 200), (240, 240, 240), (20, 20, 20)])
def test_noisy_body_on_a_busy_background(body: tuple[int, int, int]) -> None:
    rng = np.random.default_rng(7)
    expected = colour_name(to_lab(np.array(body, dtype=np.uint8)))
    for _ in range(5):
        reading = crop_colour(_scene(body, rng, noise=12.0), (50, 30, 150, 90))
        assert reading.name == expected


def test_the_same_crop_reads_the_same() -> None:
    image = _scene((40, 150, 50), np.random.default_rng(1), noise=20.0)
    assert crop_colour(image, (50, 30, 150, 90)) == crop_colour(image, (50, 30, 150, 90))


def test_tiny_and_edge_boxes() -> None:
    image = np.full((10, 10, 3), (200, 30, 30), dtype=np.uint8)
    assert crop_colour(image, (4, 4, 5, 5)).name == "red"  # one pixel
    assert crop_colour(image, (-20, -20, 3, 3)).name == "red"  # partly outside


def test_colour_distance_prefers_the_named_colour() -> None:
    red = ColourReading(
        "red", tuple(float(v) for v in to_lab(np.array((190, 40, 35), np.uint8))), 1
    )
    assert (
        colour_distance(red, "red") < colour_distance(red, "orange") < colour_distance(red, "blue")
    )
    with pytest.raises(ValueError, match="unknown colour"):
        colour_distance(red, "chartreuse")


def test_bad_input() -> None:
    image = np.zeros((10, 10, 3), dtype=np.uint8)
    with pytest.raises(ValueError, match="x1 < x2"):
        crop_colour(image, (5, 5, 5, 8))
    with pytest.raises(ValueError, match="finite"):
        crop_colour(image, (0, 0, float("nan"), 5))
    with pytest.raises(ValueError, match="uint8 RGB"):
        crop_colour(image.astype(np.float32), (0, 0, 5, 5))
    with pytest.raises(ValueError, match=r"\(\.\.\., 3\)"):
        to_lab(np.zeros((4, 4), dtype=np.uint8))
