"""``llmi3d serve``: run the service with uvicorn (DESIGN sections 4 and 7).

Every ``Settings`` field is a flag (``--max-batch-size``, ``--api-keys``, ...). Flags are
exported as ``LLMI3D_*`` environment variables before uvicorn imports the app factory, so the
command line overrides the environment and every worker process sees the same settings. With no
``--model`` (and no ``LLMI3D_MODEL``) the shipped ``default`` checkpoint is served, or ``tiny``
(random weights) with a warning when the checkpoint is missing.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
from pathlib import Path
from typing import Any, get_args

from pydantic import ValidationError

from service.settings import Settings

logger = logging.getLogger(__name__)

DEFAULT_CHECKPOINT = Path(__file__).resolve().parents[1] / "model" / "checkpoints"
_HELP = {
    "model": "registry name (tiny, small, default), a .safetensors checkpoint path, or a "
    "LLaVA-1.5 folder (served as llmi3d-7b)",
    "host": "interface to bind (0.0.0.0 for all)",
    "port": "TCP port",
    "workers": "uvicorn processes, each with its own model and batcher",
    "api_keys": "comma-separated API keys; empty = no auth",
    "preprocess_processes": "processes that decode + prepare /ground images; 0 = threads, "
    "-1 = one per core of each worker (at most 4), 0 on one core",
    "detector_threads": "windows of one image the 2D detector reads at once (serving and "
    "preparing processes); -1 = one per core of each worker (at most 4)",
    "estimate_ground": "box prompts also run the 2D detector, whose ground-standing objects "
    "estimate the camera's plane, or a given plane's pitch (captions and points always do)",
    "share_ground": "requests of one image in one batch share its ground plane, their box "
    "prompts its ground contacts (one client's boxes move another's answer: one tenant only)",
}


def add_serve_command(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "serve",
        help="serve the model over HTTP (POST /ground, WebSocket /chat)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    for name, field in Settings.model_fields.items():
        flag = "--" + name.replace("_", "-")
        help_text = _HELP.get(name, "") + f" (env LLMI3D_{name.upper()}, default {field.default!r})"
        if field.annotation is bool:
            parser.add_argument(
                flag, dest=name, action=argparse.BooleanOptionalAction, default=None, help=help_text
            )
        else:
            choices = get_args(field.annotation) if name in ("log_level", "dtype") else None
            parser.add_argument(
                flag,
                dest=name,
                default=None,
                choices=choices or None,
                metavar=name.upper(),
                help=help_text,
            )
    add_ray_arguments(parser)
    parser.set_defaults(func=run)


def add_ray_arguments(parser: argparse.ArgumentParser) -> None:
    """``--ray``: serve on Ray Serve instead (service/ray_serve.py, extra ``llmi3d[ray]``)."""
    group = parser.add_argument_group("Ray Serve (pip install 'llmi3d[ray]')")
    group.add_argument("--ray", action="store_true", help="serve replicas on Ray Serve")
    group.add_argument("--ray-address", help="join this Ray cluster (default: start a local one)")
    group.add_argument("--replicas", type=int, default=1, help="model replicas (autoscale: min)")
    group.add_argument("--max-replicas", type=int, default=0, help="> --replicas: autoscale")
    group.add_argument(
        "--target-ongoing-requests",
        type=float,
        default=0.0,
        help="autoscaling target queue depth per replica (default: max batch size)",
    )
    group.add_argument("--num-cpus", type=float, default=1.0, help="CPUs per replica")
    group.add_argument("--num-gpus", type=float, default=0.0, help="GPUs per replica")


def export_settings(args: argparse.Namespace) -> Settings:
    """Put the given flags into the environment as ``LLMI3D_*``; return the validated settings."""
    environ = os.environ
    for name in Settings.model_fields:
        value = getattr(args, name, None)
        if value is None:
            continue
        if isinstance(value, bool):
            value = "true" if value else "false"
        environ[f"LLMI3D_{name.upper()}"] = str(value)
    if "LLMI3D_MODEL" not in environ:
        environ["LLMI3D_MODEL"] = default_model()
    return Settings()


def default_model() -> str:
    # model.loaders.checkpoint.resolve_checkpoint's shipped folder; not imported here: `llmi3d
    # --help`
    # should not wait for torch
    if (DEFAULT_CHECKPOINT / "default.safetensors").is_file():
        return "default"
    logger.warning(
        "no shipped checkpoint at %s; serving the random-weight 'tiny' model instead",
        DEFAULT_CHECKPOINT / "default.safetensors",
    )
    return "tiny"


def run(args: argparse.Namespace) -> int:
    try:
        settings = export_settings(args)
    except ValidationError as exc:
        for error in exc.errors(include_url=False):
            field = ".".join(map(str, error["loc"]))
            logger.error("invalid setting %s: %s", field, error["msg"])
        return 2
    if getattr(args, "ray", False):
        return run_on_ray(args, settings)
    logger.info("serving %r on http://%s:%d", settings.model, settings.host, settings.port)
    run_uvicorn(
        "service.main:create_app",
        settings,
        factory=True,
        host=settings.host,
        port=settings.port,
        workers=settings.workers,
    )
    return 0


def run_on_ray(args: argparse.Namespace, settings: Settings) -> int:
    try:
        from service.ray_serve import RayOptions, serve_on_ray
    except ModuleNotFoundError as exc:
        logger.error("--ray needs Ray Serve: pip install 'llmi3d[ray]' (%s)", exc)
        return 2
    try:
        options = RayOptions(
            replicas=args.replicas,
            max_replicas=args.max_replicas,
            target_ongoing_requests=args.target_ongoing_requests,
            num_cpus=args.num_cpus,
            num_gpus=args.num_gpus,
            address=args.ray_address,
        )
    except ValueError as exc:
        logger.error("invalid Ray option: %s", exc)
        return 2
    return serve_on_ray(settings, options)


def run_uvicorn(app: Any, settings: Settings | None = None, **options: Any) -> None:
    """``uvicorn.run`` that returns normally after a graceful SIGTERM shutdown.

    uvicorn re-raises the signal it shut down on once it is done; with this process's own
    SIGTERM handler in place that re-raise is absorbed, so a drained server exits 0 (what
    Docker and Kubernetes expect from a clean stop) instead of dying by the signal.
    """
    from service.server import run_server

    stopped: list[int] = []
    previous = signal.signal(signal.SIGTERM, lambda signum, frame: stopped.append(signum))
    try:  # the limits below the app and the chat drain on SIGTERM: service/server.py
        run_server(app, settings or Settings(), **options)
    finally:
        signal.signal(signal.SIGTERM, previous)
    if stopped:
        logger.info("stopped by SIGTERM after a graceful shutdown")
