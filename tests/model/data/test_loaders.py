"""Omni3D / mono3d loaders, the Omni3D writer and ``load_dataset`` spec parsing."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from model.data import SyntheticDataset, export_omni3d, load_dataset, load_mono3d, load_omni3d
from model.data.synthetic import SyntheticConfig


@pytest.fixture(scope="module")
def kitti_json(kitti_frame) -> Path:
    return kitti_frame.image_path.parent / "annotations_mono3d.json"


def test_kitti_frame_loads_with_boxes_matching_the_annotated_2d_boxes(kitti_json, kitti_frame):
    (scene,) = load_mono3d(kitti_json)
    assert scene.image.shape == (375, 1242, 3)
    np.testing.assert_array_equal(scene.image, kitti_frame.image)
    np.testing.assert_allclose(scene.K, kitti_frame.K.numpy())
    assert len(scene.objects) == 4
    for obj, ref in zip(scene.objects, kitti_frame.objects, strict=True):
        x, y, w, h = ref.bbox
        np.testing.assert_allclose(obj.bbox_2d, [x, y, x + w, y + h], atol=0.5)
        np.testing.assert_allclose(obj.center_2d, ref.center2d, atol=0.5)
        assert obj.category == ref.category
        np.testing.assert_allclose(obj.size, ref.bbox_cam3d[3:6])  # (l, h, w)
        ry = ref.bbox_cam3d[6]
        np.testing.assert_allclose(obj.rotation[0], [np.cos(ry), 0, np.sin(ry)], atol=1e-12)


def test_load_dataset_reads_the_kitti_frame_as_caption_samples(kitti_json):
    samples = load_dataset(str(kitti_json))
    assert [s.text for s in samples] == ["car", "car", "car", "cyclist"]
    assert all(s.kind == "caption" for s in samples) and [s.target for s in samples] == [0, 1, 2, 3]


def _mono3d_copy(kitti_json: Path, tmp_path: Path, edit) -> Path:
    data = json.loads(kitti_json.read_text())
    edit(data)
    path = tmp_path / "mono3d.json"
    path.write_text(json.dumps(data))
    return path


@pytest.mark.parametrize(
    ("edit", "key"),
    [
        (lambda d: d["annotations"][1].pop("bbox_cam3d"), "bbox_cam3d"),
        (lambda d: d["images"][0].pop("cam_intrinsic"), "cam_intrinsic"),
        (lambda d: d.pop("annotations"), "annotations"),
        (lambda d: d["images"][0].pop("width"), "width"),
    ],
)
def test_mono3d_missing_key_names_it(kitti_json, tmp_path, edit, key):
    path = _mono3d_copy(kitti_json, tmp_path, edit)
    with pytest.raises(ValueError, match=f"missing key '{key}'"):
        load_mono3d(path, image_root=kitti_json.parent)


def test_mono3d_bad_values_are_rejected(kitti_json, tmp_path):
    def short_box(d):
        d["annotations"][0]["bbox_cam3d"] = [1, 2, 3]

    with pytest.raises(ValueError, match="bbox_cam3d must be 7 numbers"):
        load_mono3d(_mono3d_copy(kitti_json, tmp_path, short_box), kitti_json.parent)

    def no_image(d):
        d["images"][0]["file_name"] = "missing.png"

    with pytest.raises(ValueError, match="not found"):
        load_mono3d(_mono3d_copy(kitti_json, tmp_path, no_image), kitti_json.parent)


def test_malformed_json_is_a_value_error(tmp_path):
    path = tmp_path / "broken.json"
    path.write_text('{"images": [')
    with pytest.raises(ValueError, match="not valid JSON"):
        load_mono3d(path)
    with pytest.raises(ValueError, match="not valid JSON"):
        load_omni3d(path)
    path.write_text("[1, 2]")
    with pytest.raises(ValueError, match="JSON object"):
        load_omni3d(path)


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    ds = SyntheticDataset(5, 6, SyntheticConfig(width_range=(160, 200), max_side=200))
    out = tmp_path_factory.mktemp("omni3d")
    return ds, export_omni3d(ds, out)


def test_omni3d_export_then_load_reproduces_the_scenes(exported):
    ds, path = exported
    loaded = load_omni3d(path)
    assert len(loaded) == len(ds)
    for i, scene in enumerate(loaded):
        original = ds.scene(i)
        assert scene.image_id == original.image_id
        np.testing.assert_array_equal(scene.image, original.image)  # PNG is lossless
        np.testing.assert_allclose(scene.K, original.K, atol=1e-12)
        np.testing.assert_allclose(scene.ground_plane, original.ground_plane, atol=1e-12)
        assert len(scene.objects) == len(original.objects)
        for a, b in zip(scene.objects, original.objects, strict=True):
            assert (a.category, a.colour) == (b.category, b.colour)
            for field in ("center", "size", "rotation", "bbox_2d", "center_2d"):
                np.testing.assert_allclose(getattr(a, field), getattr(b, field), atol=1e-6)
            assert a.visible_fraction == pytest.approx(b.visible_fraction)
            assert a.caption is None or a.caption.startswith("the ")
    raw = json.loads(path.read_text())
    ann = raw["annotations"][0]
    obj = ds.scene(0).objects[0]
    # Omni3D stores dimensions as [W, H, L]; ours are (length, height, width).
    np.testing.assert_allclose(ann["dimensions"], obj.size[::-1])
    assert len(ann["bbox3D_cam"]) == 8 and ann["valid3D"] is True


def test_omni3d_captions_feed_the_evaluation_samples(exported):
    _, path = exported
    samples = load_dataset(str(path))
    assert len(samples) == sum(len(s.objects) for s in load_omni3d(path))
    assert all(s.text == (s.object.caption or s.object.category) for s in samples)
    assert any(s.text.startswith("the ") for s in samples)


def _omni3d_file(tmp_path: Path, annotations: list[dict]) -> Path:
    cv2.imwrite(str(tmp_path / "im.png"), np.zeros((60, 80, 3), np.uint8))
    K = [[50.0, 0, 40], [0, 50.0, 30], [0, 0, 1]]
    doc = {
        "images": [{"id": 3, "file_path": "sub/dir/im.png", "width": 80, "height": 60, "K": K}],
        "annotations": annotations,
        "categories": [{"id": 0, "name": "chair"}],
    }
    path = tmp_path / "omni.json"
    path.write_text(json.dumps(doc))
    return path


def _ann(**overrides) -> dict:
    ann = {
        "image_id": 3,
        "category_id": 0,
        "center_cam": [0.0, 0.5, 5.0],
        "dimensions": [1.0, 2.0, 3.0],
        "R_cam": np.eye(3).tolist(),
        "valid3D": True,
        "behind_camera": False,
    }
    return ann | overrides


def test_omni3d_dimension_order_and_skipping(tmp_path):
    anns = [_ann(), _ann(valid3D=False), _ann(behind_camera=True), _ann(dimensions=[-1, -1, -1])]
    (scene,) = load_omni3d(_omni3d_file(tmp_path, anns))
    assert len(scene.objects) == 1
    obj = scene.objects[0]
    np.testing.assert_array_equal(obj.size, [3.0, 2.0, 1.0])  # [W, H, L] -> (L, H, W)
    assert obj.category == "chair"  # from categories via category_id
    # Length 3 along x, height 2 along y (y from -0.5 to 1.5): the extremes lie on the near face
    # Z = 4.5, so u = 40 ± 50·1.5/4.5 and v = 30 + 50·(-0.5 | 1.5)/4.5.
    np.testing.assert_allclose(
        obj.bbox_2d, [40 - 75 / 4.5, 30 - 25 / 4.5, 40 + 75 / 4.5, 30 + 75 / 4.5]
    )


@pytest.mark.parametrize("key", ["center_cam", "R_cam", "dimensions", "image_id"])
def test_omni3d_missing_key_names_it(tmp_path, key):
    ann = _ann()
    ann.pop(key)
    with pytest.raises(ValueError, match=f"missing key '{key}'"):
        load_omni3d(_omni3d_file(tmp_path, [ann]))


def test_omni3d_bad_values_are_rejected(tmp_path):
    with pytest.raises(ValueError, match="R_cam must be finite numbers of shape"):
        load_omni3d(_omni3d_file(tmp_path, [_ann(R_cam=[[1, 0], [0, 1]])]))
    with pytest.raises(ValueError, match="unknown image ids"):
        load_omni3d(_omni3d_file(tmp_path, [_ann(image_id=99)]))
    with pytest.raises(ValueError, match="category_id 5"):
        load_omni3d(_omni3d_file(tmp_path, [_ann(category_id=5)]))
    with pytest.raises(ValueError, match="image_root is required"):
        load_omni3d({"images": [], "annotations": []})


def test_load_dataset_synthetic_spec():
    ds = load_dataset("synthetic:3:5", prompt_kinds=("box",))
    assert isinstance(ds, SyntheticDataset) and len(ds) == 5 and ds.seed == 3
    assert {s.kind for s in ds} == {"box"}


@pytest.mark.parametrize(
    "spec",
    [
        "",
        "synthetic",
        "synthetic:1",
        "synthetic:a:3",
        "synthetic:1:b",
        "synthetic:-1:3",
        "synthetic:0:0",
        "synthetic:0:3:9",
        "synthetics:0:3",
        "data.txt",
        "/nonexistent/annotations.json",
    ],
)
def test_load_dataset_rejects_bad_specs(spec):
    with pytest.raises(ValueError):
        load_dataset(spec)


def test_load_dataset_rejects_unknown_json_format(tmp_path):
    path = tmp_path / "coco.json"
    path.write_text(json.dumps({"images": [{"id": 1}], "annotations": [{"bbox": [0, 0, 1, 1]}]}))
    with pytest.raises(ValueError, match="not Omni3D"):
        load_dataset(str(path))
