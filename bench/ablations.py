"""The paper's ablations (LLMI3D Tables 4-7) on our synthetic data, each with the same budget.

    python bench/ablations.py data            # render the train / eval sets once (Omni3D JSON)
    python bench/ablations.py run [--only full,text3d] [--steps 400] [--lr 2e-3]
    python bench/ablations.py report          # markdown tables (docs/RESULTS.md)
    python bench/ablations.py run --round dense   # the same questions over the dense heads
    python bench/ablations.py report --round dense
    python bench/ablations.py latency --round dense
    python bench/ablations.py rotation --round dense  # rotation error by footprint shape
    python bench/ablations.py latency         # ms/box of 3D Query vs Text3D, nothing else running

Every run trains the `tiny` config at hr_size=96 from scratch on box prompts (the 2D box is
drawn on the image, so what differs between runs is how the model turns features into a 3D box,
not whether it finds the object) for the same number of optimizer steps, then is evaluated on
held-out scenes rendered from seeds never used in training. Scenes are small (128-224 px wide)
so that rendering does not dominate the budget; train and eval sets are rendered once to
Omni3D JSON and each object of a scene is one sample.

Groups:
- geometry: direct_xyz / metric depth + back-projection / height depth / virtual depth / both,
  on scenes with horizontal FOV 28-100 degrees;
- focal: the same depth modes trained on FOV 50-60 degrees, tested on 50-60 and on 80-100;
- decoding: Text3D (box as digits) vs 3D Query, accuracy and latency per box; and the 3D Query
  with the paper's plain MLP heads on F_3D (`query_readout=False`) vs with our spatial readout,
  and the readout over our dense heads (`dense_heads=True`), with cell rays and the scene's mean
  feature as their extra input (`dense_context=True`);
- rotation: Euler vs 6D allocentric vs 6D egocentric, and the 6D allocentric loss that treats a
  box and its 180° turn as the same (`rotation_flip_symmetric`);
- encoder: without the HR branch / the depth branch / SECBA vs the full encoder;
- context: the dense heads with and without `dense_context` on a fixed rig where ground contact,
  not apparent size, tells depth (`run --only rig_dense,rig_context --steps 1200`).

Two rounds. "paper" (the default) is the list above on the paper's 3D Query at 400 steps. At
that budget most runs barely learn (Acc@0.25 0.00-0.07), so "dense" asks the questions again on
the architecture the shipped model uses (dense heads, box assignment, flip-symmetric rotation
loss) with 4x the steps (1 600): geometry, focal generalisation, rotation and encoder over the
dense heads, and decoding (Text3D, plain heads, the readout) against them. What the dense heads
cannot take (direct_xyz, no HR branch) is asked against the readout instead. "rotation" trains the
dense round's three rotation parameterisations 4x longer again (6 400 steps).
"""

from __future__ import annotations

import argparse
import glob
import json
import logging
import math
import statistics
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
WORK = ROOT / "runs" / "ablations"
RESULTS = ROOT / "bench" / "results" / "ablations.json"
SMALL_SCENES = {"width_range": [128, 224], "max_side": 224}
RIG_SCENES = {**SMALL_SCENES, "camera_height_range": [1.5, 1.5], "size_jitter": 0.4}
# name: (seed, scenes, SyntheticConfig overrides)
DATASETS: dict[str, tuple[int, int, dict[str, Any]]] = {
    "train_vary": (500_000, 1200, SMALL_SCENES),
    "train_narrow": (600_000, 1200, {**SMALL_SCENES, "hfov_deg_range": [50.0, 60.0]}),
    "eval_vary": (1_000_000, 150, SMALL_SCENES),
    "eval_narrow": (1_200_000, 150, {**SMALL_SCENES, "hfov_deg_range": [50.0, 60.0]}),
    "eval_wide": (1_100_000, 150, {**SMALL_SCENES, "hfov_deg_range": [80.0, 100.0]}),
    # A fixed rig (one camera height, as on a car or a robot) and sizes jittered ±40 %: ground
    # contact against the horizon gives depth, an object's apparent size hardly does.
    "train_rig": (700_000, 1200, RIG_SCENES),
    "eval_rig": (1_300_000, 150, RIG_SCENES),
}
# The ablations were run before the flip-symmetric rotation loss existed: they keep the plain L1
# (the "flip_symmetric" run measures the change).
BASE_OVERRIDES: dict[str, Any] = {"hr_size": 96, "rotation_flip_symmetric": False}
# The dense round's baseline: the shipped model's box decoding on the same tiny network.
DENSE_OVERRIDES: dict[str, Any] = {
    "hr_size": 96,
    "rotation_flip_symmetric": True,
    "dense_heads": True,
    "dense_assign": "box",
}
NO_DENSE: dict[str, Any] = {"dense_heads": False, "dense_assign": "center"}


