"""Checkpoints: safetensors weights plus a JSON model card (DESIGN section 7).

A checkpoint `X` is two files side by side:

    X.safetensors   the state dict (safetensors: a length-prefixed JSON header, then raw bytes)
    X.json          the model card: format, config, tokenizer, training data, metrics, sha256

Nothing here unpickles. `load_checkpoint` refuses, with a `CheckpointError` (a ValueError) that
says why, anything but a well-formed safetensors file whose card validates and whose sha256
matches: `.pt`/`.bin`/`.pth` names, pickle or zip (`torch.save`) bytes under any name, a missing
or malformed card, a foreign format string, a truncated file.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import json
import logging
import os
import struct
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import safetensors.torch
import torch
from torch import Tensor, nn

logger = logging.getLogger(__name__)

CHECKPOINT_FORMAT = "llmi3d-checkpoint/1"
# Card fields the caller provides, with their types; `save_checkpoint` adds the rest.
CARD_FIELDS: dict[str, type] = {
    "config": dict,
    "config_name": str,
    "tokenizer": dict,
    "training": dict,
    "metrics": dict,
}
PICKLE_SUFFIXES = frozenset({".pt", ".pth", ".bin", ".ckpt", ".pkl", ".pickle", ".tar"})
MAX_HEADER_BYTES = 100 * 1024 * 1024  # safetensors' own limit on the JSON header


class CheckpointError(ValueError):
    """A file that is not a valid LLMI3D checkpoint."""


# ---- the one resolver: what a model name or path means -------------------------------------

CHECKPOINT_DIR = Path(__file__).parents[1] / "checkpoints"  # shipped: <name>.safetensors + .json
RUN_CHECKPOINT = "checkpoint"  # a training run directory holds checkpoint.safetensors


def resolve_checkpoint(name_or_path: str | os.PathLike[str]) -> Path | None:
    """The .safetensors file a name means: a file path, a training run directory, or a shipped
    checkpoint ``model/checkpoints/<name>.safetensors``; None when it names no file (a bare
    registry config such as ``tiny``). Every loader (serving, training, evaluation) uses this."""
    path = Path(name_or_path)
    if path.is_dir() and (path / f"{RUN_CHECKPOINT}.safetensors").is_file():
        return path / f"{RUN_CHECKPOINT}.safetensors"
    if path.is_file() or path.suffix == ".safetensors":
        return path
    shipped = CHECKPOINT_DIR / f"{name_or_path}.safetensors"
    return shipped if shipped.is_file() else None


# ---- model-card versions ---------------------------------------------------------------------

CARD_VERSION = 2  # "card_version" in the card; cards without it are version 1


def _card_v1_to_v2(card: dict[str, Any]) -> dict[str, Any]:
    # Version 1 cards were written before the 3D Query readout existed: the paper's plain heads.
    return {**card, "config": {"query_readout": False, **card["config"]}}


_MIGRATIONS = {1: _card_v1_to_v2}  # version -> the step to version + 1


def migrate_card(card: dict[str, Any]) -> dict[str, Any]:
    """A validated card brought to ``CARD_VERSION``, one versioned step at a time."""
    version = card.get("card_version", 1)
    if not isinstance(version, int) or not 1 <= version <= CARD_VERSION:
        raise CheckpointError(f"model card version {version!r} is not one of 1..{CARD_VERSION}")
    while version < CARD_VERSION:
        card = _MIGRATIONS[version](card)
        version += 1
    return {**card, "card_version": CARD_VERSION}


def checkpoint_paths(path: str | os.PathLike[str]) -> tuple[Path, Path]:
    """(`X.safetensors`, `X.json`) for `X`, `X.safetensors` or `X.json`; refuses pickle names."""
    p = Path(path)
    if p.suffix.lower() in PICKLE_SUFFIXES:
        raise CheckpointError(
            f"refusing {p}: {p.suffix} files are pickles, which can run code when loaded; "
            "LLMI3D checkpoints are X.safetensors + X.json"
        )
    stem = p.with_suffix("") if p.suffix in (".safetensors", ".json") else p
    return stem.with_name(stem.name + ".safetensors"), stem.with_name(stem.name + ".json")


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as f:
        while block := f.read(chunk):
            digest.update(block)
    return digest.hexdigest()


def _dedupe_shared(state: Mapping[str, Tensor]) -> tuple[dict[str, Tensor], dict[str, str]]:
    """Contiguous tensors for safetensors, which refuses tensors that share memory.

    Identical views (tied weights) are stored once and recorded as aliases; tensors that merely
    overlap another's storage are copied.
    """
    tensors: dict[str, Tensor] = {}
    aliases: dict[str, str] = {}
    seen: dict[tuple[int, int, tuple[int, ...], tuple[int, ...], torch.dtype], str] = {}
    storages: set[int] = set()
    for name, tensor in state.items():
        t = tensor.detach()
        if t.device.type != "cpu":
            t = t.cpu()
        key = (
            t.untyped_storage().data_ptr(),
            t.storage_offset(),
            tuple(t.shape),
            t.stride(),
            t.dtype,
        )
        if t.numel() and key in seen:
            aliases[name] = seen[key]
            continue
        storage = t.untyped_storage().data_ptr()
        shared = t.numel() > 0 and storage in storages
        seen[key] = name
        storages.add(storage)
        tensors[name] = t.clone() if shared or not t.is_contiguous() else t
    return tensors, aliases


def _validate_card(card: Any, where: str) -> dict[str, Any]:
    if not isinstance(card, dict):
        raise CheckpointError(
            f"{where}: the model card must be a JSON object, got {type(card).__name__}"
        )
    if card.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(
            f"{where}: card format is {card.get('format')!r}, expected {CHECKPOINT_FORMAT!r}"
        )
    for field, kind in {**CARD_FIELDS, "created": str, "sha256": str}.items():
        if not isinstance(card.get(field), kind):
            raise CheckpointError(
                f"{where}: card field {field!r} must be a {kind.__name__}, got {card.get(field)!r}"
            )
    sha = card["sha256"]
    if len(sha) != 64 or any(c not in "0123456789abcdef" for c in sha):
        raise CheckpointError(f"{where}: card sha256 is not a 64-digit hex digest: {sha!r}")
    return card


def save_checkpoint(
    path: str | os.PathLike[str],
    model: nn.Module,
    card: Mapping[str, Any],
    state: Mapping[str, Tensor] | None = None,
) -> tuple[Path, Path]:
    """Write `X.safetensors` and its card `X.json`; returns both paths.

    `state`: the tensors to write (default `model.state_dict()`; a model built from pretrained
    folders writes only what is not read from them, model/loaders/build.py).

    `card` must hold `config` (dict), `config_name` (str), `tokenizer` (dict), `training` (dict)
    and `metrics` (dict); any other JSON-serialisable fields are kept. `format`, `created` (if
    absent), `sha256`, `num_parameters` and `shared_tensors` are filled in here.
    """
    for field, kind in CARD_FIELDS.items():
        if not isinstance(card.get(field), kind):
            raise ValueError(
                f"card field {field!r} must be a {kind.__name__}, got {card.get(field)!r}"
            )
    weights_path, card_path = checkpoint_paths(path)
    weights_path.parent.mkdir(parents=True, exist_ok=True)
    tensors, aliases = _dedupe_shared(model.state_dict() if state is None else state)
    tmp_weights = weights_path.with_name(weights_path.name + ".tmp")
    safetensors.torch.save_file(tensors, str(tmp_weights), metadata={"format": "pt"})
    full_card = {
        **card,
        "format": CHECKPOINT_FORMAT,
        "card_version": CARD_VERSION,
        "created": card.get("created") or dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "sha256": sha256_file(tmp_weights),
        "num_parameters": sum(p.numel() for p in model.parameters()),
        "shared_tensors": aliases,
    }
    tmp_card = card_path.with_name(card_path.name + ".tmp")
    tmp_card.write_text(json.dumps(full_card, indent=2, sort_keys=True) + "\n")
    os.replace(tmp_weights, weights_path)
    os.replace(tmp_card, card_path)
    logger.info("saved checkpoint %s (%d tensors)", weights_path, len(tensors))
    return weights_path, card_path


def read_model_card(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The validated card of checkpoint `X` (without reading the weights)."""
    _, card_path = checkpoint_paths(path)
    if not card_path.is_file():
        raise CheckpointError(
            f"missing model card {card_path}: a checkpoint is X.safetensors + X.json"
        )
    try:
        card = json.loads(card_path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"{card_path}: model card is not valid JSON ({exc})") from exc
    return migrate_card(_validate_card(card, str(card_path)))


