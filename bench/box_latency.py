"""Box-prompt latency with and without the estimated ground plane (issue 24), in one run.

Every real_dev object is grounded as a lone box prompt (`Grounder.prepare` + `Grounder.ground`,
a batch of one, as one request is) in each mode, the modes interleaved prompt by prompt so that
the shared machine's load hits them alike:

- `default`: no plane, no detector (a lone box prompt's plane comes only from other box prompts
  of its image in the same batch, `model.pipeline.processor.share_ground`);
- `estimate_full`: `Grounder.estimate_ground` on: the detector's whole-image read (at most
  `MAX_PIXELS`, KITTI's frame at its own size) for the plane, what the setting runs;
- `estimate_quarter`: the same read at a quarter of the pixels (`detect_batch`'s
  `max_pixels`), the cheaper read that was tried and left out (it finds fewer objects).

With `--base REV` the `default` mode also runs alone from a `git archive` of that revision and
from this tree, each in a fresh process, alternating, for the ratio to the code before. Reports
median milliseconds and the ratios to `default` (and to the base), written to `--out`.

    PYTHONPATH=$PWD .venv/bin/python bench/box_latency.py --base da8a08f --threads 1
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DATA = ROOT.parent / "shared" / "data" / "real_dev" / "annotations.json"
MODES = ("default", "estimate_full", "estimate_quarter")


def time_modes(data: str, modes: list[str], threads: int, passes: int) -> dict[str, list[float]]:
    """Milliseconds per lone box prompt for each mode, interleaved (imports the tree on
    sys.path: this checkout or the archived base)."""
    import torch

    from model.data import load_dataset
    from model.pipeline import coco_detector
    from model.training.evaluate import grounding_input
    from model.training.run_setup import load_grounder

    torch.set_num_threads(threads)
    samples = list(load_dataset(f"real:{data}"))
    grounder = load_grounder("default")
    detector = grounder.detector
    full_read = detector.detect_batch
    quarter = functools.partial(full_read, max_pixels=coco_detector.MAX_PIXELS // 4)
    out: dict[str, list[float]] = {m: [] for m in modes}
    for _ in range(passes):
        for sample in samples:
            for mode in modes:
                grounder.estimate_ground = mode != "default"
                if mode != "default":  # a lone box prompt's only read is the plane's
                    detector.detect_batch = quarter if mode == "estimate_quarter" else full_read
                start = time.perf_counter()
                grounder.ground([grounder.prepare(grounding_input(sample, "box", False))])
                out[mode].append((time.perf_counter() - start) * 1000.0)
    return out


def run_tree(root: Path, data: str, modes: list[str], threads: int, passes: int) -> dict:
    """`time_modes` in a fresh interpreter importing the code under `root`."""
    env = {**os.environ, "PYTHONPATH": str(root)}
    code = (
        "import json, sys; sys.path.insert(0, sys.argv[1]); import box_latency as b; "
        "print(json.dumps(b.time_modes(sys.argv[2], sys.argv[3].split(','), "
        "int(sys.argv[4]), int(sys.argv[5]))))"
    )
    args = [str(Path(__file__).parent), data, ",".join(modes), str(threads), str(passes)]
    done = subprocess.run(
        [sys.executable, "-P", "-c", code, *args],
        env=env, cwd=root, capture_output=True, text=True, check=True,
    )  # fmt: skip
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default=str(DATA))
    parser.add_argument("--base", help="git revision whose default box prompt to time beside")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--passes", type=int, default=1)
    parser.add_argument("--rounds", type=int, default=2, help="alternations with --base")
    parser.add_argument("--out", type=Path, default=ROOT / "bench/results/box_latency.json")
    plan = parser.parse_args()
    rounds = []
    with tempfile.TemporaryDirectory() as tmp:
        base_root = None
        if plan.base:
            sys.path.insert(0, str(Path(__file__).parent))
            from ab_ground import checkout

            base_root = checkout(plan.base, Path(tmp))
        for _ in range(plan.rounds):
            new = run_tree(ROOT, plan.data, list(MODES), plan.threads, plan.passes)
            base = new_alone = None
            if base_root is not None:  # the default alone in each tree: the same work around it
                base = run_tree(base_root, plan.data, ["default"], plan.threads, plan.passes)
                new_alone = run_tree(ROOT, plan.data, ["default"], plan.threads, plan.passes)
            rounds.append({"new": new, "base": base, "new_alone": new_alone})
    median = {m: [round(statistics.median(r["new"][m]), 1) for r in rounds] for m in MODES}
    result: dict = {
        "plan": {**vars(plan), "out": str(plan.out)},
        "machine": {"cpus": os.cpu_count(), "load_average": os.getloadavg()},
        "median_ms": median,
        "ratio_to_default": {
            m: round(
                statistics.mean(
                    statistics.median(r["new"][m]) / statistics.median(r["new"]["default"])
                    for r in rounds
                ),
                3,
            )
            for m in MODES
        },
    }
    if plan.base:
        result["alone_default_median_ms"] = {
            side: [round(statistics.median(r[side]["default"]), 1) for r in rounds]
            for side in ("new_alone", "base")
        }
        result["default_over_base"] = round(
            statistics.mean(
                statistics.median(r["new_alone"]["default"])
                / statistics.median(r["base"]["default"])
                for r in rounds
            ),
            3,
        )
    plan.out.parent.mkdir(parents=True, exist_ok=True)
    plan.out.write_text(json.dumps(result, indent=2) + "\n")
    sys.stdout.write(json.dumps({k: v for k, v in result.items() if k != "plan"}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
