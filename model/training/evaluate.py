"""Evaluation of 3D grounding: the paper's metrics (LLMI3D, Sec. 4.1 "Evaluation metrics").

- `Acc@0.25`, `Acc@0.5`: the fraction of prompts whose predicted box has a 3D IoU with the
  ground-truth box *strictly greater* than the threshold. The IoU is the exact oriented one
  (`model.geometry.iou3d.box3d_iou`); `iou="axis-aligned"` uses the IoU of the camera-axis-aligned
  hulls of the corners instead, which is what Mono3DVG's evaluation computes.
- `DepthError`: mean |Z_pred − Z_gt| of the box centre, metres.
- `LengthError`, `WidthError`, `HeightError`: mean absolute size errors, metres (sizes are
  ordered (length, height, width) as everywhere in the project, DESIGN section 3).
- Extra keys: `DepthRelError` (mean |Z_pred − Z_gt| / Z_gt), `RotationError` (mean angle of
  R_gtᵀ R_pred in degrees, where a box turned 180° about its own vertical axis is the same box),
  `mean_iou`, per-category accuracies, latency and, for VQA, the answer accuracy.

A prompt the model answered without a box (a VQA answer with no `<pos>`) counts as IoU 0 for
the accuracies; the error means are over the prompts that produced a box (`n_boxes`).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import re
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
import torch

from model.data.types import GroundingSample, ObjectAnnotation, PromptKind
from model.geometry import box_corners
from model.geometry.iou3d import box3d_iou, box3d_iou_axis_aligned

if TYPE_CHECKING:
    from model.pipeline.grounder import Grounder
    from model.pipeline.prediction import Box3DPrediction

logger = logging.getLogger(__name__)

IoUMode = Literal["exact", "axis-aligned"]
# False: no plane; True: each scene's own; (a, b, c, d): one plane for all (a fixed rig)
GroundPlaneUse = bool | tuple[float, float, float, float]
IOU_MODES: tuple[str, ...] = ("exact", "axis-aligned")
THRESHOLDS: tuple[float, ...] = (0.25, 0.5)
REQUIRED_KEYS: tuple[str, ...] = (
    "Acc@0.25",
    "Acc@0.5",
    "DepthError",
    "LengthError",
    "WidthError",
    "HeightError",
    "n",
)


@dataclass(frozen=True)
class BoxArrays:
    """A batch of boxes as arrays: centre (N, 3), size (N, 3) = (L, H, W), rotation (N, 3, 3)."""

    center: np.ndarray
    size: np.ndarray
    rotation: np.ndarray

    @classmethod
    def from_annotations(cls, objects: Sequence[ObjectAnnotation]) -> BoxArrays:
        return cls(
            center=np.asarray([o.center for o in objects], dtype=np.float64).reshape(-1, 3),
            size=np.asarray([o.size for o in objects], dtype=np.float64).reshape(-1, 3),
            rotation=np.asarray([o.rotation for o in objects], dtype=np.float64).reshape(-1, 3, 3),
        )

    @classmethod
    def from_predictions(cls, predictions: Sequence[Box3DPrediction]) -> BoxArrays:
        return cls(
            center=np.asarray([p.center for p in predictions], dtype=np.float64).reshape(-1, 3),
            size=np.asarray([p.size for p in predictions], dtype=np.float64).reshape(-1, 3),
            rotation=np.asarray([p.rotation for p in predictions], dtype=np.float64).reshape(
                -1, 3, 3
            ),
        )

    def corners(self) -> torch.Tensor:
        return box_corners(
            torch.from_numpy(self.center),
            torch.from_numpy(self.size),
            torch.from_numpy(self.rotation),
        )  # (N, 8, 3)


def box_ious(pred: BoxArrays, gt: BoxArrays, iou: IoUMode = "exact") -> np.ndarray:
    """3D IoU of each predicted box with its ground-truth box: (N,) float64."""
    if iou not in IOU_MODES:
        raise ValueError(f"iou must be one of {IOU_MODES}, got {iou!r}")
    if len(pred.center) != len(gt.center):
        raise ValueError(f"{len(pred.center)} predictions for {len(gt.center)} targets")
    if len(pred.center) == 0:
        return np.zeros(0)
    iou_fn = box3d_iou if iou == "exact" else box3d_iou_axis_aligned
    return iou_fn(pred.corners(), gt.corners()).numpy()  # (N,)


def rotation_error_deg(pred: BoxArrays, gt: BoxArrays) -> np.ndarray:
    """Angle of R_gt^T R_pred in degrees, (N,), the smaller of it and the angle to the ground
    truth turned 180° about the object's own y axis (the same cuboid)."""
    out = []
    for turn in (np.diag([1.0, 1.0, 1.0]), np.diag([-1.0, 1.0, -1.0])):
        relative = np.swapaxes(gt.rotation @ turn, -1, -2) @ pred.rotation  # (N, 3, 3)
        cos = (np.trace(relative, axis1=-2, axis2=-1) - 1.0) / 2.0
        out.append(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))
    return np.minimum(*out)