def check_safetensors_file(path: Path) -> None:
    """Refuse pickles, zip archives, truncated or malformed files by their bytes."""
    size = path.stat().st_size
    with path.open("rb") as f:
        head = f.read(9)
        header_len = struct.unpack("<Q", head[:8])[0] if len(head) >= 8 else -1
        # A safetensors file opens with a u64 header length, then the JSON header's "{". Only
        # when that fails do we name what it is instead (its first byte alone proves nothing).
        if not (0 < header_len <= MAX_HEADER_BYTES and head[8:9] == b"{"):
            if head[:1] == b"\x80" and head[1:2] in (b"\x02", b"\x03", b"\x04", b"\x05"):
                raise CheckpointError(f"refusing {path}: it is a Python pickle, not safetensors")
            if head[:4] == b"PK\x03\x04":
                raise CheckpointError(
                    f"refusing {path}: it is a zip archive (torch.save), not safetensors"
                )
            raise CheckpointError(f"{path}: not a safetensors file (bad header, {size} bytes)")
        if 8 + header_len > size:
            raise CheckpointError(
                f"{path}: truncated: header length {header_len} exceeds the file ({size} bytes)"
            )
        f.seek(8)
        raw = f.read(header_len)
    try:
        header = json.loads(raw)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"{path}: safetensors header is not valid JSON") from exc
    if not isinstance(header, dict):
        raise CheckpointError(f"{path}: safetensors header is not a JSON object")
    ends = [
        int(entry["data_offsets"][1])
        for name, entry in header.items()
        if name != "__metadata__" and isinstance(entry, dict) and "data_offsets" in entry
    ]
    expected = 8 + header_len + max(ends, default=0)
    if size != expected:
        raise CheckpointError(f"{path}: truncated or padded: {size} bytes, header says {expected}")


