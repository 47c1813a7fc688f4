"""``llmi3d ground`` and ``llmi3d chat``: the command-line clients (DESIGN §4–5).

``llmi3d ground IMAGE --text ...`` grounds a caption in 3D, against a server (``--url``) or with
the model in-process (no ``--url``; ``--model`` picks it); ``llmi3d chat IMAGE`` is an
interactive, streaming VQA chat over the server's WebSocket ``/chat``.

Exit codes: 0 ok, 1 the server (or the model) refused the request, 2 usage error (bad
arguments, unreadable image), 3 the server could not be reached.
"""

from __future__ import annotations

import argparse
import asyncio
import importlib
import json
import math
import os
import sys
from collections.abc import Callable
from typing import Any, TextIO

from clients.errors import ConnectionFailed, LLMI3DError, ProblemError
from clients.images import encode_image, save_rgb, to_rgb_array

EXIT_OK, EXIT_PROBLEM, EXIT_USAGE, EXIT_CONNECTION = 0, 1, 2, 3
DEFAULT_URL = "http://127.0.0.1:8000"

GROUND_EPILOG = """\
examples:
  # in-process with the shipped model, default 60° FOV, overlay written to a PNG
  llmi3d ground 000007.png --text "the car" --out overlay.png

  # against a server, KITTI intrinsics, a 2D box prompt, JSON on stdout
  llmi3d ground 000007.png --text "this car" --box 565,175,617,225 \\
      --fx 721.54 --fy 721.54 --cx 609.56 --cy 172.85 --url http://127.0.0.1:8000 --json

  # a point prompt and a field of view; the API key from the environment
  LLMI3D_API_KEY=... llmi3d ground street.jpg --text "the cyclist" --point 343,194 \\
      --fov 90 --url https://llmi3d.example.com

exit codes: 0 ok, 1 the server/model refused the request, 2 usage error, 3 connection error
"""

CHAT_EPILOG = """\
examples:
  llmi3d chat 000007.png --url http://127.0.0.1:8000
  llmi3d chat 000007.png --fov 80 --api-key "$KEY"
  printf 'how far is the car?\\n/quit\\n' | llmi3d chat 000007.png

in the chat: type a question and press Enter; the answer streams in and a grounded box is
printed with its depth. /history shows the turns, /help the commands, /quit (or Ctrl-D) ends.
Ctrl-C while an answer streams cancels it.

exit codes: 0 ok, 1 the server refused the session, 2 usage error, 3 connection error
"""


class UsageError(Exception):
    """A bad argument found after parsing (exit code 2)."""


def _numbers(count: int, what: str) -> Callable[[str], tuple[float, ...]]:
    def parse(text: str) -> tuple[float, ...]:
        try:
            values = tuple(float(part) for part in text.split(","))
        except ValueError:
            values = ()
        if len(values) != count or not all(math.isfinite(v) for v in values):
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
        return values

    return parse


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return value


def _add_camera_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group(
        "camera", "intrinsics in pixels of IMAGE (default: 60° horizontal FOV, centred)"
    )
    group.add_argument("--fx", type=_positive, help="focal length x, px")
    group.add_argument("--fy", type=_positive, help="focal length y, px (default: fx)")
    group.add_argument("--cx", type=float, help="principal point x, px (default: width / 2)")
    group.add_argument("--cy", type=float, help="principal point y, px (default: height / 2)")
    group.add_argument("--fov", type=_positive, metavar="DEG", help="horizontal field of view")
    group.add_argument(
        "--ground-plane",
        type=float,
        nargs=4,
        metavar=("A", "B", "C", "D"),
        help="the ground a X + b Y + c Z + d = 0 in camera metres, e.g. 0 -1 0 1.65 for a level "
        "camera 1.65 m up: boxes are moved along their rays to rest on it",
    )


def _add_server_arguments(parser: argparse.ArgumentParser, url_help: str) -> None:
    parser.add_argument("--url", help=url_help)
    parser.add_argument(
        "--api-key",
        default=os.environ.get("LLMI3D_API_KEY"),
        help="API key (default: $LLMI3D_API_KEY), sent as Authorization: Bearer",
    )
    parser.add_argument("--timeout", type=_positive, default=60.0, help="seconds (default 60)")


