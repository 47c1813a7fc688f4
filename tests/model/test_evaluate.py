"""Evaluation metrics on hand-made predictions, with expectations computed independently."""

from __future__ import annotations

import math

import numpy as np
import pytest

from model.data.types import ObjectAnnotation
from model.pipeline.grounder import Grounder
from model.pipeline.prediction import Box3DPrediction
from model.training.evaluate import answer_matches, compute_metrics, evaluate, normalize_answer


def _target(center, size, yaw=0.0, category="car") -> ObjectAnnotation:
    c, s = math.cos(yaw), math.sin(yaw)
    rotation = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])  # yaw about camera y
    return ObjectAnnotation(
        category=category,
        center=np.asarray(center, dtype=np.float64),
        size=np.asarray(size, dtype=np.float64),
        rotation=rotation,
        bbox_2d=np.zeros(4),
        center_2d=np.zeros(2),
    )


def _pred(obj: ObjectAnnotation, shift=(0.0, 0.0, 0.0), dsize=(0.0, 0.0, 0.0), yaw=None):
    rotation = obj.rotation if yaw is None else _target(obj.center, obj.size, yaw).rotation
    center = obj.center + np.asarray(shift)
    return Box3DPrediction(
        label=obj.category,
        center_2d=(0.0, 0.0),
        depth=float(center[2]),
        center=tuple(float(x) for x in center),
        size=tuple(float(x) for x in obj.size + np.asarray(dsize)),
        rotation=tuple(tuple(float(x) for x in row) for row in rotation),
    )


def test_perfect_predictor_scores_one_and_zero_errors():
    targets = [
        _target((1.0, 1.5, 12.0), (4.0, 1.5, 1.8), yaw=0.3),
        _target((-2.0, 0.8, 5.0), (0.5, 0.9, 0.5), yaw=-1.2, category="chair"),
        _target((0.0, 1.0, 30.0), (2.0, 0.8, 1.0), yaw=2.5, category="table"),
    ]
    m = compute_metrics([_pred(t) for t in targets], targets)
    assert m["Acc@0.25"] == 1.0 and m["Acc@0.5"] == 1.0
    assert m["mean_iou"] == pytest.approx(1.0, abs=1e-6)
    for key in ("DepthError", "LengthError", "WidthError", "HeightError", "RotationError"):
        assert m[key] == pytest.approx(0.0, abs=1e-9)
    assert m["n"] == 3 and m["n_boxes"] == 3
    assert set(m["per_category"]) == {"car", "chair", "table"}


def test_rotation_error_per_category_counts_only_that_category():
    cars = [_target((1.0, 1.5, 10.0 + i), (4.0, 1.5, 1.8), yaw=0.2) for i in range(2)]
    chair = _target((-2.0, 0.8, 5.0), (0.5, 0.9, 0.5), yaw=-1.0, category="chair")
    # cars turned 30° and 10° from the truth, the chair exact; a second chair with no box
    preds = [_pred(cars[0], yaw=0.2 + math.radians(30)), _pred(cars[1], yaw=0.2 - math.radians(10))]
    m = compute_metrics([*preds, _pred(chair), None], [*cars, chair, chair])
    assert m["per_category"]["car"]["RotationError"] == pytest.approx(20.0)
    assert m["per_category"]["chair"]["RotationError"] == pytest.approx(0.0, abs=1e-6)
    assert m["per_category"]["chair"]["n"] == 2
    assert m["RotationError"] == pytest.approx(40.0 / 3)
    # a 180° turn about the vertical axis is the same cuboid
    turned = compute_metrics([_pred(chair, yaw=-1.0 + math.pi)], [chair])
    assert turned["per_category"]["chair"]["RotationError"] == pytest.approx(0.0, abs=1e-6)


def test_perfect_predictor_bad_input_twins():
    t = _target((0.0, 1.0, 10.0), (2.0, 1.0, 1.0))
    with pytest.raises(ValueError, match="predictions for"):
        compute_metrics([_pred(t)], [t, t])
    with pytest.raises(ValueError, match="zero samples"):
        compute_metrics([], [])
    with pytest.raises(ValueError, match="iou must be one of"):
        compute_metrics([_pred(t)], [t], iou="bev")  # type: ignore[arg-type]


def test_shifted_boxes_give_the_expected_iou_and_accuracy():
    # Axis-aligned L=4 box shifted by d along its length: IoU = (L - d) / (L + d).
    L = 4.0
    shifts = [0.5, 1.0, 2.0, 3.0]  # IoU 7/9, 3/5, 1/3, 1/7
    targets = [_target((0.0, 1.0, 10.0 + 5 * i), (L, 1.0, 2.0)) for i in range(len(shifts))]
    preds = [_pred(t, shift=(d, 0.0, 0.0)) for t, d in zip(targets, shifts, strict=True)]
    expected = [(L - d) / (L + d) for d in shifts]
    m = compute_metrics(preds, targets)
    assert m["mean_iou"] == pytest.approx(np.mean(expected), abs=1e-6)
    assert m["Acc@0.25"] == pytest.approx(sum(e > 0.25 for e in expected) / 4)  # 3 of 4
    assert m["Acc@0.5"] == pytest.approx(sum(e > 0.5 for e in expected) / 4)  # 2 of 4
    assert m["DepthError"] == pytest.approx(0.0, abs=1e-9)  # shifts were along x only
    se = math.sqrt(0.5 * 0.5 / 4)
    assert m["Acc@0.5_se"] == pytest.approx(se)


