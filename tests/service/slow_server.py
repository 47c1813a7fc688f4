"""Run the app under ``run_uvicorn`` (as ``llmi3d serve`` does) with a gated tiny model.

    python tests/service/slow_server.py --port 8123 --ground-gate /tmp/open [--workers 2]

Used by test_drain.py: the gated forward (``--ground-gate``: batches wait until that file
exists; ``--step-gate``: chat steps do) keeps accepted requests queued and running until the
test has sent SIGTERM and opens the gate. ``--trace-dir`` gets an empty file
``<pid>-<prompt text>`` for every request the model has prepared (accepted, in some worker)
and ``ready-<pid>`` for every worker that turned ready.
With ``--workers`` > 1 each worker process builds the app from ``SLOW_SERVER_ARGS``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from servicekit import SlowGrounder, tiny_settings

from model.pipeline.grounder import Grounder
from service.cli import run_uvicorn
from service.main import create_app
from service.settings import Settings

ENV = "SLOW_SERVER_ARGS"


class TracingGrounder(SlowGrounder):
    """``SlowGrounder`` that marks each prepared request in ``trace_dir`` (seen across
    processes)."""

    def __init__(self, inner: Any, trace_dir: Path | None, **kwargs: Any) -> None:
        super().__init__(inner, **kwargs)
        self.trace_dir = trace_dir

    def prepare(self, item: Any) -> Any:
        prepared = super().prepare(item)
        if self.trace_dir is not None and item.text != "warm-up":
            (self.trace_dir / f"{os.getpid()}-{item.text}").touch()
        return prepared


def parse(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    parser.add_argument("--port", type=int, required=True)
    parser.add_argument("--delay", type=float, default=0.0)
    parser.add_argument("--max-batch-size", type=int, default=2)
    parser.add_argument("--drain-timeout-s", type=float, default=30.0)
    parser.add_argument("--step-gate", type=Path, help="chat steps wait for this file")
    parser.add_argument("--ground-gate", type=Path, help="ground batches wait for this file")
    parser.add_argument("--trace-dir", type=Path, help="prepared requests are marked here")
    parser.add_argument("--workers", type=int, default=1, help="uvicorn worker processes")
    return parser.parse_args(argv)


def settings_of(args: argparse.Namespace) -> Settings:
    return tiny_settings(
        port=args.port,
        max_batch_size=args.max_batch_size,
        drain_timeout_s=args.drain_timeout_s,
        workers=args.workers,
        # prepare in this process, on the tracing grounder (a pool would prepare on its own)
        preprocess_processes=0,
    )


def app_from_env() -> Any:
    """The app factory each worker process calls (``--workers`` > 1)."""
    args = parse(json.loads(os.environ[ENV]))
    grounder = TracingGrounder(
        Grounder.from_pretrained("tiny"),
        args.trace_dir,
        delay=args.delay,
        step_gate=args.step_gate,
        ground_gate=args.ground_gate,
    )
    app = create_app(settings_of(args), grounder=grounder)
    if args.trace_dir is not None:  # the last startup hook: the worker is ready once it ran
        marker = args.trace_dir / f"ready-{os.getpid()}"
        app.state.startup_hooks.append(lambda _app: marker.touch())
    return app


def main() -> None:
    os.environ[ENV] = json.dumps(sys.argv[1:])
    args = parse()
    settings = settings_of(args)
    app: Any = "slow_server:app_from_env" if args.workers > 1 else app_from_env()
    run_uvicorn(
        app,
        settings,
        factory=args.workers > 1,
        host="127.0.0.1",
        port=args.port,
        workers=args.workers,
        log_level="info",
        timeout_graceful_shutdown=round(args.drain_timeout_s),
    )


if __name__ == "__main__":
    main()
