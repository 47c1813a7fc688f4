"""Service settings: one pydantic-settings class, env prefix ``LLMI3D_`` (DESIGN sections 4 and 6).

Every limit the HTTP and WebSocket APIs enforce lives here with a safe default. ``llmi3d serve``
exports its flags as ``LLMI3D_*`` variables before uvicorn imports the app factory, so the command
line overrides the environment. Tests pass ``create_app(settings=Settings(...))``.
"""

from __future__ import annotations

import math
import os
from typing import Annotated, Literal

from fastapi.requests import HTTPConnection
from pydantic import Field, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

# Base64 makes 3 bytes into 4 characters; a JSON body also carries the prompt, camera and keys.
BODY_SLACK_BYTES = 64 * 1024
MAX_DEFAULT_PREPROCESS = 4  # derived preprocessing processes (~300 MB each), at most


class Settings(BaseSettings):
    """Server configuration; every field is also the environment variable ``LLMI3D_<NAME>``."""

    model_config = SettingsConfigDict(env_prefix="LLMI3D_", extra="ignore", frozen=True)

    model: str = "default"  # registry name or checkpoint path for Grounder.from_pretrained
    host: str = "127.0.0.1"
    port: int = Field(8000, ge=0, le=65535)  # 0 = any free port
    workers: int = Field(1, ge=1)  # uvicorn processes; each loads its own model
    device: str = "cpu"
    # Compute dtype: bfloat16 / float16 store the pretrained backbones and LLM in it and run the
    # model under autocast (the paper-scale model on a GPU: --device cuda --dtype bfloat16).
    dtype: Literal["float32", "bfloat16", "float16"] = "float32"
    threads: int = Field(0, ge=0)  # torch intra-op threads of the worker; 0 = torch default
    # /ground decode + prepare in N spawned processes (0 = the event loop's thread pool): frees
    # the inference process's GIL at the cost of ~300 MB per process (service/preprocess.py).
    # -1 = derived: the cores per uvicorn worker, at most 4, and none on a one-core machine.
    preprocess_processes: int = Field(-1, ge=-1, le=64)
    # Windows of one image the 2D detector reads at once, in the serving process and in each
    # preprocessing process (one interpreter thread each; model/pipeline/detector.py), so a lone
    # request's passes use idle cores.
    # -1 = derived: the cores per uvicorn worker, at most 4.
    detector_threads: int = Field(-1, ge=-1, le=16)
    # Box prompts of a request without `camera.ground_plane` also run the 2D detector, whose
    # ground-standing objects estimate the camera's height and pitch (the response then says
    # `ground_plane_source: "estimated"`; with a rig's plane, its pitch). Captions and points
    # always do. Measured on real_dev (docs/RESULTS.md, issue 24): box prompts 0.378 -> 0.500
    # Acc@0.25, a lone box prompt ~4.7x slower (one detector pass); off by default.
    estimate_ground: bool = False
    # The requests of one image (same pixels and intrinsics) in one batch share its ground
    # plane, their box prompts standing as its ground contacts (no detector pass): real_dev box
    # prompts 0.378 -> 0.473 Acc@0.25 when an image's prompts meet in a batch. One client's
    # boxes then move another's answer, so only for a server with one tenant; off by default.
    share_ground: bool = False
    log_level: Literal["critical", "error", "warning", "info", "debug", "trace"] = "info"

    # --- batcher (DESIGN section 6) ---
    max_batch_size: int = Field(8, ge=1, le=1024)
    max_wait_ms: float = Field(5.0, ge=0, le=10_000)  # from the batch's first item
    max_queue: int = Field(256, ge=1)  # waiting + being-decoded requests; full -> 503
    request_timeout_s: float = Field(30.0, gt=0)  # per-request deadline -> 504
    drain_timeout_s: float = Field(30.0, ge=0)  # shutdown: time to finish accepted work
    # the body must be in within this; the queue slot is taken only once it is (slow uploads)
    body_timeout_s: float = Field(30.0, gt=0)

    # --- below the app: uvicorn's connection handling (service/server.py) ---
    max_header_bytes: int = Field(16 * 1024, ge=1024)  # request line + headers -> 431
    max_header_count: int = Field(100, ge=8)  # -> 431
    header_timeout_s: float = Field(10.0, gt=0)  # a request head not in by then -> 408, closed
    max_connections: int = Field(1024, ge=1)  # uvicorn limit_concurrency: past it 503

    # --- input limits (DESIGN section 4) ---
    max_image_bytes: int = Field(20 * 1024 * 1024, ge=1024)
    max_image_pixels: int = Field(4096 * 4096, ge=1)  # decoded pixels per image -> 413
    # decoded pixels held at once, server-wide: /ground in flight + chat session images; a
    # request that would go over waits for nobody: 503 + Retry-After (~3 bytes per pixel)
    max_pixels_in_flight: int = Field(4 * 4096 * 4096, ge=1)
    max_prompt_chars: int = Field(2000, ge=1)  # capped at the model's max_text_bytes on load
    allow_image_urls: bool = False  # server-side http(s) fetching (SSRF risk), off by default
    image_url_timeout_s: float = Field(10.0, gt=0)  # the whole fetch, resolve to last byte

    # --- auth: comma-separated keys; empty = no auth ---
    api_keys: Annotated[list[str], NoDecode] = []
    metrics_require_key: bool = True  # /metrics needs a key too when keys are configured

    # --- WebSocket /chat (DESIGN section 5) ---
    # no request frame (pings do not count) and no running answer for this long: close 1000,
    # the session's image goes back to the pixel budget
    chat_idle_timeout_s: float = Field(300.0, gt=0)
    chat_max_sessions: int = Field(64, ge=1)
    chat_max_new_tokens: int = Field(64, ge=1)
    ws_max_message_bytes: int = Field(0, ge=0)  # 0 = derived: an image data URL + slack

    @field_validator("api_keys", mode="before")
    @classmethod
    def _split_keys(cls, value: object) -> object:
        if isinstance(value, str):
            return [key.strip() for key in value.split(",") if key.strip()]
        return value

    @field_validator("api_keys")
    @classmethod
    def _check_keys(cls, keys: list[str]) -> list[str]:
        for key in keys:
            if any(c.isspace() or not c.isprintable() for c in key):
                raise ValueError("API keys must be printable characters without spaces")
        return keys

    @field_validator(
        "max_wait_ms",
        "request_timeout_s",
        "drain_timeout_s",
        "image_url_timeout_s",
        "body_timeout_s",
        "header_timeout_s",
        "chat_idle_timeout_s",
    )
    @classmethod
    def _finite(cls, value: float) -> float:
        if not math.isfinite(value):
            raise ValueError(f"must be finite, got {value}")
        return value

    @model_validator(mode="after")
    def _derive(self) -> Settings:
        if self.max_pixels_in_flight < self.max_image_pixels:
            raise ValueError(
                f"max_pixels_in_flight ({self.max_pixels_in_flight}) must be at least "
                f"max_image_pixels ({self.max_image_pixels})"
            )
        if self.preprocess_processes == -1:
            object.__setattr__(self, "preprocess_processes", default_preprocess_processes(self))
        if self.detector_threads == -1:
            object.__setattr__(self, "detector_threads", cores_per_worker(self))
        elif self.detector_threads == 0:
            raise ValueError("detector_threads must be -1 (derived) or at least 1")
        if self.ws_max_message_bytes == 0:
            # frozen model: derived fields are set once here, through object.__setattr__
            object.__setattr__(self, "ws_max_message_bytes", self.max_body_bytes)
        return self

    @property
    def max_body_bytes(self) -> int:
        """Largest request body: a base64 data URL of the largest image, plus JSON slack."""
        return math.ceil(self.max_image_bytes * 4 / 3) + BODY_SLACK_BYTES

    @property
    def max_wait_s(self) -> float:
        return self.max_wait_ms / 1000.0


def machine_cores() -> int:
    """The cores this process may run on."""
    affinity = getattr(os, "sched_getaffinity", None)
    return len(affinity(0)) if affinity is not None else os.cpu_count() or 1


def cores_per_worker(settings: Settings, cores: int | None = None) -> int:
    """``cores`` (default: ``machine_cores()``) shared among the uvicorn workers: at least 1,
    at most ``MAX_DEFAULT_PREPROCESS``."""
    cores = machine_cores() if cores is None else cores
    return min(MAX_DEFAULT_PREPROCESS, max(1, cores // settings.workers))


def default_preprocess_processes(settings: Settings, cores: int | None = None) -> int:
    """Preprocessing processes when none are configured: on a machine with more than one core,
    one per core of each uvicorn worker (``cores_per_worker``), so a request's decode and 2D
    detection run beside the model's forward pass instead of under its GIL; 0 (the thread
    pool) on one core, where another process only adds pickling."""
    cores = machine_cores() if cores is None else cores
    return cores_per_worker(settings, cores) if cores >= 2 else 0


async def get_settings(connection: HTTPConnection) -> Settings:
    """FastAPI dependency (HTTP and WebSocket): the settings the running app was built with
    (``async``: no thread-pool hop per request)."""
    return connection.app.state.settings
