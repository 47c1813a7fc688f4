"""Batching benchmark: POST /ground and WebSocket /chat, batched vs not, against LitServe.

DESIGN section 6 and the targets of issue 5. Everything runs on loopback and stops by itself:

1. raw in-process throughput of the model: `Grounder.ground` at batch sizes 1..32 (items/s) and
   `Grounder.start` + `step` decoding at batch 1 and 16 (tokens/s), no server at all;
2. our server (uvicorn, `service.main:create_app`) started twice, `max_batch_size=1` and
   batching on (`--batch`, `--max-wait-ms`); at each concurrency closed-loop clients
   (each sends its next request when the previous answer is back) hit POST /ground over HTTP,
   then the same number of /chat sessions ask questions and count streamed tokens;
3. a peer, LitServe, wrapping the same Grounder with the same `max_batch_size`/`batch_timeout`,
   serving the same /ground work (same JSON body, same detection objects back).

Each point runs for a fixed time (`--seconds`, after a warm-up) and reports throughput and
p50/p99 latency (for chat: aggregate streamed tokens/s and time to first token). Results go to
`bench/results/batching.json` and a plot `bench/results/batching.png`; `--quick` is a smoke run
(tiny model, two concurrencies, short points) written to `batching-quick.*`.

    .venv/bin/python bench/batching.py            # the full run (~8 min on 2 cores)
    .venv/bin/python bench/batching.py --quick    # a smoke run (~1-2 min)
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import contextlib
import json
import math
import os
import platform
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import httpx
import numpy as np
import websockets

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results"
KITTI = ROOT.parent / "shared" / "data" / "kitti_000007" / "000007.png"
if not KITTI.is_file():
    KITTI = Path("/work/shared/data/kitti_000007/000007.png")
KITTI_CAMERA = {"fx": 721.5377, "fy": 721.5377, "cx": 609.5593, "cy": 172.854}
CAPTION = "the white car on the left"
QUESTION = "which car is nearest to the camera?"
CHAT_MAX_NEW_TOKENS = 32


# ---- workload --------------------------------------------------------------------------------


def kitti_jpeg() -> bytes:
    """The KITTI frame (1242x375) as a JPEG, the size a camera client would upload."""
    bgr = cv2.imread(str(KITTI), cv2.IMREAD_COLOR)
    if bgr is None:
        raise SystemExit(f"cannot read {KITTI}")
    ok, buffer = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, 90])
    assert ok
    return buffer.tobytes()


def data_url(jpeg: bytes) -> str:
    return "data:image/jpeg;base64," + base64.b64encode(jpeg).decode()


def ground_body(jpeg: bytes) -> bytes:
    body = {"image": data_url(jpeg), "camera": KITTI_CAMERA, "prompt": {"text": CAPTION}}
    return json.dumps(body).encode()


def default_model() -> str:
    shipped = ROOT / "model" / "checkpoints" / "default.safetensors"
    return "default" if shipped.is_file() else "small"


# ---- statistics ------------------------------------------------------------------------------


def served_run(model: str, args: argparse.Namespace, **measured: Any) -> dict[str, Any]:
    """A served benchmark's results file: the model, the run's threads, rounds and seconds, the
    machine's load average at the end, and what was `measured`."""
    return {
        "model": model,
        "threads": args.threads,
        "rounds": args.rounds,
        "seconds": args.seconds,
        "load_average_at_end": [round(x, 2) for x in os.getloadavg()],
        **measured,
    }


def percentile(values: Sequence[float], q: float) -> float | None:
    return float(np.percentile(values, q)) if values else None


def ms(value: float | None) -> float | None:
    return None if value is None else round(1000 * value, 2)


# ---- 1. raw in-process throughput ------------------------------------------------------------


