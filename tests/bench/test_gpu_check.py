"""bench/gpu_check.sh --dry-run: the GPU check's code runs on CPU and prints one JSON line."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_gpu_check_dry_run_prints_one_json_line() -> None:
    done = subprocess.run(
        ["bash", "bench/gpu_check.sh", "--dry-run"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    lines = [line for line in done.stdout.splitlines() if line.strip()]
    result = json.loads(lines[-1])
    assert result["dry_run"] is True and result["device"] == "cpu"
    for key in ("small", "llmi3d_7b_reduced"):
        assert result[key]["loss_finite"] and result[key]["step_ms_median"] > 0
    assert result["llmi3d_7b_reduced"]["grad_checkpointing"] is True
    batching = result["ground_batching"]
    assert batching["rps_max_batch_1"] > 0 and batching["gain"] > 0 and not batching["errors"]
    assert result["ddp_smoke"] == {"returncode": 0, "world_size": 2, "backend": "gloo"}


def test_gpu_check_without_a_gpu_says_so() -> None:
    import torch

    if torch.cuda.is_available():
        pytest.skip("a CUDA device is present: the full check would run")
    done = subprocess.run(
        ["bash", "bench/gpu_check.sh"], cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 2 and "--dry-run" in done.stderr
