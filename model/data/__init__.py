"""Data for training and evaluation: synthetic IG3D-style scenes, Omni3D and mono3d loaders,
and the prompts built on them (LLMI3D, "IG3D dataset" and "Experiments").

``load_dataset(spec)`` is the one entry point the ``llmi3d train`` / ``llmi3d eval`` commands use:

- ``synthetic:SEED:N`` -> a ``SyntheticDataset`` of N on-the-fly samples;
- ``real:path/to/annotations.json`` -> real photographs in the real_dev format
  (``model/data/real.py``), one caption sample per object ("the <category>"), for measuring only;
- ``path/to/file.json`` -> Omni3D or mono3d COCO annotations (detected from their keys), one
  caption sample per object (its dataset caption, else its category name).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from model.data.mono3d import is_mono3d, load_mono3d
from model.data.omni3d import is_omni3d, load_omni3d, read_json, write_omni3d
from model.data.prompts import dataset_samples, describe, make_sample, sample_grounding
from model.data.real import load_real
from model.data.synthetic import SyntheticConfig, SyntheticDataset, export_omni3d, generate_scene
from model.data.types import GroundingSample, ObjectAnnotation, PromptKind, Scene

__all__ = [
    "GroundingSample",
    "ObjectAnnotation",
    "PromptKind",
    "Scene",
    "SyntheticConfig",
    "SyntheticDataset",
    "dataset_samples",
    "describe",
    "export_omni3d",
    "generate_scene",
    "load_dataset",
    "load_mono3d",
    "load_omni3d",
    "load_real",
    "make_sample",
    "sample_grounding",
    "write_omni3d",
]


def _parse_int(text: str, name: str, spec: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise ValueError(
            f"dataset spec {spec!r}: {name} must be an integer, got {text!r}"
        ) from None


def load_dataset(
    spec: str,
    config: SyntheticConfig | None = None,
    image_root: str | Path | None = None,
    prompt_kinds: Sequence[PromptKind] = ("caption", "box", "point", "vqa"),
) -> Sequence[GroundingSample]:
    """Samples named by ``spec``: ``synthetic:SEED:N`` or the path of an annotation JSON.

    ``config`` and ``prompt_kinds`` apply to synthetic data; ``image_root`` to JSON files
    (default: the JSON's folder).
    """
    if not isinstance(spec, str) or not spec.strip():
        raise ValueError(f"dataset spec must be a non-empty string, got {spec!r}")
    if spec.startswith("synthetic"):
        parts = spec.split(":")
        if len(parts) != 3 or parts[0] != "synthetic":
            raise ValueError(f"dataset spec {spec!r} must read synthetic:SEED:N")
        seed, n = _parse_int(parts[1], "SEED", spec), _parse_int(parts[2], "N", spec)
        if seed < 0 or n < 1:
            raise ValueError(f"dataset spec {spec!r}: need SEED >= 0 and N >= 1")
        return SyntheticDataset(seed, n, config, prompt_kinds)
    if spec.startswith("real:"):
        return dataset_samples(load_real(spec.removeprefix("real:")))
    path = Path(spec)
    if path.suffix.lower() != ".json":
        raise ValueError(f"dataset spec {spec!r} is neither synthetic:SEED:N nor a .json file")
    data = read_json(path)
    root = image_root if image_root is not None else path.parent
    if is_omni3d(data):
        scenes = load_omni3d(data, root)
    elif is_mono3d(data):
        scenes = load_mono3d(data, root)
    else:
        raise ValueError(
            f"{path}: not Omni3D (annotations with 'center_cam') nor mono3d COCO "
            "(annotations with 'bbox_cam3d')"
        )
    return dataset_samples(scenes)
