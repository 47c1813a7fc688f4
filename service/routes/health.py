"""Health and metrics (DESIGN section 4): ``/health/live``, ``/health/ready``, ``/metrics``.

Liveness is 200 while the process can serve at all (also while the model loads); it turns 503
only when loading failed, so an orchestrator restarts the container. Readiness is 200 only while
the model is loaded and the server is not draining. ``/metrics`` needs an API key when keys are
configured, unless ``metrics_require_key`` is off (a scraper inside a private network).
"""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request, Response

from service.auth import api_key_ok, presented_api_key, unauthorized
from service.errors import ProblemError
from service.metrics import CONTENT_TYPE_LATEST
from service.protocol import Problem

router = APIRouter(prefix="/health", tags=["health"])
metrics_router = APIRouter(tags=["health"])

_NOT_READY = {
    "loading": "the model is loading",
    "draining": "the server is shutting down",
    "failed": "the model failed to load; see the server log",
}
_PROBLEM = {"model": Problem, "content": {"application/problem+json": {}}}


@router.get("/live", summary="Liveness", responses={503: _PROBLEM})
async def live(request: Request) -> dict[str, Any]:
    if request.app.state.status == "failed":
        raise ProblemError(503, detail=_NOT_READY["failed"])
    return {"status": "alive"}


@router.get("/ready", summary="Readiness", responses={503: _PROBLEM})
async def ready(request: Request) -> dict[str, Any]:
    state = request.app.state
    if not state.ready:
        retry = {} if state.status == "failed" else {"Retry-After": "2"}
        raise ProblemError(503, detail=_NOT_READY.get(state.status, state.status), headers=retry)
    return {"status": "ready", "model": state.grounder.name}


@metrics_router.get(
    "/metrics", summary="Prometheus metrics", response_class=Response, responses={401: _PROBLEM}
)
async def metrics(request: Request) -> Response:
    settings = request.app.state.settings
    if settings.metrics_require_key and not api_key_ok(presented_api_key(request), settings):
        raise unauthorized()
    return Response(request.app.state.metrics.render(), media_type=CONTENT_TYPE_LATEST)