def _accuracies(ious: np.ndarray) -> dict[str, float]:
    n = max(len(ious), 1)
    return {f"Acc@{t}": float((ious > t).sum() / n) for t in THRESHOLDS}


def compute_metrics(
    predictions: Sequence[Box3DPrediction | None],
    targets: Sequence[ObjectAnnotation],
    iou: IoUMode = "exact",
) -> dict[str, Any]:
    """The paper's metrics for predictions paired with their targets (None = no box).

    Returns `Acc@0.25`, `Acc@0.5` (fractions 0–1), `DepthError`, `LengthError`, `WidthError`,
    `HeightError` (metres; NaN when no prompt produced a box), `DepthRelError` (fraction of
    the true depth), `RotationError` (degrees, a box's 180° turn about its vertical axis counts
    as the same box), `n`, `n_boxes`, `mean_iou`,
    the binomial standard error of each accuracy (`Acc@t_se`) and `per_category` (n, the
    accuracies, mean IoU and rotation error of each category).
    """
    if len(predictions) != len(targets):
        raise ValueError(f"{len(predictions)} predictions for {len(targets)} targets")
    if len(targets) == 0:
        raise ValueError("cannot evaluate zero samples")
    has_box = np.array([p is not None for p in predictions], dtype=bool)
    boxed = [p for p in predictions if p is not None]
    boxed_targets = [t for t, ok in zip(targets, has_box, strict=True) if ok]
    ious = np.zeros(len(targets))
    errors = np.full((0, 6), np.nan)
    if boxed:
        pred, gt = BoxArrays.from_predictions(boxed), BoxArrays.from_annotations(boxed_targets)
        ious[has_box] = box_ious(pred, gt, iou)
        depth_err = np.abs(pred.center[:, 2] - gt.center[:, 2])  # (M,)
        size_err = np.abs(pred.size - gt.size)  # (M, 3) = (L, H, W)
        with np.errstate(divide="ignore", invalid="ignore"):
            depth_rel = depth_err / gt.center[:, 2]  # (M,)
        errors = np.column_stack([depth_err, size_err, depth_rel, rotation_error_deg(pred, gt)])
    mean_err = errors.mean(axis=0) if len(errors) else np.full(6, np.nan)
    metrics: dict[str, Any] = {**_accuracies(ious)}
    metrics.update(
        {
            "DepthError": float(mean_err[0]),
            "LengthError": float(mean_err[1]),
            "WidthError": float(mean_err[3]),
            "HeightError": float(mean_err[2]),
            "DepthRelError": float(mean_err[4]),  # mean |Z - Z_gt| / Z_gt
            "RotationError": float(mean_err[5]),  # mean angle in degrees, 180° turn allowed
            "n": len(targets),
            "n_boxes": int(has_box.sum()),
            "mean_iou": float(ious.mean()),
            "iou": iou,
        }
    )
    for t in THRESHOLDS:
        p = metrics[f"Acc@{t}"]
        metrics[f"Acc@{t}_se"] = math.sqrt(p * (1 - p) / len(targets))
    per_category: dict[str, dict[str, float]] = {}
    categories = np.array([t.category for t in targets])
    for category in sorted(set(categories.tolist())):
        mask = categories == category
        rotation = errors[categories[has_box] == category, 5]  # of the prompts with a box
        per_category[category] = {
            "n": int(mask.sum()),
            **_accuracies(ious[mask]),
            "mean_iou": float(ious[mask].mean()),
            "RotationError": float(rotation.mean()) if len(rotation) else math.nan,
        }
    metrics["per_category"] = per_category
    return metrics


def yaw_error_deg(pred: BoxArrays, gt: BoxArrays) -> np.ndarray:
    """|Δ yaw| about camera y in degrees modulo 180° (a box turned by 180° is the same box),
    (N,): the heading error of upright objects, blind to pitch and roll."""

    def yaw(R: np.ndarray) -> np.ndarray:
        return np.arctan2(-R[:, 2, 0], R[:, 0, 0])  # R_y(θ)[:, 0] = (cos θ, 0, −sin θ)

    d = np.remainder(yaw(pred.rotation) - yaw(gt.rotation), np.pi)
    return np.degrees(np.minimum(d, np.pi - d))


