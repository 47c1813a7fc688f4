"""Pure-ASGI middleware: request ids, response metrics, the 500 guard, the body-size guard.

Pure ASGI (not ``BaseHTTPMiddleware``) so that streaming bodies, client-disconnect detection and
the exact status code of every response stay visible (DESIGN section 4, "Errors" and limits).
"""

from __future__ import annotations

import logging

from starlette.datastructures import Headers, MutableHeaders
from starlette.requests import ClientDisconnect
from starlette.responses import JSONResponse
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.errors import (
    REQUEST_ID_HEADER,
    ProblemError,
    internal_error_response,
    problem_response,
    request_id_of,
    sane_request_id,
)
from service.openai_protocol import openai_error

logger = logging.getLogger(__name__)

CLIENT_CLOSED = 499  # nginx's "client closed request": counted, never a 500
OPENAI_PREFIX = "/v1/"  # service/routes/openai.py answers errors in OpenAI's shape


def route_label(scope: Scope) -> str:
    """The matched route's path template ("/ground"), never the raw path (bounded cardinality)."""
    route = scope.get("route")
    return getattr(route, "path", None) or "unmatched"


class RequestContextMiddleware:
    """Outermost layer: assigns the request id, counts responses, turns crashes into a bare 500."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        request_id = sane_request_id(Headers(scope=scope).get(REQUEST_ID_HEADER))
        scope.setdefault("state", {})["request_id"] = request_id
        if scope["type"] == "websocket":
            await self.app(scope, receive, send)
            return

        status = 0

        async def send_with_id(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
                headers = MutableHeaders(scope=message)
                if REQUEST_ID_HEADER not in headers:
                    headers.append(REQUEST_ID_HEADER, request_id)
            await send(message)

        try:
            await self.app(scope, receive, send_with_id)
        except ClientDisconnect:
            # The client hung up mid-upload: nobody to answer, nothing wrong with the server.
            logger.info(
                "client disconnected during %s %s [request_id=%s]",
                scope.get("method"),
                scope.get("path"),
                request_id,
            )
            status = status or CLIENT_CLOSED
        except Exception:
            logger.exception(
                "unhandled error on %s %s [request_id=%s]",
                scope.get("method"),
                scope.get("path"),
                request_id,
            )
            if status == 0:  # nothing sent yet: a clean 500 is still possible
                await internal_error_response(request_id)(scope, receive, send_with_id)
        finally:
            metrics = getattr(scope["app"].state, "metrics", None) if "app" in scope else None
            if metrics is not None:
                metrics.observe_response(route_label(scope), status)


class BodySizeLimitMiddleware:
    """413 for bodies over ``settings.max_body_bytes``, decided before the body is read.

    A ``Content-Length`` over the limit is refused at once; a chunked body is counted as it
    streams and the read that crosses the limit raises a 413 ``ProblemError`` in the route.
    """

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        limit = scope["app"].state.settings.max_body_bytes
        length = Headers(scope=scope).get("content-length")
        if length is not None:
            problem = None
            if not length.isdigit():
                problem = ProblemError(400, detail="Content-Length is not a number")
            elif int(length) > limit:
                problem = _too_large(limit)
            if problem is not None:
                headers = {"Connection": "close"}
                if scope.get("path", "").startswith(OPENAI_PREFIX):  # OpenAI's error shape there
                    body = openai_error(problem.status, problem.detail)
                    response = JSONResponse(body, problem.status, headers=headers)
                else:
                    response = problem_response(problem, request_id_of(scope), headers)
                await response(scope, receive, send)
                return

        received = 0

        async def counting_receive() -> Message:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > limit:
                    raise _too_large(limit)
            return message

        await self.app(scope, counting_receive, send)


def _too_large(limit: int) -> ProblemError:
    return ProblemError(413, detail=f"request body is over the limit of {limit} bytes")
