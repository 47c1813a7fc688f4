"""3D grounding on real photographs, with a no-learning baseline on the same objects (issue 14).

Every object of a real_dev-format file (`model/data/real.py`) is grounded with a box prompt (its
dataset 2D box), a point prompt (its projected 3D centre) and a caption ("the car"); each row
reports Acc@0.25 / Acc@0.5, mean and median |dZ|, L/W/H errors, the yaw error and the 2D IoU of
the predicted box's projection with the object's 2D box, overall and per source.

Reference rows, computed here on the same objects with the box prompt:

- `prior@<yaw>`: the no-learning baseline: the category's size prior
(`model/geometry/size_priors.py`),
  Z = H · fy / h_box, the centre back-projected from the box centre, a fixed allocentric yaw;
- `prior+fit@<yaw>`: the same size and yaw, the translation solved so that the projected box
  fits the prompt box (`model/geometry/box_fit.py`).

Box-prompt rows with the camera's ground plane (issue 24): `box` gives none (the benchmarks'
requests, 16 to a batch in file order; each answered as if alone), `box_shared` the same with
`Grounder.share_ground` on (an image's objects mostly meet in one batch: its box prompts then
estimate the plane from their own boxes, `model.pipeline.processor.share_ground`),
`box_plane` gives each frame its rig's published plane (`RIG_PLANES`: KITTI's camera
1.65 m above the road; SUN RGB-D publishes no camera height, so its frames go without),
`box_plane_shared` that with `share_ground` (the box prompts refit the rig's pitch),
`box_estimated` gives none but lets the grounder estimate one from the 2D detector's
ground-standing objects (`Grounder.estimate_ground`, model/geometry/ground_plane.py), and
`box_plane_estimated` the rig's plane with that setting on: the detections refit its pitch, its
height held. Every row and
the no-learning baseline also report the depth error by distance (`DISTANCE_BINS`) and by
category (`depth_by_distance`, `depth_by_category`).

Evaluating on real photos is measurement, not tuning: every run appends a line to
bench/results/real_photos_runs.jsonl, so the number of looks is on record.

    python bench/real_photos.py --model default --data ../shared/data/real_dev/annotations.json

Writes bench/results/real_photos-MODEL.json and, with --picture, a figure of frames with the
predicted (red) and true (green) boxes.

`--prompt referring` (issue 23) grounds the captions of real_dev's `referring.json` ("the second
car from the left") instead, each through the caption pipeline (every detection of the
caption's category grounded as a box prompt, then resolved in 3D: model/pipeline/referring.py),
and on the same objects reports: `referring`; `box` (their dataset 2D box as the prompt: the
ceiling); `today` (the caption grounded on the top-scoring detection of its category, the rule
before issue 23); `point` (their projected 3D centre); and the share of captions whose chosen
detection is the right object (`right_object`: 2D IoU >= 0.5 with the dataset box), for
`referring` and `today`, beside `candidate_recall` (some candidate is the right object).

    python bench/real_photos.py --model default --prompt referring \
        --data ../shared/data/real_dev/annotations.json      # referring.json beside it

With `--wording own` the same captions are said in other words of ours (`own_caption`: "the
car closest to the camera", "counting from the left, the 2nd automobile", "the bedside table";
several wordings per template, one per caption by a stable hash), and the results go to
bench/results/real_photos_referring-own-MODEL.json.

`--prompt intents` (issue 25) asks real_dev's `intents.json` needs ("what should I switch on to
read?") through the structured answerer (model/pipeline/scene_qa.py, in this process) and scores
them as bench/vqa_real.py `--intents` does: the answer's first detection is the right object
when the 2D IoU of its projected box (clipped to the image) with the object's dataset box is at
least 0.5, and its 3D IoU gives Acc@0.25; beside it, the box prompt (the object's dataset box,
"the <category>") on the same objects. Writes bench/results/real_photos_intents-MODEL.json.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import math
import re
import sys
import zlib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from model import geometry
from model.data import load_dataset
from model.data.real import scene_source
from model.data.types import GroundingSample, PromptKind
from model.geometry.box_fit import fit_box
from model.geometry.size_priors import size_prior
from model.pipeline.prediction import Box3DPrediction
from model.pipeline.region_reader import FALLBACK_SIZE
from model.training.evaluate import compute_metrics, ground_batched, image_metrics

RESULTS = Path(__file__).resolve().parent / "results"
KINDS: tuple[PromptKind, ...] = ("box", "point", "caption")
HEADLINE = (
    "Acc@0.25",
    "Acc@0.5",
    "DepthError",
    "DepthErrorMedian",
    "LengthError",
    "WidthError",
    "HeightError",
    "YawError",
    "YawErrorMedian",
    "box2d_iou_median",
    "box2d_iou_mean",
    "n",
)


# The camera's ground plane (a, b, c, d), a X + b Y + c Z + d = 0 in the camera frame (y down),
# of the rigs real_dev's frames come from: KITTI's colour camera is 1.65 m above the road
# (Geiger et al. 2013, the recording platform), level to the car.
RIG_PLANES: dict[str, tuple[float, float, float, float]] = {
    "kitti": (0.0, -1.0, 0.0, 1.65),
    "kitti_tracking": (0.0, -1.0, 0.0, 1.65),
}
DISTANCE_BINS = ((0.0, 20.0), (20.0, 40.0), (40.0, math.inf))  # metres, true depth


def depth_breakdown(
    predictions: Sequence[Box3DPrediction | None], samples: Sequence[GroundingSample]
) -> dict[str, dict[str, dict[str, float]]]:
    """Mean and median |dZ| (metres) and n by true-depth bin and by category."""

    def row(idx: list[int]) -> dict[str, float]:
        err = [
            abs(predictions[i].depth - float(samples[i].object.center[2]))  # type: ignore[union-attr]
            for i in idx
            if predictions[i] is not None
        ]
        if not err:
            return {"n": 0}
        return {"n": len(err), "mean": float(np.mean(err)), "median": float(np.median(err))}

    by_distance, by_category = {}, {}
    for lo, hi in DISTANCE_BINS:
        name = f"{lo:g}-{hi:g}" if math.isfinite(hi) else f"{lo:g}+"
        by_distance[name] = row(
            [i for i, s in enumerate(samples) if lo <= float(s.object.center[2]) < hi]
        )
    for category in sorted({s.object.category for s in samples}):
        by_category[category] = row(
            [i for i, s in enumerate(samples) if s.object.category == category]
        )
    return {"depth_by_distance": by_distance, "depth_by_category": by_category}


def rig_plane(sample: GroundingSample) -> tuple[float, float, float, float] | bool:
    """The sample's rig plane (`RIG_PLANES`), or False where its rig publishes none."""
    return RIG_PLANES.get(scene_source(sample.scene), False)