def image_metrics(
    predictions: Sequence[Box3DPrediction | None], samples: Sequence[GroundingSample]
) -> dict[str, float]:
    """Metrics that need the image: the median depth error, the yaw error and the 2D IoU of each
    predicted box's projection (clipped to the image) with the object's 2D box (the box prompt
    of a box-prompted sample), as mean and median over the prompts that produced a box."""
    from model.geometry import bbox_2d_from_box
    from model.geometry.box_fit import box_iou_2d

    pairs = [(p, s) for p, s in zip(predictions, samples, strict=True) if p is not None]
    if not pairs:
        return {}
    pred = BoxArrays.from_predictions([p for p, _ in pairs])
    gt = BoxArrays.from_annotations([s.object for _, s in pairs])
    projected = []
    for p, s in pairs:
        height, width = s.scene.image.shape[:2]
        t = [torch.tensor(np.asarray(a, dtype=np.float64)) for a in (p.center, p.size, p.rotation)]
        projected.append(bbox_2d_from_box(*t, torch.from_numpy(s.scene.K), width, height))
    prompt = torch.tensor(
        np.array([s.box_2d if s.box_2d is not None else s.object.bbox_2d for _, s in pairs])
    )
    iou_2d = box_iou_2d(torch.stack(projected), prompt).numpy()
    yaw = yaw_error_deg(pred, gt)
    return {
        "DepthErrorMedian": float(np.median(np.abs(pred.center[:, 2] - gt.center[:, 2]))),
        "YawErrorMedian": float(np.median(yaw)),
        "YawError": float(yaw.mean()),
        "box2d_iou_median": float(np.median(iou_2d)),
        "box2d_iou_mean": float(iou_2d.mean()),
    }


def normalize_answer(text: str) -> str:
    """Lower-case, drop punctuation, articles and extra spaces: "The chair." -> "chair"."""
    words = re.sub(r"[^a-z0-9 ]+", " ", text.lower()).split()
    return " ".join(w for w in words if w not in {"a", "an", "the"})


def answer_matches(predicted: str, expected: str) -> bool:
    """A VQA answer is right when the expected answer's words appear in it as a phrase."""
    want, got = normalize_answer(expected), normalize_answer(predicted)
    return bool(want) and (got == want or f" {want} " in f" {got} ")


def grounding_input(
    sample: GroundingSample, kind: PromptKind | None = None, ground_plane: GroundPlaneUse = False
) -> Any:
    """The `GroundingInput` a user would send for `sample`, re-prompted as `kind` if given;
    `ground_plane` True gives it the scene's ground plane (ValueError if the scene has none),
    an (a, b, c, d) that plane for every scene (a fixed rig, as KITTI's).

    `kind` drops the visual prompts the kind does not use ("caption" keeps only the text) and
    keeps those the sample carries; a "box"/"point" kind needs the sample to have that prompt.
    """
    from model.pipeline.processor import GroundingInput

    kind = kind or sample.kind
    box_2d = sample.box_2d if kind == "box" else None
    point_2d = sample.point_2d if kind == "point" else None
    if kind == "box" and box_2d is None:
        box_2d = tuple(float(x) for x in sample.object.bbox_2d)  # type: ignore[assignment]
    if kind == "point" and point_2d is None:
        point_2d = tuple(float(x) for x in sample.object.center_2d)  # type: ignore[assignment]
    plane = ground_plane if isinstance(ground_plane, tuple) else None
    if ground_plane is True:
        plane = sample.scene.ground_plane
    if ground_plane is not False and plane is None:
        raise ValueError(f"scene {sample.scene.image_id or '?'} has no ground plane")
    return GroundingInput(
        image=sample.scene.image,
        K=np.asarray(sample.scene.K, dtype=np.float64),
        text=sample.text,
        box_2d=box_2d,
        point_2d=point_2d,
        task="vqa" if kind == "vqa" else "ground",
        ground_plane=None if plane is None else tuple(float(x) for x in plane),
    )


def _as_prompted(sample: GroundingSample, kind: PromptKind | None) -> GroundingSample:
    """`sample` with the box prompt `grounding_input` would give it (for the 2D IoU)."""
    inp = grounding_input(sample, kind)
    return dataclasses.replace(sample, box_2d=inp.box_2d)


def ground_batched(
    grounder: Grounder,
    samples: Sequence[GroundingSample],
    kind: PromptKind | None = None,
    batch_size: int = 16,
    ground_plane: GroundPlaneUse = False,
) -> tuple[list[Box3DPrediction], float]:
    """`Grounder.ground` over `samples` (re-prompted as `kind`, with `ground_plane` as in
    `grounding_input`) in batches → (one box per sample, seconds spent in the model)."""
    boxes: list[Box3DPrediction] = []
    model_seconds = 0.0
    for start in range(0, len(samples), batch_size):
        chunk = [samples[i] for i in range(start, min(start + batch_size, len(samples)))]
        prepared = [grounder.prepare(grounding_input(s, kind, ground_plane)) for s in chunk]
        t0 = time.perf_counter()
        out = grounder.ground(prepared)
        model_seconds += time.perf_counter() - t0
        if len(out) != len(chunk):
            raise RuntimeError(f"ground() returned {len(out)} boxes for {len(chunk)} inputs")
        boxes += out
    return boxes, model_seconds


