"""Python SDK for the LLMI3D service (DESIGN §4): sync and async clients on httpx.

    from clients import GroundingClient

    with GroundingClient("http://127.0.0.1:8000", api_key="...") as client:
        result = client.ground("000007.png", camera={"fx": 721.5, "fy": 721.5,
                               "cx": 609.6, "cy": 172.9}, text="the car")
        for det in result.detections:
            print(det.label, det.depth, det.box_3d.center)
        overlay = result.draw("000007.png")  # (H, W, 3) RGB

Behaviour:

- The image is sent as ``multipart/form-data`` (an ``image`` file part and a ``request`` JSON
  part) by default, or inline as a data URL in a JSON body with ``encoding="json"``.
- Retries: on 429 and 503 and on connection failures (refused, reset, dropped before a
  response), up to ``max_retries`` times. The wait is the server's ``Retry-After`` (seconds or
  an HTTP date) when sent, else exponential backoff with jitter:
  ``min(backoff_max, backoff · 2^attempt) · U(0.5, 1)``. A ``Retry-After`` longer than
  ``max_retry_wait`` is not slept through: the `Overloaded` error is raised at once. No other
  4xx is retried, nor a read timeout (the server was busy with it; it has its own deadline).
- ``api_key`` is sent as ``Authorization: Bearer <key>``.
- Errors are typed (`clients.errors`): a `ProblemError` subclass per status carrying the
  problem+json document and the ``request_id``; `ConnectionFailed` / `RequestTimeout` when
  there is no response.
"""

from __future__ import annotations

import asyncio
import json
import logging
import random
import time
import uuid
from collections.abc import Awaitable, Callable, Sequence
from typing import Any, Literal

import httpx
import numpy as np
import pydantic

from clients.errors import (
    ConnectionFailed,
    LLMI3DError,
    RequestTimeout,
    error_from_response,
    parse_retry_after,
)
from clients.images import ColorOrder, EncodedImage, encode_image
from clients.results import GroundingResult
from service.protocol import Camera, GroundResponse

logger = logging.getLogger(__name__)

__version__ = "0.1.0"
REQUEST_ID_HEADER = "X-Request-ID"  # the server echoes a plain client-chosen id
RETRY_STATUSES = frozenset({429, 503})
# Transport failures where the request cannot have produced an answer the client saw; the
# grounding call has no side effects, so sending it again is safe.
RETRY_EXCEPTIONS: tuple[type[Exception], ...] = (
    httpx.ConnectError,
    httpx.ConnectTimeout,
    httpx.RemoteProtocolError,
    httpx.ReadError,
    httpx.WriteError,
)
Encoding = Literal["multipart", "json"]
CameraLike = Camera | dict[str, Any] | Sequence[Sequence[float]] | np.ndarray | None


def camera_payload(camera: CameraLike) -> dict[str, Any] | None:
    """The request's ``camera`` object from a `Camera`, a dict (``{"fx", "fy", "cx", "cy"}``,
    ``{"K"}`` or ``{"fov_deg"}``) or a 3×3 ``K``; ``None`` lets the server default to 60° FOV."""
    if camera is None:
        return None
    if isinstance(camera, Camera):
        return camera.model_dump(mode="json", exclude_none=True)
    if isinstance(camera, dict):
        return dict(camera)
    K = np.asarray(camera, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"camera must be a Camera, a dict or a (3, 3) K, got shape {K.shape}")
    return {"K": K.tolist()}


def _pair_or_quad(name: str, value: Sequence[float] | None, n: int) -> list[float] | None:
    if value is None:
        return None
    values = [float(x) for x in value]
    if len(values) != n:
        raise ValueError(f"{name} must have {n} numbers, got {value!r}")
    return values


def build_request(
    image: Any,
    camera: CameraLike = None,
    text: str = "",
    box: Sequence[float] | None = None,
    point: Sequence[float] | None = None,
    task: Literal["ground", "vqa"] = "ground",
    include: Sequence[str] | None = None,
    color_order: ColorOrder | None = None,
) -> tuple[dict[str, Any], EncodedImage]:
    """The ``/ground`` body (without its image) and the encoded image."""
    if task not in ("ground", "vqa"):
        raise ValueError(f'task must be "ground" or "vqa", got {task!r}')
    if not isinstance(text, str):
        raise ValueError(f"text must be a string, got {type(text).__name__}")
    encoded = encode_image(image, color_order)
    prompt: dict[str, Any] = {"text": text}
    if (box_2d := _pair_or_quad("box", box, 4)) is not None:
        prompt["box_2d"] = box_2d
    if (point_2d := _pair_or_quad("point", point, 2)) is not None:
        prompt["point_2d"] = point_2d
    body: dict[str, Any] = {"prompt": prompt, "task": task}
    if (camera_body := camera_payload(camera)) is not None:
        body["camera"] = camera_body
    if include is not None:
        body["include"] = list(include)
    return body, encoded