def ground_with_rig_planes(grounder: Any, samples: Sequence[GroundingSample]) -> list[Any]:
    """Box prompts, each frame with its rig's plane (where known), batched per plane."""
    out: list[Any] = [None] * len(samples)
    groups: dict[Any, list[int]] = {}
    for i, s in enumerate(samples):
        groups.setdefault(rig_plane(s), []).append(i)
    for plane, idx in groups.items():
        boxes, _ = ground_batched(grounder, [samples[i] for i in idx], "box", ground_plane=plane)
        for i, b in zip(idx, boxes, strict=True):
            out[i] = b
    return out


def _prediction(label: str, center: np.ndarray, size: np.ndarray, R: np.ndarray, K: np.ndarray):
    uv = geometry.project_points(torch.from_numpy(center)[None], torch.from_numpy(K)).numpy()[0]
    return Box3DPrediction(
        label=label,
        center_2d=(float(uv[0]), float(uv[1])),
        depth=float(center[2]),
        center=tuple(float(c) for c in center),  # type: ignore[arg-type]
        size=tuple(float(s) for s in size),  # type: ignore[arg-type]
        rotation=tuple(tuple(float(r) for r in row) for row in R),  # type: ignore[arg-type]
    )


def prior_baseline(
    samples: Sequence[GroundingSample], alpha_deg: float, fit: bool
) -> list[Box3DPrediction]:
    """The no-learning boxes of the module docstring for each sample's 2D box."""
    out = []
    alpha = math.radians(alpha_deg)
    for s in samples:
        box = np.asarray(s.object.bbox_2d, dtype=np.float64)
        K = np.asarray(s.scene.K, dtype=np.float64)
        size = np.asarray(size_prior(s.text) or FALLBACK_SIZE, dtype=np.float64)
        if fit:
            f = fit_box(
                torch.from_numpy(size)[None],
                torch.from_numpy(box)[None],
                torch.from_numpy(K)[None],
                torch.tensor([alpha], dtype=torch.float64),
                image_size=torch.tensor([s.scene.image.shape[1::-1]], dtype=torch.float64),
                fit_yaw=False,
            )
            center, R = f.center[0].numpy(), f.rotation[0].numpy()
        else:
            z = K[1, 1] * size[1] / (box[3] - box[1])
            uv = torch.tensor([(box[0] + box[2]) / 2, (box[1] + box[3]) / 2], dtype=torch.float64)
            center = geometry.back_project(uv, torch.tensor(z), torch.from_numpy(K)).numpy()
            R = geometry.yaw_to_matrix(torch.tensor(alpha + math.atan2(center[0], center[2])))
            R = R.numpy()
        out.append(_prediction(s.text, center, size, R, K))
    return out


