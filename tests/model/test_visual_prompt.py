"""Visual prompts drawn onto the image (model/pipeline/visual_prompt.py)."""

from __future__ import annotations

import numpy as np
import pytest

from model.pipeline.visual_prompt import (
    OUTLINE_COLOUR,
    PROMPT_COLOUR,
    box_margin,
    draw_box_prompt,
    draw_point_prompt,
)


@pytest.mark.parametrize("background", [0, 255, (255, 32, 32)])
def test_box_is_drawn_on_its_edges_and_shows_on_any_background(background) -> None:
    image = np.zeros((200, 300, 3), np.uint8)
    image[:] = background
    out = draw_box_prompt(image, (50.0, 40.0, 150.0, 120.0))
    assert out is not image and (image == np.array(background, np.uint8)).all()  # a copy
    changed = (out != image).any(-1)  # (H, W)
    ys, xs = np.nonzero(changed)
    # Drawn only around the box outline, not inside and not far outside.
    assert xs.min() >= 50 - 4 and xs.max() <= 150 + 4 and ys.min() >= 40 - 4 and ys.max() <= 120 + 4
    assert not changed[60:100, 70:130].any()
    # Every stretch of edge is marked within 2 px (on red, only the white outline shows).
    assert changed[38:43, 50:150].any(0).mean() > 0.9 and changed[40:120, 48:53].any(1).mean() > 0.9
    colours = {tuple(c) for c in out[changed]}
    assert tuple(PROMPT_COLOUR) in colours or tuple(OUTLINE_COLOUR) in colours


def test_line_thickness_scales_with_image_size() -> None:
    small = draw_box_prompt(np.zeros((100, 100, 3), np.uint8), (20, 20, 80, 80))
    big = draw_box_prompt(np.zeros((1000, 1000, 3), np.uint8), (200, 200, 800, 800))
    assert (big[:, 500] > 0).any(-1).sum() > 2 * (small[:, 50] > 0).any(-1).sum()


def test_box_touching_the_border_is_clipped_not_rejected() -> None:
    image = np.zeros((100, 100, 3), np.uint8)
    m = box_margin(image)
    out = draw_box_prompt(image, (-m, -m, 100 + m, 100 + m))
    assert out[0].any() and out[-1].any()


@pytest.mark.parametrize(
    ("box", "message"),
    [
        ((50, 40, 50, 120), "x2 > x1"),
        ((50, 120, 150, 40), "y2 > y1"),
        ((50, 40, 400, 120), "outside"),
        ((-20, 40, 150, 120), "outside"),
        ((50, float("inf"), 150, 120), "finite"),
        ((50, 40, 150), "4 finite"),
        (("a", 40, 150, 120), "4 numbers"),
    ],
)
def test_bad_box_raises_with_the_values(box, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        draw_box_prompt(np.zeros((200, 300, 3), np.uint8), box)


@pytest.mark.parametrize("background", [0, 255])
def test_point_is_drawn_at_the_point(background: int) -> None:
    image = np.full((200, 300, 3), background, np.uint8)
    out = draw_point_prompt(image, (120.5, 80.5))
    ys, xs = np.nonzero((out != image).any(-1))
    assert abs(xs.mean() - 120) < 1.5 and abs(ys.mean() - 80) < 1.5
    assert tuple(out[80, 120]) == PROMPT_COLOUR
    # On the image corner the point is still drawn inside the image.
    corner = draw_point_prompt(image, (300.0, 200.0))
    assert (corner != image).any()


@pytest.mark.parametrize("point", [(-1.0, 10.0), (10.0, 201.0), (float("nan"), 5.0), (1.0,)])
def test_bad_point_raises(point) -> None:
    with pytest.raises(ValueError, match="point_2d"):
        draw_point_prompt(np.zeros((200, 300, 3), np.uint8), point)


def test_bad_image_raises() -> None:
    with pytest.raises(ValueError, match="H, W, 3"):
        draw_point_prompt(np.zeros((200, 300), np.uint8), (1.0, 1.0))
    with pytest.raises(ValueError, match="uint8"):
        draw_box_prompt(np.zeros((200, 300, 3), np.float32), (1, 1, 5, 5))