def raw_throughput(
    model: str, jpeg: bytes, seconds: float, batches: Sequence[int], threads: int
) -> dict:
    """Items/s of `Grounder.ground` per batch size and tokens/s of batched decoding."""
    import torch

    from model.pipeline.grounder import Grounder
    from model.pipeline.processor import GroundingInput

    torch.set_num_threads(threads)
    grounder = Grounder.from_pretrained(model)
    rgb = cv2.cvtColor(
        cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB
    )
    K = np.array([[721.5377, 0, 609.5593], [0, 721.5377, 172.854], [0, 0, 1.0]])
    item = grounder.prepare(GroundingInput(rgb, K, CAPTION))
    question = grounder.prepare(GroundingInput(rgb, K, QUESTION, task="vqa"))
    ground: dict[str, float] = {}
    with torch.inference_mode():
        grounder.ground([item] * 2)  # warm-up
        for b in batches:
            times = _timed(lambda b=b: grounder.ground([item] * b), seconds / len(batches))
            ground[str(b)] = round(b / statistics.median(times), 2)
        decode: dict[str, float] = {}
        for b in (1, 16):  # decoding only (prefill excluded), until the answers end
            live = grounder.start([question] * b)
            tokens, started = 0, time.perf_counter()
            while live:
                grounder.step(live)
                tokens += len(live)
                live = [g for g in live if not g.done]
            decode[str(b)] = round(tokens / (time.perf_counter() - started), 1)
            decode[f"answer_tokens_b{b}"] = tokens // b
    best = max(ground, key=lambda k: ground[k])
    work = serving_work_ms(grounder, jpeg, seconds / 4)
    per_item_ms = sum(work.values()) + 1000 / ground[best]
    return {
        "model": grounder.name,
        "parameters_m": round(sum(p.numel() for p in grounder.model.parameters()) / 1e6, 2),
        "prompt_tokens": len(item.token_ids),
        "ground_items_per_s": ground,
        "ground_batch1_items_per_s": ground["1"],
        "ground_best": {"batch": int(best), "items_per_s": ground[best]},
        "decode_tokens_per_s": decode,
        # per request, one thread, no HTTP: what a server does besides the forward pass
        "serving_work_ms": work,
        "pipeline_one_thread_items_per_s": round(1000 / per_item_ms, 2),
    }


def serving_work_ms(grounder: Any, jpeg: bytes, budget_s: float) -> dict[str, float]:
    """Median ms of each per-request step around the forward pass (parse, decode, prepare,
    response geometry), run in-process on the benchmark's thread."""
    from model.pipeline.processor import GroundingInput
    from service.images import decode_data_url, decode_image
    from service.protocol import GroundRequest
    from service.request_geometry import resolve_camera
    from service.responses import detection_from_prediction
    from service.settings import Settings

    settings, body = Settings(), ground_body(jpeg)
    request = GroundRequest.model_validate_json(body)
    data = decode_data_url(request.image)
    pixels = decode_image(data, settings)
    K, _ = resolve_camera(request.camera, pixels.shape[1], pixels.shape[0])
    item = GroundingInput(pixels, K, request.prompt.text)
    box = grounder.ground([grounder.prepare(item)])[0]
    steps: dict[str, Callable[[], Any]] = {
        "parse_json_and_base64": lambda: decode_data_url(
            GroundRequest.model_validate_json(body).image
        ),
        "decode_image": lambda: decode_image(data, settings),
        "prepare": lambda: grounder.prepare(item),
        "detection_geometry": lambda: detection_from_prediction(box, K, 1242, 375, set()),
    }
    return {
        name: round(1000 * statistics.median(_timed(fn, budget_s / len(steps))), 3)
        for name, fn in steps.items()
    }


def _timed(fn: Callable[[], Any], budget_s: float, min_reps: int = 3) -> list[float]:
    times: list[float] = []
    deadline = time.perf_counter() + budget_s
    while len(times) < min_reps or time.perf_counter() < deadline:
        started = time.perf_counter()
        fn()
        times.append(time.perf_counter() - started)
        if len(times) >= 200:
            break
    return times