@dataclass(frozen=True)
class Run:
    name: str
    groups: tuple[str, ...]
    overrides: dict[str, Any] = field(default_factory=dict)
    train: str = "train_vary"
    evals: tuple[str, ...] = ("eval_vary",)


def focal_runs(modes: tuple[str, ...]) -> tuple[Run, ...]:
    """One run per depth mode trained on FOV 50-60° and tested on 50-60° and 80-100°."""
    return tuple(
        Run(
            f"focal_{mode}",
            ("focal",),
            {"depth_mode": mode},
            train="train_narrow",
            evals=("eval_narrow", "eval_wide"),
        )
        for mode in modes
    )


RUNS: tuple[Run, ...] = (
    Run("full", ("geometry", "decoding", "rotation", "encoder")),
    Run("direct_xyz", ("geometry",), {"depth_mode": "direct_xyz"}),
    Run("metric", ("geometry",), {"depth_mode": "metric"}),
    Run("height", ("geometry",), {"depth_mode": "height"}),
    Run("virtual", ("geometry",), {"depth_mode": "virtual"}),
    Run("text3d", ("decoding",), {"box_decoding": "text"}),
    Run("plain_heads", ("decoding",), {"query_readout": False}),
    Run("dense_heads", ("decoding",), {"dense_heads": True}),
    Run("dense_heads_box", ("decoding",), {"dense_heads": True, "dense_assign": "box"}),
    Run(
        "dense_context",
        ("decoding",),
        {"dense_heads": True, "dense_assign": "box", "dense_context": True},
    ),
    Run(
        "rig_dense",
        ("context",),
        {"dense_heads": True, "dense_assign": "box"},
        train="train_rig",
        evals=("eval_rig",),
    ),
    Run(
        "rig_context",
        ("context",),
        {"dense_heads": True, "dense_assign": "box", "dense_context": True},
        train="train_rig",
        evals=("eval_rig",),
    ),
    Run("euler", ("rotation",), {"rotation": "euler"}),
    Run("6d_egocentric", ("rotation",), {"rotation": "6d_egocentric"}),
    Run("flip_symmetric", ("rotation",), {"rotation_flip_symmetric": True}),
    Run("no_hr_branch", ("encoder",), {"use_hr_branch": False}),
    Run("no_depth_branch", ("encoder",), {"use_depth_branch": False}),
    Run("no_secba", ("encoder",), {"use_secba": False}),
    *focal_runs(("virtual+height", "direct_xyz", "metric", "virtual", "height")),
)


