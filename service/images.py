"""Image intake for ``POST /ground`` and ``/chat`` (DESIGN section 4, limits).

Order matters for safety: byte limit -> header parse (format, width, height) -> pixel limit ->
full decode with OpenCV. The header is parsed here by hand, so a decompression bomb (a small file
that claims an enormous pixel count) is refused before any decoder allocates memory for it.
Only JPEG, PNG, WebP and BMP are accepted; EXIF orientation is ignored (pixels as stored).

These functions block: callers run them off the event loop (``anyio.to_thread``).
"""

from __future__ import annotations

import base64
import binascii
import re
import struct
import threading
from collections.abc import Callable
from typing import NamedTuple

import cv2
import numpy as np

from service.errors import ProblemError
from service.settings import Settings

SUPPORTED_FORMATS = ("jpeg", "png", "webp", "bmp")
# Recognised but refused (415): telling the client what it sent beats "undecodable".
_OTHER_SIGNATURES = {
    b"GIF87a": "gif",
    b"GIF89a": "gif",
    b"II*\x00": "tiff",
    b"MM\x00*": "tiff",
    b"\x00\x00\x01\x00": "ico",
}
_DATA_URL = re.compile(r"data:(?P<media>[\w.+-]+/[\w.+-]+)?(?P<params>(;[^;,]*)*?);base64,", re.I)
# JPEG markers without a length field: TEM, RST0-7, SOI, EOI.
_STANDALONE_MARKERS = {0x01, *range(0xD0, 0xD8), 0xD8, 0xD9}
# Start-of-frame markers carry the image size; C4 (DHT), C8 (JPG), CC (DAC) are not frames.
_SOF_MARKERS = set(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}


def _bad_image(detail: str) -> ProblemError:
    return ProblemError(400, detail=detail)


def decode_data_url(value: str) -> bytes:
    """Bytes of ``data:image/...;base64,<payload>`` (or a bare base64 string).

    Raises 415 for a non-image media type, 400 for invalid base64 or an http(s) URL (fetching
    is a separate, opt-in path).
    """
    value = value.strip()
    if value[:8].lower().startswith(("http://", "https://")):
        raise ProblemError(400, detail="image URLs are not fetched by this server; send a data URL")
    payload = value
    if value[:5].lower() == "data:":
        match = _DATA_URL.match(value)
        if match is None:
            raise _bad_image("image must be a base64 data URL: data:image/<type>;base64,<data>")
        media = (match.group("media") or "").lower()
        if media and not (media.startswith("image/") or media == "application/octet-stream"):
            raise ProblemError(415, detail=f"data URL media type {media!r} is not an image")
        payload = value[match.end() :]
    try:
        return base64.b64decode(payload, validate=True)
    except (binascii.Error, ValueError):
        raise _bad_image("image is not valid base64") from None


class ImageHeader(NamedTuple):
    format: str
    width: int
    height: int
    grey: bool  # one channel (a grey PNG, with or without alpha; a one-component JPEG)


def read_image_header(data: bytes) -> ImageHeader:
    """Format, size and channels from the file header alone, without decoding pixels.

    Raises 415 for a recognised but unsupported format, 400 for anything unrecognisable or a
    header that is cut short.
    """
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        grey = len(data) > 25 and data[25] in (0, 4)  # IHDR colour type: grey, grey + alpha
        return ImageHeader("png", *_png_size(data), grey)
    if data[:3] == b"\xff\xd8\xff":
        width, height, _, components = _jpeg_size(data)
        return ImageHeader("jpeg", width, height, components == 1)
    if data[:4] == b"RIFF" and data[8:12] == b"WEBP":
        return ImageHeader("webp", *_webp_size(data), False)
    if data[:2] == b"BM":
        return ImageHeader("bmp", *_bmp_size(data), False)
    for signature, name in _OTHER_SIGNATURES.items():
        if data.startswith(signature):
            raise ProblemError(
                415, detail=f"{name} images are not supported; send JPEG, PNG, WebP or BMP"
            )
    raise _bad_image("image bytes are not a JPEG, PNG, WebP or BMP file")


