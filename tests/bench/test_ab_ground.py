"""bench/ab_ground.py serves an earlier revision from its own archived code, not the checkout's."""

from __future__ import annotations

import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "bench"))

import ab_ground  # noqa: E402


def test_the_base_revision_runs_its_archived_code(tmp_path: Path) -> None:
    base = ab_ground.checkout("HEAD", tmp_path / "base")
    env = {**os.environ, "PYTHONPATH": str(base)}
    files = ab_ground.imported_from(env)
    assert len(files) == 2
    assert all(f.is_relative_to(base.resolve()) for f in files), files
    here = ab_ground.imported_from({**env, "PYTHONPATH": str(ROOT)})
    assert all(f.is_relative_to(ROOT) for f in here), here
