"""Input normalisation for the clients: whatever a user holds → encoded bytes + size.

The service takes the image as uploaded (DESIGN §4): intrinsics refer to its pixels, so the
clients never resize. Accepted inputs:

- a path (``str`` or ``os.PathLike``) to an image file, sent as it is on disk;
- encoded bytes (PNG, JPEG, WebP, BMP, TIFF), sent as they are;
- a numpy array ``(H, W, 3)`` or ``(H, W)`` of ``uint8``; a colour array needs
  ``color_order="rgb"`` or ``"bgr"`` stated, because guessing swaps red and blue silently;
- a ``PIL.Image.Image`` when Pillow is installed.

Arrays and PIL images are encoded losslessly as PNG.
"""

from __future__ import annotations

import base64
import os
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any, Literal

import numpy as np

ColorOrder = Literal["rgb", "bgr"]

# Magic numbers of the formats OpenCV decodes on both ends; anything else is refused early.
_SIGNATURES: tuple[tuple[bytes, str], ...] = (
    (b"\x89PNG\r\n\x1a\n", "image/png"),
    (b"\xff\xd8\xff", "image/jpeg"),
    (b"BM", "image/bmp"),
    (b"II*\x00", "image/tiff"),
    (b"MM\x00*", "image/tiff"),
)


@dataclass(frozen=True)
class EncodedImage:
    """An image ready to upload: its encoded bytes and media type; its size on demand.

    Encoded bytes are sent as they are, without a client-side decode: the server is the one
    judge of what it can decode (a 400 problem otherwise), and a large upload is not decoded
    twice. ``width`` / ``height`` decode the image the first time they are asked for.
    """

    data: bytes
    media_type: str
    known_size: tuple[int, int] | None = None  # (width, height) when the pixels were in hand

    @cached_property
    def size(self) -> tuple[int, int]:
        """``(width, height)`` in pixels; ``ValueError`` if the bytes do not decode."""
        if self.known_size is not None:
            return self.known_size
        height, width = _decode(self.data).shape[:2]
        return int(width), int(height)

    @property
    def width(self) -> int:
        return self.size[0]

    @property
    def height(self) -> int:
        return self.size[1]

    @property
    def filename(self) -> str:
        """A file name for the multipart part, e.g. ``image.png``."""
        return "image." + self.media_type.split("/")[1]

    def data_url(self) -> str:
        """The image as a ``data:`` URL, as the JSON body and the chat frames carry it."""
        return f"data:{self.media_type};base64," + base64.b64encode(self.data).decode("ascii")


def sniff_media_type(data: bytes) -> str:
    """The media type of encoded image bytes from their magic number; ``ValueError`` if unknown."""
    for signature, media_type in _SIGNATURES:
        if data.startswith(signature):
            return media_type
    if data[:4] == b"RIFF" and data[8:12] == b"WEBP":
        return "image/webp"
    raise ValueError(f"not a PNG/JPEG/WebP/BMP/TIFF image (first bytes {data[:12]!r})")


def _is_pil_image(image: object) -> bool:
    try:
        from PIL import Image
    except ImportError:  # Pillow is optional
        return False
    return isinstance(image, Image.Image)


def _check_array(image: np.ndarray) -> np.ndarray:
    if image.dtype != np.uint8:
        raise ValueError(f"image array must be uint8, got dtype {image.dtype}")
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[..., 0]
    if not (image.ndim == 2 or (image.ndim == 3 and image.shape[2] == 3)):
        raise ValueError(f"image array must have shape (H, W, 3) or (H, W), got {image.shape}")
    if image.shape[0] < 1 or image.shape[1] < 1:
        raise ValueError(f"image array is empty, got shape {image.shape}")
    return image


def _check_color_order(color_order: str | None) -> ColorOrder:
    if color_order not in ("rgb", "bgr"):
        raise ValueError(
            f'a colour numpy array needs color_order="rgb" or "bgr" stated, got {color_order!r}'
        )
    return color_order  # type: ignore[return-value]


def opencv() -> Any:
    """OpenCV: only pixel work (decoding files, encoding arrays, drawing) needs it, so the SDK
    itself (``pip install 'llmi3d[client]'``) runs without it."""
    try:
        import cv2
    except ModuleNotFoundError as exc:
        raise ImportError(
            "decoding, encoding or drawing pixels needs OpenCV: pip install opencv-python-headless"
        ) from exc
    return cv2


def _decode(data: bytes) -> np.ndarray:
    """Decode encoded bytes to an ``(H, W, 3)`` uint8 BGR array (OpenCV's order)."""
    cv2 = opencv()
    array = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
    if array is None:
        raise ValueError("could not decode the image bytes")
    return array


def encode_image(image: Any, color_order: ColorOrder | None = None) -> EncodedImage:
    """Normalise a path, bytes, numpy array or PIL image to an :class:`EncodedImage`."""
    if isinstance(image, (bytes, bytearray, memoryview)):
        data = bytes(image)
        return EncodedImage(data, sniff_media_type(data))
    if isinstance(image, (str, os.PathLike)):
        path = Path(image)
        if not path.is_file():
            raise ValueError(f"image file not found: {str(path)!r}")
        return encode_image(path.read_bytes())
    if isinstance(image, np.ndarray):
        rgb = to_rgb_array(image, color_order)
        cv2 = opencv()
        ok, buffer = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        assert ok, "PNG encoding of a checked uint8 array cannot fail"
        return EncodedImage(buffer.tobytes(), "image/png", (rgb.shape[1], rgb.shape[0]))
    if _is_pil_image(image):
        return encode_image(to_rgb_array(image), "rgb")
    raise ValueError(
        f"image must be a path, bytes, a numpy array or a PIL image, got {type(image).__name__}"
    )


def to_rgb_array(image: Any, color_order: ColorOrder | None = None) -> np.ndarray:
    """Any accepted input as an ``(H, W, 3)`` uint8 RGB array (a copy), for drawing."""
    cv2 = opencv()
    if isinstance(image, np.ndarray):
        array = _check_array(image)
        if array.ndim == 2:
            return np.repeat(array[..., None], 3, axis=2)
        order = _check_color_order(color_order)
        return np.ascontiguousarray(array[..., ::-1] if order == "bgr" else array.copy())
    if _is_pil_image(image):
        return np.asarray(image.convert("RGB"), dtype=np.uint8).copy()
    if isinstance(image, (str, os.PathLike)):
        path = Path(image)
        if not path.is_file():
            raise ValueError(f"image file not found: {str(path)!r}")
        return to_rgb_array(path.read_bytes())
    if isinstance(image, (bytes, bytearray, memoryview)):
        return cv2.cvtColor(_decode(bytes(image)), cv2.COLOR_BGR2RGB)
    raise ValueError(
        f"image must be a path, bytes, a numpy array or a PIL image, got {type(image).__name__}"
    )


def save_rgb(path: str | os.PathLike[str], rgb: np.ndarray) -> None:
    """Write an ``(H, W, 3)`` uint8 RGB array to an image file (format from the suffix)."""
    cv2 = opencv()
    rgb = _check_array(rgb)
    if rgb.ndim != 3:
        raise ValueError(f"save_rgb needs an (H, W, 3) array, got shape {rgb.shape}")
    if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
        raise ValueError(f"could not write an image to {str(path)!r} (unknown suffix?)")
