"""RFC 9457 problem details for every error the service returns (DESIGN section 4, "Errors").

Every error body is ``application/problem+json``: ``{type, title, status, detail, errors?,
request_id}``. Routes raise ``ProblemError``; FastAPI's validation errors, Starlette's HTTP
errors (404, 405, ...) and anything unexpected are converted by the handlers installed with
``install_error_handlers``. An unexpected exception becomes a bare 500 "internal error": its text
is logged with the request id, never shown to the client.
"""

from __future__ import annotations

import logging
import re
import uuid
from collections.abc import Mapping, Sequence
from http import HTTPStatus
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import ValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import Scope

logger = logging.getLogger(__name__)

PROBLEM_MEDIA_TYPE = "application/problem+json"
REQUEST_ID_HEADER = "X-Request-ID"
# A client-chosen request id is echoed only when it is short and plain (no header injection,
# no log forging); anything else is replaced by a fresh one.
_SANE_REQUEST_ID = re.compile(r"[A-Za-z0-9._:\-]{1,128}")


class ProblemError(Exception):
    """An error with an HTTP status that is safe to show the client as problem+json."""

    def __init__(
        self,
        status: int,
        title: str | None = None,
        detail: str = "",
        type_: str = "about:blank",
        errors: list[dict[str, Any]] | None = None,
        headers: Mapping[str, str] | None = None,
    ) -> None:
        if not 400 <= status <= 599:
            raise ValueError(f"problem status must be 4xx or 5xx, got {status}")
        self.status = status
        self.title = title or HTTPStatus(status).phrase
        self.detail = detail
        self.type_ = type_
        self.errors = errors
        self.headers = dict(headers or {})
        super().__init__(f"{status} {self.title}: {detail}")

    def __reduce__(self) -> tuple[Any, ...]:
        # Rebuilt from its fields, not from the message (it crosses from preprocess processes).
        fields = (self.status, self.title, self.detail, self.type_, self.errors, self.headers)
        return (type(self), fields)


def problem_json(
    status: int,
    title: str,
    detail: str,
    request_id: str,
    errors: list[dict[str, Any]] | None = None,
    type_: str = "about:blank",
) -> dict[str, Any]:
    """The problem+json body; ``errors`` is left out when there are none."""
    body: dict[str, Any] = {
        "type": type_,
        "title": title,
        "status": status,
        "detail": detail,
        "request_id": request_id,
    }
    if errors:
        body["errors"] = errors
    return body


def new_request_id() -> str:
    return uuid.uuid4().hex


def sane_request_id(presented: str | None) -> str:
    """The client's ``X-Request-ID`` when it is plain and short, else a fresh id."""
    if presented and _SANE_REQUEST_ID.fullmatch(presented):
        return presented
    return new_request_id()


def request_id_of(scope: Scope) -> str:
    """The id the request-context middleware stored for this request (a fresh one if none)."""
    state = scope.setdefault("state", {})
    if "request_id" not in state:
        state["request_id"] = new_request_id()
    return state["request_id"]


def problem_response(
    problem: ProblemError, request_id: str, extra_headers: Mapping[str, str] | None = None
) -> JSONResponse:
    headers = {**problem.headers, **(extra_headers or {}), REQUEST_ID_HEADER: request_id}
    body = problem_json(
        problem.status, problem.title, problem.detail, request_id, problem.errors, problem.type_
    )
    return JSONResponse(
        body, status_code=problem.status, headers=headers, media_type=PROBLEM_MEDIA_TYPE
    )


def validation_errors(
    errors: Sequence[Mapping[str, Any]], prefix: tuple[str | int, ...] = ()
) -> list[dict[str, Any]]:
    """Fold pydantic / FastAPI error dicts into ``{loc, msg, type}``.

    The offending ``input`` and ``ctx`` are dropped on purpose: an error must not echo a client's
    (possibly megabyte-sized, possibly secret) input back, and ``ctx`` may hold exception objects.
    """
    folded = []
    for error in errors:
        loc = [*prefix, *error.get("loc", ())]
        folded.append({"loc": loc, "msg": str(error.get("msg", "")), "type": error.get("type", "")})
    return folded


def unprocessable(
    errors: list[dict[str, Any]], detail: str = "the request does not match the schema"
) -> ProblemError:
    return ProblemError(422, detail=detail, errors=errors)


def from_validation_error(
    exc: ValidationError, prefix: tuple[str | int, ...] = ("body",)
) -> ProblemError:
    errors = validation_errors(exc.errors(include_url=False, include_input=False), prefix)
    return unprocessable(errors, _summary(errors))


def _summary(errors: list[dict[str, Any]]) -> str:
    first = errors[0] if errors else {"loc": [], "msg": "invalid request"}
    where = ".".join(str(part) for part in first["loc"])
    more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
    return f"{where}: {first['msg']}{more}" if where else f"{first['msg']}{more}"


async def _on_problem(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, ProblemError)
    return problem_response(exc, request_id_of(request.scope))


async def _on_validation(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, RequestValidationError)
    errors = validation_errors(exc.errors())
    return problem_response(unprocessable(errors, _summary(errors)), request_id_of(request.scope))


async def _on_http(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, StarletteHTTPException)
    title = HTTPStatus(exc.status_code).phrase
    detail = exc.detail if isinstance(exc.detail, str) and exc.detail != title else ""
    problem = ProblemError(exc.status_code, title, detail, headers=exc.headers)
    return problem_response(problem, request_id_of(request.scope))


def internal_error_response(request_id: str) -> JSONResponse:
    """The 500 body: no exception text, only the id to find it in the logs."""
    problem = ProblemError(500, "Internal Server Error", "internal error")
    return problem_response(problem, request_id)


def install_error_handlers(app: FastAPI) -> None:
    """Problem+json for ProblemError, 422 validation, Starlette HTTP errors.

    Unexpected exceptions are caught by ``service.middleware.RequestContextMiddleware``, which
    must wrap the app (``create_app`` adds it) so that even a 500 carries the request id.
    """
    app.add_exception_handler(ProblemError, _on_problem)
    app.add_exception_handler(RequestValidationError, _on_validation)
    app.add_exception_handler(StarletteHTTPException, _on_http)
