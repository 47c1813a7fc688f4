"""Is one checkpoint better than another? A paired comparison on the same held-out objects.

Two `llmi3d eval` runs on the same `--data` already ground the same samples, but they report
two accuracies, not the standard error of their difference, which is what deciding between
checkpoints needs. Here every sample of each `--prompt` kind is grounded by every `--model`,
and each model after the first is scored against the first with `bench.prompt_gain.paired_gain`:
the gain in Acc@t, its standard error from the per-object differences, and McNemar's z on the
objects only one of the two gets right.

    python -m bench.model_gain --model default --model runs/dense7/ema.safetensors \
        --data synthetic:2000000:300 --prompt caption --prompt box --prompt point

Writes bench/results/model_gain-NAME.json, NAME the last model's file stem (or `--name`).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from bench.prompt_gain import compare, grounded_ious, write_result
from model.data.types import PromptKind

KINDS: tuple[PromptKind, ...] = ("caption", "box", "point", "vqa")


def model_names(models: list[str]) -> list[str]:
    """Distinct short names for the models (file stems, with their folder where stems repeat)."""
    stems = [Path(m).stem for m in models]
    names = [
        f"{Path(m).parent.name}/{s}" if stems.count(s) > 1 else s
        for m, s in zip(models, stems, strict=True)
    ]
    if len(set(names)) != len(names):
        raise ValueError(f"give distinct models, got {models}")
    return names


def main(argv: list[str] | None = None) -> int:
    import torch

    from model.data.synthetic import SyntheticDataset
    from model.training.run_setup import load_grounder

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--model", action="append", required=True, help="twice or more")
    parser.add_argument("--data", default="synthetic:2000000:300", help="synthetic:SEED:N")
    parser.add_argument("--prompt", action="append", choices=KINDS, help="default: caption")
    parser.add_argument("--name", help="the results file's suffix")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--batch-size", type=int, default=32)
    args = parser.parse_args(argv)
    if len(args.model) < 2:
        parser.error("give --model at least twice: the first is the baseline")
    try:
        names = model_names(args.model)
    except ValueError as err:
        parser.error(str(err))
    _, seed, n = args.data.split(":")
    torch.set_num_threads(args.threads)
    grounders = [load_grounder(m) for m in args.model]
    result: dict[str, object] = {
        "models": dict(zip(names, args.model, strict=True)),
        "data": args.data,
    }
    for kind in args.prompt or ["caption"]:
        samples = list(SyntheticDataset(int(seed), int(n), prompt_kinds=(kind,)))
        ious = {
            name: grounded_ious(grounder, samples, kind, args.batch_size)
            for name, grounder in zip(names, grounders, strict=True)
        }
        result[kind] = compare(ious, base=names[0])
    write_result(f"model_gain-{(args.name or names[-1]).replace('/', '-')}", result)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
