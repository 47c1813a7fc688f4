"""Optional API keys for ``/ground`` and ``/chat`` (DESIGN section 4: 401 without a valid key).

Keys come from ``LLMI3D_API_KEYS`` (comma-separated; empty = no auth). A client presents one as
``Authorization: Bearer <key>`` or ``X-API-Key: <key>``. Browsers cannot set headers on a
WebSocket, so ``/chat`` also accepts the ``?api_key=<key>`` query parameter; prefer the header
where the client can (query strings end up in access logs). Comparison is constant-time.
"""

from __future__ import annotations

import hmac
from typing import Annotated

from fastapi import Depends
from fastapi.requests import HTTPConnection

from service.errors import ProblemError
from service.settings import Settings, get_settings

WWW_AUTHENTICATE = 'Bearer realm="llmi3d"'


def api_key_ok(presented: str | None, settings: Settings) -> bool:
    """True when auth is off, or ``presented`` equals one of the configured keys."""
    if not settings.api_keys:
        return True
    if not presented:
        return False
    candidate = presented.encode()
    matched = False
    for key in settings.api_keys:  # no early exit: the time taken does not say which key matched
        matched |= hmac.compare_digest(candidate, key.encode())
    return matched


def presented_api_key(connection: HTTPConnection) -> str | None:
    """The key a client sent: Bearer token, then ``X-API-Key``, then (WebSocket only) query."""
    authorization = connection.headers.get("authorization", "")
    scheme, _, token = authorization.partition(" ")
    if scheme.lower() == "bearer" and token.strip():
        return token.strip()
    header = connection.headers.get("x-api-key")
    if header:
        return header.strip()
    if connection.scope["type"] == "websocket":
        return connection.query_params.get("api_key")
    return None


def unauthorized() -> ProblemError:
    return ProblemError(
        401,
        detail="a valid API key is required (Authorization: Bearer <key> or X-API-Key)",
        headers={"WWW-Authenticate": WWW_AUTHENTICATE},
    )


async def require_api_key(
    connection: HTTPConnection, settings: Annotated[Settings, Depends(get_settings)]
) -> None:
    """Dependency for HTTP routes: 401 problem + ``WWW-Authenticate`` without a valid key.
    ``async`` although it never awaits: FastAPI runs a plain ``def`` in its thread pool, a
    thread hop per request for a dictionary lookup."""
    if not api_key_ok(presented_api_key(connection), settings):
        raise unauthorized()


RequireApiKey = Depends(require_api_key)
