"""The "Text3D" baseline: the LLM writes the box as text digits (DESIGN section 2.6).

Instead of reading the 3D Query's hidden state with MLP heads, the LLM generates, after `<pos>`,
the same head-space values (model/network/heads.py) as text in one fixed format, then `<eos>`:

    uv=0.512,0.433 depth=-0.231 height=-0.870 size=0.981,-0.012,0.118 rotation=0.998,...

Keys follow `head_keys(config)` in order; each value has `DECIMALS` decimals. Training targets
are the bytes of `format_box_text`; `parse_box_text` turns generated text back into head-space
tensors for `decode_boxes`, so both baselines share the geometry decoding.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence

import torch
from torch import Tensor

from model.network.config import LLMI3DConfig
from model.network.heads import head_dims, head_keys

DECIMALS = 3
_NUMBER = r"[-+]?\d+(?:\.\d+)?"


def format_box_text(
    head_values: Mapping[str, Sequence[float] | Tensor], config: LLMI3DConfig
) -> str:
    """Head-space values {key: (dim,)} → the fixed-format box text."""
    dims = head_dims(config)
    parts = []
    for key in head_keys(config):
        if key not in head_values:
            raise ValueError(f"box text needs head value {key!r}, got keys {sorted(head_values)}")
        values = [float(v) for v in torch.as_tensor(head_values[key]).reshape(-1).tolist()]
        if len(values) != dims[key] or not all(math.isfinite(v) for v in values):
            raise ValueError(f"{key} must be {dims[key]} finite values, got {values}")
        # "+0.000" and "-0.000" would be two spellings of one value: normalise to 0.000.
        parts.append(
            f"{key}=" + ",".join(f"{v:.{DECIMALS}f}".replace("-0.000", "0.000") for v in values)
        )
    return " ".join(parts)


def parse_box_text(text: str, config: LLMI3DConfig) -> dict[str, Tensor]:
    """The box text (as generated, after `<pos>`) → {key: (1, dim)} float64 head-space values.

    Raises ValueError naming what is missing or malformed.
    """
    dims = head_dims(config)
    out: dict[str, Tensor] = {}
    for key in head_keys(config):
        numbers = rf"{_NUMBER}(?:,{_NUMBER}){{{dims[key] - 1}}}"
        match = re.search(rf"(?:^|\s){key}=({numbers})(?=\s|$)", text)
        if match is None:
            raise ValueError(f"box text lacks {dims[key]} values for {key!r}: {text[:200]!r}")
        values = [float(v) for v in match.group(1).split(",")]
        out[key] = torch.tensor(values, dtype=torch.float64)[None]  # (1, dim)
    return out
