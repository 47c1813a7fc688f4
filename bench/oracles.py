"""How good can a monocular model be on our synthetic scenes? Accuracy of oracle predictions.

No network runs here: each "prediction" is the ground-truth box changed in one controlled way,
scored with the same exact oriented IoU as `llmi3d eval`. Two questions:

1. **Scale ambiguity.** A cuboid seen from one camera looks the same at depth Z with size S as
   at depth kZ with size kS (the image changes only through its ground contact and shadow). A
   model that perceives everything in 2D perfectly but knows an object's size only from its
   category can do no better than scaling the true box about the camera centre until its size is
   the category-typical one. `scale_oracle` is that prediction. In our scenes every object
   stands on one ground plane, so ground contact against the horizon fixes all depths up to
   one common factor, the camera height: a reasoner that uses it can pool the category priors
   of all the scene's objects into that one factor. `scene_scale_oracle` scales the true box
   by the scene's mean log scale, the best such a reasoner can do without knowing sizes.
2. **Error budget.** Gaussian errors on log depth (the whole box slides along its ray), log
   size and yaw: which accuracy does each level of error allow?
3. **Where a model loses** (`--model NAME`): its boxes with one part replaced by the truth at
   a time (depth along the predicted ray, the whole centre, size, rotation). The accuracy each
   swap gains is what perfecting that part alone would buy. For captions also how often it
   picks the right object (its box's centre inside the object's 2D box), by caption form. And
   how its log depth error follows the scene's camera height (which the image does not show),
   and its boxes moved onto the scene's true ground plane (`model/geometry/ground_plane.py`, what
   `llmi3d eval --ground-plane` measures), and onto a plane with the true normal but the
   camera height pooled from its own boxes of every object in the scene (`pooled_planes`).

    python bench/oracles.py [--data synthetic:1000000:500] [--prompt caption]
    python bench/oracles.py --model default --data synthetic:2000000:300 --prompt box

Writes bench/results/oracles.json (with `--model`: oracles-MODEL-PROMPT.json).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from model.data.prompts import parse_caption
from model.data.synthetic import CATEGORY_SIZES, SyntheticDataset
from model.data.types import GroundingSample, ObjectAnnotation
from model.training.evaluate import BoxArrays, box_ious

if TYPE_CHECKING:
    from model.pipeline.grounder import Grounder

RESULTS = Path(__file__).resolve().parent / "results" / "oracles.json"
# (sigma log depth, sigma log size, sigma yaw in radians)
ERROR_LEVELS = (
    (0.05, 0.05, 0.1),
    (0.1, 0.05, 0.1),
    (0.1, 0.1, 0.2),
    (0.15, 0.1, 0.2),
    (0.2, 0.1, 0.2),
    (0.3, 0.15, 0.3),
    (0.5, 0.15, 0.3),
)


def _yaw(theta: np.ndarray) -> np.ndarray:
    """Rotations about the camera's y axis (down), (N, 3, 3)."""
    c, s = np.cos(theta), np.sin(theta)
    R = np.zeros((len(theta), 3, 3))
    R[:, 0, 0], R[:, 0, 2], R[:, 1, 1], R[:, 2, 0], R[:, 2, 2] = c, s, 1.0, -s, c
    return R


def _accuracy(ious: np.ndarray) -> dict[str, float]:
    return {"Acc@0.25": float((ious > 0.25).mean()), "Acc@0.5": float((ious > 0.5).mean())}


def scale_oracle(gt: BoxArrays, categories: list[str]) -> BoxArrays:
    """The true box scaled about the camera centre to its category-typical size."""
    prior = np.array([CATEGORY_SIZES[c] for c in categories])  # (N, 3)
    scale = np.exp(np.log(prior / gt.size).mean(axis=1))[:, None]  # (N, 1)
    return BoxArrays(gt.center * scale, gt.size * scale, gt.rotation)


def perturbed(gt: BoxArrays, levels: tuple[float, float, float], seed: int) -> BoxArrays:
    sd_depth, sd_size, sd_yaw = levels
    rng = np.random.default_rng(seed)
    n = len(gt.center)
    center = gt.center * np.exp(rng.normal(0, sd_depth, n))[:, None]
    size = gt.size * np.exp(rng.normal(0, sd_size, gt.size.shape))
    return BoxArrays(center, size, _yaw(rng.normal(0, sd_yaw, n)) @ gt.rotation)