DEPTH_MODES = ("virtual+height", "metric", "virtual", "height")
DENSE_RUNS: tuple[Run, ...] = (
    Run("full", ("geometry", "decoding", "rotation", "encoder")),
    *(Run(mode, ("geometry",), {"depth_mode": mode}) for mode in DEPTH_MODES[1:]),
    Run("readout", ("decoding", "geometry", "encoder"), NO_DENSE),
    # what the dense heads cannot take, against the readout instead of them
    Run("readout_direct_xyz", ("geometry",), {**NO_DENSE, "depth_mode": "direct_xyz"}),
    Run("readout_no_hr_branch", ("encoder",), {**NO_DENSE, "use_hr_branch": False}),
    Run("plain_heads", ("decoding",), {**NO_DENSE, "query_readout": False}),
    Run("text3d", ("decoding",), {**NO_DENSE, "box_decoding": "text"}),
    Run("euler", ("rotation",), {"rotation": "euler"}),
    Run("6d_egocentric", ("rotation",), {"rotation": "6d_egocentric"}),
    Run("no_flip_symmetric", ("rotation",), {"rotation_flip_symmetric": False}),
    Run("no_depth_branch", ("encoder",), {"use_depth_branch": False}),
    Run("no_secba", ("encoder",), {"use_secba": False}),
    *focal_runs(DEPTH_MODES),
)


@dataclass(frozen=True)
class Round:
    """One set of runs over one baseline: where they are kept and how long each trains."""

    base: dict[str, Any]
    runs: tuple[Run, ...]
    steps: int
    work: Path
    results: Path
    latency: tuple[str, ...] = ("full", "plain_heads", "text3d")  # runs `latency` times


ROUNDS: dict[str, Round] = {
    "paper": Round(BASE_OVERRIDES, RUNS, 400, WORK, RESULTS),
    "dense": Round(
        DENSE_OVERRIDES,
        DENSE_RUNS,
        1600,
        WORK / "dense",
        RESULTS.with_name("ablations-dense.json"),
        latency=("full", "plain_heads", "text3d", "readout"),
    ),
    # At 1 600 steps no rotation parameterisation learns yaw much past a constant: 4x longer.
    "rotation": Round(
        DENSE_OVERRIDES,
        tuple(r for r in DENSE_RUNS if r.name in ("full", "euler", "6d_egocentric")),
        6400,
        WORK / "rotation",
        RESULTS.with_name("ablations-rotation.json"),
    ),
}


def run_overrides(round_: Round, run: Run) -> dict[str, Any]:
    """The config overrides of one run: the round's baseline with the run's change on top."""
    return {**round_.base, **run.overrides}


def dataset_path(name: str) -> Path:
    return WORK / "data" / name / "annotations.json"


def make_data() -> None:
    from model.data.synthetic import SyntheticDataset, export_omni3d
    from model.training.run_setup import synthetic_config

    for name, (seed, n, overrides) in DATASETS.items():
        if dataset_path(name).is_file():
            print(f"{name}: exists")
            continue
        t0 = time.perf_counter()
        dataset = SyntheticDataset(seed, n, synthetic_config(overrides), prompt_kinds=("box",))
        export_omni3d(dataset, dataset_path(name).parent)
        print(f"{name}: {n} scenes in {time.perf_counter() - t0:.0f} s")


def run_dir(round_: Round, run: Run, seed: int) -> Path:
    """Where a run keeps its checkpoint and result: <work>/<name>, or <name>.seed<N>."""
    return round_.work / (run.name if seed == 0 else f"{run.name}.seed{seed}")


def run_name(key: str) -> str:
    """The run a result key (a `run_dir` name: <name> or <name>.seed<N>) belongs to."""
    return key.partition(".seed")[0]


def _load_results(round_: Round) -> dict[str, Any]:
    """Every finished run's result (<run_dir>/result.json), in the round's order, seed 0 first;
    keyed by the run directory's name."""
    runs = {}
    for run in round_.runs:
        seeds = sorted(round_.work.glob(f"{glob.escape(run.name)}.seed*"), key=lambda p: p.name)
        for path in (round_.work / run.name, *seeds):
            if (path / "result.json").is_file():
                runs[path.name] = json.loads((path / "result.json").read_text())
    return {"runs": runs}