def _png_size(data: bytes) -> tuple[int, int]:
    # signature (8) | length (4) | "IHDR" | width (4, big-endian) | height (4)
    if len(data) < 24 or data[12:16] != b"IHDR":
        raise _bad_image("PNG header is truncated or has no IHDR chunk")
    width, height = struct.unpack(">II", data[16:24])
    return width, height


def _jpeg_size(data: bytes) -> tuple[int, int, int, int]:
    """(width, height, offset of the first SOS segment, colour components), walking the
    marker segments."""
    pos, size = 2, None
    while pos + 4 <= len(data):
        if data[pos] != 0xFF:
            raise _bad_image("JPEG marker structure is corrupt")
        marker = data[pos + 1]
        if marker == 0xFF:  # fill byte before a marker
            pos += 1
            continue
        if marker in _STANDALONE_MARKERS:
            pos += 2
            continue
        (length,) = struct.unpack(">H", data[pos + 2 : pos + 4])
        if length < 2:
            raise _bad_image("JPEG segment length is corrupt")
        if marker in _SOF_MARKERS and size is None:
            if pos + 10 > len(data):
                break
            height, width = struct.unpack(">HH", data[pos + 5 : pos + 9])  # after precision
            size = (width, height, data[pos + 9])
        if marker == 0xDA:  # start of scan: entropy-coded data follows
            if size is None:
                raise _bad_image("JPEG has no frame header before its scan")
            return size[0], size[1], pos, size[2]
        pos += 2 + length
    raise _bad_image("JPEG is truncated before its image data")


def _webp_size(data: bytes) -> tuple[int, int]:
    chunk = data[12:16]
    if chunk == b"VP8 " and len(data) >= 30:
        if data[23:26] != b"\x9d\x01\x2a":
            raise _bad_image("WebP (VP8) frame header is corrupt")
        width, height = struct.unpack("<HH", data[26:30])
        return width & 0x3FFF, height & 0x3FFF
    if chunk == b"VP8L" and len(data) >= 25:
        if data[20] != 0x2F:
            raise _bad_image("WebP (VP8L) signature is corrupt")
        (bits,) = struct.unpack("<I", data[21:25])
        return (bits & 0x3FFF) + 1, ((bits >> 14) & 0x3FFF) + 1
    if chunk == b"VP8X" and len(data) >= 30:
        width = int.from_bytes(data[24:27], "little") + 1
        height = int.from_bytes(data[27:30], "little") + 1
        return width, height
    raise _bad_image("WebP header is truncated or of an unknown kind")


def _bmp_size(data: bytes) -> tuple[int, int]:
    if len(data) < 26:
        raise _bad_image("BMP header is truncated")
    (dib_size,) = struct.unpack("<I", data[14:18])
    if dib_size == 12:  # BITMAPCOREHEADER: 16-bit unsigned sizes
        width, height = struct.unpack("<HH", data[18:22])
    else:  # BITMAPINFOHEADER and later: signed; a negative height means top-down rows
        width, height = struct.unpack("<ii", data[18:26])
    return abs(width), abs(height)


def check_image_limits(data: bytes, settings: Settings) -> ImageHeader:
    """Byte limit, header, pixel limit: everything that can be decided before decoding."""
    if len(data) > settings.max_image_bytes:
        raise ProblemError(
            413, detail=f"image is {len(data)} bytes, over the limit of {settings.max_image_bytes}"
        )
    if not data:
        raise _bad_image("image is empty")
    header = read_image_header(data)
    width, height = header.width, header.height
    if width == 0 or height == 0:
        raise _bad_image(f"image header gives an empty image ({width}x{height})")
    if width * height > settings.max_image_pixels:
        raise ProblemError(
            413,
            detail=f"image is {width}x{height} = {width * height} pixels, "
            f"over the limit of {settings.max_image_pixels}",
        )
    if header.format == "jpeg":
        _check_jpeg_complete(data)
    return header