# ---- servers ---------------------------------------------------------------------------------


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@dataclass
class Process:
    name: str
    proc: subprocess.Popen[bytes]
    base: str  # http://127.0.0.1:port
    log: Path

    def stop(self) -> None:
        """SIGTERM to the server's own process group (LitServe forks workers), then SIGKILL."""
        group = self.proc.pid  # start_new_session=True: the group id is the server's pid
        with contextlib.suppress(ProcessLookupError):
            os.killpg(group, signal.SIGTERM)
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.proc.wait(30)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and _group_alive(group):
            time.sleep(0.2)
        with contextlib.suppress(ProcessLookupError):
            os.killpg(group, signal.SIGKILL)
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.proc.wait(10)


def _group_alive(group: int) -> bool:
    try:
        os.killpg(group, 0)
    except ProcessLookupError:
        return False
    return True


def start_ours(
    model: str,
    max_batch: int,
    max_wait_ms: float,
    threads: int,
    log_dir: Path,
    preprocess_processes: int = 0,
    settings: dict[str, str] | None = None,
) -> Process:
    """`settings`: more LLMI3D_* variables for the server, over the ones set here."""
    port = free_port()
    env = {
        **os.environ,
        "LLMI3D_PREPROCESS_PROCESSES": str(preprocess_processes),
        "LLMI3D_MODEL": model,
        "LLMI3D_THREADS": str(threads),
        "LLMI3D_MAX_BATCH_SIZE": str(max_batch),
        "LLMI3D_MAX_WAIT_MS": str(max_wait_ms),
        "LLMI3D_MAX_QUEUE": "1024",
        "LLMI3D_REQUEST_TIMEOUT_S": "300",
        "LLMI3D_CHAT_MAX_SESSIONS": "256",
        "LLMI3D_CHAT_MAX_NEW_TOKENS": str(CHAT_MAX_NEW_TOKENS),
        "LLMI3D_LOG_LEVEL": "warning",
        **(settings or {}),
    }
    # `llmi3d serve` itself: the limits below the app (service/server.py) are measured too
    command = [
        sys.executable, "-m", "clients.cli", "serve",
        "--host", "127.0.0.1", "--port", str(port), "--log-level", "warning",
    ]  # fmt: skip
    return _spawn(f"ours-b{max_batch}", command, env, port, "/health/ready", log_dir)


def start_litserve(
    model: str, max_batch: int, max_wait_ms: float, threads: int, log_dir: Path
) -> Process:
    port = free_port()
    env = {**os.environ, "LLMI3D_MODEL": model, "LLMI3D_THREADS": str(threads)}
    command = [
        sys.executable, str(Path(__file__).resolve()), "--litserve-worker",
        "--port", str(port), "--batch", str(max_batch),
        "--max-wait-ms", str(max_wait_ms),
    ]  # fmt: skip
    return _spawn(f"litserve-b{max_batch}", command, env, port, "/health", log_dir)


def _spawn(
    name: str, command: list[str], env: dict[str, str], port: int, health: str, log_dir: Path
) -> Process:
    log = log_dir / f"{name}.log"
    with log.open("wb") as out:
        proc = subprocess.Popen(
            command, env=env, cwd=ROOT, stdout=out, stderr=subprocess.STDOUT,
            start_new_session=True,
        )  # fmt: skip
    server = Process(name, proc, f"http://127.0.0.1:{port}", log)
    deadline = time.monotonic() + 180
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise SystemExit(f"{name} exited with {proc.returncode}; see {log}")
        try:
            if httpx.get(server.base + health, timeout=2).status_code == 200:
                return server
        except httpx.HTTPError:
            pass
        time.sleep(0.25)
    server.stop()
    raise SystemExit(f"{name} did not become ready; see {log}")


# ---- 2. closed-loop HTTP clients ---------------------------------------------------------------


@dataclass
class Window:
    """The measured interval of one point: after the warm-up, until the stop time."""

    start: float
    stop: float

    def holds(self, t: float) -> bool:
        return self.start <= t <= self.stop