def run_one(
    round_: Round, run: Run, steps: int, batch_size: int, lr: float, eval_batch: int, seed: int
) -> dict[str, Any]:
    import torch

    from model.pipeline.grounder import Grounder
    from model.training.evaluate import evaluate
    from model.training.run_setup import eval_samples
    from model.training.settings import TrainSettings
    from model.training.train import Trainer

    out = run_dir(round_, run, seed)
    settings = TrainSettings(
        config="tiny",
        overrides=run_overrides(round_, run),
        data=str(dataset_path(run.train)),
        prompt_kinds=("box",),
        steps=steps,
        batch_size=batch_size,
        lr=lr,
        seed=seed,
        threads=1,
        out=str(out),
        checkpoint_every=10**9,
        progress=False,
        plot=False,
    )
    t0 = time.perf_counter()
    result = Trainer(settings).train()
    train_s = time.perf_counter() - t0
    grounder = Grounder.from_pretrained(str(out / "checkpoint.safetensors"))
    evals = {}
    with torch.inference_mode():
        for name in run.evals:
            samples = eval_samples(str(dataset_path(name)), "box")
            m = evaluate(grounder, samples, "box", batch_size=eval_batch)
            evals[name] = {k: v for k, v in m.items() if k != "per_category"}
            print(
                f"  {run.name} on {name}: Acc@0.25 {m['Acc@0.25']:.3f} Acc@0.5 {m['Acc@0.5']:.3f} "
                f"mIoU {m['mean_iou']:.3f} depth {m['DepthError']:.2f} m  n={m['n']} "
                f"{m['latency_ms_per_box']:.1f} ms/box"
            )
    return {
        "overrides": run_overrides(round_, run),
        "train": run.train,
        "seed": seed,
        "steps": result.steps,
        "batch_size": batch_size,
        "lr": lr,
        "samples": result.samples,
        "train_s": round(train_s, 1),
        "final_loss": result.final_loss,
        "evals": evals,
    }


def json_safe(value: Any) -> Any:
    from model.training.metrics import json_safe as safe

    return safe(value)


def run_all(
    round_: Round,
    only: list[str] | None,
    steps: int,
    batch_size: int,
    lr: float,
    eval_batch: int,
    seed: int = 0,
) -> None:
    order = only or [run.name for run in round_.runs]
    by_name = {run.name: run for run in round_.runs}
    unknown = [name for name in order if name not in by_name]
    if unknown:
        raise SystemExit(f"unknown runs {unknown}; known: {list(by_name)}")
    for run in (by_name[name] for name in order):
        out = run_dir(round_, run, seed)
        if (out / "result.json").is_file():
            print(f"{run.name}: done already (delete {out} to rerun)")
            continue
        print(f"{run.name}: {run.overrides or 'baseline'}", flush=True)
        result = run_one(round_, run, steps, batch_size, lr, eval_batch, seed)
        (out / "result.json").write_text(json.dumps(json_safe(result), indent=1) + "\n")


def _fmt(m: dict[str, Any], key: str, decimals: int = 3) -> str:
    value = m.get(key)
    missing = value is None or (isinstance(value, float) and math.isnan(value))
    return "—" if missing else f"{value:.{decimals}f}"


def _means(ms: list[dict[str, Any]], keys: tuple[str, ...]) -> dict[str, float]:
    """The mean over `ms` of each key, over the entries that have it (NaN if none do)."""
    out = {}
    for key in keys:
        values = [m[key] for m in ms if m.get(key) is not None]
        out[key] = statistics.fmean(values) if values else math.nan
    return out


