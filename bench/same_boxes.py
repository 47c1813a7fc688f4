"""Every box the shipped model gives, written exactly, to check a change alters none
22).

Grounds every real_dev object with a box, a point and a caption prompt and every object of
`--synthetic N` held-out synthetic scenes with each prompt kind, then writes each prediction's
label, centre, size, rotation and depth sources as Python float reprs (exact for float64).

    python bench/same_boxes.py --out /tmp/before.json          # on the old code
    python bench/same_boxes.py --out /tmp/after.json --against /tmp/before.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import torch

from model.data import load_dataset
from model.training.evaluate import ground_batched
from model.training.run_setup import load_grounder

REAL_DEV = Path(__file__).resolve().parents[2] / "shared" / "data" / "real_dev" / "annotations.json"


def boxes(model: str, real: Path, synthetic: str) -> dict[str, list[dict[str, Any]]]:
    grounder = load_grounder(model)
    out: dict[str, list[dict[str, Any]]] = {}
    for name, spec in (("real_dev", f"real:{real}"), ("synthetic", synthetic)):
        samples = list(load_dataset(spec))
        for kind in ("box", "point", "caption"):
            found, _ = ground_batched(grounder, samples, kind)
            out[f"{name}/{kind}"] = [
                {
                    "label": p.label,
                    "center": [repr(float(v)) for v in p.center],
                    "size": [repr(float(v)) for v in p.size],
                    "rotation": [repr(float(v)) for row in p.rotation for v in row],
                    "depth_sources": list(p.depth_sources),
                }
                for p in found
            ]
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--model", default="default")
    p.add_argument("--real", type=Path, default=REAL_DEV)
    p.add_argument("--synthetic", default="synthetic:1000000:200", help="a synthetic data spec")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--against", type=Path, help="an earlier run's file: exit 1 on any difference")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    result = boxes(args.model, args.real, args.synthetic)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    counts = {k: len(v) for k, v in result.items()}
    print(json.dumps(counts))
    if args.against is None:
        return 0
    before = json.loads(args.against.read_text())
    differ = [
        f"{key}[{i}]"
        for key in sorted(set(before) | set(result))
        for i in range(max(len(before.get(key, [])), len(result.get(key, []))))
        if before.get(key, [])[i : i + 1] != result.get(key, [])[i : i + 1]
    ]
    print(
        f"{sum(counts.values())} boxes, {len(differ)} differ"
        + (f": {differ[:10]}" if differ else "")
    )
    return 1 if differ else 0


if __name__ == "__main__":
    sys.exit(main())
