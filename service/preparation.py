"""Preparing a request for the model (DESIGN sections 4 and 6): blocking work, run in the
event loop's thread pool or in a process of the preprocessing pool (``service/preprocess.py``).

    image bytes -> decode (pixel lease) -> camera for the image -> prompt inside the image
    -> Grounder.prepare (detector, visual prompt, letterbox, tokenize; as much of the
    conversation as the context takes)

``GroundingService`` (``service/grounding.py``) calls ``prepare_request`` here, and so does a
pool process (``service/preprocess.py``): one copy, and the pool never imports the service that
submits to it (no import circle).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from service.errors import ProblemError
from service.images import PixelBudget, PixelLease
from service.images import decode_leased as _decode_leased
from service.protocol import Camera, CameraOut, GroundParams, Prompt
from service.request_geometry import check_prompt_geometry, resolve_camera
from service.settings import Settings

if TYPE_CHECKING:
    from model.network.inputs import PreparedInput
    from model.pipeline.prediction import Box3DPrediction
    from model.pipeline.processor import GroundingInput

Prepare = Callable[["GroundingInput"], "PreparedInput"]
History = tuple[tuple[str, str], ...]  # earlier (user, assistant) turns, oldest first


@dataclass
class SessionImage:
    """A decoded image with its intrinsics, and the pixel lease it holds while kept."""

    pixels: np.ndarray  # (H, W, 3) uint8 RGB
    K: np.ndarray  # (3, 3) float64
    camera: CameraOut
    camera_in: Camera | None  # as the client sent it
    lease: PixelLease | None = None

    @property
    def width(self) -> int:
        return int(self.pixels.shape[1])

    @property
    def height(self) -> int:
        return int(self.pixels.shape[0])

    def release(self) -> None:
        if self.lease is not None:
            self.lease.release()


@dataclass
class Prepared:
    """A request ready for the model, with what its response needs."""

    prepared: PreparedInput
    K: np.ndarray  # (3, 3) intrinsics of the uploaded image
    camera: CameraOut
    width: int
    height: int
    decode_s: float
    preprocess_s: float  # decode + checks + Grounder.prepare
    lease: PixelLease | None = field(default=None, compare=False)


@dataclass(frozen=True)
class Result:
    """What the model produced for one request."""

    answer: str | None  # VQA only
    predictions: list[Box3DPrediction]
    queue_s: float
    model_s: float
    batch_size: int


def grounding_input(
    image: SessionImage, prompt: Prompt, task: str, history: History = ()
) -> GroundingInput:
    from model.pipeline.processor import GroundingInput

    return GroundingInput(
        image=image.pixels,
        K=image.K,
        text=prompt.text,
        box_2d=prompt.box_2d,
        point_2d=prompt.point_2d,
        task=task,  # type: ignore[arg-type]
        history=history,
        ground_plane=image.camera.ground_plane,
    )


def model_prepare(
    prepare: Prepare, image: SessionImage, prompt: Prompt, task: str, history: History = ()
) -> PreparedInput:
    """``Grounder.prepare`` with as many of the latest ``history`` turns as the context takes
    (the oldest go first); its ValueErrors are written for the client (400)."""
    turns = history
    while True:
        try:
            return prepare(grounding_input(image, prompt, task, turns))
        except ValueError as exc:
            if turns:  # most likely the context: drop the oldest turn, try again
                turns = turns[1:]
                continue
            raise ProblemError(400, detail=str(exc)) from None


def decode_session_image(
    data: bytes | np.ndarray,
    camera: Camera | None,
    settings: Settings,
    budget: PixelBudget | None,
) -> SessionImage:
    """Decode bytes (leasing the pixels) or take decoded pixels; resolve the camera for them."""
    lease = None
    if isinstance(data, np.ndarray):
        pixels = data
    else:
        pixels, lease = _decode_leased(data, settings, budget)  # (H, W, 3) RGB
    try:
        height, width = pixels.shape[:2]
        K, resolved = resolve_camera(camera, width, height)
    except BaseException:
        if lease is not None:
            lease.release()
        raise
    return SessionImage(pixels, K, resolved, camera, lease)


def prepare_request(
    params: GroundParams,
    image: bytes | SessionImage,
    settings: Settings,
    budget: PixelBudget | None,
    *,
    prepare: Prepare,
    history: History = (),
) -> Prepared:
    """Decode (unless given a decoded image), resolve the camera, check the prompt, prepare
    (with the conversation's earlier turns, as many as fit)."""
    started = time.perf_counter()
    if isinstance(image, SessionImage):
        decoded, owned = image, False
        if params.camera is not None:
            decoded = decode_session_image(image.pixels, params.camera, settings, None)
    else:
        decoded, owned = decode_session_image(image, params.camera, settings, budget), True
    decode_s = time.perf_counter() - started
    try:
        check_prompt_geometry(params.prompt, decoded.width, decoded.height)
        prepared = model_prepare(prepare, decoded, params.prompt, params.task, history)
    except BaseException:
        if owned:
            decoded.release()
        raise
    return Prepared(
        prepared=prepared,
        K=decoded.K,
        camera=decoded.camera,
        width=decoded.width,
        height=decoded.height,
        decode_s=decode_s,
        preprocess_s=time.perf_counter() - started,
        lease=decoded.lease if owned else None,
    )
