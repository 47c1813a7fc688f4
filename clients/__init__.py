"""Clients of the LLMI3D service (DESIGN §1): the Python SDK, the chat session, drawing.

    from clients import GroundingClient, ChatSession, draw

See `clients.sdk` (HTTP, sync + async), `clients.chat` (WebSocket VQA), `clients.results`
(typed results and helpers; their numpy geometry in `clients.box_geometry`), `clients.drawing`
(overlays), `clients.errors` (typed errors).
"""

from clients.chat import ChatSession, DetectionEvent, Done, TextDelta
from clients.drawing import draw
from clients.errors import (
    BadRequest,
    ConnectionFailed,
    LLMI3DError,
    Overloaded,
    PayloadTooLarge,
    ProblemError,
    RequestTimeout,
    ServerError,
    Timeout,
    Unauthorized,
    UnsupportedMediaType,
    ValidationFailed,
)
from clients.results import GroundingResult
from clients.sdk import AsyncGroundingClient, GroundingClient
from service.protocol import Box3D, CameraOut, Detection, GroundResponse, Problem

__all__ = [
    "AsyncGroundingClient",
    "BadRequest",
    "Box3D",
    "CameraOut",
    "ChatSession",
    "ConnectionFailed",
    "Detection",
    "DetectionEvent",
    "Done",
    "GroundResponse",
    "GroundingClient",
    "GroundingResult",
    "LLMI3DError",
    "Overloaded",
    "PayloadTooLarge",
    "Problem",
    "ProblemError",
    "RequestTimeout",
    "ServerError",
    "TextDelta",
    "Timeout",
    "Unauthorized",
    "UnsupportedMediaType",
    "ValidationFailed",
    "draw",
]
