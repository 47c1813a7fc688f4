"""Synthetic IG3D-style scenes: determinism, camera variety, exact annotations."""

from __future__ import annotations

import itertools

import cv2
import numpy as np
import pytest
import torch

from model import geometry
from model.data import synthetic
from model.data.synthetic import (
    CATEGORY_SIZES,
    PALETTE,
    SyntheticConfig,
    SyntheticDataset,
    generate_scene,
)
from model.data.types import Scene

N_SCENES = 200


@pytest.fixture(scope="module")
def scenes() -> list[Scene]:
    return [generate_scene(seed) for seed in range(N_SCENES)]


def _corners_np(obj) -> np.ndarray:
    """Independent of model.geometry: corner = R · (signs ⊙ size / 2) + center. -> (8, 3)"""
    signs = np.array([[-1, -1, -1], [1, -1, -1], [1, 1, -1], [-1, 1, -1]] * 2, dtype=float)
    signs[4:, 2] = 1
    return (signs * obj.size / 2) @ obj.rotation.T + obj.center


def _project_np(points: np.ndarray, K: np.ndarray) -> np.ndarray:
    h = points @ K.T
    return h[:, :2] / h[:, 2:]


def test_same_seed_same_scene_different_seed_different():
    a, b, c = generate_scene(7), generate_scene(7), generate_scene(8)
    assert a.image.tobytes() == b.image.tobytes()
    assert a.depth_map.tobytes() == b.depth_map.tobytes()
    assert np.array_equal(a.K, b.K)
    assert len(a.objects) == len(b.objects)
    for oa, ob in zip(a.objects, b.objects, strict=True):
        assert np.array_equal(oa.center, ob.center) and np.array_equal(oa.rotation, ob.rotation)
        assert np.array_equal(oa.bbox_2d, ob.bbox_2d) and oa.category == ob.category
    assert a.image.shape != c.image.shape or a.image.tobytes() != c.image.tobytes()
    assert not np.array_equal(a.objects[0].center, c.objects[0].center)


@pytest.mark.parametrize("seed", [-1, 1.5, "3", True, None])
def test_bad_seed_is_rejected(seed):
    with pytest.raises(ValueError, match="seed"):
        generate_scene(seed)


def test_dataset_sample_depends_on_seed_and_index_only():
    short, long = SyntheticDataset(3, 4), SyntheticDataset(3, 9)
    for i in range(4):
        a, b = short[i], long[i]
        assert (a.kind, a.text, a.target, a.answer) == (b.kind, b.text, b.target, b.answer)
        assert a.box_2d == b.box_2d and a.point_2d == b.point_2d
        assert a.scene.image.tobytes() == b.scene.image.tobytes()
    assert [s.scene.image_id for s in short] == [f"synthetic-3-{i}" for i in range(4)]
    other = SyntheticDataset(4, 4)
    assert any(
        x.scene.image.shape != y.scene.image.shape or x.text != y.text
        for x, y in zip(short, other, strict=True)
    )
    assert short[-1].scene.image.tobytes() == short[3].scene.image.tobytes()


@pytest.mark.parametrize(
    "kwargs",
    [{"n": 0}, {"n": 2.0}, {"seed": -2}, {"prompt_kinds": ()}, {"prompt_kinds": ("caption", "x")}],
)
def test_bad_dataset_arguments_are_rejected(kwargs):
    args = {"seed": 0, "n": 3} | kwargs
    with pytest.raises(ValueError):
        SyntheticDataset(**args)


def test_dataset_index_out_of_range():
    ds = SyntheticDataset(0, 2)
    with pytest.raises(IndexError):
        ds[2]
    assert len(list(ds)) == 2


def test_camera_intrinsics_and_image_sizes_vary_widely(scenes):
    ratio = np.array([s.K[0, 0] / s.image.shape[1] for s in scenes])  # fx / W
    assert ratio.max() / ratio.min() >= 4.0
    widths = np.array([s.image.shape[1] for s in scenes])
    aspects = np.array([s.image.shape[1] / s.image.shape[0] for s in scenes])
    assert widths.min() < 200 and widths.max() > 340
    assert aspects.min() < 0.6 and aspects.max() > 1.8
    cfg = SyntheticConfig()
    for s in scenes:
        h, w = s.image.shape[:2]
        assert max(h, w) <= cfg.max_side
        assert abs(s.K[0, 2] / w - 0.5) <= cfg.principal_jitter + 1e-9
        assert abs(s.K[1, 2] / h - 0.5) <= cfg.principal_jitter + 1e-9
        assert s.K[0, 0] == s.K[1, 1] and s.K.dtype == np.float64
    assert len({round(float(s.K[0, 2]) / s.image.shape[1], 3) for s in scenes}) > 50


@pytest.mark.parametrize(
    "kwargs",
    [
        {"hfov_deg_range": (100.0, 30.0)},
        {"hfov_deg_range": (30.0, 180.0)},
        {"width_range": (8, 100)},
        {"depth_range": (0.0, 10.0)},
        {"objects_range": (0, 3)},
        {"categories": ("car", "unicorn")},
        {"colours": ()},
        {"principal_jitter": 0.6},
        {"near": 0.5},
        {"lookalike_prob": 1.5},
    ],
)
def test_bad_config_is_rejected(kwargs):
    with pytest.raises(ValueError):
        SyntheticConfig(**kwargs)


