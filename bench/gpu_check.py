"""GPU check for the paper-scale path (issue 15): prints one JSON line.

1. CUDA forward + backward of `small` and of a reduced-width `llmi3d-7b` (the paper's token
   counts: 576 LR slots at 336 px, a 768 px HR branch; narrower and shallower parts) under bf16
   autocast, with gradient checkpointing on the reduced 7B: median step ms, peak memory;
2. the /ground batching gain on the device: the real server (uvicorn) started with
   max_batch_size=1 and with batching, closed-loop HTTP clients, throughput ratio;
3. a DDP smoke that needs no second GPU: `llmi3d train --nproc 2` on gloo for 2 steps.

    bench/gpu_check.sh             # on a CUDA machine (the JSON goes to bench/results/ too)
    bench/gpu_check.sh --dry-run   # the same code on CPU with tiny sizes, seconds (in the tests)
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from bench.batching import ground_point, start_ours
from model.data.synthetic import SyntheticDataset
from model.network.config import LLMI3DConfig
from model.pipeline.grounder import Grounder
from model.training.targets import prepare_training_input

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results"


def reduced_7b(dry_run: bool) -> LLMI3DConfig:
    """llmi3d-7b's layout and token counts at reduced widths (random init, byte tokenizer)."""
    if dry_run:  # CPU: the same structure, tiny
        sizes = {"hr_size": 128, "lr_size": 56, "convnext_dims": (16, 32, 64, 128)}
        sizes |= {"convnext_depths": (1, 1, 1, 1), "vit_dim": 64, "vit_depth": 2, "vit_heads": 4}
        sizes |= {"n_embd": 128, "n_layer": 2, "n_head": 4, "secba_heads": 4, "lora_rank": 8}
    else:
        sizes = {"convnext_dims": (48, 96, 192, 384), "convnext_depths": (1, 1, 3, 1)}
        sizes |= {"vit_dim": 512, "vit_depth": 6, "vit_heads": 8, "secba_heads": 8}
        sizes |= {"n_embd": 1024, "n_layer": 8, "n_head": 16, "lora_rank": 64}
    return LLMI3DConfig.from_name(
        "llmi3d-7b", vocab_size=263, max_seq_len=2048, max_text_bytes=1000, **sizes
    )


def fwd_bwd(config: LLMI3DConfig, device: str, batch: int, reps: int, ckpt: bool) -> dict:
    from model.network.llmi3d import LLMI3D
    from model.training.distributed import enable_gradient_checkpointing

    torch.manual_seed(0)
    model = LLMI3D(config).to(device).train()
    if ckpt:
        enable_gradient_checkpointing(model)
    grounder = Grounder(model, device=device)
    data = SyntheticDataset(seed=0, n=batch, prompt_kinds=("caption",))
    items = [
        prepare_training_input(data[i], grounder.config, grounder.tokenizer) for i in range(batch)
    ]
    params = [p for p in model.parameters() if p.requires_grad]
    times = []
    if device.startswith("cuda"):
        torch.cuda.reset_peak_memory_stats()
    for _ in range(reps + 1):  # the first is warm-up
        t0 = time.perf_counter()
        with torch.autocast(torch.device(device).type, dtype=torch.bfloat16):
            loss = model.loss(model.collate(items))["total"]
        loss.backward()
        for p in params:
            p.grad = None
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
    peak = torch.cuda.max_memory_allocated() / 2**30 if device.startswith("cuda") else None
    return {
        "config": config.name,
        "batch": batch,
        "grad_checkpointing": ckpt,
        "parameters_m": round(sum(p.numel() for p in model.parameters()) / 1e6, 1),
        "step_ms_median": round(1000 * statistics.median(times[1:]), 2),
        "loss_finite": bool(torch.isfinite(loss).item()),
        "peak_gib": None if peak is None else round(peak, 2),
    }


