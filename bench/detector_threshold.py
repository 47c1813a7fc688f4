"""The 2D detector's score threshold, chosen on synthetic scenes only (issue 14).

Caption and point prompts get the detector's box (model/pipeline/detector.py) when it finds one
above
`MIN_SCORE`; this grounds the synthetic held-out seeds with the detector off and at each
threshold, so the threshold can be one at which synthetic caption and point numbers do not fall.
Real photographs are never used here.

    python bench/detector_threshold.py --data synthetic:1000000:500 --threads 1

Writes bench/results/detector_threshold.json.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

from model.pipeline.detector import MIN_SCORE
from model.pipeline.detectors import load_detector
from model.training.evaluate import evaluate
from model.training.metrics import json_safe
from model.training.run_setup import eval_samples, load_grounder

KEYS = ("Acc@0.25", "Acc@0.5", "DepthError", "box2d_iou_median")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", default="default")
    p.add_argument("--data", default="synthetic:1000000:500")
    p.add_argument("--prompts", nargs="+", default=["caption", "point"])
    p.add_argument("--thresholds", nargs="+", type=float, default=[0.3, 0.4, 0.5, 0.6, 0.7])
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", type=Path, default=Path("bench/results/detector_threshold.json"))
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    grounder = load_grounder(args.model, "cpu")
    detector = grounder.detector or load_detector()
    if detector is None:
        sys.exit("no detector: run `make setup`")
    fired = 0  # prompts the detector gave a box to (`prompted_box` refines each chosen one)
    refine = detector.refine

    def counting_refine(image, found):  # type: ignore[no-untyped-def]
        nonlocal fired
        fired += 1
        return refine(image, found)

    detector.refine = counting_refine  # type: ignore[method-assign]
    if hasattr(detector, "refine_batch"):  # the COCO detector refines a batch's boxes at once
        refine_batch = detector.refine_batch

        def counting_refine_batch(found):  # type: ignore[no-untyped-def]
            nonlocal fired
            fired += len(found)
            return refine_batch(found)

        detector.refine_batch = counting_refine_batch  # type: ignore[method-assign]
    rows = []
    for prompt in args.prompts:
        samples = eval_samples(args.data, prompt, {})
        for threshold in [None, *args.thresholds]:
            grounder.detector = None if threshold is None else detector
            detector.min_score = MIN_SCORE[prompt] = threshold or 0.0
            if hasattr(detector, "prompt_min_score"):  # the COCO detector's own thresholds
                detector.prompt_min_score = {**detector.prompt_min_score, prompt: threshold or 0.0}
            fired = 0
            with torch.inference_mode():
                metrics = evaluate(grounder, samples, prompt)
            row = {
                "prompt": prompt,
                "threshold": threshold,
                "detector_boxes": fired / len(samples),
                **{k: metrics[k] for k in KEYS},
            }
            rows.append(row)
            print(json.dumps(json_safe(row)))
    args.out.write_text(
        json.dumps({"model": args.model, "data": args.data, "rows": json_safe(rows)}, indent=1)
        + "\n"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