def report(round_: Round) -> str:
    """Markdown tables of every finished run of a round; also writes them to bench/results/."""
    results = _load_results(round_)["runs"]
    round_.results.parent.mkdir(parents=True, exist_ok=True)
    round_.results.write_text(json.dumps({"runs": results}, indent=1) + "\n")
    lines: list[str] = []
    titles = {
        "geometry": "Geometry (train and test FOV 28-100°)",
        "focal": "Focal-length generalisation (train FOV 50-60°)",
        "decoding": "Box decoding",
        "rotation": "Rotation parameterisation",
        "encoder": "Encoder",
        "context": "Dense context on a fixed rig (camera height 1.5 m, sizes ±40 %)",
    }
    for group, title in titles.items():
        names = {r.name for r in round_.runs if group in r.groups}
        keys = [k for k in results if run_name(k) in names]
        if not keys:
            continue
        lines += [f"#### {title}", ""]
        lines.append(
            "| run | steps | eval set | n | Acc@0.25 | Acc@0.5 | mIoU | Depth err (m) "
            "| rel. depth err | L / W / H err (m) | rot. err (°) | ms/box |"
        )
        lines.append("|---|---|---|---|---|---|---|---|---|---|---|---|")
        for key in keys:
            for eval_name, m in results[key]["evals"].items():
                lines.append(
                    f"| {key} | {results[key]['steps']} | {eval_name} | {m['n']} "
                    f"| {m['Acc@0.25']:.3f} ± {m['Acc@0.25_se']:.3f} "
                    f"| {m['Acc@0.5']:.3f} ± {m['Acc@0.5_se']:.3f} | {m['mean_iou']:.3f} "
                    f"| {_fmt(m, 'DepthError')} | {_fmt(m, 'DepthRelError')} "
                    f"| {_fmt(m, 'LengthError')} / "
                    f"{_fmt(m, 'WidthError')} / {_fmt(m, 'HeightError')} "
                    f"| {_fmt(m, 'RotationError', 1)} | {m['latency_ms_per_box']:.1f} |"
                )
        lines.append("")
    return "\n".join(lines + seed_summary(results))


def seed_summary(results: dict[str, Any]) -> list[str]:
    """Markdown lines: per run and eval set trained with more than one seed, the mean and the
    sample standard deviation over seeds of Acc@0.25, and the means of mean IoU and errors."""
    by_run: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for key, result in results.items():
        for eval_name, m in result["evals"].items():
            by_run.setdefault((run_name(key), eval_name), []).append(m)
    rows = [(k, ms) for k, ms in by_run.items() if len(ms) > 1]
    if not rows:
        return []
    lines = [
        "#### Over seeds",
        "",
        "| run | eval set | seeds | Acc@0.25 mean ± sd | mIoU | rel. depth err | rot. err (°) |",
        "|---|---|---|---|---|---|---|",
    ]
    for (name, eval_name), ms in rows:
        acc = [m["Acc@0.25"] for m in ms]
        mean = _means(ms, ("mean_iou", "DepthRelError", "RotationError"))
        lines.append(
            f"| {name} | {eval_name} | {len(ms)} "
            f"| {statistics.fmean(acc):.3f} ± {statistics.stdev(acc):.3f} "
            f"| {_fmt(mean, 'mean_iou')} | {_fmt(mean, 'DepthRelError')} "
            f"| {_fmt(mean, 'RotationError', 1)} |"
        )
    return [*lines, ""]


def square_footprint(category: str) -> bool:
    """Whether a category's typical footprint is near square (length / width < 1.25): its yaw
    is then close to ambiguous by 90°, not only by the 180° the rotation error forgives."""
    from model.data.synthetic import CATEGORY_SIZES

    length, _, width = CATEGORY_SIZES[category]
    return max(length, width) / min(length, width) < 1.25


def footprint_rotation_error(per_category: dict[str, dict[str, Any]]) -> dict[str, float]:
    """`per_category` metrics (n, RotationError) → the n-weighted mean rotation error over the
    elongated and over the near-square categories."""
    out: dict[str, float] = {}
    for label, square in (("elongated", False), ("square", True)):
        rows = [m for c, m in per_category.items() if square_footprint(c) == square]
        n = sum(m["n"] for m in rows)
        out[label] = sum(m["RotationError"] * m["n"] for m in rows) / n if n else math.nan
        out[f"n_{label}"] = n
    return out


