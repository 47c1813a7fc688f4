"""Run the app under ``uvicorn.run`` (as ``llmi3d serve`` does) with a slowed-down tiny model.

    python tests/service/slow_server.py --port 8123 --delay 0.3 [--max-batch-size 2]

Used by test_drain.py: the slow forward keeps accepted requests in flight long enough to send
SIGTERM while they are queued and running.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from servicekit import SlowGrounder, tiny_settings

from model.inference import Grounder
from service.cli import run_uvicorn
from service.main import create_app


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--port", type=int, required=True)
    parser.add_argument("--delay", type=float, default=0.3)
    parser.add_argument("--max-batch-size", type=int, default=2)
    parser.add_argument("--drain-timeout-s", type=float, default=30.0)
    parser.add_argument("--step-gate", type=Path, help="chat steps wait for this file")
    args = parser.parse_args()
    settings = tiny_settings(
        port=args.port, max_batch_size=args.max_batch_size, drain_timeout_s=args.drain_timeout_s
    )
    grounder = SlowGrounder(Grounder.from_pretrained("tiny"), args.delay, args.step_gate)
    app = create_app(settings, grounder=grounder)
    run_uvicorn(
        app,
        settings,
        host="127.0.0.1",
        port=args.port,
        log_level="info",
        timeout_graceful_shutdown=round(args.drain_timeout_s),
    )


if __name__ == "__main__":
    main()
