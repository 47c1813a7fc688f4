"""ConvNeXt weights in four namings → the HR branch `model.network.encoder.ConvNeXt` (DESIGN
section 7).

Mini-Gemini's HR branch is OpenCLIP's ConvNeXt-L (a timm trunk under `visual.trunk.`); ImageNet
ConvNeXts come as HF `ConvNextModel` folders, timm or the original release. The naming is
detected from the keys; a prefix (`convnext.`, `visual.trunk.`, `trunk.`, `model.`) is stripped.
Per stage i and block j, ours ← HF | timm/OpenCLIP | original:

    stem.0 (4×4 conv)        <- embeddings.patch_embeddings | stem.0 | downsample_layers.0.0
    stem.1 (LayerNorm2d)     <- embeddings.layernorm        | stem.1 | downsample_layers.0.1
    downsample.{i-1}.{0,1}   <- encoder.stages.i.downsampling_layer.{0,1}
                                | stages.i.downsample.{0,1} | downsample_layers.i.{0,1}  (i >= 1)
    stages.i.j.dwconv        <- encoder.stages.i.layers.j.dwconv | stages.i.blocks.j.conv_dw
                                | stages.i.j.dwconv
    stages.i.j.norm          <- ...layers.j.layernorm | ...blocks.j.norm | ...j.norm
    stages.i.j.fc1 / fc2     <- ...layers.j.pwconv1/2 | ...blocks.j.mlp.fc1/2 | ...j.pwconv1/2
    stages.i.j.gamma         <- ...layers.j.layer_scale_parameter | ...blocks.j.gamma | ...j.gamma
    norm (LayerNorm2d)       <- layernorm | head.norm (or norm_pre) | norm

The last LayerNorm: HF, timm and the original apply it to the pooled vector, we apply the same
LayerNorm at every cell of the map (F_local). Without one in the file (a trunk saved headless)
it starts as the identity affine map. Classifier heads and OpenCLIP projections are skipped.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Callable

import torch
from torch import Tensor

from model.loaders.checkpoint import load_state_dict_strict
from model.loaders.weights import LoaderError, WeightSource
from model.network.encoder import ConvNeXt

logger = logging.getLogger(__name__)

PREFIXES = ("convnext.", "visual.trunk.", "trunk.", "model.")
NAMINGS = ("hf", "timm", "original")

_RULES: dict[str, list[tuple[re.Pattern[str], Callable[[re.Match[str]], str]]]] = {
    "hf": [
        (re.compile(r"embeddings\.patch_embeddings\.(weight|bias)"), lambda m: f"stem.0.{m[1]}"),
        (re.compile(r"embeddings\.layernorm\.(weight|bias)"), lambda m: f"stem.1.{m[1]}"),
        (
            re.compile(r"encoder\.stages\.(\d+)\.downsampling_layer\.([01])\.(weight|bias)"),
            lambda m: f"downsample.{int(m[1]) - 1}.{m[2]}.{m[3]}",
        ),
        (
            re.compile(r"encoder\.stages\.(\d+)\.layers\.(\d+)\.(\w+)(?:\.(weight|bias))?"),
            lambda m: _block_key(
                m,
                {
                    "dwconv": "dwconv",
                    "layernorm": "norm",
                    "pwconv1": "fc1",
                    "pwconv2": "fc2",
                    "layer_scale_parameter": "gamma",
                },
            ),
        ),
        (re.compile(r"layernorm\.(weight|bias)"), lambda m: f"norm.{m[1]}"),
    ],
    "timm": [
        (re.compile(r"stem\.([01])\.(weight|bias)"), lambda m: f"stem.{m[1]}.{m[2]}"),
        (
            re.compile(r"stages\.(\d+)\.downsample\.([01])\.(weight|bias)"),
            lambda m: f"downsample.{int(m[1]) - 1}.{m[2]}.{m[3]}",
        ),
        (
            re.compile(r"stages\.(\d+)\.blocks\.(\d+)\.([\w.]+?)(?:\.(weight|bias))?"),
            lambda m: _block_key(
                m,
                {
                    "conv_dw": "dwconv",
                    "norm": "norm",
                    "mlp.fc1": "fc1",
                    "mlp.fc2": "fc2",
                    "gamma": "gamma",
                },
            ),
        ),
        (re.compile(r"(?:head\.norm|norm_pre)\.(weight|bias)"), lambda m: f"norm.{m[1]}"),
    ],
    "original": [
        (
            re.compile(r"downsample_layers\.(\d+)\.([01])\.(weight|bias)"),
            lambda m: (
                f"stem.{m[2]}.{m[3]}"
                if m[1] == "0"
                else f"downsample.{int(m[1]) - 1}.{m[2]}.{m[3]}"
            ),
        ),
        (
            re.compile(r"stages\.(\d+)\.(\d+)\.(\w+)(?:\.(weight|bias))?"),
            lambda m: _block_key(
                m,
                {
                    "dwconv": "dwconv",
                    "norm": "norm",
                    "pwconv1": "fc1",
                    "pwconv2": "fc2",
                    "gamma": "gamma",
                },
            ),
        ),
        (re.compile(r"norm\.(weight|bias)"), lambda m: f"norm.{m[1]}"),
    ],
}
# Keys of classifier heads / projections: not part of the trunk.
_SKIP = re.compile(r"(classifier|head\.fc|head\.proj|head\.mlp|fc|proj|pooler)(\.|$)")


def _block_key(m: re.Match[str], names: dict[str, str]) -> str:
    stage, block, module, param = m[1], m[2], m[3], m[4]
    if module not in names:
        raise LoaderError(f"unexpected ConvNeXt block weight {m[0]!r}")
    suffix = f".{param}" if param else ""
    return f"stages.{stage}.{block}.{names[module]}{suffix}"


def strip_prefix(key: str) -> str:
    for prefix in PREFIXES:
        if key.startswith(prefix):
            return key[len(prefix) :]
    return key


def detect_naming(keys: list[str]) -> str:
    """ "hf", "timm" or "original", from which stem key the file has."""
    stripped = {strip_prefix(k) for k in keys}
    if "embeddings.patch_embeddings.weight" in stripped:
        return "hf"
    if "stem.0.weight" in stripped:
        return "timm"
    if "downsample_layers.0.0.weight" in stripped:
        return "original"
    raise LoaderError(
        "not a ConvNeXt checkpoint in HF, timm/OpenCLIP or original naming (no stem weight "
        f"among {sorted(stripped)[:5]}...)"
    )


def convnext_key_map(keys: list[str]) -> dict[str, str]:
    """Source key -> our `ConvNeXt` key, for every trunk weight in `keys`."""
    # An OpenCLIP checkpoint holds the whole CLIP model: only its `visual.trunk.` is the HR branch.
    keys = [k for k in keys if k.startswith("visual.trunk.")] or keys
    naming = detect_naming(keys)
    out: dict[str, str] = {}
    for key in keys:
        name = strip_prefix(key)
        for pattern, rename in _RULES[naming]:
            if (match := pattern.fullmatch(name)) is not None:
                out[key] = rename(match)
                break
        else:
            if not _SKIP.match(name) and not name.startswith("head."):
                raise LoaderError(f"unexpected weight {key!r} in a {naming} ConvNeXt checkpoint")
    return out


def convnext_shape(key_map: dict[str, str], source: WeightSource) -> tuple[tuple[int, ...], ...]:
    """(dims, depths) of the ConvNeXt in `source`, read from its keys and stem/downsample shapes."""
    by_ours = {v: k for k, v in key_map.items()}
    depths: dict[int, int] = {}
    for ours in key_map.values():
        if (m := re.fullmatch(r"stages\.(\d+)\.(\d+)\.dwconv\.weight", ours)) is not None:
            depths[int(m[1])] = max(depths.get(int(m[1]), 0), int(m[2]) + 1)
    n = len(depths)
    if n == 0 or sorted(depths) != list(range(n)):
        raise LoaderError(f"ConvNeXt stages are not 0..n-1: {sorted(depths)}")
    dims = [int(source.get(by_ours["stem.0.weight"]).shape[0])]
    for i in range(n - 1):
        dims.append(int(source.get(by_ours[f"downsample.{i}.1.weight"]).shape[0]))
    return tuple(dims), tuple(depths[i] for i in range(n))


def load_convnext(
    model: ConvNeXt, source: WeightSource, dtype: torch.dtype = torch.float32
) -> ConvNeXt:
    """Fill our `ConvNeXt` from a checkpoint in any of the namings (shapes must agree)."""
    key_map = convnext_key_map(source.keys())
    state: dict[str, Tensor] = {}
    for key, tensor in source.read(list(key_map), dtype):
        state[key_map[key]] = tensor
    missing_norm = "norm.weight" not in state
    if missing_norm:
        logger.info("%s has no final ConvNeXt LayerNorm: it starts as the identity", source.path)
        state["norm.weight"] = torch.ones_like(model.norm.weight, dtype=dtype)
        state["norm.bias"] = torch.zeros_like(model.norm.bias, dtype=dtype)
    load_state_dict_strict(model, state)
    return model