def camera_from_args(
    args: argparse.Namespace, size: Callable[[], tuple[int, int]]
) -> dict[str, Any] | None:
    """The request's ``camera`` object from the flags; ``UsageError`` on a bad combination.
    ``size()`` gives the image's (width, height), asked only for a default principal point."""
    camera = _intrinsics_from_args(args, size)
    plane = getattr(args, "ground_plane", None)
    if plane is None:
        return camera
    if not all(math.isfinite(v) for v in plane):
        raise UsageError(f"--ground-plane must be finite, got {plane}")
    return {**(camera or {}), "ground_plane": list(plane)}


def _intrinsics_from_args(
    args: argparse.Namespace, size: Callable[[], tuple[int, int]]
) -> dict[str, Any] | None:
    pinhole = (args.fx, args.fy, args.cx, args.cy)
    if args.fov is not None:
        if any(v is not None for v in pinhole):
            raise UsageError("give either --fov or --fx/--fy/--cx/--cy, not both")
        if not args.fov < 180:
            raise UsageError(f"--fov must be below 180 degrees, got {args.fov:g}")
        return {"fov_deg": args.fov}
    if all(v is None for v in pinhole):
        return None
    if args.fx is None:
        raise UsageError("--fy/--cx/--cy need --fx")
    return {
        "fx": args.fx,
        "fy": args.fy if args.fy is not None else args.fx,
        "cx": args.cx if args.cx is not None else size()[0] / 2,
        "cy": args.cy if args.cy is not None else size()[1] / 2,
    }


def _size_of(encoded: Any, path: str) -> tuple[int, int]:
    try:
        return encoded.size
    except ValueError as exc:
        raise UsageError(f"cannot read {path!r} as an image ({exc})") from exc


def _check_image_arg(path: str) -> None:
    if not os.path.isfile(path):
        raise UsageError(f"image file not found: {path!r}")


def _fail(command: str, message: str, code: int, stream: TextIO | None = None) -> int:
    (stream or sys.stderr).write(f"llmi3d {command}: error: {message}\n")
    return code


# --------------------------------------------------------------------------- ground


