"""Does a 2D box or point make the model better than the caption alone? A paired comparison.

`llmi3d eval --prompt box` and `--prompt caption` draw their samples separately (the prompt
kind steers which object of a scene is asked about), so their accuracies come from different
objects and their difference carries both sets' sampling noise. Here every caption sample of
`--data` is grounded three times on the same image and object: the caption alone, the caption
plus the object's 2D box, the caption plus its projected centre as a point (as
`model.training.evaluate.grounding_input` re-prompts a sample). The difference in Acc@t is then the
mean
of per-object differences; its standard error comes from those, and the discordant counts
(`better`: right only with the visual prompt, `worse`: right only with the caption) give
McNemar's z = (better - worse) / sqrt(better + worse).

    python bench/prompt_gain.py --model default --data synthetic:1000000:2000

Writes bench/results/prompt_gain-MODEL.json.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from model.data.types import GroundingSample, PromptKind
from model.training.evaluate import BoxArrays, box_ious

if TYPE_CHECKING:
    from model.pipeline.grounder import Grounder

RESULTS = Path(__file__).resolve().parent / "results"
THRESHOLDS = (0.25, 0.5)
KINDS: tuple[PromptKind, ...] = ("caption", "box", "point")


def paired_gain(base: np.ndarray, other: np.ndarray, threshold: float) -> dict[str, float]:
    """IoUs (N,) of the same objects under two prompts → the gain in Acc@threshold of `other`
    over `base`, its standard error and McNemar's z on the discordant objects."""
    a, b = base > threshold, other > threshold
    diff = b.astype(np.float64) - a
    better, worse = int((b & ~a).sum()), int((a & ~b).sum())
    return {
        "gain": float(diff.mean()),
        "se": float(diff.std(ddof=1) / math.sqrt(len(diff))) if len(diff) > 1 else math.nan,
        "better": better,
        "worse": worse,
        "mcnemar_z": (better - worse) / math.sqrt(better + worse) if better + worse else 0.0,
    }


def compare(ious: dict[str, np.ndarray], base: str = "caption") -> dict[str, object]:
    """{prompt: IoUs (N,)} → per prompt Acc@t, and for each other prompt its `paired_gain`."""
    out: dict[str, object] = {
        "n": len(ious[base]),
        "accuracy": {
            kind: {f"Acc@{t}": float((v > t).mean()) for t in THRESHOLDS}
            for kind, v in ious.items()
        },
    }
    out["gain_over_" + base] = {
        kind: {f"Acc@{t}": paired_gain(ious[base], v, t) for t in THRESHOLDS}
        for kind, v in ious.items()
        if kind != base
    }
    return out


def grounded_ious(
    grounder: Grounder, samples: list[GroundingSample], kind: PromptKind, batch_size: int
) -> np.ndarray:
    """IoUs (N,) of `grounder`'s boxes for `samples` re-prompted as `kind`, with their objects."""
    import torch

    from model.training.evaluate import ground_batched

    grounder.model.eval()
    with torch.inference_mode():
        boxes, _ = ground_batched(grounder, samples, kind, batch_size=batch_size)
    gt = BoxArrays.from_annotations([s.object for s in samples])
    return box_ious(BoxArrays.from_predictions(boxes), gt)


def write_result(name: str, result: dict[str, object]) -> Path:
    """`result` as bench/results/NAME.json, and printed."""
    RESULTS.mkdir(parents=True, exist_ok=True)
    out = RESULTS / f"{name}.json"
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))
    return out


def main(argv: list[str] | None = None) -> int:
    import torch

    from model.data.synthetic import SyntheticDataset
    from model.training.run_setup import load_grounder

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--model", default="default")
    parser.add_argument("--data", default="synthetic:1000000:500", help="synthetic:SEED:N")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--batch-size", type=int, default=32)
    args = parser.parse_args(argv)
    _, seed, n = args.data.split(":")
    torch.set_num_threads(args.threads)
    samples: list[GroundingSample] = list(
        SyntheticDataset(int(seed), int(n), prompt_kinds=("caption",))
    )
    grounder = load_grounder(args.model)
    ious = {kind: grounded_ious(grounder, samples, kind, args.batch_size) for kind in KINDS}
    result = {"model": args.model, "data": args.data} | compare(ious)
    write_result(f"prompt_gain-{Path(args.model).stem}", result)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
