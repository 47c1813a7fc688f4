"""bench/real_photos.py: real-photo rows and the no-learning baseline on the same objects."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from bench.real_photos import main, prior_baseline, rig_plane, unique_category
from model.data import load_dataset
from model.data.synthetic import generate_scene


def write_real_file(folder: Path, seeds: tuple[int, ...] = (3, 4)) -> Path:
    """Synthetic scenes written in the real_dev JSON format (images as PNG beside it)."""
    images = []
    for seed in seeds:
        scene = generate_scene(seed)
        name = f"scene_{seed}.png"
        cv2.imwrite(str(folder / name), cv2.cvtColor(scene.image, cv2.COLOR_RGB2BGR))
        objects = [
            {
                "category": o.category,
                "center": o.center.tolist(),
                "size": {"length": o.size[0], "height": o.size[1], "width": o.size[2]},
                "rotation": o.rotation.tolist(),
                "bbox_2d": o.bbox_2d.tolist(),
            }
            for o in scene.objects
        ]
        h, w = scene.image.shape[:2]
        images.append(
            {
                "file": name,
                "width": w,
                "height": h,
                "K": scene.K.tolist(),
                "source_key": f"synthetic{seed % 2}",
                "objects": objects,
            }
        )
    path = folder / "annotations.json"
    path.write_text(json.dumps({"description": "test", "images": images}))
    return path


def test_prior_baseline_is_the_height_depth_of_the_box(tmp_path: Path) -> None:
    samples = list(load_dataset(f"real:{write_real_file(tmp_path)}"))
    (box,) = prior_baseline(samples[:1], 90.0, fit=False)
    s = samples[0]
    x1, y1, x2, y2 = s.object.bbox_2d
    fy = s.scene.K[1, 1]
    assert box.depth == pytest.approx(fy * box.size[1] / (y2 - y1))  # Z = H · fy / h
    assert box.center_2d == pytest.approx(((x1 + x2) / 2, (y1 + y2) / 2))
    fitted = prior_baseline(samples, 90.0, fit=True)
    assert len(fitted) == len(samples) and all(b.depth > 0 for b in fitted)


def test_unique_category_counts_within_each_image(tmp_path: Path) -> None:
    samples = list(load_dataset(f"real:{write_real_file(tmp_path)}"))
    unique = unique_category(samples)
    for i, s in enumerate(samples):
        same = sum(o.category == s.object.category for o in s.scene.objects)
        assert (i in unique) == (same == 1)


def test_main_writes_rows_per_prompt_source_and_baseline(tmp_path: Path) -> None:
    data = write_real_file(tmp_path)
    out = tmp_path / "result.json"
    log = tmp_path / "runs.jsonl"
    assert (
        main(
            [
                "--model",
                "tiny",
                "--data",
                str(data),
                "--out",
                str(out),
                "--log",
                str(log),
                "--picture",
                str(tmp_path / "p.png"),
            ]
        )
        == 0
    )
    result = json.loads(out.read_text())
    for kind in ("box", "point", "caption", "box_plane", "box_estimated"):
        row = result["model_rows"][kind]
        assert row["n"] == result["n_objects"]
        assert set(row["per_source"]) == {"synthetic0", "synthetic1"}
        assert 0 <= row["box2d_iou_median"] <= 1
        # every object is in one distance bin and one category row
        for key in ("depth_by_distance", "depth_by_category"):
            assert sum(b["n"] for b in row[key].values()) == result["n_objects"]
    # no rig publishes a plane for these frames: the plane row is the plain box row
    assert result["model_rows"]["box_plane"]["DepthError"] == pytest.approx(
        result["model_rows"]["box"]["DepthError"]
    )
    assert "depth_by_distance" in result["baselines"]["prior@90"]
    assert result["model_rows"]["box"]["depth_sources"]
    assert result["baselines"]["best_prior"].startswith("prior@")
    assert len(log.read_text().splitlines()) == 1  # every look is on record
    assert cv2.imread(str(tmp_path / "p.png")) is not None
    assert np.isfinite(result["baselines"]["prior@90"]["DepthError"])


def test_kitti_frames_get_their_rigs_plane_and_others_none() -> None:
    from types import SimpleNamespace

    kitti = SimpleNamespace(scene=SimpleNamespace(image_id="kitti/000003"))
    indoor = SimpleNamespace(scene=SimpleNamespace(image_id="sunrgbd/000001"))
    assert rig_plane(kitti) == (0.0, -1.0, 0.0, 1.65)  # type: ignore[arg-type]
    assert rig_plane(indoor) is False  # type: ignore[arg-type]


def test_referring_rows_choose_among_detections(tmp_path: Path) -> None:
    """`--prompt referring` on one scene whose detector finds every object at its true box:
    the leftmost and rightmost objects are the right objects, and the box row is the ceiling."""
    from bench.real_photos import referring, referring_samples
    from model.pipeline.detector import Detection
    from model.pipeline.grounder import Grounder

    samples = list(load_dataset(f"real:{write_real_file(tmp_path, seeds=(3,))}"))
    objects = samples[0].scene.objects
    order = sorted(range(len(objects)), key=lambda j: objects[j].bbox_2d[0] + objects[j].bbox_2d[2])
    captions = [
        {"image": "scene_3.png", "index": order[0], "canonical": "the leftmost object"},
        {"image": "scene_3.png", "index": order[-1], "canonical": "the rightmost one"},
    ]

    class TrueBoxes:  # the detector: every object, at its dataset box
        def detect(self, image: np.ndarray) -> list[Detection]:
            return [
                Detection(tuple(float(v) for v in o.bbox_2d), "Box", "box", 0.9) for o in objects
            ]

        def refine(self, image: np.ndarray, found: Detection) -> Detection:
            return found

    grounder = Grounder.from_pretrained("tiny")
    grounder.detector = TrueBoxes()  # type: ignore[assignment]
    picked = referring_samples(samples, captions)
    assert [s.text for s in picked] == ["the leftmost object", "the rightmost one"]
    assert all(s.object is objects[c["index"]] for s, c in zip(picked, captions, strict=True))
    result = referring(grounder, picked)
    assert result["shares"]["right_object"]["referring"] == 1.0
    assert result["shares"]["candidate_recall"] == 1.0
    assert set(result["rows"]) == {"referring", "box", "today", "point"}
    assert [c["relation"] for c in result["captions"]] == ["leftmost", "rightmost"]


@pytest.mark.parametrize(
    "caption",
    [
        "the car",
        "the nearest pedestrian",
        "the farthest car",
        "the leftmost books",
        "the rightmost car",
        "the second car from the left",
        "the second pedestrian from the right",
        "the night stand",
    ],
)
def test_own_wording_says_each_template_otherwise_and_means_the_same(caption: str) -> None:
    """`--wording own`: other words of ours for real_dev's templates, parsed to the same
    category, relation and ordinal, the same wording for a caption on every run."""
    from bench.real_photos import own_caption
    from model.language.referring import parse_caption

    said = {own_caption(caption, f"frame_{i}.png") for i in range(12)}
    assert len(said - {caption}) >= 2
    for text in said:
        a, b = parse_caption(caption), parse_caption(text)
        assert (a.category, a.relation, a.ordinal) == (b.category, b.relation, b.ordinal), text
    assert own_caption(caption, "frame_0.png") == own_caption(caption, "frame_0.png")
