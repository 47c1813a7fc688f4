"""bench/region_decode.py: the yaw read-out table on synthetic selection crops."""

from __future__ import annotations

import json
from pathlib import Path

from bench import region_decode
from model.loaders.checkpoint import save_checkpoint
from model.pipeline.region_reader import RegionHead, region_checkpoint_card


def test_region_decode_writes_the_four_readouts_per_crop_set(tmp_path: Path) -> None:
    card = region_checkpoint_card({}, {})
    save_checkpoint(tmp_path / "r", RegionHead(), card)
    out = tmp_path / "decode.json"
    region_decode.main(
        ["--region", str(tmp_path / "r.safetensors"), "--scenes", "3", "--out", str(out)]
    )
    result = json.loads(out.read_text())
    rows = result["regions"]["r"]
    assert len(rows) == 8 and result["n_crops"]["plain"] > 0
    assert all(0 <= r["median_deg"] <= 90 and 0 <= r["mean_deg"] <= 90 for r in rows.values())