def test_boxes_and_centres_are_exact_projections(scenes):
    for s in scenes:
        h, w = s.image.shape[:2]
        for obj in s.objects:
            corners = _corners_np(obj)
            assert corners[:, 2].min() > 0  # every annotated box lies in front of the camera
            uv = _project_np(corners, s.K)
            extent = np.r_[uv.min(0), uv.max(0)]
            expected = np.clip(extent, 0, [w, h, w, h])
            np.testing.assert_allclose(obj.bbox_2d, expected, atol=1e-9)
            np.testing.assert_allclose(obj.center_2d, _project_np(obj.center[None], s.K)[0])
            u, v = obj.center_2d
            assert 0 <= u <= w and 0 <= v <= h  # centre in the image, truncation allowed
            assert 0.0 <= obj.visible_fraction <= 1.0
            assert obj.colour in PALETTE and obj.category in CATEGORY_SIZES
            np.testing.assert_allclose(obj.rotation @ obj.rotation.T, np.eye(3), atol=1e-12)


def test_depth_map_holds_the_nearest_boxed_object_depth(scenes):
    for s in scenes[:60]:
        h, w = s.image.shape[:2]
        assert s.depth_map.shape == (h, w) and s.depth_map.dtype == np.float32
        u = np.arange(w) + 0.5
        v = np.arange(h) + 0.5
        expected = np.full((h, w), np.inf)
        for obj in s.objects:
            x1, y1, x2, y2 = obj.bbox_2d
            inside = ((v >= y1) & (v <= y2))[:, None] & ((u >= x1) & (u <= x2))[None, :]
            expected = np.where(inside, np.minimum(expected, obj.center[2]), expected)
        expected[np.isinf(expected)] = 0
        np.testing.assert_allclose(s.depth_map, expected.astype(np.float32), rtol=1e-6)


def test_objects_do_not_intersect_in_3d(scenes):
    pairs = 0
    for s in scenes[:80]:
        for a, b in itertools.combinations(s.objects, 2):
            ca, cb = (torch.from_numpy(_corners_np(o)) for o in (a, b))
            assert float(geometry.box3d_iou(ca, cb)) == 0.0
            pairs += 1
    assert pairs > 50


def test_instance_mask_matches_objects(scenes):
    for s in scenes[:60]:
        mask = s.instance_mask
        assert mask.shape == s.image.shape[:2] and mask.max() <= len(s.objects)
        for k, obj in enumerate(s.objects):
            ys, xs = np.nonzero(mask == k + 1)
            if len(xs) == 0:
                assert obj.visible_fraction == 0.0
                continue
            x1, y1, x2, y2 = obj.bbox_2d
            assert xs.min() >= np.floor(x1) - 1 and xs.max() <= np.ceil(x2)
            assert ys.min() >= np.floor(y1) - 1 and ys.max() <= np.ceil(y2)
    # The nearest object in a scene is never hidden behind another one.
    for s in scenes:
        nearest = min(range(len(s.objects)), key=lambda k: np.linalg.norm(s.objects[k].center))
        assert s.objects[nearest].visible_fraction > 0.0


def test_scenes_cover_categories_and_object_counts(scenes):
    categories = {o.category for s in scenes for o in s.objects}
    assert len(categories) >= 10
    counts = {len(s.objects) for s in scenes}
    assert min(counts) >= 1 and max(counts) == 6 and len(counts) >= 5
    depths = np.array([o.center[2] for s in scenes for o in s.objects])
    assert depths.min() >= 1.0 and depths.max() <= 60.0 and depths.max() > 20


def test_restricted_config_is_obeyed():
    cfg = SyntheticConfig(categories=("car", "chair"), colours=("red",), objects_range=(2, 2))
    for seed in range(10):
        s = generate_scene(seed, cfg)
        assert {o.category for o in s.objects} <= {"car", "chair"}
        assert {o.colour for o in s.objects} == {"red"}
        assert len(s.objects) <= 2


def test_near_plane_clipping_keeps_faces_in_front():
    quad = np.array([[-1.0, 0, -1.0], [1.0, 0, -1.0], [1.0, 0, 3.0], [-1.0, 0, 3.0]])
    clipped = synthetic._clip_near(quad, 0.05)
    assert clipped.shape == (4, 3) and clipped[:, 2].min() >= 0.05 - 1e-12
    assert synthetic._clip_near(quad - [0, 0, 10], 0.05).shape == (0, 3)  # wholly behind


def test_image_is_rgb_uint8_with_objects_drawn(scenes):
    s = scenes[0]
    assert s.image.dtype == np.uint8 and s.image.ndim == 3 and s.image.shape[2] == 3
    mask = s.instance_mask > 0
    assert mask.any()
    # Object pixels carry palette-like colours distinct from the surrounding background.
    assert np.abs(s.image[mask].mean(0) - s.image[~mask].mean(0)).max() > 5


def test_cli_writes_a_montage(tmp_path):
    out = tmp_path / "x.png"
    assert synthetic.main(["--seed", "0", "--count", "2", "--out", str(out)]) == 0
    image = cv2.imread(str(out))
    assert image is not None and image.shape[0] >= 256


def test_cli_rejects_missing_output():
    with pytest.raises(SystemExit):
        synthetic.main(["--seed", "0"])
