"""bench/oracles.py: the scale oracle and the component swaps score what they claim to."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from bench.oracles import (
    _yaw,
    camera_height_dependence,
    component_swaps,
    model_swaps,
    on_ground_plane,
    pooled_planes,
    scale_oracle,
    scene_scale_oracle,
    selection_by_caption,
)
from model.data.synthetic import CATEGORY_SIZES, SyntheticDataset
from model.pipeline.prediction import Box3DPrediction
from model.pipeline.processor import GroundingInput
from model.training.evaluate import BoxArrays, box_ious


@pytest.fixture(scope="module")
def truth() -> tuple[BoxArrays, list[str]]:
    objects = [s.object for s in SyntheticDataset(5, 12, prompt_kinds=("box",))]
    return BoxArrays.from_annotations(objects), [o.category for o in objects]


def test_scale_oracle_keeps_the_ray_and_reaches_the_category_size(
    truth: tuple[BoxArrays, list[str]],
) -> None:
    gt, categories = truth
    scaled = scale_oracle(gt, categories)
    prior = np.array([CATEGORY_SIZES[c] for c in categories])
    np.testing.assert_allclose(np.exp(np.log(scaled.size / prior).mean(1)), 1.0, rtol=1e-9)
    rays = gt.center / np.linalg.norm(gt.center, axis=1, keepdims=True)
    np.testing.assert_allclose(scaled.center / np.linalg.norm(scaled.center, axis=1)[:, None], rays)
    assert bool((box_ious(scaled, gt) < 1 - 1e-6).any())  # sizes are jittered, not the prior


def test_swapping_in_the_wrong_part_restores_the_box(truth: tuple[BoxArrays, list[str]]) -> None:
    gt, _ = truth
    n = len(gt.center)
    far = BoxArrays(gt.center * 1.4, gt.size, gt.rotation)  # only depth wrong, along the ray
    turned = BoxArrays(gt.center, gt.size, _yaw(np.full(n, 0.6)) @ gt.rotation)
    for pred, fixed, untouched in (
        (far, "true depth", "true size"),
        (turned, "true rotation", "true depth"),
    ):
        ious = {name: box_ious(b, gt) for name, b in component_swaps(pred, gt).items()}
        np.testing.assert_allclose(ious[fixed], 1.0, atol=1e-6)
        np.testing.assert_allclose(ious[untouched], ious["model"], atol=1e-9)
        assert bool((ious["model"] < 0.9).all())
    wrong_size = BoxArrays(gt.center, gt.size * 1.5, gt.rotation)
    ious = {k: box_ious(b, gt) for k, b in component_swaps(wrong_size, gt).items()}
    np.testing.assert_allclose(ious["only the model's rotation"], 1.0, atol=1e-6)
    np.testing.assert_allclose(ious["only the model's size"], ious["model"], atol=1e-9)


def test_model_swaps_scores_a_model_on_every_swap() -> None:
    samples = SyntheticDataset(6, 3, prompt_kinds=("box",))
    out = model_swaps("tiny", samples, "box")
    swaps = out["swaps"]
    assert isinstance(swaps, dict) and "model" in swaps and "true centre" in swaps
    assert "the true ground plane" in swaps and "a plane pooled from its own boxes" in swaps
    assert all(0.0 <= v["Acc@0.25"] <= 1.0 for v in swaps.values())
    assert -1.0 <= out["depth_error_vs_camera_height"]["corr"] <= 1.0


def test_a_model_that_assumes_one_camera_height_shows_slope_minus_one() -> None:
    samples = list(SyntheticDataset(8, 12, prompt_kinds=("box",)))
    gt = BoxArrays.from_annotations([s.object for s in samples])
    planes = np.array([s.scene.ground_plane for s in samples])
    h = -planes[:, 3]  # synthetic planes have unit normals
    # depth from ground contact with h taken as 1.5 m: Z scales by 1.5 / h
    assumed = BoxArrays(gt.center * (1.5 / h)[:, None], gt.size * (1.5 / h)[:, None], gt.rotation)
    dependence = camera_height_dependence(assumed, gt, planes)
    assert dependence["slope"] == pytest.approx(-1.0) and dependence["corr"] == pytest.approx(-1.0)
    # and the true plane puts those boxes back (within the 2x gate they all are)
    restored = on_ground_plane(assumed, planes)
    assert (
        np.abs(np.log(restored.center[:, 2] / gt.center[:, 2])).mean()
        < 0.5 * np.abs(np.log(assumed.center[:, 2] / gt.center[:, 2])).mean()
    )


def test_scene_scale_oracle_pools_one_factor_over_the_scene() -> None:
    samples = list(SyntheticDataset(5, 12, prompt_kinds=("box",)))
    objects = [s.object for s in samples]
    gt = BoxArrays.from_annotations(objects)
    alone = scene_scale_oracle(gt, [[o] for o in objects])  # one-object scenes: no pooling
    np.testing.assert_allclose(alone.center, scale_oracle(gt, [o.category for o in objects]).center)
    # A scene whose objects are all 1.2× their category size: the pooled factor undoes it.
    big = [
        dataclasses.replace(o, size=tuple(1.2 * np.array(CATEGORY_SIZES[o.category])))
        for o in objects[:4]
    ]
    pooled = scene_scale_oracle(BoxArrays.from_annotations(big), [big] * 4)
    np.testing.assert_allclose(pooled.size, [CATEGORY_SIZES[o.category] for o in big])
    # Pooled over the real scenes, the scale error is smaller than one object's own prior gives.
    scenes = [list(s.scene.objects) for s in samples]
    err = np.abs(np.log(scene_scale_oracle(gt, scenes).center[:, 2] / gt.center[:, 2]))
    assert err.mean() < np.abs(np.log(alone.center[:, 2] / gt.center[:, 2])).mean()


def test_selection_counts_a_centre_inside_the_prompted_box() -> None:
    samples = list(SyntheticDataset(7, 10, prompt_kinds=("caption",)))
    inside = [tuple((s.object.bbox_2d[:2] + s.object.bbox_2d[2:]) / 2) for s in samples]
    outside = [(-5.0, -5.0)] * len(samples)
    right = selection_by_caption(samples, inside)
    assert right["all"] == {"n": 10, "selected": 1.0}
    assert sum(v["n"] for k, v in right.items() if k != "all") == 10
    mixed = selection_by_caption(samples, inside[:5] + outside[5:])
    assert mixed["all"]["selected"] == 0.5


class _TrueBoxes:
    """A stand-in grounder that answers each box prompt with the prompted object's true box,
    scaled about the camera by `scale`."""

    def __init__(self, samples: list, scale: float) -> None:
        self.objects = {
            (id(s.scene.image), tuple(float(x) for x in o.bbox_2d)): o
            for s in samples
            for o in s.scene.objects
        }
        self.scale = scale

    def prepare(self, item: GroundingInput) -> GroundingInput:
        return item

    def ground(self, items: list[GroundingInput]) -> list[Box3DPrediction]:
        out = []
        for item in items:
            o = self.objects[(id(item.image), item.box_2d)]
            center = np.asarray(o.center) * self.scale
            out.append(
                Box3DPrediction(
                    label=o.category,
                    center_2d=tuple(o.center_2d),
                    depth=float(center[2]),
                    center=tuple(center),
                    size=tuple(np.asarray(o.size) * self.scale),
                    rotation=tuple(map(tuple, o.rotation)),
                )
            )
        return out


def test_pooled_planes_read_the_camera_height_off_the_boxes() -> None:
    samples = list(SyntheticDataset(9, 6, prompt_kinds=("box",)))
    truth = np.array([s.scene.ground_plane for s in samples])
    # every object stands on the ground, so true boxes give the true height exactly ...
    np.testing.assert_allclose(pooled_planes(_TrueBoxes(samples, 1.0), samples), truth, atol=1e-6)
    # ... and boxes all 1.2x too far give a camera 1.2x too high, with the normal unchanged
    far = pooled_planes(_TrueBoxes(samples, 1.2), samples)
    np.testing.assert_allclose(far[:, :3], truth[:, :3], atol=1e-9)
    np.testing.assert_allclose(far[:, 3], 1.2 * truth[:, 3], rtol=1e-6)
