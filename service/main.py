"""The FastAPI app factory and its lifespan (DESIGN sections 4-6). Wiring only.

``create_app`` builds the app; its lifespan loads the Grounder in a background thread (liveness
answers at once, readiness is 503 until the model is loaded and warmed up), starts the one
inference worker, and on shutdown turns readiness off and drains the worker. uvicorn's graceful
shutdown (SIGTERM) first lets in-flight HTTP requests finish, then runs this shutdown.

    uvicorn --factory service.main:create_app      # or: llmi3d serve
"""

from __future__ import annotations

import asyncio
import functools
import importlib
import inspect
import logging
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from typing import TYPE_CHECKING, Any

import anyio
from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi

from service.chat_engine import ChatMetrics
from service.clock import Clock
from service.errors import install_error_handlers
from service.grounding import GroundingService
from service.logs import install_log_redaction
from service.metrics import Metrics
from service.middleware import BodySizeLimitMiddleware, RequestContextMiddleware
from service.routes import demo, ground, health, openai
from service.settings import Settings
from service.worker import InferenceWorker

if TYPE_CHECKING:
    from concurrent.futures import Executor

    from model.pipeline.grounder import Grounder

logger = logging.getLogger(__name__)

# Hooks other modules (the chat router) register through ``setup(app)``: called with the app
# once the worker runs (before readiness turns on) and before the worker drains.
Hook = Callable[[FastAPI], Any]


def create_app(
    settings: Settings | None = None, grounder: Grounder | None = None, clock: Clock | None = None
) -> FastAPI:
    """The service app. ``grounder`` skips loading (tests inject a shared or fake one);
    ``clock`` (service/clock.py) times deadlines and idle sessions (tests move it by hand)."""
    settings = settings or Settings()
    app = FastAPI(
        title="LLMI3D grounding service",
        version="0.1.0",
        summary="3D grounding from a single image: POST /ground, WebSocket /chat.",
        lifespan=_lifespan,
    )
    app.state.settings = settings
    app.state.metrics = Metrics()
    app.state.grounder = grounder
    app.state.clock = clock or Clock()
    app.state.worker = None
    app.state.grounding = None  # service/grounding.py, once the model is loaded
    app.state.preprocess_pool = None  # service/preprocess.py, when preprocess_processes > 0
    app.state.status = "loading"  # loading -> ready -> draining, or loading -> failed
    app.state.ready = False
    app.state.max_prompt_chars = settings.max_prompt_chars
    app.state.startup_hooks: list[Hook] = []
    app.state.shutdown_hooks: list[Hook] = []
    app.state.drain_hooks: list[Hook] = []  # SIGTERM, before uvicorn closes connections

    install_error_handlers(app)
    app.add_middleware(BodySizeLimitMiddleware)
    app.add_middleware(RequestContextMiddleware)  # added last = outermost
    app.include_router(ground.router)
    app.include_router(openai.router)
    app.include_router(health.router)
    app.include_router(health.metrics_router)
    app.include_router(demo.router)
    demo.mount_static(app)
    _include_chat(app)
    app.openapi = functools.partial(_openapi, app)  # type: ignore[method-assign]
    return app


def _include_chat(app: FastAPI) -> None:
    try:
        chat = importlib.import_module("service.routes.chat")
    except ModuleNotFoundError as exc:
        if exc.name != "service.routes.chat":
            raise
        logger.warning("WebSocket /chat is unavailable: service.routes.chat is not installed")
        return
    except Exception:  # the app serves /ground without the chat module; say why it is missing
        logger.exception("WebSocket /chat is unavailable: service.routes.chat failed to import")
        return
    app.include_router(chat.router)
    if hasattr(chat, "setup"):
        chat.setup(app)


def _openapi(app: FastAPI) -> dict[str, Any]:
    if app.openapi_schema is None:
        schema = get_openapi(
            title=app.title, version=app.version, summary=app.summary, routes=app.routes
        )
        # /ground reads its body itself (JSON or multipart): publish the models it accepts.
        components = schema.setdefault("components", {}).setdefault("schemas", {})
        components.update(ground.openapi_schemas())
        components.update(openai.request_schemas())
        app.openapi_schema = schema
    return app.openapi_schema


def stop_readiness(app: FastAPI) -> None:
    """Readiness 503 from now on; new work is refused with 503 + Retry-After."""
    state = app.state
    state.ready = False
    state.status = "draining"
    state.metrics.ready.set(0)


