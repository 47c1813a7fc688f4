"""Images and ``/ground`` bodies the audit's hostile, WebSocket and bomb cases share
(``bench/audit.py``): plain PNG and JPEG files, crafted PNG headers (truncated data, bombs), data
URLs."""

from __future__ import annotations

import base64
import struct
import zlib
from typing import Any

import cv2
import numpy as np

# ---- hostile cases: images -------------------------------------------------------------------


def png(width: int, height: int) -> bytes:
    return cv2.imencode(".png", np.full((height, width, 3), 120, np.uint8))[1].tobytes()


def jpeg(width: int, height: int) -> bytes:
    rng = np.random.default_rng(0)
    image = rng.integers(0, 255, (height, width, 3), dtype=np.uint8)
    return cv2.imencode(".jpg", image)[1].tobytes()


def crafted_png(width: int, height: int, rows: int | None = None) -> bytes:
    """A grey PNG whose header says ``width x height``; ``rows`` rows of data (all: a bomb)."""

    def chunk(kind: bytes, payload: bytes) -> bytes:
        crc = zlib.crc32(kind + payload) & 0xFFFFFFFF
        return struct.pack(">I", len(payload)) + kind + payload + struct.pack(">I", crc)

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    raw = (b"\x00" + b"\x00" * width) * (height if rows is None else rows)
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", ihdr)
        + chunk(b"IDAT", zlib.compress(raw, 9))
        + chunk(b"IEND", b"")
    )


def url_of(data: bytes, media: str = "image/png") -> str:
    return f"data:{media};base64,{base64.b64encode(data).decode()}"


SMALL = url_of(png(64, 48))


def ground(image: str = SMALL, **changes: Any) -> dict[str, Any]:
    body: dict[str, Any] = {"image": image, "prompt": {"text": "the car"}}
    body.update(changes)
    return body