def test_depth_and_size_errors_are_mean_absolute():
    targets = [
        _target((0.0, 1.0, 10.0), (4.0, 1.5, 2.0)),
        _target((1.0, 1.0, 20.0), (1.0, 1.0, 1.0)),
    ]
    preds = [
        _pred(targets[0], shift=(0.0, 0.0, 2.0), dsize=(0.4, -0.2, 0.1)),
        _pred(targets[1], shift=(0.0, 0.0, -1.0), dsize=(-0.2, 0.6, -0.3)),
    ]
    m = compute_metrics(preds, targets)
    assert m["DepthError"] == pytest.approx(1.5)
    assert m["LengthError"] == pytest.approx(0.3)
    assert m["HeightError"] == pytest.approx(0.4)
    assert m["WidthError"] == pytest.approx(0.2)
    assert m["DepthRelError"] == pytest.approx((2.0 / 10.0 + 1.0 / 20.0) / 2)


def test_rotation_error_is_the_yaw_difference_and_a_half_turn_is_no_error():
    targets = [_target((0.0, 1.0, 10.0), (4.0, 1.5, 2.0), yaw=0.2) for _ in range(3)]
    preds = [
        _pred(targets[0], yaw=0.2 + math.radians(30.0)),
        _pred(targets[1], yaw=0.2 + math.pi),  # the same cuboid turned around
        _pred(targets[2], yaw=0.2 + math.pi - math.radians(10.0)),
    ]
    m = compute_metrics(preds, targets)
    assert m["RotationError"] == pytest.approx((30.0 + 0.0 + 10.0) / 3, abs=1e-6)
    half_turn = compute_metrics(preds[1:2], targets[1:2])
    assert half_turn["mean_iou"] == pytest.approx(1.0, abs=1e-6)  # IoU agrees: the same box


def test_threshold_is_strict():
    # L = 3 shifted by 1: axis-aligned IoU = 2 / 4 = 0.5 exactly, which is not > 0.5.
    t = _target((0.0, 1.0, 8.0), (3.0, 1.0, 2.0))
    m = compute_metrics([_pred(t, shift=(1.0, 0.0, 0.0))], [t], iou="axis-aligned")
    assert m["mean_iou"] == 0.5
    assert m["Acc@0.5"] == 0.0 and m["Acc@0.25"] == 1.0


def test_rotated_square_exact_vs_axis_aligned():
    # A square footprint turned 45° about y overlaps the original in a regular octagon:
    # area 2(√2 − 1)s², so IoU = 2(√2−1) / (2 − 2(√2−1)) = 1/√2. The axis-aligned hull of the
    # turned box is √2 s wide and contains the original: IoU = s² / 2s² = 0.5.
    t = _target((0.0, 1.0, 10.0), (2.0, 1.0, 2.0))
    pred = [_pred(t, yaw=math.pi / 4)]
    exact = compute_metrics(pred, [t], iou="exact")
    aligned = compute_metrics(pred, [t], iou="axis-aligned")
    octagon = 2 * (math.sqrt(2) - 1)
    assert exact["mean_iou"] == pytest.approx(octagon / (2 - octagon), abs=1e-5)
    assert aligned["mean_iou"] == pytest.approx(0.5, abs=1e-6)


def test_missing_box_counts_as_a_miss():
    targets = [
        _target((0.0, 1.0, 10.0), (2.0, 1.0, 1.0)),
        _target((1.0, 1.0, 12.0), (2.0, 1.0, 1.0)),
    ]
    m = compute_metrics([_pred(targets[0]), None], targets)
    assert m["Acc@0.25"] == 0.5 and m["n_boxes"] == 1 and m["n"] == 2
    assert m["DepthError"] == pytest.approx(0.0)
    none = compute_metrics([None, None], targets)
    assert none["Acc@0.25"] == 0.0 and math.isnan(none["DepthError"])


def test_answer_matching():
    assert normalize_answer("The Chair.") == "chair"
    assert answer_matches("the chair", "The chair")
    assert answer_matches("you can use the red chair", "the red chair")
    assert not answer_matches("the table", "the chair")
    assert not answer_matches("the armchair", "the chair")
    assert not answer_matches("anything", "")


@pytest.fixture(scope="module")
def tiny() -> Grounder:
    return Grounder.from_pretrained("tiny")


def test_evaluate_runs_a_model_over_samples(tiny):
    from model.data.synthetic import SyntheticDataset

    samples = list(SyntheticDataset(1_000_000, 3, prompt_kinds=("box",)))
    m = evaluate(tiny, samples, "box", batch_size=2)
    assert m["n"] == 3 and m["n_boxes"] == 3 and m["prompt"] == "box"
    assert 0.0 <= m["Acc@0.25"] <= 1.0 and m["latency_ms_per_box"] > 0
    assert math.isfinite(m["DepthError"])


def test_evaluate_bad_input(tiny):
    from model.data.synthetic import SyntheticDataset

    with pytest.raises(ValueError, match="batch_size"):
        evaluate(tiny, list(SyntheticDataset(1_000_000, 1)), batch_size=0)
    with pytest.raises(ValueError, match="zero samples"):
        evaluate(tiny, [])