async def ground_point(
    url: str, body: bytes, concurrency: int, warmup_s: float, seconds: float
) -> dict[str, Any]:
    now = time.perf_counter()
    window = Window(now + warmup_s, now + warmup_s + seconds)
    latencies: list[float] = []
    batch_sizes: list[int] = []
    errors: dict[str, int] = {}
    headers = {"content-type": "application/json"}
    limits = httpx.Limits(max_connections=concurrency, max_keepalive_connections=concurrency)

    async def client(http: httpx.AsyncClient) -> None:
        while time.perf_counter() < window.stop:
            started = time.perf_counter()
            try:
                response = await http.post(url, content=body, headers=headers)
                status = str(response.status_code)
            except httpx.HTTPError as exc:
                status, response = type(exc).__name__, None
            ended = time.perf_counter()
            if not window.holds(ended):
                continue
            if status == "200" and response is not None:
                latencies.append(ended - started)
                size = response.json().get("batch_size")
                if isinstance(size, int):
                    batch_sizes.append(size)
            else:
                errors[status] = errors.get(status, 0) + 1

    async with httpx.AsyncClient(timeout=300, limits=limits) as http:
        await asyncio.gather(*(client(http) for _ in range(concurrency)))
    return {
        "concurrency": concurrency,
        "requests": len(latencies),
        "throughput_rps": round(len(latencies) / seconds, 2),
        "p50_ms": ms(percentile(latencies, 50)),
        "p99_ms": ms(percentile(latencies, 99)),
        "mean_batch_size": round(statistics.mean(batch_sizes), 2) if batch_sizes else None,
        "errors": errors,
    }


async def chat_point(
    url: str,
    image: str,
    sessions: int,
    warmup_s: float,
    seconds: float,
    question: str = QUESTION,
) -> dict[str, Any]:
    """`sessions` WebSockets, each asking `question` again and again until the stop time."""
    now = time.perf_counter()
    window = Window(now + warmup_s, now + warmup_s + seconds)
    token_times: list[float] = []  # arrival of each streamed token (deltas + the box step)
    ttfts: list[float] = []
    answers: list[float] = []
    errors: dict[str, int] = {}

    async def session(i: int) -> None:
        try:
            async with websockets.connect(url, max_size=None, open_timeout=120) as ws:
                await ws.recv()  # session.created
                update = json.dumps(
                    {"type": "session.update", "image": image, "camera": KITTI_CAMERA}
                )
                turn = 0
                while time.perf_counter() < window.stop:
                    turn += 1
                    # A fresh image each turn clears the history: every question costs the
                    # same prefill, whatever the number of sessions (a growing history would
                    # make one busy session pay for ever longer prompts).
                    await ws.send(update)
                    await ws.recv()  # session.updated
                    rid = f"s{i}-{turn}"
                    text = f"{question} ({turn})"
                    started = time.perf_counter()
                    await ws.send(
                        json.dumps({"type": "chat.message", "text": text, "request_id": rid})
                    )
                    first = None
                    while True:
                        frame = json.loads(await ws.recv())
                        now = time.perf_counter()
                        kind = frame["type"]
                        if kind in ("response.text.delta", "response.done"):
                            token_times.append(now)
                            first = first or now
                        if kind == "error":
                            status = str(frame["error"]["status"])
                            errors[status] = errors.get(status, 0) + 1
                            break
                        if kind == "response.done":
                            if window.holds(now):
                                ttfts.append((first or now) - started)
                                answers.append(now - started)
                            break
        except (OSError, websockets.WebSocketException) as exc:
            errors[type(exc).__name__] = errors.get(type(exc).__name__, 0) + 1

    await asyncio.gather(*(session(i) for i in range(sessions)))
    tokens = sum(1 for t in token_times if window.holds(t))
    return {
        "sessions": sessions,
        "answers": len(answers),
        "answers_per_s": round(len(answers) / seconds, 3),
        "tokens_per_s": round(tokens / seconds, 2),
        "ttft_p50_ms": ms(percentile(ttfts, 50)),
        "ttft_p99_ms": ms(percentile(ttfts, 99)),
        "answer_p50_ms": ms(percentile(answers, 50)),
        "errors": errors,
    }