def _check_jpeg_complete(data: bytes) -> None:
    # libjpeg pads a truncated scan with grey and only warns; entropy-coded data can never hold
    # FF D9 (0xFF is always stuffed), so a complete file has its EOI after the first scan.
    scan = _jpeg_size(data)[2]
    if data.rfind(b"\xff\xd9") < scan:
        raise _bad_image("JPEG is truncated (no end-of-image marker)")


def decode_image(data: bytes, settings: Settings) -> np.ndarray:
    """Checked, decoded image: (H, W, 3) uint8 RGB. Grayscale is expanded, alpha dropped."""
    return _decode(data, check_image_limits(data, settings))


def decode_leased(
    data: bytes, settings: Settings, budget: PixelBudget | None
) -> tuple[np.ndarray, PixelLease | None]:
    """``decode_image`` whose pixels are leased from ``budget`` after the header check and
    before the decode (503 when over); the lease is the caller's to release."""
    header = check_image_limits(data, settings)
    lease = budget.lease(header.width * header.height) if budget is not None else None
    try:
        return _decode(data, header), lease
    except BaseException:
        if lease is not None:
            lease.release()
        raise


def _decode(data: bytes, header: ImageHeader) -> np.ndarray:
    buffer = np.frombuffer(data, dtype=np.uint8)  # (N,)
    # A grey image is decoded grey and then expanded: OpenCV's own expansion of one
    # (IMREAD_COLOR) holds ~1.7x the decoded RGB bytes at its peak, past what the budget leased.
    grey, width, height = header.grey, header.width, header.height
    flags = (cv2.IMREAD_GRAYSCALE if grey else cv2.IMREAD_COLOR) | cv2.IMREAD_IGNORE_ORIENTATION
    try:
        decoded = cv2.imdecode(buffer, flags)
    except cv2.error:
        decoded = None
    if decoded is None or decoded.shape[2:] != (() if grey else (3,)):
        raise _bad_image("image could not be decoded (corrupt or truncated file)")
    if decoded.shape[:2] != (height, width):
        raise _bad_image(
            f"decoded size {decoded.shape[1]}x{decoded.shape[0]} disagrees with the header "
            f"({width}x{height})"
        )
    if grey:
        return cv2.cvtColor(decoded, cv2.COLOR_GRAY2RGB)  # (H, W, 3) RGB
    # in place: a second full-size copy would hold twice the pixels the budget leased
    return cv2.cvtColor(decoded, cv2.COLOR_BGR2RGB, dst=decoded)  # (H, W, 3) RGB


class PixelBudget:
    """Decoded pixels held server-wide: /ground requests in flight and chat session images.

    ``lease(n)`` reserves ``n`` pixels before a decode, or refuses with 503 + Retry-After when
    the total would pass ``limit``: memory stays bounded by the budget, not by the number of
    clients. Thread-safe (leases are taken in the thread pool and released on the event loop).
    """

    def __init__(self, limit: int, on_change: Callable[[int], None] | None = None) -> None:
        self.limit = limit
        self.used = 0
        self._lock = threading.Lock()
        self._on_change = on_change

    def lease(self, pixels: int) -> PixelLease:
        with self._lock:
            if self.used + pixels > self.limit:
                raise ProblemError(
                    503,
                    detail=f"the server holds too many decoded images ({self.used} of "
                    f"{self.limit} pixels); retry shortly",
                    headers={"Retry-After": "1"},
                )
            self.used += pixels
            used = self.used
        if self._on_change is not None:
            self._on_change(used)
        return PixelLease(self, pixels)

    def _give_back(self, pixels: int) -> None:
        with self._lock:
            self.used -= pixels
            used = self.used
        if self._on_change is not None:
            self._on_change(used)


class PixelLease:
    """Pixels held from a ``PixelBudget`` until ``release()`` (idempotent; also on exit)."""

    def __init__(self, budget: PixelBudget, pixels: int) -> None:
        self.budget = budget
        self.pixels = pixels
        self._held = True

    def release(self) -> None:
        if self._held:
            self._held = False
            self.budget._give_back(self.pixels)

    def __enter__(self) -> PixelLease:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()