def load_checkpoint(
    path: str | os.PathLike[str],
    model: nn.Module | None = None,
    *,
    device: str | torch.device = "cpu",
    verify_sha256: bool = True,
) -> tuple[dict[str, Tensor], dict[str, Any]]:
    """Load checkpoint `X` (`X`, `X.safetensors` or `X.json`): (state dict, model card).

    With `model`, the state is also loaded into it with `load_state_dict_strict`.
    """
    weights_path, card_path = checkpoint_paths(path)
    if not weights_path.is_file():
        raise FileNotFoundError(f"no checkpoint weights at {weights_path}")
    check_safetensors_file(weights_path)
    card = read_model_card(weights_path)
    if verify_sha256 and (actual := sha256_file(weights_path)) != card["sha256"]:
        raise CheckpointError(
            f"{weights_path}: sha256 {actual} does not match the card's {card['sha256']}: "
            "the weights changed after the card was written"
        )
    try:
        state = safetensors.torch.load_file(str(weights_path), device=str(device))
    except Exception as exc:  # safetensors raises its own error types
        raise CheckpointError(f"{weights_path}: cannot read safetensors ({exc})") from exc
    aliases = card.get("shared_tensors", {})
    if not isinstance(aliases, dict):
        raise CheckpointError(f"{card_path}: 'shared_tensors' must be an object")
    for alias, canonical in aliases.items():
        if canonical not in state:
            raise CheckpointError(f"{card_path}: shared tensor {alias!r} -> missing {canonical!r}")
        state[alias] = state[canonical]
    if model is not None:
        load_state_dict_strict(model, state)
    return state, card


def load_state_dict_strict(
    model: nn.Module,
    state: Mapping[str, Tensor],
    allow_missing: Iterable[str] = (),
    assign: bool = False,
) -> None:
    """`model.load_state_dict(state)` with one readable error listing every problem.

    `allow_missing` names substrings of keys that may be absent from `state` (e.g. `"lora_"` to
    load base weights into a LoRA-adapted model); those keep their current values. `assign`
    adopts the given tensors instead of copying (for a model built on the meta device).
    """
    allowed = tuple(allow_missing)
    expected = model.state_dict()
    missing = [k for k in expected if k not in state and not any(a in k for a in allowed)]
    unexpected = [k for k in state if k not in expected]
    mismatched = [
        f"{k}: checkpoint {tuple(state[k].shape)} vs model {tuple(expected[k].shape)}"
        for k in state
        if k in expected and tuple(state[k].shape) != tuple(expected[k].shape)
    ]
    problems = []
    for title, items in (
        ("missing keys", missing),
        ("unexpected keys", unexpected),
        ("shape mismatches", mismatched),
    ):
        if items:
            shown = ", ".join(items[:20]) + (
                f", ... ({len(items) - 20} more)" if len(items) > 20 else ""
            )
            problems.append(f"{len(items)} {title}: {shown}")
    if problems:
        raise ValueError(f"state dict does not fit {type(model).__name__}: " + "; ".join(problems))
    model.load_state_dict(dict(state), strict=False, assign=assign)