# ---- 3. LitServe peer ---------------------------------------------------------------------------


try:  # the `bench` extra; without it the peer is skipped
    import litserve as ls
except ImportError:  # pragma: no cover
    ls = None

if ls is not None:

    class GroundAPI(ls.LitAPI):
        """POST /predict: the same Grounder, image decode, checks and detection objects as ours.

        Module level so that LitServe's spawned inference process can unpickle it; the model
        and thread count come from the environment (`LLMI3D_MODEL`, `LLMI3D_THREADS`).
        """

        def setup(self, device: str) -> None:
            import torch

            from model.pipeline.grounder import Grounder
            from service.settings import Settings

            torch.set_num_threads(int(os.environ.get("LLMI3D_THREADS", "1")))
            self.grounder = Grounder.from_pretrained(os.environ["LLMI3D_MODEL"])
            self.settings = Settings()

        # No annotations on `request` and on encode_response's return: LitServe builds its
        # FastAPI endpoint from them, and under `from __future__ import annotations` they are
        # strings it cannot resolve (every request would be a 422).
        def decode_request(self, request):  # type: ignore[no-untyped-def]
            from model.pipeline.processor import GroundingInput
            from service.images import decode_data_url, decode_image
            from service.protocol import GroundRequest
            from service.request_geometry import check_prompt_geometry, resolve_camera

            body = GroundRequest.model_validate(request)
            pixels = decode_image(decode_data_url(body.image), self.settings)  # (H, W, 3)
            height, width = pixels.shape[:2]
            K, _ = resolve_camera(body.camera, width, height)
            check_prompt_geometry(body.prompt, width, height)
            prompt = body.prompt
            item = GroundingInput(pixels, K, prompt.text, prompt.box_2d, prompt.point_2d)
            return self.grounder.prepare(item), K, width, height, set(body.include)

        def predict(self, x: Any) -> Any:
            import torch

            items = x if isinstance(x, list) else [x]
            with torch.inference_mode():
                boxes = self.grounder.ground([prepared for prepared, *_ in items])
            out = list(zip(items, boxes, strict=True))
            return out if isinstance(x, list) else out[0]

        def unbatch(self, output: Any) -> list[Any]:
            return list(output)

        def encode_response(self, output):  # type: ignore[no-untyped-def]
            from service.responses import detection_from_prediction

            (_, K, width, height, include), box = output
            detection = detection_from_prediction(box, K, width, height, include)
            return {"detections": [detection.model_dump(mode="json")]}


def litserve_worker(args: argparse.Namespace) -> int:
    """Serve the LitServe peer on `args.port` (run as a subprocess of the benchmark)."""
    if ls is None:
        raise SystemExit("litserve is not installed: pip install -e '.[bench]'")
    api = GroundAPI(max_batch_size=args.batch, batch_timeout=args.max_wait_ms / 1000)
    server = ls.LitServer(api, accelerator="cpu", workers_per_device=1, timeout=300)
    server.run(port=args.port, log_level="warning", generate_client_file=False)
    return 0


# ---- the run ---------------------------------------------------------------------------------


@dataclass
class Plan:
    model: str
    concurrency: list[int]
    seconds: float
    warmup_s: float
    batch: int
    max_wait_ms: float
    out: Path
    threads: int = 1
    preprocess_processes: int = 0
    repeats: int = 1
    raw_batches: list[int] = field(default_factory=lambda: [1, 2, 4, 8, 16, 32])