class _ClientBase:
    """What the sync and async clients share: configuration, request shape, retry policy."""

    def __init__(
        self,
        base_url: str,
        api_key: str | None = None,
        timeout: float | httpx.Timeout = 30.0,
        max_retries: int = 3,
        backoff: float = 0.5,
        backoff_max: float = 20.0,
        max_retry_wait: float = 60.0,
        jitter: Callable[[], float] = random.random,
    ) -> None:
        if not base_url.startswith(("http://", "https://")):
            raise ValueError(f"base_url must start with http:// or https://, got {base_url!r}")
        if max_retries < 0:
            raise ValueError(f"max_retries must be >= 0, got {max_retries}")
        if backoff < 0 or backoff_max < 0 or max_retry_wait < 0:
            raise ValueError(
                f"backoff, backoff_max, max_retry_wait must be >= 0, "
                f"got {backoff}, {backoff_max}, {max_retry_wait}"
            )
        self.base_url = base_url.rstrip("/")
        self.max_retries = max_retries
        self.backoff = backoff
        self.backoff_max = backoff_max
        self.max_retry_wait = max_retry_wait
        self._jitter = jitter
        self._timeout = timeout if isinstance(timeout, httpx.Timeout) else httpx.Timeout(timeout)
        self._headers = {"User-Agent": f"llmi3d-python/{__version__}"}
        if api_key:
            self._headers["Authorization"] = f"Bearer {api_key}"

    def _ground_kwargs(self, encoding: Encoding, **request: Any) -> dict[str, Any]:
        body, encoded = build_request(**request)
        if encoding == "json":
            return {"json": {**body, "image": encoded.data_url()}}
        if encoding == "multipart":
            return {
                "files": {"image": (encoded.filename, encoded.data, encoded.media_type)},
                "data": {"request": json.dumps(body)},
            }
        raise ValueError(f'encoding must be "multipart" or "json", got {encoding!r}')

    def _backoff_delay(self, attempt: int) -> float:
        return min(self.backoff_max, self.backoff * 2**attempt) * (0.5 + 0.5 * self._jitter())

    def _failure_delay(
        self, attempt: int, exc: httpx.TransportError, request: httpx.Request
    ) -> float | None:
        """Seconds to wait before trying again after a transport failure, or ``None``."""
        if attempt >= self.max_retries or not isinstance(exc, RETRY_EXCEPTIONS):
            return None
        delay = self._backoff_delay(attempt)
        logger.info("retry %d of %s after %s in %.2fs", attempt + 1, request.url, exc, delay)
        return delay

    def _retry_delay(self, attempt: int, response: httpx.Response) -> float | None:
        """Seconds to wait before trying again after ``response``, or ``None`` to return it."""
        if attempt >= self.max_retries or response.status_code not in RETRY_STATUSES:
            return None
        retry_after = parse_retry_after(response.headers.get("retry-after"))
        if retry_after is not None and retry_after > self.max_retry_wait:
            return None
        delay = self._backoff_delay(attempt) if retry_after is None else retry_after
        logger.info(
            "retry %d of %s after HTTP %d in %.2fs",
            attempt + 1,
            response.request.url,
            response.status_code,
            delay,
        )
        return delay

    @staticmethod
    def _raise_for_error(response: httpx.Response) -> None:
        if response.status_code >= 400:
            raise error_from_response(
                response.status_code, response.content, response.headers, response.reason_phrase
            )

    @staticmethod
    def _result(response: httpx.Response) -> GroundingResult:
        _ClientBase._raise_for_error(response)
        try:
            parsed = GroundResponse.model_validate_json(response.content)
        except pydantic.ValidationError as exc:
            raise LLMI3DError(f"the response is not a GroundResponse: {exc}") from exc
        return GroundingResult(parsed, request_id=response.headers.get("x-request-id"))

    @staticmethod
    def _transport_error(exc: httpx.TransportError, url: str) -> ConnectionFailed:
        if isinstance(exc, httpx.TimeoutException):
            return RequestTimeout(f"no answer from {url} in time ({type(exc).__name__})")
        return ConnectionFailed(f"could not reach {url}: {exc or type(exc).__name__}")