async def drain_before_close(app: FastAPI) -> None:
    """SIGTERM, before uvicorn closes anything (service/server.py): readiness off, then every
    chat's running answer ends with ``response.done`` and its socket closes 1001, within
    ``drain_timeout_s``. The lifespan shutdown drains the worker afterwards."""
    stop_readiness(app)
    await _run_hooks(app, app.state.drain_hooks)


@asynccontextmanager
async def _lifespan(app: FastAPI) -> AsyncIterator[None]:
    install_log_redaction()
    loader = asyncio.create_task(_load(app), name="llmi3d-load-model")
    try:
        yield
    finally:
        state = app.state
        stop_readiness(app)
        if not loader.done():
            loader.cancel()  # the loading thread itself finishes in the background
        await _run_hooks(app, state.shutdown_hooks)
        worker: InferenceWorker | None = state.worker
        if worker is not None:
            timeout = state.settings.drain_timeout_s
            finished = await anyio.to_thread.run_sync(worker.drain, timeout)
            logger.info("drain %s", "complete" if finished else f"cut short after {timeout} s")
        if state.preprocess_pool is not None:
            await _stop_pool(state.preprocess_pool)


POOL_STOP_S = 10.0  # after the drain the pool is idle: its processes exit at once


async def _stop_pool(pool: Executor) -> None:
    """Shut the preprocessing pool down and wait (in a thread, at most POOL_STOP_S) for its
    manager thread. ``shutdown(wait=False)`` leaves that thread closing its wake-up pipe while
    the interpreter's exit hook writes to it: a race in CPython 3.11's ProcessPoolExecutor
    (gh-125451, locked only from 3.12) that printed an OSError traceback at exit."""
    stop = functools.partial(pool.shutdown, wait=True, cancel_futures=True)
    with anyio.move_on_after(POOL_STOP_S):
        await anyio.to_thread.run_sync(stop, abandon_on_cancel=True)


async def _load(app: FastAPI) -> None:
    state, settings = app.state, app.state.settings
    try:
        if state.grounder is None:
            from model.pipeline.grounder import Grounder

            logger.info("loading model %r on %s", settings.model, settings.device)
            load = functools.partial(
                Grounder.from_pretrained,
                settings.model,
                device=settings.device,
                dtype=settings.dtype,
                detector_threads=settings.detector_threads,
            )
            state.grounder = await anyio.to_thread.run_sync(load)
        grounder = state.grounder
        grounder.estimate_ground = settings.estimate_ground
        grounder.share_ground = settings.share_ground
        state.max_prompt_chars = min(settings.max_prompt_chars, grounder.config.max_text_bytes)
        if settings.preprocess_processes > 0:
            from service.preprocess import start_pool

            start = functools.partial(
                start_pool,
                settings.preprocess_processes,
                grounder.config.to_dict(),
                grounder.tokenizer.to_dict(),
                # A batched detector runs in the worker over each batch (`Grounder.ground`):
                # the pool only marks captions and points for it.
                None
                if grounder.detector is None or grounder.detects_in_batches
                else str(grounder.detector.path),
                settings.detector_threads,
                grounder.detects_in_batches,
                settings.estimate_ground,
            )
            state.preprocess_pool = await anyio.to_thread.run_sync(start)
        start_service = functools.partial(
            GroundingService.start,
            grounder,
            settings,
            state.metrics,
            engine_metrics=ChatMetrics(state.metrics.registry),
            pool=state.preprocess_pool,
            clock=state.clock,
        )
        service = await anyio.to_thread.run_sync(start_service)
        state.grounding = service
        state.worker = service.worker
        await _run_hooks(app, state.startup_hooks)
    except asyncio.CancelledError:
        raise
    except Exception:
        state.status = "failed"
        logger.exception("loading model %r failed; the server stays unready", settings.model)
        return
    if state.status == "loading":
        state.status = "ready"
        state.ready = True
        state.metrics.ready.set(1)
        logger.info("ready: serving %s", grounder.name)


async def _run_hooks(app: FastAPI, hooks: list[Hook]) -> None:
    for hook in hooks:
        try:
            result = hook(app)
            if inspect.isawaitable(result):
                await result
        except Exception:
            logger.exception("lifespan hook %r failed", hook)
