"""Where the shared real data (``../shared/data``, the KITTI frame) lives, for every test.

In order: ``LLMI3D_SHARED_DATA``; ``shared/data`` beside the repository root (``/X/main`` ->
``/X/shared``); and, for a local clone made elsewhere (``git clone /X/main /tmp/ci``, which is
how CI checks a submission), ``shared/data`` beside the repository it was cloned from.
"""

from __future__ import annotations

import os
import subprocess
from functools import cache
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


@cache
def shared_data_dir() -> Path:
    if "LLMI3D_SHARED_DATA" in os.environ:
        return Path(os.environ["LLMI3D_SHARED_DATA"]).resolve()
    beside = (REPO.parent / "shared" / "data").resolve()
    if beside.is_dir():
        return beside
    try:
        origin = subprocess.run(
            ["git", "-C", str(REPO), "remote", "get-url", "origin"],
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return beside
    origin_path = Path(origin.removeprefix("file://"))
    if origin_path.is_absolute() and (origin_path.parent / "shared" / "data").is_dir():
        return (origin_path.parent / "shared" / "data").resolve()
    return beside