def evaluate(
    grounder: Grounder,
    samples: Sequence[GroundingSample],
    kind: PromptKind | None = None,
    iou: IoUMode = "exact",
    batch_size: int = 16,
    ground_plane: GroundPlaneUse = False,
) -> dict[str, Any]:
    """Ground every sample with `grounder` (batched) and score it; `kind=None` keeps each
    sample's own prompt kind; `ground_plane` as in `grounding_input`. VQA
    samples go through `Grounder.answer` one at a time and add `answer_accuracy`. Adds
    `latency_ms_per_box`: model wall time per prompt."""
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    if not samples:
        raise ValueError("cannot evaluate zero samples")
    predictions: list[Box3DPrediction | None] = [None] * len(samples)
    answers_right: list[bool] = []
    ground_idx = [i for i, s in enumerate(samples) if (kind or s.kind) != "vqa"]
    vqa_idx = [i for i, s in enumerate(samples) if (kind or s.kind) == "vqa"]
    boxes, model_seconds = ground_batched(
        grounder, [samples[i] for i in ground_idx], kind, batch_size, ground_plane
    )
    for i, box in zip(ground_idx, boxes, strict=True):
        predictions[i] = box
    for i in vqa_idx:
        prepared = grounder.prepare(grounding_input(samples[i], "vqa", ground_plane))
        t0 = time.perf_counter()
        text, box = grounder.answer(prepared)
        model_seconds += time.perf_counter() - t0
        predictions[i] = box
        answers_right.append(answer_matches(text, samples[i].answer or ""))
    metrics = compute_metrics(predictions, [s.object for s in samples], iou)
    metrics.update(image_metrics(predictions, [_as_prompted(s, kind) for s in samples]))
    metrics["latency_ms_per_box"] = 1000.0 * model_seconds / len(samples)
    metrics["prompt"] = kind or "mixed"
    metrics["ground_plane"] = (
        list(ground_plane) if isinstance(ground_plane, tuple) else ground_plane
    )
    if vqa_idx:
        metrics["answer_accuracy"] = float(np.mean(answers_right))
    return metrics


def format_table(metrics: dict[str, Any]) -> str:
    """A human-readable summary: the headline metrics, then one row per category."""
    lines = [
        f"prompt={metrics.get('prompt', '?')}  iou={metrics['iou']}  n={metrics['n']}  "
        f"boxes={metrics['n_boxes']}",
        f"{'Acc@0.25':>10} {'Acc@0.5':>10} {'mIoU':>7} {'Depth':>7} {'Length':>7} "
        f"{'Width':>7} {'Height':>7} {'Rot°':>6} {'ms/box':>8}",
        f"{metrics['Acc@0.25']:>10.3f} {metrics['Acc@0.5']:>10.3f} {metrics['mean_iou']:>7.3f} "
        f"{metrics['DepthError']:>7.2f} {metrics['LengthError']:>7.2f} "
        f"{metrics['WidthError']:>7.2f} {metrics['HeightError']:>7.2f} "
        f"{metrics['RotationError']:>6.1f} "
        f"{metrics.get('latency_ms_per_box', float('nan')):>8.1f}",
    ]
    if "box2d_iou_median" in metrics:
        lines.append(
            f"median |dZ| {metrics['DepthErrorMedian']:.2f} m  yaw error median "
            f"{metrics['YawErrorMedian']:.1f}° (mean {metrics['YawError']:.1f}°)  projected-box "
            f"2D IoU with the prompt box median {metrics['box2d_iou_median']:.3f} "
            f"(mean {metrics['box2d_iou_mean']:.3f})"
        )
    if "answer_accuracy" in metrics:
        lines.append(f"VQA answer accuracy: {metrics['answer_accuracy']:.3f}")
    lines.append(f"{'category':<14} {'n':>5} {'Acc@0.25':>9} {'Acc@0.5':>8} {'mIoU':>6}")
    for category, row in metrics["per_category"].items():
        lines.append(
            f"{category:<14} {row['n']:>5} {row['Acc@0.25']:>9.3f} {row['Acc@0.5']:>8.3f} "
            f"{row['mean_iou']:>6.3f}"
        )
    return "\n".join(lines)
