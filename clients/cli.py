"""The `llmi3d` command line: one parser, subcommands registered beside the code they run.

llmi3d serve   [--model NAME_OR_PATH] [--host] [--port] [--workers]     (service/cli.py)
llmi3d ground  IMAGE --text "..." [--box ...] [--point ...] [--url ...]  (clients/commands.py)
llmi3d chat    IMAGE [--url ...]                                          (clients/commands.py)
llmi3d train   ...                                                        (model/cli.py)
llmi3d eval    --model NAME_OR_PATH --data synthetic:SEED:N [--json]      (model/cli.py)
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence

# (module, function) pairs; each function adds one subcommand and sets `func=run(args) -> int`.
_COMMANDS: tuple[tuple[str, str], ...] = (
    ("service.cli", "add_serve_command"),
    ("clients.commands", "add_ground_command"),
    ("clients.commands", "add_chat_command"),
    ("model.cli", "add_train_command"),
    ("model.cli", "add_eval_command"),
)


# What `pip install 'llmi3d[server]'` adds; without it serve / train / eval are not offered.
_SERVER_PACKAGES = frozenset(
    {"torch", "fastapi", "starlette", "uvicorn", "pydantic_settings", "cv2", "safetensors"}
)
logger = logging.getLogger(__name__)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="llmi3d",
        description="LLMI3D: 3D grounding from a single image — serve, query, train, evaluate.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for module_name, function_name in _COMMANDS:
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:  # the SDK alone (llmi3d[client]): no server, model
            if exc.name is None or exc.name.split(".")[0] not in _SERVER_PACKAGES:
                raise
            logger.debug("llmi3d %s needs the server install (%s)", module_name, exc.name)
            continue
        getattr(module, function_name)(subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
