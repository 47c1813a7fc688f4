"""Safetensors weight sources: a Hugging Face folder (sharded or not) or one file.

`WeightSource` answers which keys exist and reads one tensor at a time, so a 7B checkpoint
is never held twice in memory. Pickled weights (`*.bin`, `*.pt`) are refused, never opened.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from pathlib import Path

import torch
from safetensors import safe_open
from torch import Tensor


class LoaderError(ValueError):
    """A checkpoint folder that this project cannot represent or that is malformed."""


class WeightSource:
    """Keys → tensors of a `*.safetensors` file or a folder of them (with or without an index)."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self._where = _weight_files(self.path)

    def keys(self) -> list[str]:
        return sorted(self._where)

    def __iter__(self) -> Iterator[str]:
        return iter(self.keys())

    def __contains__(self, key: object) -> bool:
        return key in self._where

    def get(self, key: str, dtype: torch.dtype | None = None, device: str = "cpu") -> Tensor:
        path = self._where[key]
        if not path.is_file():
            raise FileNotFoundError(f"weight file {path} (for {key}) is missing")
        with safe_open(str(path), framework="pt", device=str(device)) as f:
            tensor = f.get_tensor(key)
        return tensor if dtype is None else tensor.to(dtype)

    def read(
        self, keys: list[str], dtype: torch.dtype | None = None, device: str = "cpu"
    ) -> Iterator[tuple[str, Tensor]]:
        """(key, tensor) for `keys`, opening each shard once."""
        by_file: dict[Path, list[str]] = {}
        for key in keys:
            by_file.setdefault(self._where[key], []).append(key)
        for path, file_keys in by_file.items():
            if not path.is_file():
                raise FileNotFoundError(f"weight file {path} (for {file_keys[0]}) is missing")
            with safe_open(str(path), framework="pt", device=str(device)) as f:
                for key in file_keys:
                    tensor = f.get_tensor(key)
                    yield key, tensor if dtype is None else tensor.to(dtype)


def _weight_files(path: Path) -> dict[str, Path]:
    """Key -> the safetensors file holding it (sharded index, or every *.safetensors)."""
    if path.is_file():
        if path.suffix != ".safetensors":
            raise LoaderError(f"{path}: only .safetensors weights are read (pickles are refused)")
        files = [path]
    else:
        if not path.is_dir():
            raise FileNotFoundError(f"{path} is neither a weights file nor a folder")
        index = path / "model.safetensors.index.json"
        if index.is_file():
            weight_map = json.loads(index.read_text()).get("weight_map")
            if not isinstance(weight_map, dict):
                raise LoaderError(f"{index} has no 'weight_map' object")
            return {key: path / name for key, name in weight_map.items()}
        files = sorted(path.glob("*.safetensors"))
        if not files:
            raise FileNotFoundError(
                f"no *.safetensors weights in {path} (pickle .bin is refused; convert it first)"
            )
    where: dict[str, Path] = {}
    for file in files:
        with safe_open(str(file), framework="pt") as f:
            where.update(dict.fromkeys(f.keys(), file))
    return where