def run(plan: Plan) -> dict[str, Any]:
    jpeg = kitti_jpeg()
    body, image = ground_body(jpeg), data_url(jpeg)
    log_dir = Path(tempfile.mkdtemp(prefix="llmi3d-bench-"))  # server logs, for failures
    results: dict[str, Any] = {
        "machine": {
            "cpus": os.cpu_count(),
            "platform": platform.platform(),
            "python": platform.python_version(),
            "load_avg_at_start": [round(x, 2) for x in os.getloadavg()],
            "note": "shared 2-core CPU; other jobs ran at the same time",
        },
        "plan": {
            "model": plan.model,
            "concurrency": plan.concurrency,
            "seconds_per_point": plan.seconds,
            "rounds": plan.repeats,
            "warmup_s": plan.warmup_s,
            "batched": {"max_batch_size": plan.batch, "max_wait_ms": plan.max_wait_ms},
            "torch_threads": plan.threads,
            "preprocess_processes": plan.preprocess_processes,
            "chat_max_new_tokens": CHAT_MAX_NEW_TOKENS,
            "image": "KITTI 000007, 1242x375, JPEG q90",
            "image_bytes": len(jpeg),
        },
    }
    log(f"raw in-process throughput of {plan.model!r}")
    results["raw"] = raw_throughput(
        plan.model, jpeg, 4 * plan.seconds, plan.raw_batches, plan.threads
    )
    log(f"  {results['raw']}")
    # All three servers run side by side and the points interleave (every concurrency on each
    # server in turn, `repeats` rounds): background load on a shared machine then hits them
    # alike, and each figure is the median over the rounds.
    servers: dict[str, Process] = {}
    points: dict[tuple[str, str, int], list[dict[str, Any]]] = {}
    try:
        pre = plan.preprocess_processes
        servers["unbatched"] = start_ours(plan.model, 1, 0.0, plan.threads, log_dir, pre)
        servers["batched"] = start_ours(
            plan.model, plan.batch, plan.max_wait_ms, plan.threads, log_dir, pre
        )
        servers["litserve"] = start_litserve(
            plan.model, plan.batch, plan.max_wait_ms, plan.threads, log_dir
        )
        for round_ in range(plan.repeats):
            for c in plan.concurrency:
                for label, server in servers.items():
                    path = "/predict" if label == "litserve" else "/ground"
                    point = ground_point(server.base + path, body, c, plan.warmup_s, plan.seconds)
                    name = f"[{round_}] {label} {path} c={c}"
                    points.setdefault(("ground", label, c), []).append(_point(name, point))
                for label in ("unbatched", "batched"):
                    url = servers[label].base.replace("http://", "ws://") + "/chat"
                    point = chat_point(url, image, c, plan.warmup_s, plan.seconds)
                    name = f"[{round_}] {label} /chat sessions={c}"
                    points.setdefault(("chat", label, c), []).append(_point(name, point))
    finally:
        for server in servers.values():
            server.stop()
    results["ground"] = {
        label: [_median(points[("ground", label, c)]) for c in plan.concurrency]
        for label in servers
    }
    results["chat"] = {
        label: [_median(points[("chat", label, c)]) for c in plan.concurrency]
        for label in ("unbatched", "batched")
    }
    results["targets"] = targets(results)
    return results