def component_swaps(pred: BoxArrays, gt: BoxArrays) -> dict[str, BoxArrays]:
    """The predicted boxes, and the same with one part (or all but one) set to the truth."""
    along_ray = pred.center * (gt.center[:, 2] / pred.center[:, 2])[:, None]
    return {
        "model": pred,
        "true depth": BoxArrays(along_ray, pred.size, pred.rotation),
        "true centre": BoxArrays(gt.center, pred.size, pred.rotation),
        "true size": BoxArrays(pred.center, gt.size, pred.rotation),
        "true rotation": BoxArrays(pred.center, pred.size, gt.rotation),
        "true depth + size": BoxArrays(along_ray, gt.size, pred.rotation),
        "true depth + rotation": BoxArrays(along_ray, pred.size, gt.rotation),
        "only the model's rotation": BoxArrays(gt.center, gt.size, pred.rotation),
        "only the model's size": BoxArrays(gt.center, pred.size, gt.rotation),
    }


def camera_height_dependence(
    pred: BoxArrays, gt: BoxArrays, planes: np.ndarray
) -> dict[str, float]:
    """Correlation and least-squares slope of the log depth error log(Z_pred / Z_true) against
    the log camera height over the ground, planes (N, 4) as `Scene.ground_plane`. A slope of
    -1 is a model that reads depth from ground contact with one fixed camera height."""
    import torch

    from model.geometry.ground_plane import normalise_plane

    err = np.log(pred.center[:, 2] / gt.center[:, 2])
    log_h = np.log(normalise_plane(torch.from_numpy(planes))[1].numpy())
    slope, _ = np.polyfit(log_h, err, 1)
    return {"corr": float(np.corrcoef(log_h, err)[0, 1]), "slope": float(slope)}


def on_ground_plane(pred: BoxArrays, planes: np.ndarray) -> BoxArrays:
    """The boxes moved onto their scenes' ground planes (N, 4), as `Grounder` does with one."""
    import torch

    from model.geometry.ground_plane import rest_on_plane

    center, size = rest_on_plane(
        *(torch.from_numpy(a) for a in (pred.center, pred.size, pred.rotation, planes))
    )
    return BoxArrays(center.numpy(), size.numpy(), pred.rotation)


def pooled_planes(grounder: Grounder, samples: list[GroundingSample]) -> np.ndarray:
    """Each sample's scene plane with its true normal but the camera height pooled from the
    model's own boxes of every object in the scene (box prompts): the geometric mean of each
    box's lowest corner along the normal. What a scene-level reasoner built from the model's
    per-object depths could know → (N, 4)."""
    import torch

    from model.geometry.ground_plane import lowest_corners, normalise_plane
    from model.training.evaluate import ground_batched

    prompts = [
        GroundingSample(s.scene, j, "box", o.category)
        for s in samples
        for j, o in enumerate(s.scene.objects)
    ]
    owner = np.repeat(np.arange(len(samples)), [len(s.scene.objects) for s in samples])
    boxes = BoxArrays.from_predictions(ground_batched(grounder, prompts, "box", 32)[0])
    planes = torch.from_numpy(np.array([s.scene.ground_plane for s in samples], dtype=np.float64))
    normal = normalise_plane(planes)[0]  # (N, 3)
    low = lowest_corners(
        *(torch.from_numpy(a) for a in (boxes.center, boxes.size, boxes.rotation)), normal[owner]
    )
    log_h = np.log(np.clip((low * normal[owner]).sum(-1).numpy(), 1e-3, None))  # (M,)
    height = np.exp(np.bincount(owner, log_h) / np.bincount(owner))  # (N,)
    return np.concatenate([normal.numpy(), -height[:, None]], axis=1)


def model_swaps(model: str, samples: SyntheticDataset, prompt: str) -> dict[str, object]:
    """Ground `samples` with `model` (as `llmi3d eval`), then score `component_swaps`, the
    boxes on the true ground plane and the depth error's dependence on the camera height."""
    import torch

    from model.training.evaluate import ground_batched
    from model.training.run_setup import load_grounder

    grounder = load_grounder(model)
    grounder.model.eval()
    with torch.no_grad():
        boxes, _ = ground_batched(grounder, samples, prompt, batch_size=32)
    gt = BoxArrays.from_annotations([s.object for s in samples])
    pred = BoxArrays.from_predictions(boxes)
    planes = np.array([s.scene.ground_plane for s in samples], dtype=np.float64)  # (N, 4)
    with torch.no_grad():
        pooled = pooled_planes(grounder, list(samples))
    swaps = component_swaps(pred, gt) | {
        "the true ground plane": on_ground_plane(pred, planes),
        "a plane pooled from its own boxes": on_ground_plane(pred, pooled),
    }
    out: dict[str, object] = {
        "model": model,
        "swaps": {name: _accuracy(box_ious(b, gt)) for name, b in swaps.items()},
        "depth_error_vs_camera_height": camera_height_dependence(pred, gt, planes),
    }
    if prompt == "caption":
        out["selection"] = selection_by_caption(list(samples), [b.center_2d for b in boxes])
    return out


