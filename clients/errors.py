"""Typed errors of the clients (DESIGN §4 error model).

Every error the service sends is RFC 9457 ``application/problem+json``; the SDK raises it as a
`ProblemError` subclass chosen by status, carrying the parsed problem and its ``request_id``:

=====  ========================  ==========================================================
400    `BadRequest`              undecodable image, bad prompt geometry
401    `Unauthorized`            missing or wrong API key
413    `PayloadTooLarge`         image over the byte or pixel limit, text too long
415    `UnsupportedMediaType`    body or image type the server does not take
422    `ValidationFailed`        schema violations; ``.errors`` lists them
429    `Overloaded`              queue full (``.retry_after`` seconds, when sent)
503    `Overloaded`              not ready / draining
504    `Timeout`                 the request ran past its deadline on the server
5xx    `ServerError`             anything else on the server side
=====  ========================  ==========================================================

`ConnectionFailed` (and its `RequestTimeout`) is raised when the server could not be reached
or did not answer in time: there is no problem document then.
"""

from __future__ import annotations

import email.utils
import json
import time
from collections.abc import Mapping
from typing import Any

from service.protocol import Problem, ProblemItem


class LLMI3DError(Exception):
    """Base of every error the clients raise."""


class ConnectionFailed(LLMI3DError):
    """The server could not be reached (refused, DNS, TLS, dropped connection)."""


class RequestTimeout(ConnectionFailed):
    """The server did not answer within the client's timeout."""


class ProblemError(LLMI3DError):
    """An HTTP error response, with its parsed problem+json document."""

    def __init__(
        self, problem: Problem, request_id: str | None = None, retry_after: float | None = None
    ) -> None:
        self.problem = problem
        self.status = problem.status
        self.request_id = request_id or problem.request_id
        self.retry_after = retry_after
        message = f"{problem.status} {problem.title}"
        if problem.detail:
            message += f": {problem.detail}"
        if self.request_id:
            message += f" (request_id {self.request_id})"
        super().__init__(message)

    @property
    def title(self) -> str:
        return self.problem.title

    @property
    def detail(self) -> str:
        return self.problem.detail

    @property
    def errors(self) -> list[ProblemItem]:
        """Where a 422 request broke the schema: ``[{loc, msg, type}, ...]``."""
        return list(self.problem.errors or [])


class BadRequest(ProblemError):
    """400: the server could not use the request (undecodable image, bad prompt geometry)."""


class Unauthorized(ProblemError):
    """401: an API key is required and was missing or wrong."""


class PayloadTooLarge(ProblemError):
    """413: the image or text is over a server limit."""


class UnsupportedMediaType(ProblemError):
    """415: the body or the image has a media type the server does not take."""


class ValidationFailed(ProblemError):
    """422: the request broke the schema; ``.errors`` lists where."""


class Overloaded(ProblemError):
    """429 / 503: the server is busy or not ready; retry after ``.retry_after`` seconds."""


class Timeout(ProblemError):
    """504: the request ran past its deadline on the server."""


class ServerError(ProblemError):
    """Any other 5xx."""


_BY_STATUS: dict[int, type[ProblemError]] = {
    400: BadRequest,
    401: Unauthorized,
    413: PayloadTooLarge,
    415: UnsupportedMediaType,
    422: ValidationFailed,
    429: Overloaded,
    503: Overloaded,
    504: Timeout,
}


def parse_retry_after(value: str | None, now: float | None = None) -> float | None:
    """Seconds to wait from a ``Retry-After`` header: delta-seconds or an HTTP date."""
    if value is None or not value.strip():
        return None
    value = value.strip()
    try:
        seconds = float(value)
    except ValueError:
        try:
            when = email.utils.parsedate_to_datetime(value)
        except (TypeError, ValueError):
            return None
        seconds = when.timestamp() - (time.time() if now is None else now)
    if seconds != seconds:  # NaN
        return None
    return max(0.0, seconds)


def error_from_response(
    status: int, body: bytes, headers: Mapping[str, str], reason: str = ""
) -> ProblemError:
    """The typed error for an HTTP error response (a non-problem body still maps by status)."""
    problem: Problem | None = None
    try:
        document = json.loads(body)
        if isinstance(document, dict):
            document.setdefault("status", status)
            document.setdefault("title", reason or "Error")
            document.setdefault("detail", "")
            document.setdefault("request_id", headers.get("x-request-id", ""))
            problem = Problem.model_validate(document)
    except ValueError:  # not JSON, or not a problem document (pydantic errors are ValueErrors)
        problem = None
    if problem is None:
        text = body[:500].decode("utf-8", errors="replace").strip()
        problem = Problem(
            title=reason or "Error",
            status=status,
            detail=text,
            request_id=headers.get("x-request-id", ""),
        )
    cls = _BY_STATUS.get(status, ServerError if status >= 500 else ProblemError)
    return cls(
        problem,
        request_id=problem.request_id or headers.get("x-request-id"),
        retry_after=parse_retry_after(headers.get("retry-after")),
    )


def error_from_problem(document: Any, status: int = 500) -> ProblemError:
    """The typed error for a problem document that came without an HTTP response (a chat
    ``error`` frame); ``status`` is used when the document has none."""
    body = json.dumps(document if isinstance(document, dict) else {"detail": str(document)})
    if isinstance(document, dict) and isinstance(document.get("status"), int):
        status = document["status"]
    return error_from_response(status, body.encode(), {})