def rotation_by_footprint(round_: Round) -> str:
    """Re-evaluate the round's finished rotation-group runs (every seed) on their first eval
    set and split the rotation error by footprint; writes <results>_footprint.json and returns
    a markdown table."""
    import torch

    from model.pipeline.grounder import Grounder
    from model.training.evaluate import evaluate
    from model.training.run_setup import eval_samples

    torch.set_num_threads(1)
    names = {r.name: r for r in round_.runs if "rotation" in r.groups}
    out: dict[str, Any] = {}
    for key in _load_results(round_)["runs"]:
        run = names.get(run_name(key))
        if run is None:
            continue
        grounder = Grounder.from_pretrained(str(round_.work / key / "checkpoint.safetensors"))
        samples = eval_samples(str(dataset_path(run.evals[0])), "box")
        with torch.inference_mode():
            m = evaluate(grounder, samples, "box", batch_size=32)
        out[key] = {"all": m["RotationError"], **footprint_rotation_error(m["per_category"])}
    path = round_.results.with_name(round_.results.stem + "_footprint.json")
    path.write_text(json.dumps(out, indent=1) + "\n")
    lines = [
        "| run | rot. err (°), all | elongated footprint (n) | near-square footprint (n) |",
        "|---|---|---|---|",
    ]
    for key, r in out.items():
        lines.append(
            f"| {key} | {r['all']:.1f} | {r['elongated']:.1f} ({r['n_elongated']}) "
            f"| {r['square']:.1f} ({r['n_square']}) |"
        )
    return "\n".join(lines)


def latency(round_: Round, n: int = 128, batch: int = 16, repeats: int = 3) -> dict[str, Any]:
    """ms per box of `Grounder.ground` for the round's `latency` runs, measured alone (no training
    running)."""
    import torch

    from model.pipeline.grounder import Grounder
    from model.training.evaluate import grounding_input
    from model.training.run_setup import eval_samples

    torch.set_num_threads(1)
    samples = list(eval_samples(str(dataset_path("eval_vary")), "box"))[:n]
    out: dict[str, Any] = {"n": n, "batch": batch, "threads": 1}
    for name in round_.latency:
        grounder = Grounder.from_pretrained(str(round_.work / name / "checkpoint.safetensors"))
        prepared = [grounder.prepare(grounding_input(s, "box")) for s in samples]
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            for i in range(0, n, batch):
                grounder.ground(prepared[i : i + batch])
            times.append(1000.0 * (time.perf_counter() - t0) / n)
        out[name] = round(min(times), 2)
        print(f"{name}: {out[name]:.2f} ms/box (best of {repeats}, batches of {batch})")
    path = round_.results.with_name(round_.results.stem + "_latency.json")
    path.write_text(json.dumps(out, indent=1) + "\n")
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("data")
    r = sub.add_parser("run")
    r.add_argument("--round", choices=tuple(ROUNDS), default="paper")
    r.add_argument("--only", help="comma-separated run names, run in this order")
    r.add_argument("--steps", type=int, help="optimizer steps (default: the round's)")
    r.add_argument("--lr", type=float, default=2e-3)
    r.add_argument("--batch-size", type=int, default=16)
    r.add_argument("--eval-batch", type=int, default=32)
    r.add_argument("--seed", type=int, default=0, help="training seed; not 0: <run>.seed<N>")
    sub.add_parser("report").add_argument("--round", choices=tuple(ROUNDS), default="paper")
    sub.add_parser("latency").add_argument("--round", choices=tuple(ROUNDS), default="paper")
    sub.add_parser("rotation").add_argument("--round", choices=tuple(ROUNDS), default="dense")
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    if args.command == "data":
        make_data()
    elif args.command == "run":
        round_ = ROUNDS[args.round]
        only = args.only.split(",") if args.only else None
        steps = args.steps or round_.steps
        run_all(round_, only, steps, args.batch_size, args.lr, args.eval_batch, args.seed)
    elif args.command == "latency":
        latency(ROUNDS[args.round])
    elif args.command == "rotation":
        print(rotation_by_footprint(ROUNDS[args.round]))
    else:
        print(report(ROUNDS[args.round]))


if __name__ == "__main__":
    main()
