"""The /chat frame models (service/chat_protocol.py) that the server and the SDK share.

The live tests (test_chat.py, tests/clients/test_sdk.py) speak through them end to end; these
pin what each side relies on: a client's frame reaches the server as given (the server is the one
that refuses a bad value) and a server frame carries only its kind's fields.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from typing import Any

import pytest
from pydantic import ValidationError

from service.chat_protocol import (
    CLIENT_FRAMES,
    ChatMessage,
    ClientFrame,
    DetectionFrame,
    DoneFrame,
    DoneTiming,
    ErrorFrame,
    GroundFrame,
    Ping,
    PongFrame,
    RequestCancel,
    SessionUpdate,
    Usage,
)
from service.protocol import Box3D, Detection, Rotation, Size3D

CAMERA = {"fx": 721.5, "fy": 721.5, "cx": 609.6, "cy": 172.9}


def _detection(**extra: Any) -> Detection:
    eye = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
    return Detection(
        label="car",
        center_2d=(600.0, 180.0),
        depth=12.5,
        box_3d=Box3D(
            center=(1.0, 1.5, 12.5),
            size=Size3D(length=4.0, width=1.7, height=1.5),
            rotation=Rotation(matrix=eye, quaternion_wxyz=(1.0, 0.0, 0.0, 0.0)),
        ),
        bbox_2d=(550.0, 160.0, 650.0, 200.0),
        **extra,
    )


@pytest.mark.parametrize(
    ("kind", "fields"),
    [
        (SessionUpdate, {"image": "data:image/png;base64,AAAA", "camera": CAMERA}),
        (SessionUpdate, {"camera": {"fov_deg": 70}}),
        (ChatMessage, {"text": "how far is the car?", "box_2d": [1.0, 2.0, 30.0, 40.0]}),
        (ChatMessage, {"text": "this one", "point_2d": [3.0, 4.0], "include": ["corners_2d"]}),
        (GroundFrame, {"prompt": {"text": "the car"}, "include": ["corners_2d", "corners_3d"]}),
        (RequestCancel, {}),
        (Ping, {}),
    ],
)
def test_a_client_frame_reaches_the_server_as_given(
    kind: type[ClientFrame], fields: dict[str, Any]
) -> None:
    sent = json.loads(json.dumps(kind.unchecked(**fields, request_id="q-1").wire()))
    assert sent == {"type": sent["type"], **fields, "request_id": "q-1"}  # nothing added
    parsed = CLIENT_FRAMES[sent["type"]].model_validate(sent)
    assert type(parsed) is kind and parsed.request_id == "q-1"
    for name, value in fields.items():
        dumped = parsed.model_dump(mode="json", exclude_none=True)[name]
        assert dumped == value


@pytest.mark.parametrize(
    ("kind", "fields"),
    [
        (SessionUpdate, {"camera": {"fx": -1, "fy": 1, "cx": 1, "cy": 1}}),
        (SessionUpdate, {"camera": {"fov_deg": 60, "bogus": 1}}),
        (ChatMessage, {"text": "x", "box_2d": [30.0, 2.0, 1.0, 40.0]}),
        (GroundFrame, {"prompt": {"text": "x", "point_2d": [1.0]}}),
    ],
)
def test_a_bad_client_frame_is_refused_by_the_server_not_the_client(
    kind: type[ClientFrame], fields: dict[str, Any]
) -> None:
    sent = json.loads(json.dumps(kind.unchecked(**fields, request_id="q-2").wire()))
    assert {name: sent[name] for name in fields} == fields  # the client sent it unchanged
    with pytest.raises(ValidationError):
        CLIENT_FRAMES[sent["type"]].model_validate(sent)


def test_a_done_frame_carries_only_its_kind_of_extras() -> None:
    chat = json.loads(
        DoneFrame(
            request_id="c", status="completed", answer="12 m", usage=Usage(tokens=5, ttft_ms=None)
        ).wire_text()
    )
    assert chat == {
        "type": "response.done",
        "request_id": "c",
        "status": "completed",
        "answer": "12 m",
        "usage": {"tokens": 5, "ttft_ms": None},
    }
    ground = json.loads(
        DoneFrame(
            request_id="g",
            status="completed",
            answer=None,
            batch_size=3,
            timing_ms=DoneTiming(queue=1.5, model=20.25, total=30.0),
        ).wire_text()
    )
    assert set(ground) == {"type", "request_id", "status", "answer", "batch_size", "timing_ms"}
    assert ground["answer"] is None and ground["timing_ms"]["model"] == 20.25
    cancelled = json.loads(DoneFrame(request_id="g", status="cancelled", answer=None).wire_text())
    assert cancelled == {
        "type": "response.done",
        "request_id": "g",
        "status": "cancelled",
        "answer": None,
    }


def test_server_frames_are_compact_json_and_refuse_nan() -> None:
    assert PongFrame(request_id=None).wire_text() == '{"type":"pong","request_id":null}'
    body = {"type": "about:blank", "title": "Bad Request", "status": 400, "detail": "x"}
    error = json.loads(ErrorFrame(request_id="e", error=body).wire_text())
    assert error == {"type": "error", "request_id": "e", "error": body}
    timing = DoneTiming(queue=math.nan, model=1.0, total=1.0)
    with pytest.raises(ValueError, match="JSON compliant"):
        DoneFrame(request_id="n", status="completed", answer=None, timing_ms=timing).wire_text()
    with pytest.raises(ValidationError):
        DoneFrame(request_id="n", status="finished", answer=None)  # type: ignore[arg-type]


def test_a_detection_frame_holds_the_ground_detection() -> None:
    plain = _detection()
    frame = json.loads(DetectionFrame(request_id="d", detection=plain).wire_text())
    assert frame["detection"] == plain.model_dump(mode="json")
    assert "corners_3d" not in frame["detection"]  # not asked for: left out, as in /ground
    corners = [(0.0, 0.0, 10.0)] * 8
    with_corners = _detection(corners_3d=corners)
    frame = json.loads(DetectionFrame(request_id="d", detection=with_corners).wire_text())
    assert frame["detection"]["corners_3d"] == [list(c) for c in corners]


def test_the_routes_import_without_torch_or_the_model() -> None:
    # torch loads with the model, in the lifespan: a route's import must not pay for it
    code = (
        "import sys\n"
        "import service.main, service.routes.chat, service.routes.ground, service.routes.openai\n"
        "print(sorted(m for m in sys.modules if m == 'torch' or m.split('.')[0] == 'model'))\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120
    )
    assert result.stdout.strip() == "[]", result.stdout