def ground_body() -> bytes:
    rng = np.random.default_rng(0)
    image = rng.integers(0, 255, (375, 1242, 3), dtype=np.uint8)
    ok, jpeg = cv2.imencode(".jpg", image)
    assert ok
    url = "data:image/jpeg;base64," + base64.b64encode(jpeg.tobytes()).decode()
    camera = {"fx": 721.5, "fy": 721.5, "cx": 609.6, "cy": 172.9}
    return json.dumps({"image": url, "camera": camera, "prompt": {"text": "the car"}}).encode()


def batching_gain(model: str, device: str, concurrency: int, seconds: float) -> dict:
    os.environ["LLMI3D_DEVICE"] = device  # start_ours passes the environment on
    os.environ["LLMI3D_DTYPE"] = "bfloat16" if device.startswith("cuda") else "float32"
    body = ground_body()
    points = {}
    with tempfile.TemporaryDirectory() as logs:
        for max_batch in (1, concurrency):
            server = start_ours(model, max_batch, 5.0, 1, Path(logs))
            try:
                coro = ground_point(server.base + "/ground", body, concurrency, 0.5, seconds)
                points[max_batch] = asyncio.run(coro)
            finally:
                server.stop()
    one, many = points[1]["throughput_rps"], points[concurrency]["throughput_rps"]
    return {
        "model": model,
        "concurrency": concurrency,
        "rps_max_batch_1": one,
        f"rps_max_batch_{concurrency}": many,
        "mean_batch_size": points[concurrency]["mean_batch_size"],
        "gain": round(many / one, 2) if one else None,
        "errors": {**points[1]["errors"], **points[concurrency]["errors"]},
    }


def ddp_smoke(out: Path) -> dict:
    command = [
        sys.executable, "-m", "model.cli", "train", "--nproc", "2", "--config", "tiny",
        "--data", "synthetic:0:8", "--steps", "2", "--batch-size", "2", "--threads", "1",
        "--no-progress", "--out", str(out),
    ]  # fmt: skip
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    done = subprocess.run(command, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    state = out / "trainer_state.json"
    world = json.loads(state.read_text())["world_size"] if state.is_file() else None
    return {"returncode": done.returncode, "world_size": world, "backend": "gloo"}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dry-run", action="store_true", help="CPU, tiny sizes, seconds")
    args = parser.parse_args(argv)
    if not args.dry_run and not torch.cuda.is_available():
        sys.stderr.write("gpu_check: no CUDA device here; use --dry-run to check the script\n")
        return 2
    device = "cpu" if args.dry_run else "cuda"
    if args.dry_run:
        torch.set_num_threads(1)  # a shared CI box: one thread is the fastest
    result: dict[str, Any] = {
        "check": "gpu_check",
        "dry_run": args.dry_run,
        "device": "cpu" if args.dry_run else torch.cuda.get_device_name(0),
        "torch": torch.__version__,
        "host": platform.node(),
    }
    small = LLMI3DConfig.from_name("tiny" if args.dry_run else "small")
    reps = 1 if args.dry_run else 10
    result["small"] = fwd_bwd(small, device, 2 if args.dry_run else 16, reps, ckpt=False)
    result["llmi3d_7b_reduced"] = fwd_bwd(
        reduced_7b(args.dry_run), device, 2 if args.dry_run else 8, reps, ckpt=True
    )
    result["ground_batching"] = batching_gain(
        "tiny" if args.dry_run else "small", device, 4 if args.dry_run else 16,
        1.0 if args.dry_run else 10.0,
    )  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        result["ddp_smoke"] = ddp_smoke(Path(tmp) / "ddp")
    line = json.dumps(result)
    if not args.dry_run:
        RESULTS.mkdir(exist_ok=True)
        (RESULTS / "gpu_check.json").write_text(line + "\n")
    sys.stdout.write(line + "\n")
    ok = result["ddp_smoke"]["returncode"] == 0 and all(
        result[k]["loss_finite"] for k in ("small", "llmi3d_7b_reduced")
    )
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