def add_ground_command(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "ground",
        help="ground a caption in 3D (server or in-process)",
        description="Find the object a caption describes and print its 3D box.",
        epilog=GROUND_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("image", metavar="IMAGE", help="image file (PNG, JPEG, WebP, BMP, TIFF)")
    parser.add_argument("--text", required=True, help="caption (or the question, --task vqa)")
    parser.add_argument("--task", choices=("ground", "vqa"), default="ground")
    prompt = parser.add_mutually_exclusive_group()
    prompt.add_argument(
        "--box", type=_numbers(4, "x1,y1,x2,y2"), metavar="X1,Y1,X2,Y2", help="2D box prompt, px"
    )
    prompt.add_argument("--point", type=_numbers(2, "x,y"), metavar="X,Y", help="2D point, px")
    _add_camera_arguments(parser)
    _add_server_arguments(parser, "server base URL; without it the model runs in-process")
    parser.add_argument(
        "--model",
        help="in-process model: registry name or .safetensors path (default: 'default'); "
        "not with --url",
    )
    parser.add_argument("--out", metavar="PNG", help="write the image with the 3D boxes drawn")
    parser.add_argument("--json", action="store_true", help="print the response JSON")
    parser.set_defaults(func=run_ground)


def _ground_remote(args: argparse.Namespace, camera: dict[str, Any] | None) -> Any:
    from clients.sdk import GroundingClient

    with GroundingClient(args.url, api_key=args.api_key, timeout=args.timeout) as client:
        return client.ground(
            args.image, camera, text=args.text, box=args.box, point=args.point, task=args.task
        )


def _ground_local(args: argparse.Namespace, camera: dict[str, Any] | None, rgb: Any) -> Any:
    """The server's pipeline in-process (``service.grounding``: same checks and response).

    Imported by name: the SDK (``llmi3d[client]``) never imports the server, torch or the model.
    """
    import pydantic

    from clients.results import GroundingResult
    from service.protocol import GroundParams

    grounding = importlib.import_module("service.grounding")
    try:
        params = GroundParams.model_validate(
            {
                "camera": camera,
                "prompt": {"text": args.text, "box_2d": args.box, "point_2d": args.point},
                "task": args.task,
                "include": ["corners_2d", "corners_3d"],
            }
        )
    except pydantic.ValidationError as exc:
        raise UsageError("; ".join(e["msg"] for e in exc.errors())) from exc
    try:
        grounder = grounding.load_grounder(args.model or "default")
    except (ValueError, FileNotFoundError) as exc:
        raise LocalProblem(503, "Model Unavailable", str(exc)) from exc
    try:
        response = grounding.ground_local(grounder, params, rgb)
    except grounding.ProblemError as exc:
        raise LocalProblem(exc.status, exc.title, exc.detail) from exc
    return GroundingResult(response)


class LocalProblem(Exception):
    """What the server would have answered with a problem document, in-process."""

    def __init__(self, status: int, title: str, detail: str) -> None:
        super().__init__(f"{status} {title}: {detail}")


def format_result(result: Any) -> str:
    """A human summary of a `GroundingResult`: one line per detection."""
    response = result.response
    camera = response.camera
    lines = [
        f"{response.model} · {len(response.detections)} detection(s) · camera {camera.source} "
        f"(fx {camera.fx:.1f}, fy {camera.fy:.1f}, cx {camera.cx:.1f}, cy {camera.cy:.1f}) · "
        f"{response.timing_ms.total:.0f} ms"
    ]
    if response.answer is not None:
        lines.append(f"answer: {response.answer}")
    if (how := getattr(response, "resolution", None)) is not None:
        lines.append(describe_resolution(how))
    for index, det in enumerate(response.detections, start=1):
        x, y, z = det.box_3d.center
        size = det.box_3d.size
        R = det.box_3d.rotation.matrix
        yaw = math.degrees(math.atan2(R[0][2], R[0][0]))  # rotation about camera y
        lines.append(
            f"  {index}. {det.label!r}: depth {det.depth:.2f} m, center ({x:.2f}, {y:.2f}, "
            f"{z:.2f}) m, size l×w×h {size.length:.2f}×{size.width:.2f}×{size.height:.2f} m, "
            f"yaw {yaw:.0f}°, 2D center ({det.center_2d[0]:.1f}, {det.center_2d[1]:.1f}) px"
        )
    return "\n".join(lines)


def describe_resolution(how: Any) -> str:
    """How a caption's first detection was chosen among its candidates, or why none was."""
    category = how.category or "object"
    if how.reason is not None:
        return f"not found ({how.n_candidates} {category} candidate(s)): {how.reason}"
    note = f"; {how.note}" if how.note else ""
    fitted = ""
    if how.box_2d is not None:
        fitted = ", fitted to the 2D box ({:.0f}, {:.0f}, {:.0f}, {:.0f}) px".format(*how.box_2d)
    return (
        f"chosen: 1. the {how.relation} of {how.n_candidates} {category} candidate(s)"
        f"{fitted} (the others follow){note}"
    )


def run_ground(args: argparse.Namespace) -> int:
    try:
        _check_image_arg(args.image)
        if args.url and args.model:
            raise UsageError("--model runs the model in-process; it cannot be used with --url")
        if args.url and not args.url.startswith(("http://", "https://")):
            raise UsageError(f"--url must start with http:// or https://, got {args.url!r}")
        rgb = None
        if not args.url or args.out:  # pixels in hand: in-process model, or an overlay to draw
            try:
                rgb = to_rgb_array(args.image)  # (H, W, 3): a bad file is a usage error
            except ValueError as exc:
                raise UsageError(f"cannot read {args.image!r} as an image ({exc})") from exc
        try:
            encoded = encode_image(args.image)  # sent as is with --url; decoded only for size
        except ValueError as exc:
            raise UsageError(f"cannot read {args.image!r} as an image ({exc})") from exc
        camera = camera_from_args(args, lambda: _size_of(encoded, args.image))
        result = _ground_remote(args, camera) if args.url else _ground_local(args, camera, rgb)
    except UsageError as exc:
        return _fail("ground", str(exc), EXIT_USAGE)
    except ConnectionFailed as exc:
        return _fail("ground", str(exc), EXIT_CONNECTION)
    except (ProblemError, LocalProblem) as exc:
        return _fail("ground", str(exc), EXIT_PROBLEM)
    except LLMI3DError as exc:
        return _fail("ground", str(exc), EXIT_PROBLEM)
    if args.out:
        try:
            save_rgb(args.out, result.draw(rgb, color_order="rgb"))
        except ValueError as exc:
            return _fail("ground", str(exc), EXIT_USAGE)
    if args.json:
        sys.stdout.write(json.dumps(result.to_dict(), indent=2) + "\n")
    else:
        sys.stdout.write(format_result(result) + "\n")
        if args.out:
            sys.stdout.write(f"overlay written to {args.out}\n")
    return EXIT_OK


# --------------------------------------------------------------------------- chat


def add_chat_command(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "chat",
        help="interactive VQA chat about an image (streaming, over WebSocket /chat)",
        description="Ask questions about an image; answers stream in, boxes are printed.",
        epilog=CHAT_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("image", metavar="IMAGE", help="image file (PNG, JPEG, WebP, BMP, TIFF)")
    _add_camera_arguments(parser)
    _add_server_arguments(
        parser, f"server base URL (default: $LLMI3D_URL or {DEFAULT_URL}); ws:// also works"
    )
    parser.set_defaults(func=run_chat)


CHAT_HELP = "commands: /history  /help  /quit   (Ctrl-C cancels a streaming answer)\n"


async def _chat_loop(args: argparse.Namespace, camera: dict[str, Any] | None, out: TextIO) -> int:
    from clients.chat import ChatSession, DetectionEvent, Done, TextDelta

    async with ChatSession(args.url, api_key=args.api_key, open_timeout=args.timeout) as chat:
        await chat.set_image(args.image, camera)
        out.write(f"connected to {chat.url} · type a question, /help for commands\n")
        out.flush()
        while True:
            try:
                line = await asyncio.to_thread(_read_line)
            except EOFError:
                return EXIT_OK
            text = line.strip()
            if not text:
                continue
            if text in ("/quit", "/exit"):
                return EXIT_OK
            if text == "/help":
                out.write(CHAT_HELP)
                continue
            if text == "/history":
                for user, assistant in chat.history:
                    out.write(f"you: {user}\nllmi3d: {assistant}\n")
                continue
            out.write("llmi3d: ")
            out.flush()
            try:
                async for event in chat.ask(text):
                    if isinstance(event, TextDelta):
                        out.write(event.text)
                    elif isinstance(event, DetectionEvent):
                        det = event.detection
                        x, y, z = det.box_3d.center
                        out.write(
                            f"\n  [box] {det.label!r} depth {det.depth:.2f} m, "
                            f"center ({x:.2f}, {y:.2f}, {z:.2f}) m"
                        )
                    elif isinstance(event, Done) and event.cancelled:
                        out.write(" [cancelled]")
                    out.flush()
            except ProblemError as exc:
                out.write(f"\n[error] {exc}")
            except KeyboardInterrupt:  # pragma: no cover - interactive only
                await chat.cancel()
                out.write(" [cancelled]")
            out.write("\n")
            out.flush()


def _read_line() -> str:
    if sys.stdin.isatty():
        return input("> ")
    line = sys.stdin.readline()
    if not line:
        raise EOFError
    return line


def run_chat(args: argparse.Namespace) -> int:
    args.url = args.url or os.environ.get("LLMI3D_URL") or DEFAULT_URL
    try:
        _check_image_arg(args.image)
        if not args.url.startswith(("http://", "https://", "ws://", "wss://")):
            raise UsageError(f"--url must be http(s):// or ws(s)://, got {args.url!r}")
        encoded = encode_image(args.image)
        try:
            encoded.size  # noqa: B018 - decodes once: a bad file is a usage error here
        except ValueError as exc:
            raise UsageError(f"cannot read {args.image!r} as an image ({exc})") from exc
        camera = camera_from_args(args, lambda: encoded.size)
        return asyncio.run(_chat_loop(args, camera, sys.stdout))
    except UsageError as exc:
        return _fail("chat", str(exc), EXIT_USAGE)
    except ValueError as exc:
        return _fail("chat", str(exc), EXIT_USAGE)
    except ConnectionFailed as exc:
        return _fail("chat", str(exc), EXIT_CONNECTION)
    except LLMI3DError as exc:
        return _fail("chat", str(exc), EXIT_PROBLEM)
    except KeyboardInterrupt:
        return EXIT_OK