def _median(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """One point from its rounds: the median of every number, the rounds' errors summed."""
    out: dict[str, Any] = {}
    for key, value in runs[0].items():
        if key == "errors":
            errors: dict[str, int] = {}
            for run_ in runs:
                for status, n in run_["errors"].items():
                    errors[status] = errors.get(status, 0) + n
            out[key] = errors
        elif isinstance(value, int | float) and not isinstance(value, bool):
            values = [r[key] for r in runs if r[key] is not None]
            out[key] = round(statistics.median(values), 2) if values else None
        else:
            out[key] = value
    main = "throughput_rps" if "throughput_rps" in out else "tokens_per_s"
    out["rounds"] = [r[main] for r in runs]
    return out


def _point(name: str, coro: Any) -> dict[str, Any]:
    point = asyncio.run(coro)
    log(f"  {name}: {point}")
    return point


def targets(results: dict[str, Any]) -> list[dict[str, Any]]:
    """The issue's targets, each with the measured value and whether it was met."""
    ground, chat, raw = results["ground"], results["chat"], results["raw"]
    best_raw = raw["ground_best"]["items_per_s"]
    batched, unbatched, peer = ground["batched"], ground["unbatched"], ground["litserve"]
    out = []
    saturation = max(p["throughput_rps"] for p in batched)
    out.append(_target(
        "/ground served throughput at saturation / raw best-batch throughput",
        saturation / best_raw, ">= 0.90", saturation / best_raw >= 0.90))  # fmt: skip
    ratios = [
        b["throughput_rps"] / max(u["throughput_rps"], 1e-9)
        for b, u in zip(batched, unbatched, strict=True)
    ]
    out.append(_target(
        "/ground batched / unbatched throughput, worst concurrency", min(ratios), ">= 1.0",
        min(ratios) >= 1.0, per_concurrency=_by_c(batched, ratios)))  # fmt: skip
    p50 = batched[0]["p50_ms"] / unbatched[0]["p50_ms"]
    out.append(_target(
        f"/ground p50 at concurrency {batched[0]['concurrency']}: batched / unbatched",
        p50, "<= 1.05", p50 <= 1.05))  # fmt: skip
    chat_b = {p["sessions"]: p for p in chat["batched"]}
    if 1 in chat_b and 16 in chat_b:
        gain = chat_b[16]["tokens_per_s"] / chat_b[1]["tokens_per_s"]
        out.append(
            _target("/chat tokens/s at 16 sessions / 1 session (batched)", gain, ">= 3", gain >= 3)
        )
    thr = [
        b["throughput_rps"] / max(p["throughput_rps"], 1e-9)
        for b, p in zip(batched, peer, strict=True)
    ]
    p99 = [
        b["p99_ms"] / p["p99_ms"] if b["p99_ms"] and p["p99_ms"] else math.inf
        for b, p in zip(batched, peer, strict=True)
    ]
    out.append(_target(
        "/ground throughput ours / LitServe, worst concurrency", min(thr), "> 1", min(thr) > 1,
        per_concurrency=_by_c(batched, thr)))  # fmt: skip
    out.append(_target(
        "/ground p99 ours / LitServe, worst concurrency", max(p99), "< 1", max(p99) < 1,
        per_concurrency=_by_c(batched, p99)))  # fmt: skip
    return out


def _by_c(points: list[dict[str, Any]], values: list[float]) -> dict[str, float]:
    return {str(p["concurrency"]): round(v, 3) for p, v in zip(points, values, strict=True)}


def _target(name: str, value: float, goal: str, met: bool, **extra: Any) -> dict[str, Any]:
    return {"target": name, "value": round(value, 3), "goal": goal, "met": bool(met), **extra}


def plot(results: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(11, 8))
    ground, chat = results["ground"], results["chat"]
    styles = {"unbatched": "o--", "batched": "o-", "litserve": "s:"}
    colours = {"unbatched": "C0", "batched": "C1", "litserve": "C2"}
    names = {"unbatched": "ours, max_batch_size=1", "batched": "ours, batched",
             "litserve": "LitServe, batched"}  # fmt: skip
    ax = axes[0][0]
    for label, points in ground.items():
        ax.plot([p["concurrency"] for p in points], [p["throughput_rps"] for p in points],
                styles[label], color=colours[label], label=names[label])  # fmt: skip
    raw = results["raw"]
    ax.axhline(raw["ground_best"]["items_per_s"], color="grey", lw=1,
               label=f"raw in-process, batch {raw['ground_best']['batch']}")  # fmt: skip
    ax.axhline(raw["ground_batch1_items_per_s"], color="grey", lw=1, ls="--",
               label="raw in-process, batch 1")  # fmt: skip
    ax.set(title="POST /ground throughput", xlabel="concurrent clients", ylabel="requests/s")
    ax = axes[0][1]
    for label, points in ground.items():
        ax.plot([p["concurrency"] for p in points], [p["p99_ms"] for p in points],
                styles[label], color=colours[label], label=names[label])  # fmt: skip
    ax.set(title="POST /ground p99 latency", xlabel="concurrent clients", ylabel="ms", yscale="log")
    ax = axes[1][0]
    for label, points in chat.items():
        ax.plot([p["sessions"] for p in points], [p["tokens_per_s"] for p in points],
                styles[label], color=colours[label], label=names[label])  # fmt: skip
    ax.set(
        title="/chat aggregate streamed tokens/s", xlabel="concurrent sessions", ylabel="tokens/s"
    )
    ax = axes[1][1]
    for label, points in chat.items():
        ax.plot([p["sessions"] for p in points], [p["ttft_p50_ms"] for p in points],
                styles[label], color=colours[label], label=f"{names[label]} p50")  # fmt: skip
        ax.plot([p["sessions"] for p in points], [p["ttft_p99_ms"] for p in points],
                styles[label], color=colours[label], alpha=0.4,
                label=f"{names[label]} p99")  # fmt: skip
    ax.set(
        title="/chat time to first token", xlabel="concurrent sessions", ylabel="ms", yscale="log"
    )
    ticks = results["plan"]["concurrency"]
    for ax in axes.flat:
        ax.set_xscale("log", base=2)
        ax.set_xticks(ticks, [str(t) for t in ticks])
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle(f"{results['raw']['model']} on a shared {results['machine']['cpus']}-core CPU")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def log(message: str) -> None:
    print(message, flush=True)


def parse(argv: Sequence[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", default=None, help="registry name or .safetensors path")
    parser.add_argument("--quick", action="store_true", help="smoke run: tiny model, 2 points")
    parser.add_argument("--concurrency", type=int, nargs="+", default=None)
    parser.add_argument("--seconds", type=float, default=None, help="measured seconds per point")
    parser.add_argument("--batch", type=int, default=16, help="max_batch_size when batching")
    parser.add_argument("--max-wait-ms", type=float, default=5.0)
    parser.add_argument(
        "--preprocess-processes",
        type=int,
        default=0,
        help="our servers' LLMI3D_PREPROCESS_PROCESSES (decode + prepare in N processes)",
    )
    parser.add_argument("--repeats", type=int, default=None, help="rounds per point (median)")
    parser.add_argument(
        "--threads", type=int, default=1, help="torch threads of the model (all three setups)"
    )
    parser.add_argument("--out", type=Path, default=None, help="JSON path (PNG beside it)")
    parser.add_argument("--litserve-worker", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--port", type=int, default=0, help=argparse.SUPPRESS)
    return parser.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    args = parse(argv)
    if args.litserve_worker:
        return litserve_worker(args)
    quick = args.quick
    plan = Plan(
        model=args.model or ("tiny" if quick else default_model()),
        concurrency=args.concurrency or ([1, 4] if quick else [1, 4, 16, 64]),
        seconds=args.seconds or (2.0 if quick else 4.0),
        warmup_s=1.0 if quick else 1.5,
        repeats=args.repeats or (1 if quick else 3),
        batch=args.batch,
        max_wait_ms=args.max_wait_ms,
        out=args.out or RESULTS / ("batching-quick.json" if quick else "batching.json"),
        threads=args.threads,
        raw_batches=[1, 4, 16] if quick else [1, 2, 4, 8, 16, 32],
        preprocess_processes=args.preprocess_processes,
    )
    plan.out.parent.mkdir(parents=True, exist_ok=True)
    started = time.monotonic()
    results = run(plan)
    results["wall_s"] = round(time.monotonic() - started, 1)
    plan.out.write_text(json.dumps(results, indent=2) + "\n")
    plot(results, plan.out.with_suffix(".png"))
    for target in results["targets"]:
        log(f"{'MET ' if target['met'] else 'NOT MET'}  {target['target']}: "
            f"{target['value']} (goal {target['goal']})")  # fmt: skip
    log(f"wrote {plan.out} and {plan.out.with_suffix('.png')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
