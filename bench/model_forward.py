"""Benchmark: LLMI3D parameter counts, grounding forward latency and VQA decode throughput.

For `tiny`, `default` and `small` (random init; `default` has the shipped model's numbers,
dense heads included): parameters in total and
trainable under the paper's LoRA recipe (LoRA + encoder fusion + projector + heads + 3D Query),
median `Grounder.ground` time at batch 1 and 16 (for `default` also with box prompts through
the pretrained region reader and the box fit, the issue-14 budget: <= 40 ms per item at batch 16
on one core), and greedy VQA decoding tokens/s at batch 1
and 8 (`Grounder.step`, one batched step per token). Prints JSON and writes
bench/results/model_forward.json.

    .venv/bin/python bench/model_forward.py [--threads N] [--repeats R]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from pathlib import Path

import numpy as np
import torch

from model.loaders.checkpoint import CHECKPOINT_DIR
from model.network.config import LLMI3DConfig
from model.network.llmi3d import LLMI3D
from model.pipeline.grounder import Grounder
from model.pipeline.processor import GroundingInput
from model.pipeline.region_reader import load_region

PAPER_TRAINABLE = ("lora", "encoder_fusion", "projector", "heads", "query")


def inputs(n: int, task: str = "ground", box: bool = False) -> list[GroundingInput]:
    rng = np.random.default_rng(0)
    K = np.array([[721.5, 0.0, 609.6], [0.0, 721.5, 172.9], [0.0, 0.0, 1.0]])
    texts = ["the white car on the left", "the pedestrian near the tree", "the cyclist"]
    return [
        GroundingInput(
            rng.integers(0, 255, (375, 1242, 3), dtype=np.uint8),
            K,
            texts[i % len(texts)] + ("?" if task == "vqa" else ""),
            task=task,  # type: ignore[arg-type]
            box_2d=(400.0 + 20 * i, 150.0, 560.0 + 20 * i, 260.0) if box else None,
        )
        for i in range(n)
    ]


def median_time(fn, repeats: int) -> tuple[float, float]:
    """Median (wall, process CPU) seconds of `fn()`. On a shared machine the CPU time of one
    thread (`--threads 1`) estimates the uncontended single-core time better than the wall."""
    fn()  # warm-up
    wall, cpu = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return statistics.median(wall), statistics.median(cpu)


def decode_tokens_per_s(grounder: Grounder, batch: int, steps: int) -> tuple[float, float]:
    items = [grounder.prepare(x) for x in inputs(batch, task="vqa")]
    live = grounder.start(items)
    for _ in range(2):  # warm-up steps
        grounder.step(live)
    t0, c0 = time.perf_counter(), time.process_time()
    tokens = 0
    for _ in range(steps):
        live = [g for g in live if not g.done]
        if not live:
            break
        grounder.step(live)
        tokens += len(live)
    return tokens / (time.perf_counter() - t0), tokens / (time.process_time() - c0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--threads", type=int, default=None, help="torch threads (default: torch's)"
    )
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--decode-steps", type=int, default=24)
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    results: dict = {
        "torch_threads": torch.get_num_threads(),
        "load_average_1min": os.getloadavg()[0],  # > cores: the machine was shared, wall is noisy
        "cpu_count": os.cpu_count(),
        "models": {},
    }
    for name in ("tiny", "default", "small"):
        # A long budget so that no random-weight generation stops early inside the timed steps.
        config = LLMI3DConfig.from_name(name, max_new_tokens=args.decode_steps + 8)
        torch.manual_seed(config.seed)
        lora_model = LLMI3D(config.replace(trainable=PAPER_TRAINABLE))
        grounder = Grounder(LLMI3D(config).eval())
        row: dict = {
            "parameters": lora_model.num_parameters(),
            "trainable_under_lora": lora_model.num_parameters(trainable_only=True),
            "lora_rank": config.lora_rank,
        }
        for batch in (1, 16):
            prepared = [grounder.prepare(x) for x in inputs(batch)]
            wall, cpu = median_time(lambda g=grounder, p=prepared: g.ground(p), args.repeats)
            row[f"ground_ms_batch{batch}"] = 1e3 * wall
            row[f"ground_cpu_ms_batch{batch}"] = 1e3 * cpu
        for batch in (1, 8):
            per_wall, per_cpu = decode_tokens_per_s(grounder, batch, args.decode_steps)
            row[f"vqa_tokens_per_s_batch{batch}"] = per_wall
            row[f"vqa_tokens_per_cpu_s_batch{batch}"] = per_cpu
        if name == "default":
            # Box prompts through the pretrained region reader (model/pipeline/region_reader.py)
            # and the box fit:
            # what the shipped default runs for every box prompt its heads do not explain.
            grounder.region = load_region(CHECKPOINT_DIR / "default_region.safetensors")
            for batch in (1, 16):
                prepared = [grounder.prepare(x) for x in inputs(batch, box=True)]
                wall, cpu = median_time(lambda g=grounder, p=prepared: g.ground(p), args.repeats)
                row[f"ground_box_region_ms_batch{batch}"] = 1e3 * wall
                row[f"ground_box_region_cpu_ms_batch{batch}"] = 1e3 * cpu
                row[f"ground_box_region_cpu_ms_per_item_batch{batch}"] = 1e3 * cpu / batch
            row["region_parameters_trained"] = sum(
                p.numel() for p in grounder.region.head.parameters()
            )
            row["region_parameters_pretrained_frozen"] = sum(
                p.numel() for p in grounder.region.backbone.parameters()
            )
        results["models"][name] = row
    text = json.dumps(results, indent=2)
    print(text)
    out = Path(__file__).parent / "results" / "model_forward.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text + "\n")


if __name__ == "__main__":
    main()
