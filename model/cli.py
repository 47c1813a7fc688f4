"""`llmi3d train` and `llmi3d eval` (registered by clients/cli.py, docs/ARCHITECTURE.md).

    llmi3d train --config default --data synthetic:0:1000000 --time-budget-min 20 --out runs/d
    llmi3d train --resume runs/d --steps 4000
    llmi3d eval  --model default --data synthetic:1000000:500 --prompt box --json

User errors (unknown config, bad --data spec, missing checkpoint, bad values) exit with code 2
and a one-line message on stderr; `eval --json` prints one JSON object as the last stdout line.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from pathlib import Path
from typing import Any

logger = logging.getLogger(__name__)

EXIT_USAGE = 2
_PROMPTS = ("caption", "box", "point", "vqa")


def _fail(command: str, err: BaseException) -> int:
    sys.stderr.write(f"llmi3d {command}: error: {err}\n")
    return EXIT_USAGE


def _add_set_option(p: argparse.ArgumentParser, help_text: str) -> None:
    """The repeatable `--set KEY=VALUE` (parsed by `model.training.settings.parse_overrides`)."""
    p.add_argument(
        "--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE", help=help_text
    )


def _kinds(text: str) -> tuple[str, ...]:
    kinds = tuple(k.strip() for k in text.split(",") if k.strip())
    bad = [k for k in kinds if k not in _PROMPTS]
    if not kinds or bad:
        raise argparse.ArgumentTypeError(
            f"expected a comma-separated subset of {','.join(_PROMPTS)}, got {text!r}"
        )
    return kinds


def add_train_command(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "train",
        help="train / LoRA fine-tune a model on synthetic or Omni3D-style data",
        description="Train LLMI3D: LoRA on the LLM + full training of the parts the config "
        "names, AdamW, warmup + cosine LR, checkpoints + metrics in --out.",
    )
    p.add_argument("--config", default="default", help="registered config name (default: default)")
    p.add_argument("--from", dest="init_from", metavar="CKPT", help="start from a checkpoint")
    p.add_argument(
        "--data",
        default="synthetic:0:1000000",
        help="synthetic:SEED:N or an Omni3D / mono3d JSON path",
    )
    p.add_argument("--prompt-kinds", type=_kinds, default=_PROMPTS, help="e.g. caption,box")
    p.add_argument("--steps", type=int, help="optimizer steps")
    p.add_argument("--time-budget-min", type=float, help="stop after this many minutes")
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--grad-accum", type=int, default=1)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--weight-decay", type=float, default=0.05)
    p.add_argument("--warmup-steps", type=int)
    p.add_argument("--grad-clip", type=float, default=1.0)
    p.add_argument(
        "--ema-decay",
        type=float,
        default=0.0,
        help="also keep an EMA of the weights, saved as OUT/ema.safetensors (e.g. 0.999; 0 = off)",
    )
    p.add_argument("--lora-rank", type=int, help="override the config's LoRA rank")
    p.add_argument("--lora-alpha", type=float, help="override the config's LoRA alpha")
    p.add_argument("--device", default="cpu", help="cpu or cuda[:N]")
    p.add_argument("--amp", action="store_true", help="mixed precision (bf16; fp16 on old GPUs)")
    p.add_argument(
        "--nproc",
        type=int,
        default=1,
        help="data-parallel processes: relaunches under torchrun --nproc_per_node N",
    )
    p.add_argument("--fsdp", action="store_true", help="under torchrun: FSDP instead of DDP")
    p.add_argument(
        "--grad-checkpointing",
        action="store_true",
        help="recompute LLM/CLIP block activations in backward (less memory, ~30%% more time)",
    )
    p.add_argument("--num-workers", type=int, default=0, help="DataLoader worker processes")
    p.add_argument("--threads", type=int, help="torch threads (1 is fastest on a busy CPU)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="runs/train", help="output directory")
    p.add_argument("--resume", metavar="DIR", help="continue the run saved in DIR exactly")
    p.add_argument("--checkpoint-every", type=int, default=200, help="steps between checkpoints")
    _add_set_option(p, "override a config field, e.g. --set depth_mode=virtual (repeatable)")
    p.add_argument(
        "--synthetic",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a SyntheticConfig field of synthetic data, e.g. 'hfov_deg_range=[50,60]'",
    )
    p.add_argument("--eval-data", help="held-out spec evaluated at the end (recorded in the card)")
    p.add_argument("--eval-prompts", type=_kinds, default=("caption",))
    p.add_argument("--no-progress", action="store_true", help="no tqdm bar")
    p.set_defaults(func=run_train)


def _settings_from_args(args: argparse.Namespace) -> Any:
    from model.training.settings import TrainSettings, load_settings, parse_overrides

    if args.resume:
        settings = load_settings(args.resume)
        # A resumed run keeps its settings; only how long it runs and where may change.
        if args.steps is not None:
            settings.steps = args.steps
        if args.time_budget_min is not None:
            settings.time_budget_min = args.time_budget_min
        settings.out = args.resume
        settings.progress = not args.no_progress
        settings.grad_checkpointing = settings.grad_checkpointing or args.grad_checkpointing
        settings.__post_init__()
        return settings
    overrides = parse_overrides(args.overrides)
    if args.lora_rank is not None:
        overrides["lora_rank"] = args.lora_rank
    if args.lora_alpha is not None:
        overrides["lora_alpha"] = args.lora_alpha
    return TrainSettings(
        config=args.config,
        overrides=overrides,
        init_from=args.init_from,
        data=args.data,
        prompt_kinds=args.prompt_kinds,
        steps=args.steps,
        time_budget_min=args.time_budget_min,
        batch_size=args.batch_size,
        grad_accum=args.grad_accum,
        lr=args.lr,
        warmup_steps=args.warmup_steps,
        weight_decay=args.weight_decay,
        grad_clip=args.grad_clip,
        ema_decay=args.ema_decay,
        device=args.device,
        amp=args.amp,
        fsdp=args.fsdp,
        grad_checkpointing=args.grad_checkpointing,
        num_workers=args.num_workers,
        threads=args.threads,
        seed=args.seed,
        out=args.out,
        checkpoint_every=args.checkpoint_every,
        eval_data=args.eval_data,
        eval_prompts=args.eval_prompts,
        synthetic=parse_overrides(args.synthetic),
        progress=not args.no_progress,
    )


def _relaunch_under_torchrun(args: argparse.Namespace) -> int:
    """`--nproc N`: run this same command under torchrun, without --nproc, and wait for it."""
    import subprocess

    from model.training.distributed import torchrun_command

    argv = list(getattr(args, "argv", None) or sys.argv[1:])
    if argv[:1] != ["train"]:
        argv = argv[argv.index("train") :] if "train" in argv else ["train", *argv]
    kept: list[str] = []
    skip = False
    for item in argv:
        if skip:
            skip = False
        elif item == "--nproc":
            skip = True
        elif not item.startswith("--nproc="):
            kept.append(item)
    return subprocess.call(torchrun_command(args.nproc, kept))


def run_train(args: argparse.Namespace) -> int:
    from model.training.distributed import shutdown

    try:
        code = _train(args)
    except BaseException:
        shutdown(wait=False)
        raise
    shutdown(wait=code == 0)  # under torchrun: every rank leaves the process group
    return code


def _train(args: argparse.Namespace) -> int:
    from model.training.train import train

    if args.nproc < 1:
        return _fail("train", ValueError(f"--nproc must be >= 1, got {args.nproc}"))
    if args.nproc > 1 and "WORLD_SIZE" not in os.environ:
        return _relaunch_under_torchrun(args)
    if args.fsdp and "WORLD_SIZE" not in os.environ:
        return _fail("train", ValueError("--fsdp shards over processes: give --nproc N (N > 1)"))
    try:
        settings = _settings_from_args(args)
        result = train(settings, resume=args.resume)
    except (ValueError, FileNotFoundError, KeyError) as err:
        return _fail("train", err)
    summary = {
        "out": str(result.out),
        "steps": result.steps,
        "samples": result.samples,
        "elapsed_s": round(result.elapsed_s, 1),
        "final_loss": result.final_loss,
        "checkpoint": str(Path(result.out) / "checkpoint.safetensors"),
        "ema_checkpoint": (
            str(Path(result.out) / "ema.safetensors") if settings.ema_decay > 0 else None
        ),
        "metrics": result.metrics,
    }
    if os.environ.get("RANK", "0") == "0":  # under torchrun, one summary line
        sys.stdout.write(json.dumps(summary) + "\n")
    return 0


def add_eval_command(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "eval",
        help="evaluate a model: Acc@0.25 / Acc@0.5, depth and size errors",
        description="Ground every sample of --data and report the paper's metrics.",
    )
    p.add_argument("--model", default="default", help="config/checkpoint name or path")
    p.add_argument(
        "--data",
        required=True,
        help="synthetic:SEED:N, real:PATH (real_dev-format photos) or an Omni3D / mono3d JSON path",
    )
    p.add_argument("--prompt", choices=_PROMPTS, default="caption", help="prompt kind")
    p.add_argument("--iou", choices=("exact", "axis-aligned"), default="exact")
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, help="torch threads (1 is fastest on a busy CPU)")
    p.add_argument(
        "--synthetic",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a SyntheticConfig field, e.g. --synthetic 'hfov_deg_range=[80,100]'",
    )
    _add_set_option(p, "an inference-only setting, e.g. --set dense_window=0 (not with --record)")
    p.add_argument(
        "--ground-plane",
        nargs="*",
        type=float,
        metavar="A B C D",
        help="give the model the ground plane, as a calibrated camera would: alone, each "
        "scene's own (synthetic scenes know theirs); with a X + b Y + c Z + d = 0, that one "
        "for all (e.g. 0 -1 0 1.65, KITTI's rig). Recorded as metrics.<prompt>+ground_plane",
    )
    p.add_argument("--json", action="store_true", help="last stdout line: one JSON object")
    p.add_argument(
        "--record",
        action="store_true",
        help="also store the metrics in the checkpoint's model card (metrics.<prompt>)",
    )
    p.set_defaults(func=run_eval)


def run_eval(args: argparse.Namespace) -> int:
    import torch

    from model.geometry.ground_plane import normalise_plane
    from model.loaders.checkpoint import resolve_checkpoint
    from model.training.evaluate import GroundPlaneUse, evaluate, format_table
    from model.training.metrics import json_safe, record_metrics
    from model.training.run_setup import eval_samples, load_grounder
    from model.training.settings import parse_overrides

    try:
        if args.batch_size < 1:
            raise ValueError(f"--batch-size must be >= 1, got {args.batch_size}")
        if args.threads is not None:
            if args.threads < 1:
                raise ValueError(f"--threads must be >= 1, got {args.threads}")
            torch.set_num_threads(args.threads)
        samples = eval_samples(args.data, args.prompt, parse_overrides(args.synthetic))
        plane: GroundPlaneUse = False
        if args.ground_plane is not None:
            if len(args.ground_plane) not in (0, 4):
                raise ValueError("--ground-plane takes no values or four: A B C D")
            plane = tuple(args.ground_plane) if args.ground_plane else True  # type: ignore[assignment]
            if isinstance(plane, tuple):
                normalise_plane(torch.tensor(plane, dtype=torch.float64))
            elif samples[0].scene.ground_plane is None:
                raise ValueError(f"--ground-plane: the scenes of {args.data} have no ground plane")
        settings = parse_overrides(args.overrides)
        if args.record and settings:
            raise ValueError("--record keeps the model card's metrics as shipped: drop --set")
        grounder = load_grounder(args.model, args.device)
        grounder.reconfigure(**settings)
        checkpoint = resolve_checkpoint(args.model) if args.record else None
        if args.record and checkpoint is None:
            raise ValueError(f"--record needs a checkpoint, but {args.model!r} is not one")
    except (ValueError, FileNotFoundError, KeyError) as err:
        return _fail("eval", err)
    grounder.model.eval()
    with torch.inference_mode():
        metrics = evaluate(grounder, samples, args.prompt, args.iou, args.batch_size, plane)
    metrics = {
        "model": grounder.name,
        "data": args.data,
        "synthetic": args.synthetic,
        "settings": settings,
        **metrics,
    }
    if checkpoint is not None:
        key = args.prompt + ("" if plane is False else "+ground_plane")
        key = key if args.iou == "exact" else f"{key}/{args.iou}"
        record_metrics(checkpoint, key, {k: v for k, v in metrics.items() if k != "model"})
    sys.stdout.write(format_table(metrics) + "\n")
    if args.json:
        sys.stdout.write(json.dumps(json_safe(metrics)) + "\n")
    return 0


def main(argv: list[str] | None = None) -> int:
    """`python -m model.cli train|eval ...`: the two commands without the rest of `llmi3d`."""
    parser = argparse.ArgumentParser(prog="python -m model.cli")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    add_train_command(subparsers)
    add_eval_command(subparsers)
    args = parser.parse_args(argv)
    args.argv = list(argv) if argv is not None else sys.argv[1:]
    logging.basicConfig(
        level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