def score(
    predictions: Sequence[Box3DPrediction | None], samples: Sequence[GroundingSample]
) -> dict[str, Any]:
    """Headline metrics, overall and per source (and per category overall)."""

    def one(idx: list[int]) -> dict[str, Any]:
        p = [predictions[i] for i in idx]
        s = [samples[i] for i in idx]
        m = compute_metrics(p, [x.object for x in s])
        m.update(image_metrics(p, s))
        return {k: m[k] for k in HEADLINE if k in m}

    everything = list(range(len(samples)))
    by_source: dict[str, list[int]] = {}
    for i, s in enumerate(samples):
        by_source.setdefault(scene_source(s.scene), []).append(i)
    full = compute_metrics(list(predictions), [s.object for s in samples])
    return {
        **one(everything),
        "per_source": {src: one(idx) for src, idx in sorted(by_source.items())},
        "per_category": full["per_category"],
        **depth_breakdown(predictions, samples),
    }


def unique_category(samples: Sequence[GroundingSample]) -> list[int]:
    """Indices of objects whose category is the only one of its kind in the image."""
    return [
        i
        for i, s in enumerate(samples)
        if sum(o.category == s.object.category for o in s.scene.objects) == 1
    ]


def draw(
    samples: Sequence[GroundingSample],
    predictions: Sequence[Box3DPrediction],
    path: Path,
    n_frames: int = 6,
) -> None:
    """A column of frames with the true (green) and predicted (red) boxes."""
    from model.training.evaluate import BoxArrays

    frames: dict[str, list[int]] = {}
    for i, s in enumerate(samples):
        frames.setdefault(s.scene.image_id, []).append(i)
    ids = list(frames)  # spread over the file, first and last frame included (by position only)
    chosen = list(dict.fromkeys(ids[round(i)] for i in np.linspace(0, len(ids) - 1, n_frames)))
    rows = []
    for image_id in chosen:
        idx = frames[image_id]
        image = cv2.cvtColor(samples[idx[0]].scene.image, cv2.COLOR_RGB2BGR).copy()
        K = torch.from_numpy(samples[idx[0]].scene.K)
        for i in idx:
            for boxes, colour in (
                (BoxArrays.from_annotations([samples[i].object]), (60, 200, 60)),
                (BoxArrays.from_predictions([predictions[i]]), (40, 40, 230)),
            ):
                corners = boxes.corners()[0]
                if corners[:, 2].min() <= 0.1:
                    continue
                uv = geometry.project_points(corners, K).numpy()
                for a, b in geometry.BOX_EDGES:
                    cv2.line(image, tuple(uv[a].astype(int)), tuple(uv[b].astype(int)), colour, 2)
        scale = 1000 / image.shape[1]
        rows.append(cv2.resize(image, (1000, round(image.shape[0] * scale))))
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), np.concatenate(rows, axis=0))


