"""WebSocket ``/chat``: multi-turn VQA chat about one image, answers streamed (DESIGN section 5).

A thin transport: it admits a socket (API key, readiness, draining, the session cap; each refusal
is a close code after ``accept``) and hands it to a ``service.chat_session.ChatSession``, which
speaks the frames of ``service/chat_protocol.py`` and answers through the ``GroundingService``.
``setup`` ties the sessions' hub to the app's startup, drain and shutdown.
"""

from __future__ import annotations

from fastapi import APIRouter, FastAPI, WebSocket

from service.auth import api_key_ok, presented_api_key
from service.chat_session import (
    CLOSE_GOING_AWAY,
    CLOSE_POLICY,
    CLOSE_TRY_AGAIN,
    ChatHub,
    ChatSession,
)
from service.settings import Settings

router = APIRouter(tags=["chat"])


def setup(app: FastAPI) -> None:
    """Called by ``create_app``: start the hub once the worker runs, drain and close sessions
    on shutdown (on SIGTERM before uvicorn closes connections, see service/server.py)."""
    app.state.chat = None

    async def start(app: FastAPI) -> None:
        app.state.chat = ChatHub(app)

    async def drain(app: FastAPI) -> None:
        if app.state.chat is not None:
            await app.state.chat.drain(app.state.settings.drain_timeout_s)

    async def stop(app: FastAPI) -> None:
        if app.state.chat is not None:
            await app.state.chat.close_all()

    app.state.startup_hooks.append(start)
    app.state.drain_hooks.append(drain)
    app.state.shutdown_hooks.append(stop)


# ---- the endpoint --------------------------------------------------------------------------


@router.websocket("/chat")
async def chat(websocket: WebSocket) -> None:
    # accept() first: a close before it is an HTTP 403 that a client cannot tell apart.
    state = websocket.app.state
    settings: Settings = state.settings
    if not api_key_ok(presented_api_key(websocket), settings):
        await websocket.accept()
        await websocket.close(CLOSE_POLICY, "a valid API key is required")
        return
    hub: ChatHub | None = getattr(state, "chat", None)
    if state.status == "draining" or (hub is not None and hub.closing):
        await websocket.accept()
        await websocket.close(CLOSE_GOING_AWAY, "the server is shutting down")
        return
    if hub is None or not state.ready:
        await websocket.accept()
        await websocket.close(CLOSE_TRY_AGAIN, "the model is not ready; try again shortly")
        return
    if len(hub.sessions) >= settings.chat_max_sessions:
        await websocket.accept()
        await websocket.close(CLOSE_TRY_AGAIN, f"too many chat sessions ({len(hub.sessions)})")
        return
    session = ChatSession(websocket, hub)
    hub.sessions.add(session)  # no await since the count: the check above still holds
    hub.metrics.active_sessions.inc()
    try:
        await websocket.accept()
        await session.run()
    finally:
        hub.sessions.discard(session)
        hub.metrics.active_sessions.dec()
        await session.stop_requests()
        session.forget_image()