class GroundingClient(_ClientBase):
    """Blocking client: `ground`, `health`, `ready`. Use as a context manager or `close()`."""

    def __init__(
        self,
        base_url: str,
        api_key: str | None = None,
        timeout: float | httpx.Timeout = 30.0,
        max_retries: int = 3,
        backoff: float = 0.5,
        *,
        backoff_max: float = 20.0,
        max_retry_wait: float = 60.0,
        transport: httpx.BaseTransport | None = None,
        sleep: Callable[[float], None] = time.sleep,
        jitter: Callable[[], float] = random.random,
    ) -> None:
        super().__init__(
            base_url, api_key, timeout, max_retries, backoff, backoff_max, max_retry_wait, jitter
        )
        self._sleep = sleep
        self._http = httpx.Client(
            base_url=self.base_url,
            headers=self._headers,
            timeout=self._timeout,
            transport=transport,
        )

    def __enter__(self) -> GroundingClient:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def close(self) -> None:
        self._http.close()

    def _send(self, method: str, path: str, retry: bool = True, **kwargs: Any) -> httpx.Response:
        kwargs["headers"] = {REQUEST_ID_HEADER: uuid.uuid4().hex}  # one id for all retries
        attempt = 0
        while True:
            request = self._http.build_request(method, path, **kwargs)
            try:
                response = self._http.send(request)
            except httpx.TransportError as exc:
                delay = self._failure_delay(attempt, exc, request) if retry else None
                if delay is None:
                    raise self._transport_error(exc, str(request.url)) from exc
            else:
                delay = self._retry_delay(attempt, response) if retry else None
                if delay is None:
                    return response
            self._sleep(delay)
            attempt += 1

    def ground(
        self,
        image: Any,
        camera: CameraLike = None,
        *,
        text: str,
        box: Sequence[float] | None = None,
        point: Sequence[float] | None = None,
        task: Literal["ground", "vqa"] = "ground",
        include: Sequence[str] | None = ("corners_2d", "corners_3d"),
        color_order: ColorOrder | None = None,
        encoding: Encoding = "multipart",
    ) -> GroundingResult:
        """``POST /ground``: the 3D boxes of what ``text`` describes (or answers, for vqa)."""
        kwargs = self._ground_kwargs(
            encoding,
            image=image,
            camera=camera,
            text=text,
            box=box,
            point=point,
            task=task,
            include=include,
            color_order=color_order,
        )
        return self._result(self._send("POST", "/ground", **kwargs))

    def health(self) -> dict[str, Any]:
        """``GET /health/live``: the liveness document (raises if the server is not up)."""
        response = self._send("GET", "/health/live")
        self._raise_for_error(response)
        return response.json()

    def ready(self) -> bool:
        """``GET /health/ready``: True when the model is loaded and the server takes work."""
        response = self._send("GET", "/health/ready", retry=False)
        if response.status_code == 503:
            return False
        self._raise_for_error(response)
        return True


class AsyncGroundingClient(_ClientBase):
    """The `GroundingClient` API, async: ``async with AsyncGroundingClient(url) as client``."""

    def __init__(
        self,
        base_url: str,
        api_key: str | None = None,
        timeout: float | httpx.Timeout = 30.0,
        max_retries: int = 3,
        backoff: float = 0.5,
        *,
        backoff_max: float = 20.0,
        max_retry_wait: float = 60.0,
        transport: httpx.AsyncBaseTransport | None = None,
        sleep: Callable[[float], Awaitable[None]] = asyncio.sleep,
        jitter: Callable[[], float] = random.random,
    ) -> None:
        super().__init__(
            base_url, api_key, timeout, max_retries, backoff, backoff_max, max_retry_wait, jitter
        )
        self._sleep = sleep
        self._http = httpx.AsyncClient(
            base_url=self.base_url,
            headers=self._headers,
            timeout=self._timeout,
            transport=transport,
        )

    async def __aenter__(self) -> AsyncGroundingClient:
        return self

    async def __aexit__(self, *exc_info: object) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        await self._http.aclose()

    async def _send(
        self, method: str, path: str, retry: bool = True, **kwargs: Any
    ) -> httpx.Response:
        kwargs["headers"] = {REQUEST_ID_HEADER: uuid.uuid4().hex}  # one id for all retries
        attempt = 0
        while True:
            request = self._http.build_request(method, path, **kwargs)
            try:
                response = await self._http.send(request)
            except httpx.TransportError as exc:
                delay = self._failure_delay(attempt, exc, request) if retry else None
                if delay is None:
                    raise self._transport_error(exc, str(request.url)) from exc
            else:
                delay = self._retry_delay(attempt, response) if retry else None
                if delay is None:
                    return response
            await self._sleep(delay)
            attempt += 1

    async def ground(
        self,
        image: Any,
        camera: CameraLike = None,
        *,
        text: str,
        box: Sequence[float] | None = None,
        point: Sequence[float] | None = None,
        task: Literal["ground", "vqa"] = "ground",
        include: Sequence[str] | None = ("corners_2d", "corners_3d"),
        color_order: ColorOrder | None = None,
        encoding: Encoding = "multipart",
    ) -> GroundingResult:
        """``POST /ground``; see `GroundingClient.ground`."""
        # Encoding a large image is CPU work; keep it off the event loop.
        kwargs = await asyncio.to_thread(
            self._ground_kwargs,
            encoding,
            image=image,
            camera=camera,
            text=text,
            box=box,
            point=point,
            task=task,
            include=include,
            color_order=color_order,
        )
        return self._result(await self._send("POST", "/ground", **kwargs))

    async def health(self) -> dict[str, Any]:
        response = await self._send("GET", "/health/live")
        self._raise_for_error(response)
        return response.json()

    async def ready(self) -> bool:
        response = await self._send("GET", "/health/ready", retry=False)
        if response.status_code == 503:
            return False
        self._raise_for_error(response)
        return True


__all__ = ["AsyncGroundingClient", "GroundingClient", "build_request", "camera_payload"]