def referring_samples(
    samples: Sequence[GroundingSample], captions: Sequence[dict[str, Any]], own: bool = False
) -> list[GroundingSample]:
    """The sample of each `referring.json` caption (its image and object index), re-captioned
    (with `own`, in our words: `own_caption`)."""
    import dataclasses

    by_key = {}
    for s in samples:
        j = next(j for j, o in enumerate(s.scene.objects) if o is s.object)
        by_key[(s.scene.image_id.split("/", 1)[-1], j)] = s
    return [
        dataclasses.replace(
            by_key[(c["image"], int(c["index"]))],
            text=own_caption(c["canonical"], c["image"]) if own else c["canonical"],
        )
        for c in captions
    ]


# `--wording own`: real_dev's caption templates said in other words of ours (several each, one
# picked per caption by a stable hash), with other nouns for the category.
OWN_RELATIONS: dict[str, tuple[str, ...]] = {
    "nearest": ("the {n} closest to the camera", "the {n} in front", "the closest {n} to us"),
    "farthest": ("the {n} furthest away", "the most distant {n}", "the {n} in the background"),
    "leftmost": ("the {n} on the far left", "the {n} furthest to the left", "the left-most {n}"),
    "rightmost": (
        "the {n} on the far right",
        "the {n} furthest to the right",
        "the right-hand {n}",
    ),
    "second from the left": (
        "counting from the left, the 2nd {n}",
        "the {n} second from the left",
        "the 2nd {n} from left",
    ),
    "second from the right": (
        "counting from the right, the 2nd {n}",
        "the {n} second from the right",
        "the 2nd {n} from right",
    ),
    "": ("the {n} in the picture", "the {n}", "a {n}"),
}
OWN_NOUNS = {
    "car": ("automobile", "car", "sedan"),
    "pedestrian": ("person", "pedestrian", "person on foot"),
    "cyclist": ("bike rider",),
    "truck": ("lorry",),
    "van": ("van",),
    "dresser mirror": ("mirror",),
    "night stand": ("bedside table",),
    "ottoman": ("footstool",),
    "bookshelf": ("bookcase",),
    "switch": ("light switch",),
}
_TEMPLATE = re.compile(
    r"the (?:(?P<rel>nearest|farthest|leftmost|rightmost) )?(?P<n>.+?)"
    r"(?: (?P<from>from the (?:left|right)))?"
)


