"""A caption's explanation in the /ground response: how the first detection was chosen, or
why there is none (service/grounding.py, service/protocol.py `Resolution`)."""

from __future__ import annotations

import base64

import cv2
import pytest
from servicekit import asgi_client, tiny_settings

from model.pipeline.grounder import Grounder
from service.main import create_app
from tests.model.pipeline.test_referring_pipeline import DETECTIONS, LEFT, FixedDetector
from tests.model.test_inference import image

pytestmark = pytest.mark.anyio


@pytest.fixture(scope="module")
def grounder() -> Grounder:
    g = Grounder.from_pretrained("tiny")
    g.detector = FixedDetector(DETECTIONS)  # type: ignore[assignment]
    return g


def _png_url() -> str:
    ok, png = cv2.imencode(".png", image(480, 640, 1))
    assert ok
    return "data:image/png;base64," + base64.b64encode(png.tobytes()).decode()


async def test_the_response_says_how_it_was_chosen(grounder: Grounder) -> None:
    camera = {"fx": 500.0, "fy": 510.0, "cx": 323.0, "cy": 238.0}
    async with asgi_client(create_app(tiny_settings(), grounder=grounder)) as client:
        chosen = await client.post(
            "/ground",
            json={"image": _png_url(), "camera": camera, "prompt": {"text": "the leftmost car"}},
        )
        missing = await client.post(
            "/ground", json={"image": _png_url(), "camera": camera, "prompt": {"text": "the dog"}}
        )
        boxed = await client.post(
            "/ground",
            json={
                "image": _png_url(),
                "camera": camera,
                "prompt": {"text": "car", "box_2d": list(LEFT)},
            },
        )
    assert chosen.status_code == missing.status_code == boxed.status_code == 200, chosen.text
    body = chosen.json()
    assert body["resolution"] == {
        "category": "car",
        "relation": "leftmost",
        "n_candidates": 3,
        "box_2d": list(LEFT),  # the 2D box its 3D box was fitted to
    }
    assert len(body["detections"]) == 3
    first = body["detections"][0]["bbox_2d"]
    assert abs((first[0] + first[2]) / 2 - (LEFT[0] + LEFT[2]) / 2) < 20  # the leftmost first
    body = missing.json()
    assert body["detections"] == []
    assert body["resolution"]["reason"] == "no dog was found"
    assert "resolution" not in boxed.json()  # box prompts: the response as before


async def test_a_caption_that_names_no_object_is_answered_with_why(grounder: Grounder) -> None:
    """A caption with no category, relation or colour ("r0", "friendship") is a 200 with no
    detection and the reason, not a 500 (its resolution has no category)."""
    camera = {"fx": 500.0, "fy": 510.0, "cx": 323.0, "cy": 238.0}
    async with asgi_client(create_app(tiny_settings(), grounder=grounder)) as client:
        for text in ("r0", "friendship"):
            r = await client.post(
                "/ground", json={"image": _png_url(), "camera": camera, "prompt": {"text": text}}
            )
            assert r.status_code == 200, r.text
            body = r.json()
            assert body["detections"] == [] and body["resolution"]["category"] is None
            assert "names no object" in body["resolution"]["reason"]
