"""A run's metrics: the JSON-lines log, the loss-curve figure, and the metrics recorded in a
checkpoint's model card (`record_metrics`, safe under concurrent writers).
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import math
import os
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np


def record_metrics(checkpoint: str | Path, key: str, metrics: dict[str, Any]) -> Path:
    """Store `metrics` under `card["metrics"][key]` of checkpoint `X` (its weights unchanged).

    The read-modify-write holds an exclusive lock on `<card>.lock`, so evaluations recording
    into one card at the same time (one per prompt kind, say) all keep their metrics."""
    from model.loaders.checkpoint import checkpoint_paths, read_model_card

    _, card_path = checkpoint_paths(checkpoint)
    with _locked(card_path.with_name(card_path.name + ".lock")):
        card = read_model_card(checkpoint)
        card["metrics"][key] = json_safe(metrics)
        tmp = card_path.with_name(f"{card_path.name}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps(card, indent=2, sort_keys=True) + "\n")
        tmp.replace(card_path)
    return card_path


@contextlib.contextmanager
def _locked(path: Path) -> Iterator[None]:
    """An exclusive advisory lock on `path` (created if missing) for the `with` block."""
    with open(path, "a") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def json_safe(value: Any) -> Any:
    """NaN / inf -> None, recursively (JSON has no NaN)."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    return value


def append_metrics(path: Path, record: dict[str, Any]) -> None:
    with path.open("a") as f:
        f.write(json.dumps(record) + "\n")


def read_metrics(path: Path) -> list[dict[str, Any]]:
    if not path.is_file():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def write_metrics(path: Path, records: list[dict[str, Any]]) -> None:
    path.write_text("".join(json.dumps(r) + "\n" for r in records))


def plot_loss_curve(history: Sequence[dict[str, Any]], path: Path) -> None:
    """Total loss (and its terms) per optimizer step, log-scale, with a moving average."""
    if not history:
        return
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = np.array([r["step"] for r in history])
    fig, ax = plt.subplots(figsize=(7, 4), dpi=110)
    skip = {"step", "lr", "grad_norm", "samples_per_s", "elapsed_s"}
    terms = sorted({k for r in history for k in r} - skip, key=lambda k: (k == "total", k))
    window = max(1, len(history) // 50)
    kernel = np.ones(window)
    for key in terms:
        # A term can be absent from a step (e.g. "text" without VQA rows): average what is there.
        values = np.array([r.get(key, np.nan) for r in history], dtype=float)
        present = np.isfinite(values)
        sums = np.convolve(np.where(present, values, 0.0), kernel, mode="valid")
        counts = np.convolve(present.astype(float), kernel, mode="valid")
        with np.errstate(invalid="ignore", divide="ignore"):
            smooth = np.where(counts > 0, sums / counts, np.nan)
        ax.plot(steps[window - 1 :], smooth, lw=2.0 if key == "total" else 1.0, label=key)
    ax.set_yscale("log")
    ax.set_xlabel("optimizer step")
    ax.set_ylabel(f"loss (moving average over {window} steps)")
    ax.legend(fontsize=7, ncol=3)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