def own_caption(caption: str, image: str) -> str:
    """A real_dev caption ("the second car from the left") in other words of ours."""
    m = _TEMPLATE.fullmatch(caption)
    if m is None:
        return caption
    noun, relation = m.group("n"), m.group("rel") or ""
    if m.group("from"):
        noun = noun.removeprefix("second ")
        relation = f"second {m.group('from')}"
    pick = zlib.crc32(f"{image}/{caption}".encode())
    nouns = OWN_NOUNS.get(noun, (noun,))
    templates = OWN_RELATIONS[relation]
    return templates[pick % len(templates)].format(n=nouns[(pick // 7) % len(nouns)])


def _iou_2d(a: Sequence[float] | None, b: Sequence[float]) -> float:
    if a is None:
        return 0.0
    from model.geometry.box_fit import box_iou_2d

    return float(
        box_iou_2d(torch.tensor(a, dtype=torch.float64), torch.tensor(b, dtype=torch.float64))
    )


def referring(grounder: Any, samples: Sequence[GroundingSample]) -> dict[str, Any]:
    """The `--prompt referring` rows (module docstring) for captioned `samples`."""
    import dataclasses

    from model.training.evaluate import grounding_input

    if grounder.detector is None:
        raise SystemExit("--prompt referring needs the 2D detector (`make setup`)")
    chosen: list[Box3DPrediction | None] = []
    today: list[Box3DPrediction | None] = []
    rows_right, today_right, recall, explained = [], [], [], []
    for s in samples:
        item = grounder.prepare(grounding_input(s, "caption"))
        (item,) = grounder.detect_pending([item])  # as `Grounder.ground` does
        truth = s.object.bbox_2d
        (old,) = grounder.ground([dataclasses.replace(item, referring=None)])
        today.append(old)
        today_right.append(_iou_2d(item.box_2d, truth) >= 0.5)
        plan = item.referring
        (pred,) = grounder.ground([item])
        resolution = dict(pred.resolution or {})
        chosen.append(pred if pred.found else None)
        box = resolution.pop("box_2d", None) if pred.found else None  # the chosen one's 2D box
        rows_right.append(_iou_2d(box, truth) >= 0.5)
        recall.append(
            plan is not None and any(_iou_2d(d.box, truth) >= 0.5 for d in plan.detections)
        )
        explained.append(
            {
                "caption": s.text,
                "image": s.scene.image_id,
                **resolution,
                "right_object": rows_right[-1],
            }
        )
    boxes, _ = ground_batched(grounder, samples, "box")
    points, _ = ground_batched(grounder, samples, "point")
    rows = {
        "referring": score(chosen, samples),
        "box": score(boxes, [_with_box(s) for s in samples]),
        "today": score(today, samples),
        "point": score(points, samples),
    }
    shares = {
        "right_object": {
            "referring": float(np.mean(rows_right)),
            "today": float(np.mean(today_right)),
        },
        "candidate_recall": float(np.mean(recall)),
        "not_found": int(sum(c is None for c in chosen)),
    }
    ratios = {
        "referring_over_box_acc25": rows["referring"]["Acc@0.25"]
        / max(rows["box"]["Acc@0.25"], 1e-9),
        "point_over_box_acc25": rows["point"]["Acc@0.25"] / max(rows["box"]["Acc@0.25"], 1e-9),
    }
    return {"rows": rows, "shares": shares, "ratios": ratios, "captions": explained}


BOX_ROWS = (
    "box",
    "box_shared",
    "box_plane",
    "box_plane_shared",
    "box_estimated",
    "box_plane_estimated",
)


def save_run(
    args: argparse.Namespace, grounder: Any, result: dict[str, Any], stem: str, **logged: Any
) -> None:
    """`result` to `--out` (default bench/results/<stem>-<model>.json) and the run's line, with
    `logged`, appended to the run log (`--log`)."""
    from model.training.metrics import json_safe

    name = Path(args.model).stem if args.model.endswith(".safetensors") else args.model
    out = Path(args.out) if args.out else RESULTS / f"{stem}-{name}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(json_safe(result), indent=2) + "\n")
    line = {
        "time": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "model": grounder.name,
        "data": args.data,
        "note": args.note,
        **logged,
    }
    with Path(args.log).open("a") as f:
        f.write(json.dumps(line) + "\n")


def main(argv: list[str] | None = None) -> int:
    from model.training.run_setup import load_grounder

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--model", default="default")
    p.add_argument("--data", required=True, help="a real_dev-format annotations.json")
    p.add_argument("--out", help="results JSON (default bench/results/real_photos-MODEL.json)")
    p.add_argument("--picture", help="also draw frames with the boxes to this PNG")
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--region", help="a region reader checkpoint to use instead of the model card's")
    p.add_argument("--note", default="", help="why this run (kept in the run log)")
    p.add_argument("--log", default=str(RESULTS / "real_photos_runs.jsonl"), help="run log")
    p.add_argument(
        "--prompt",
        choices=("all", "referring", "intents"),
        default="all",
        help="all: box, point and caption rows; referring: referring.json's captions (issue 23); "
        "intents: intents.json's needs through the structured answerer (issue 25)",
    )
    p.add_argument(
        "--wording",
        choices=("canonical", "own"),
        default="canonical",
        help="--prompt referring: referring.json's captions as written, or in other words of ours "
        "(`own_caption`)",
    )
    p.add_argument(
        "--no-finder",
        action="store_true",
        help="turn the indoor finder off (model/pipeline/indoor_finder.py): the run before it",
    )
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads or 1)
    samples = list(load_dataset(f"real:{args.data}"))
    grounder = load_grounder(args.model)
    if args.no_finder:
        grounder.finder = None
    if args.region:
        from model.pipeline.region_reader import load_region

        grounder.region = load_region(args.region).to(grounder.device)
    if args.prompt == "referring":
        return _main_referring(args, grounder, samples)
    if args.prompt == "intents":
        return _main_intents(args, grounder, samples)
    rows: dict[str, Any] = {}
    boxes: dict[str, list[Box3DPrediction]] = {}
    for kind in KINDS:
        boxes[kind], _ = ground_batched(grounder, samples, kind)
        prompted = samples if kind != "box" else [_with_box(s) for s in samples]
        rows[kind] = score(boxes[kind], prompted)
        rows[kind]["depth_sources"] = _count_sources(boxes[kind])
    boxed = [_with_box(s) for s in samples]
    boxes["box_plane"] = ground_with_rig_planes(grounder, samples)
    share = grounder.share_ground
    grounder.share_ground = True
    boxes["box_shared"], _ = ground_batched(grounder, samples, "box")
    boxes["box_plane_shared"] = ground_with_rig_planes(grounder, samples)
    grounder.share_ground = share
    estimate = grounder.estimate_ground
    grounder.estimate_ground = True
    boxes["box_estimated"], _ = ground_batched(grounder, samples, "box")
    boxes["box_plane_estimated"] = ground_with_rig_planes(grounder, samples)
    grounder.estimate_ground = estimate
    for kind in BOX_ROWS[1:]:
        rows[kind] = score(boxes[kind], boxed)
        rows[kind]["depth_sources"] = _count_sources(boxes[kind])
    unique = unique_category(samples)
    rows["caption_unique_category"] = score(
        [boxes["caption"][i] for i in unique], [samples[i] for i in unique]
    )
    baselines: dict[str, Any] = {}
    for fit in (False, True):
        for alpha in (0.0, 45.0, 90.0, 135.0):
            name = f"prior{'+fit' if fit else ''}@{alpha:g}"
            baselines[name] = score(prior_baseline(samples, alpha, fit), samples)
    best = max((k for k in baselines if "+fit" not in k), key=lambda k: baselines[k]["Acc@0.25"])
    baselines["best_prior"] = best
    baselines["prior_unique_category"] = score(
        [prior_baseline([samples[i]], float(best.split("@")[1]), False)[0] for i in unique],
        [samples[i] for i in unique],
    )
    result = {
        "model": grounder.name,
        "region": args.region or "the model card's",
        "data": args.data,
        "n_objects": len(samples),
        "n_unique_category": len(unique),
        "model_rows": rows,
        "baselines": baselines,
    }
    save_run(
        args,
        grounder,
        result,
        "real_photos",
        region=args.region or "the model card's",
        **{f"{k}_acc25": rows[k]["Acc@0.25"] for k in BOX_ROWS},
    )
    if args.picture:
        draw(samples, boxes["box"], Path(args.picture))
    for label, row in [*rows.items(), *((k, v) for k, v in baselines.items() if k[0] == "p")]:
        if isinstance(row, dict):
            sys.stdout.write(
                f"{label:26s} Acc@0.25 {row['Acc@0.25']:.3f}  Acc@0.5 {row['Acc@0.5']:.3f}  "
                f"|dZ| {row['DepthError']:.2f} (med {row['DepthErrorMedian']:.2f})  "
                f"yaw {row['YawErrorMedian']:.1f}°  IoU2D med {row['box2d_iou_median']:.2f}\n"
            )
    return 0


def _main_referring(args: argparse.Namespace, grounder: Any, samples: list[GroundingSample]) -> int:

    captions = json.loads((Path(args.data).parent / "referring.json").read_text())["captions"]
    result = {
        "model": grounder.name,
        "detector": type(grounder.detector).__name__,
        "data": args.data,
        "n_captions": len(captions),
        "wording": args.wording,
        **referring(grounder, referring_samples(samples, captions, own=args.wording == "own")),
    }
    save_run(
        args,
        grounder,
        result,
        "real_photos_referring" + ("-own" if args.wording == "own" else ""),
        prompt="referring",
        referring_acc25=result["rows"]["referring"]["Acc@0.25"],
    )
    for label, row in result["rows"].items():
        sys.stdout.write(
            f"{label:10s} Acc@0.25 {row['Acc@0.25']:.3f}  Acc@0.5 {row['Acc@0.5']:.3f}  "
            f"|dZ| {row['DepthError']:.2f} (med {row['DepthErrorMedian']:.2f})  n {row['n']}\n"
        )
    sys.stdout.write(f"{json.dumps(result['shares'])}\n{json.dumps(result['ratios'])}\n")
    return 0


def intents(grounder: Any, samples: Sequence[GroundingSample], questions: Sequence[dict[str, Any]]):
    """The `--prompt intents` rows (module docstring): `samples` are the questions' objects."""
    import dataclasses

    from model.geometry.box_fit import clip_extent, projected_extent
    from model.geometry.iou3d import box3d_iou
    from model.pipeline.processor import GroundingInput
    from model.pipeline.scene_qa import SceneQA
    from model.training.evaluate import BoxArrays

    if grounder.detector is None:
        raise SystemExit("--prompt intents needs the 2D detector (`make setup`)")
    qa = SceneQA(grounder)
    t = lambda v: torch.tensor(v, dtype=torch.float64)  # noqa: E731

    def judge(pred: Box3DPrediction | None, s: GroundingSample) -> tuple[float, bool]:
        if pred is None:
            return 0.0, False
        truth = BoxArrays.from_annotations([s.object]).corners().to(torch.float64)
        mine = BoxArrays.from_predictions([pred]).corners().to(torch.float64)
        extent = projected_extent(
            t([pred.center]), t([pred.size]), t([pred.rotation]), t([s.scene.K])
        )
        drawn = clip_extent(extent, t([s.scene.image.shape[1::-1]]))[0].tolist()
        return float(box3d_iou(mine, truth)[0]), _iou_2d(drawn, s.object.bbox_2d) >= 0.5

    rows = []
    boxed = [
        dataclasses.replace(_with_box(s), text=f"the {q['category']}")
        for s, q in zip(samples, questions, strict=True)
    ]
    box_preds, _ = ground_batched(grounder, boxed, "box")
    for s, q, box_pred in zip(samples, questions, box_preds, strict=True):
        item = GroundingInput(image=s.scene.image, K=s.scene.K, text=q["question"], task="vqa")
        answer = qa.answer(item)
        first = answer.used[0] if answer.used else None
        iou, right = judge(first, s)
        box_iou, _ = judge(box_pred, s)
        rows.append(
            {
                **q,
                "reply": answer.text,
                "label": None if first is None else first.label,
                "iou3d": iou,
                "right_object": right,
                "box_prompt_iou3d": box_iou,
            }
        )
    return intents_summary(rows)


def intents_summary(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """The intents rows' totals: right objects, Acc@0.25, and the box prompt's beside it."""
    n = len(rows)
    return {
        "right_object": sum(r["right_object"] for r in rows),
        "n": n,
        "acc25": sum(r["iou3d"] >= 0.25 for r in rows) / n,
        "box_prompt_acc25": sum(r["box_prompt_iou3d"] >= 0.25 for r in rows) / n,
        "rows": rows,
    }


def _main_intents(args: argparse.Namespace, grounder: Any, samples: list[GroundingSample]) -> int:

    questions = json.loads((Path(args.data).parent / "intents.json").read_text())["questions"]
    by_key = {}
    for s in samples:
        j = next(j for j, o in enumerate(s.scene.objects) if o is s.object)
        by_key[(s.scene.image_id.split("/", 1)[-1], j)] = s
    chosen = [by_key[(q["image"], int(q["index"]))] for q in questions]
    result = {
        "model": grounder.name,
        "detector": type(grounder.detector).__name__,
        "finder": type(grounder.finder).__name__ if grounder.finder is not None else None,
        "data": args.data,
        **intents(grounder, chosen, questions),
    }
    save_run(
        args,
        grounder,
        result,
        "real_photos_intents",
        prompt="intents",
        intents_right_object=result["right_object"],
        intents_acc25=result["acc25"],
    )
    for r in result["rows"]:
        sys.stdout.write(
            f"{r['category']:14s} right {r['right_object']!s:5s} IoU3D {r['iou3d']:.2f} "
            f"(box prompt {r['box_prompt_iou3d']:.2f})  {r['reply']}\n"
        )
    sys.stdout.write(
        f"intents: right object {result['right_object']}/{result['n']}, Acc@0.25 "
        f"{result['acc25']:.2f} (box prompt {result['box_prompt_acc25']:.2f})\n"
    )
    return 0


def _with_box(sample: GroundingSample) -> GroundingSample:
    import dataclasses

    return dataclasses.replace(sample, box_2d=tuple(float(v) for v in sample.object.bbox_2d))


def _count_sources(predictions: Sequence[Box3DPrediction]) -> dict[str, int]:
    counts: dict[str, int] = {}
    for p in predictions:
        key = "+".join(getattr(p, "depth_sources", ()) or ("model",))
        counts[key] = counts.get(key, 0) + 1
    return counts


if __name__ == "__main__":
    sys.exit(main())