def selection_by_caption(
    samples: list[GroundingSample], centres: list[tuple[float, float]]
) -> dict[str, dict[str, float]]:
    """How often the predicted box's projected centre lies inside the prompted object's 2D box,
    overall and by the caption's form (category only, + colour, or its relation)."""
    groups: dict[str, list[bool]] = {"all": []}
    for sample, (u, v) in zip(samples, centres, strict=True):
        ref = parse_caption(
            sample.text,
            [o.category for o in sample.scene.objects],
            [o.colour for o in sample.scene.objects if o.colour],
        )
        form = ref.relation or ("colour" if ref.colour else "category")
        x1, y1, x2, y2 = sample.object.bbox_2d
        hit = bool(x1 <= u <= x2 and y1 <= v <= y2)
        groups["all"].append(hit)
        groups.setdefault(form, []).append(hit)
    return {k: {"n": len(v), "selected": float(np.mean(v))} for k, v in groups.items()}


def scene_scale_oracle(gt: BoxArrays, scenes: list[list[ObjectAnnotation]]) -> BoxArrays:
    """The true box scaled about the camera centre by one factor per scene: the mean over the
    scene's objects of their log (category-typical / true) size."""
    factors = []
    for objects in scenes:
        prior = np.array([CATEGORY_SIZES[o.category] for o in objects])  # (n, 3)
        size = np.array([o.size for o in objects])
        factors.append(np.exp(np.log(prior / size).mean()))
    scale = np.array(factors)[:, None]  # (N, 1)
    return BoxArrays(gt.center * scale, gt.size * scale, gt.rotation)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--data", default="synthetic:1000000:500", help="synthetic:SEED:N")
    parser.add_argument("--prompt", default="caption", choices=("caption", "box", "point"))
    parser.add_argument("--model", help="also score this model's boxes with parts swapped")
    args = parser.parse_args(argv)
    _, seed, n = args.data.split(":")
    samples = SyntheticDataset(int(seed), int(n), prompt_kinds=(args.prompt,))
    if args.model:
        out = RESULTS.with_name(f"oracles-{Path(args.model).stem}-{args.prompt}.json")
        result = {"data": args.data, "prompt": args.prompt} | model_swaps(
            args.model, samples, args.prompt
        )
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(result, indent=2) + "\n")
        print(json.dumps(result, indent=2))
        return 0
    objects = [s.object for s in samples]
    gt = BoxArrays.from_annotations(objects)
    scaled = scale_oracle(gt, [o.category for o in objects])
    depth_error = np.abs(scaled.center[:, 2] - gt.center[:, 2])
    pooled = scene_scale_oracle(gt, [list(s.scene.objects) for s in samples])
    result: dict[str, object] = {
        "data": args.data,
        "prompt": args.prompt,
        "n": len(objects),
        "median_depth_m": float(np.median(gt.center[:, 2])),
        "scale_oracle": {
            **_accuracy(box_ious(scaled, gt)),
            "DepthError": float(depth_error.mean()),
            "mean_abs_log_scale": float(
                np.abs(np.log(scaled.center[:, 2] / gt.center[:, 2])).mean()
            ),
        },
        "scene_scale_oracle": {
            **_accuracy(box_ious(pooled, gt)),
            "DepthError": float(np.abs(pooled.center[:, 2] - gt.center[:, 2]).mean()),
            "mean_abs_log_scale": float(
                np.abs(np.log(pooled.center[:, 2] / gt.center[:, 2])).mean()
            ),
            "mean_objects_per_scene": float(np.mean([len(s.scene.objects) for s in samples])),
        },
        "error_budget": [
            {"sigma_log_depth": d, "sigma_log_size": s, "sigma_yaw_rad": y}
            | _accuracy(box_ious(perturbed(gt, (d, s, y), seed=i), gt))
            for i, (d, s, y) in enumerate(ERROR_LEVELS)
        ],
    }
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
