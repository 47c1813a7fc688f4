"""Grounder: preparation, batched grounding, step-wise VQA, loading (model/pipeline/grounder.py)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from model import geometry
from model.data.types import GroundingSample, ObjectAnnotation, Scene
from model.geometry.ground_plane import ground_contact_scale, lowest_corners
from model.geometry.size_priors import ALL_PRIORS
from model.loaders.checkpoint import save_checkpoint
from model.network.config import LLMI3DConfig
from model.network.heads import decode_boxes
from model.network.inputs import PreparedInput
from model.network.llmi3d import LLMI3D
from model.pipeline.grounder import Grounder
from model.pipeline.prediction import Box3DPrediction
from model.pipeline.processor import GroundingInput, letterbox
from model.training.targets import prepare_training_input
from tests.shared_data import shared_data_dir

KITTI = shared_data_dir() / "kitti_000007"


@pytest.fixture(scope="module")
def grounder() -> Grounder:
    return Grounder.from_pretrained("tiny")


def image(h: int, w: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 255, (h, w, 3), dtype=np.uint8)


def intrinsics(w: int, h: int, f: float) -> np.ndarray:
    return np.array([[f, 0, w / 2 + 3], [0, f * 1.02, h / 2 - 2], [0, 0, 1.0]])


def mixed_inputs() -> list[GroundingInput]:
    return [
        GroundingInput(image(375, 1242, 0), intrinsics(1242, 375, 721.5), "the car"),
        GroundingInput(
            image(480, 640, 1),
            intrinsics(640, 480, 500.0),
            "a much longer caption about a chair",
            box_2d=(100.0, 120.0, 300.0, 400.0),
        ),
        GroundingInput(
            image(300, 200, 2), intrinsics(200, 300, 180.0), "that", point_2d=(50.0, 60.0)
        ),
        GroundingInput(
            image(64, 64, 3), intrinsics(64, 64, 55.0), "the lamp", history=(("hi", "hello"),)
        ),
    ]


def as_array(p: Box3DPrediction) -> np.ndarray:
    return np.array([*p.center_2d, p.depth, *p.center, *p.size, *np.ravel(p.rotation)])


@pytest.fixture(scope="module")
def dense_grounder() -> Grounder:
    torch.manual_seed(0)
    return Grounder(LLMI3D(LLMI3DConfig.from_name("tiny", dense_heads=True)))


@pytest.mark.parametrize("which", ["grounder", "dense_grounder"])
def test_ground_batch_equals_single_calls(which: str, request: pytest.FixtureRequest) -> None:
    grounder: Grounder = request.getfixturevalue(which)
    prepared = [grounder.prepare(x) for x in mixed_inputs()]
    assert len({len(p.token_ids) for p in prepared}) == len(prepared)  # really different lengths
    batched = grounder.ground(prepared)
    singles = [grounder.ground([p])[0] for p in prepared]
    for b, s in zip(batched, singles, strict=True):
        assert b.label == s.label
        np.testing.assert_allclose(as_array(b), as_array(s), atol=1e-5, rtol=1e-5)
    # ... and the inputs are told apart (the equality above is not of constant outputs).
    assert np.ptp([p.depth for p in batched]) > 1e-3


def test_ground_rejects_vqa_items(grounder: Grounder) -> None:
    item = grounder.prepare(
        GroundingInput(image(32, 32, 0), intrinsics(32, 32, 30.0), "what?", task="vqa")
    )
    with pytest.raises(ValueError, match="ground"):
        grounder.ground([item])
    assert grounder.ground([]) == []


def test_prediction_is_in_original_image_pixels(grounder: Grounder) -> None:
    x = mixed_inputs()[1]
    p = grounder.ground([grounder.prepare(x)])[0]
    uv = geometry.project_points(
        torch.tensor([p.center], dtype=torch.float64), torch.from_numpy(x.K)
    )[0]
    np.testing.assert_allclose(uv.numpy(), p.center_2d, atol=1e-6)
    R = np.array(p.rotation)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-6)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-6)
    assert p.depth > 0 and all(s > 0 for s in p.size)


def test_prepare_letterboxes_and_maps_intrinsics(grounder: Grounder) -> None:
    x = mixed_inputs()[0]
    item = grounder.prepare(x)
    c = grounder.config
    assert item.hr_image.shape == (c.hr_size, c.hr_size, 3) and item.lr_image.shape == (
        c.lr_size,
        c.lr_size,
        3,
    )
    # A 3D point projects to canvas pixels = letterbox(image pixels).
    point = torch.tensor([[1.0, 0.5, 10.0]], dtype=torch.float64)
    uv_image = geometry.project_points(point, torch.from_numpy(x.K))[0].numpy()
    uv_canvas = geometry.project_points(point, torch.from_numpy(item.K))[0].numpy()
    np.testing.assert_allclose(item.to_image_pixels(uv_canvas), uv_image, atol=1e-9)
    _, _, pad_x, pad_y = item.letterbox
    assert pad_x == 0 and pad_y > 0  # wide image: padded top and bottom
    assert item.hr_image[: int(pad_y)].max() == 0


def test_letterbox_keeps_aspect_ratio() -> None:
    canvas, (sx, sy, pad_x, pad_y) = letterbox(np.full((100, 50, 3), 200, np.uint8), 64)
    assert (
        canvas.shape == (64, 64, 3)
        and (sx, sy) == (32 / 50, 64 / 100)
        and (pad_x, pad_y) == (16, 0)
    )
    assert canvas[:, :16].max() == 0 and canvas[:, 16:48].min() == 200


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"text": "x" * 2001}, "2001 UTF-8 bytes"),
        ({"text": "é" * 1001}, "2002 UTF-8 bytes"),
        ({"text": "", "box_2d": None}, "empty"),
        ({"box_2d": (300.0, 120.0, 100.0, 400.0)}, "x2 > x1"),
        ({"box_2d": (100.0, 120.0, 900.0, 400.0)}, "outside"),
        ({"box_2d": (100.0, float("nan"), 300.0, 400.0)}, "finite"),
        ({"point_2d": (-5.0, 10.0)}, "outside"),
        ({"K": np.array([[0.0, 0, 1], [0, 1, 1], [0, 0, 1]])}, "focal"),
        ({"K": np.eye(2)}, "3, 3"),
        ({"image": np.zeros((10, 10), np.uint8)}, "H, W, 3"),
        ({"image": np.zeros((10, 10, 3), np.float32)}, "uint8"),
        ({"task": "segment"}, "task"),
        ({"history": (("q", "a" * 3000),)}, "context"),
        ({"ground_plane": (0.0, 0.0, 0.0, 1.0)}, "non-zero normal"),
        ({"ground_plane": (0.0, 1.0, 1.65)}, r"\(a, b, c, d\)"),
        ({"ground_plane": (0.0, 1.0, 0.0, float("inf"))}, "finite"),
    ],
)
def test_prepare_rejects_bad_input(grounder: Grounder, changes: dict, message: str) -> None:
    base = mixed_inputs()[1]
    bad = GroundingInput(**{**base.__dict__, **changes})
    with pytest.raises(ValueError, match=message):
        grounder.prepare(bad)


def test_a_ground_plane_slides_every_box_along_its_ray(vqa_grounder) -> None:
    grounder, _ = vqa_grounder
    sample = vqa_sample(*VQA[0])
    for task in ("ground", "vqa"):
        base = GroundingInput(sample.scene.image, sample.scene.K, sample.text, task=task)

        def run(item: GroundingInput, task: str = task) -> Box3DPrediction:
            prepared = grounder.prepare(item)
            box = (
                grounder.ground([prepared])[0] if task == "ground" else grounder.answer(prepared)[1]
            )
            assert box is not None
            return box

        plain = run(base)
        c, s, R = (
            torch.tensor(v, dtype=torch.float64) for v in (plain.center, plain.size, plain.rotation)
        )
        down = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)
        lowest = float(lowest_corners(c, s, R, down) @ down)
        plane = (0.0, -1.0, 0.0, 1.3 * lowest)  # the ground 30 % lower than the box's bottom
        moved = run(GroundingInput(**{**base.__dict__, "ground_plane": plane}))
        scale = float(ground_contact_scale(c, s, R, torch.tensor(plane, dtype=torch.float64)))
        assert 1.05 < scale < 1.3  # towards the contact, held back by the model's own depth
        np.testing.assert_allclose(moved.center, np.array(plain.center) * scale)
        np.testing.assert_allclose(moved.size, np.array(plain.size) * scale)
        assert moved.center_2d == pytest.approx(plain.center_2d)
        assert moved.rotation == plain.rotation


def test_prepare_accepts_the_longest_allowed_text(grounder: Grounder) -> None:
    item = grounder.prepare(GroundingInput(**{**mixed_inputs()[1].__dict__, "text": "x" * 2000}))
    assert len(item.token_ids) > 2000


def test_from_pretrained_is_deterministic_and_rejects_unknown_names() -> None:
    a, b = Grounder.from_pretrained("tiny"), Grounder.from_pretrained("tiny")
    assert a.name == "llmi3d-tiny" and not a.model.training
    for (k, va), vb in zip(
        a.model.state_dict().items(), b.model.state_dict().values(), strict=True
    ):
        assert torch.equal(va, vb), k
    with pytest.raises(ValueError, match="tiny"):
        Grounder.from_pretrained("no-such-model")
    with pytest.raises(FileNotFoundError, match="llmi3d-7b"):
        Grounder.from_pretrained("llmi3d-7b")  # paper scale: no weights shipped


def test_checkpoint_round_trip_gives_the_same_boxes(tmp_path: Path, grounder: Grounder) -> None:
    config = LLMI3DConfig(name="tiny-ckpt")
    torch.manual_seed(1)
    model = LLMI3D(config)
    card = {
        "config": config.to_dict(),
        "config_name": config.name,
        "tokenizer": model.tokenizer.to_dict(),
        "training": {},
        "metrics": {},
    }
    path, _ = save_checkpoint(tmp_path / "m", model, card)
    loaded = Grounder.from_pretrained(str(path))
    fresh = Grounder(model.eval())
    item = loaded.prepare(mixed_inputs()[1])
    np.testing.assert_allclose(
        as_array(loaded.ground([item])[0]), as_array(fresh.ground([item])[0]), atol=1e-6
    )
    assert loaded.name == "llmi3d-tiny-ckpt"
    (tmp_path / "m.json").write_text(json.dumps({"config": {}}))
    with pytest.raises(ValueError):
        Grounder.from_pretrained(str(path))


# --------------------------------------------------------------------------------------------
# VQA generation
# --------------------------------------------------------------------------------------------


def vqa_sample(seed: int, question: str, answer: str) -> GroundingSample:
    img = image(48, 64, seed)
    K = intrinsics(64, 48, 50.0)
    center, size = np.array([0.3 * seed - 0.3, 0.2, 5.0 + seed]), np.array([1.0, 1.0, 1.0])
    R = np.eye(3)
    corners = geometry.box_corners(*(torch.from_numpy(a) for a in (center, size, R)))
    uv = geometry.project_points(corners, torch.from_numpy(K)).numpy()
    bbox = np.array([uv[:, 0].min(), uv[:, 1].min(), uv[:, 0].max(), uv[:, 1].max()])
    obj = ObjectAnnotation("box", center, size, R, bbox, uv.mean(0))
    return GroundingSample(Scene(img, K, [obj]), 0, "vqa", question, answer=answer)


VQA = [(0, "which one?", "ab"), (1, "and this?", "xyz"), (2, "the last one, please?", "q")]


@pytest.fixture(scope="module")
def vqa_grounder() -> tuple[Grounder, list[PreparedInput]]:
    """A tiny model overfit on three VQA samples, so that it answers and then emits <pos>."""
    config = LLMI3DConfig(hr_size=32, lr_size=16, max_new_tokens=8)  # 4 image tokens: fast
    torch.manual_seed(0)
    model = LLMI3D(config)
    model.set_trainable(("llm", "projector", "query"))  # no encoder backward: faster
    trainer = Grounder(model)
    batch = model.collate(
        [prepare_training_input(vqa_sample(*v), trainer.config, trainer.tokenizer) for v in VQA]
    )
    optimizer = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-2)
    supervised = batch.text_labels != -100
    for _ in range(150):
        optimizer.zero_grad()
        loss = model.loss(batch)["text"]
        loss.backward()
        optimizer.step()
        if loss.item() < 0.3:  # stop once greedy decoding reproduces every answer and <pos>
            with torch.no_grad():
                logits = model(batch, with_logits=True)["logits"]
            if torch.equal(logits.argmax(-1)[supervised], batch.text_labels[supervised]):
                break
    model.eval()
    grounder = Grounder(model)
    items = [
        grounder.prepare(GroundingInput(s.scene.image, s.scene.K, s.text, task="vqa"))
        for s in (vqa_sample(*v) for v in VQA)
    ]
    return grounder, items


def test_answer_generates_text_then_the_box(vqa_grounder) -> None:
    grounder, items = vqa_grounder
    for (_, _, expected), item in zip(VQA, items, strict=True):
        answer, detection = grounder.answer(item)
        assert answer == expected
        assert detection is not None and detection.label == expected and detection.depth > 0


def test_generations_joining_at_different_steps_equal_each_alone(vqa_grounder) -> None:
    grounder, items = vqa_grounder
    alone = [grounder.answer(item) for item in items]
    live, gens, texts = [], {}, {i: [] for i in range(3)}
    finished: dict[int, tuple[str, Box3DPrediction | None]] = {}
    for step in range(20):
        if step in (0, 1, 3):  # sessions join at steps 0, 1 and 3
            i = (0, 1, 3).index(step)
            (g,) = grounder.start([items[i]])
            gens[id(g)] = i
            live.append(g)
        if not live:
            break
        for g, event in zip(live, grounder.step(live), strict=True):
            i = gens[id(g)]
            texts[i].append(event.text_delta)
            if event.done:
                finished[i] = (event.answer, event.detection)
        live = [g for g in live if not g.done]
    assert sorted(finished) == [0, 1, 2]
    for i, (answer, detection) in enumerate(alone):
        assert finished[i][0] == answer == "".join(texts[i])
        assert detection is not None
        np.testing.assert_allclose(as_array(finished[i][1]), as_array(detection), atol=1e-5)


def test_batched_start_equals_single_start(vqa_grounder) -> None:
    grounder, items = vqa_grounder
    together = grounder.start(items)
    for g, item in zip(together, items, strict=True):
        (alone,) = grounder.start([item])
        assert g.pending == alone.pending and g.length == alone.length == len(item.token_ids)
        torch.testing.assert_close(g.cache.k[0], alone.cache.k[0], atol=1e-5, rtol=1e-5)


def test_step_rejects_finished_generations_and_start_rejects_ground_items(vqa_grounder) -> None:
    grounder, items = vqa_grounder
    (g,) = grounder.start([items[0]])
    while not g.done:
        grounder.step([g])
    with pytest.raises(ValueError, match="finished"):
        grounder.step([g])
    ground_item = grounder.prepare(GroundingInput(image(32, 32, 0), intrinsics(32, 32, 30.0), "x"))
    with pytest.raises(ValueError, match="vqa"):
        grounder.start([ground_item])


def test_max_new_tokens_ends_without_detection() -> None:
    torch.manual_seed(0)
    grounder = Grounder(LLMI3D(LLMI3DConfig(max_new_tokens=5)).eval())
    item = grounder.prepare(
        GroundingInput(image(32, 32, 0), intrinsics(32, 32, 30.0), "what?", task="vqa")
    )
    (g,) = grounder.start([item])
    events = []
    while not g.done:
        events += grounder.step([g])
    assert len(g.tokens) <= 5 and g.answer == "".join(e.text_delta for e in events)
    assert events[-1].done and events[-1].answer == g.answer
    assert all(not e.done for e in events[:-1])
    if g.detection is None:  # the budget ran out before <pos> (most likely with random weights)
        assert len(g.tokens) == 5


# --------------------------------------------------------------------------------------------
# Training inputs on real data
# --------------------------------------------------------------------------------------------


def kitti_scene() -> Scene:
    import cv2

    data = json.loads((KITTI / "annotations_mono3d.json").read_text())
    info = data["images"][0]
    K = np.array(info["cam_intrinsic"], dtype=np.float64)[:3, :3]
    img = cv2.cvtColor(cv2.imread(str(KITTI / "000007.png")), cv2.COLOR_BGR2RGB)
    objects = []
    for a in data["annotations"]:
        x, y, z, length, h, w, ry = a["bbox_cam3d"]
        R = geometry.yaw_to_matrix(torch.tensor(ry, dtype=torch.float64)).numpy()
        bx, by, bw, bh = a["bbox"]
        objects.append(
            ObjectAnnotation(
                a["category_name"],
                np.array([x, y, z]),
                np.array([length, h, w]),
                R,
                np.array([bx, by, bx + bw, by + bh]),
                np.array(a["center2d"][:2]),
            )
        )
    return Scene(img, K, objects, image_id="000007")


def test_training_targets_on_kitti_decode_back_to_the_annotation() -> None:
    grounder = Grounder.from_pretrained("tiny")
    scene = kitti_scene()
    for target, obj in enumerate(scene.objects):
        item = prepare_training_input(
            GroundingSample(scene, target, "caption", f"the {obj.category}"),
            grounder.config,
            grounder.tokenizer,
        )
        head = {k: torch.from_numpy(v)[None] for k, v in item.targets.head.items()}
        side = float(grounder.config.hr_size)
        box = decode_boxes(head, torch.from_numpy(item.K)[None], (side, side), grounder.config)
        np.testing.assert_allclose(box["center"][0].numpy(), obj.center, atol=1e-6)
        np.testing.assert_allclose(box["size"][0].numpy(), obj.size, atol=1e-6)
        uv = item.to_image_pixels(box["center_2d"][0].numpy())
        K = torch.from_numpy(scene.K)
        expected_uv = geometry.project_points(torch.from_numpy(obj.center)[None], K)[0].numpy()
        np.testing.assert_allclose(uv, expected_uv, atol=1e-6)
        # The depth target is finite (log virtual depth) inside boxes only, nearest object first.
        depth = item.targets.depth_map
        assert np.isfinite(depth).any() and np.isnan(depth).any()


def test_prepare_training_rejects_bad_samples() -> None:
    grounder = Grounder.from_pretrained("tiny")
    scene = kitti_scene()
    with pytest.raises(ValueError, match="target"):
        prepare_training_input(
            GroundingSample(scene, 9, "caption", "x"), grounder.config, grounder.tokenizer
        )
    with pytest.raises(ValueError, match="answer"):
        prepare_training_input(
            GroundingSample(scene, 0, "vqa", "which?"), grounder.config, grounder.tokenizer
        )


def test_text3d_ground_generates_and_falls_back_to_the_prior_box() -> None:
    """Text3D: ground() runs the generation loop; random weights write no parsable box."""
    torch.manual_seed(0)
    config = LLMI3DConfig(box_decoding="text", max_new_tokens=6)
    grounder = Grounder(LLMI3D(config).eval())
    items = [grounder.prepare(x) for x in mixed_inputs()[:2]]
    assert all(item.token_ids[-1] == grounder.tokenizer.pos_id for item in items)
    predictions = grounder.ground(items)
    assert [p.label for p in predictions] == [x.text for x in mixed_inputs()[:2]]
    for item, p in zip(items, predictions, strict=True):
        # The prior box: centred in the canvas, at the prior virtual depth, prior size.
        cx = item.to_image_pixels(np.array([config.hr_size / 2, config.hr_size / 2]))
        np.testing.assert_allclose(p.center_2d, cx, atol=1e-6)
        np.testing.assert_allclose(p.size, config.size_prior, atol=1e-9)


def test_a_card_from_before_the_readout_loads_the_paper_heads(tmp_path) -> None:
    """Cards without `query_readout` were written by the plain-MLP-heads network."""
    config = LLMI3DConfig.from_dict(
        {**LLMI3DConfig.from_name("tiny").to_dict(), "query_readout": False}
    )
    model = LLMI3D(config)
    old_config = config.to_dict()
    del old_config["query_readout"], old_config["readout_dim"]
    card = {
        "config": old_config,
        "config_name": "tiny",
        "tokenizer": model.tokenizer.to_dict(),
        "training": {},
        "metrics": {},
    }
    path, card_path = save_checkpoint(tmp_path / "old", model, card)
    written = json.loads(card_path.read_text())
    del written["card_version"]  # as version-1 cards were written
    card_path.write_text(json.dumps(written))
    loaded = Grounder.from_pretrained(str(path))
    assert loaded.config.query_readout is False and loaded.model.heads.readout is None
    item = loaded.prepare(mixed_inputs()[0])
    np.testing.assert_allclose(
        as_array(loaded.ground([item])[0]),
        as_array(Grounder(model.eval()).ground([item])[0]),
        atol=1e-6,
    )


# ------------------------------------------------------------------ the prompt's geometry


def projected_box_iou(p: Box3DPrediction, K: np.ndarray, box: tuple, wh: tuple) -> float:
    from model.geometry.box_fit import box_iou_2d

    t = [torch.tensor(np.asarray(a, dtype=np.float64)) for a in (p.center, p.size, p.rotation)]
    extent = geometry.bbox_2d_from_box(*t, torch.from_numpy(K), *wh)
    return float(box_iou_2d(extent, torch.tensor(box, dtype=torch.float64)))


@pytest.mark.parametrize(
    "box", [(100.0, 120.0, 300.0, 400.0), (0.0, 30.0, 90.0, 200.0), (600.0, 5.0, 640.0, 25.0)]
)
def test_a_box_prompt_comes_back_on_the_prompt_box(grounder: Grounder, box: tuple) -> None:
    """Whatever the heads say (tiny: random weights), the box fit puts the projection on the
    prompt box, at image borders and for slivers too."""
    K = intrinsics(640, 480, 500.0)
    item = GroundingInput(image(480, 640, 1), K, "the red chair", box_2d=box)
    (pred,) = grounder.ground([grounder.prepare(item)])
    assert projected_box_iou(pred, K, box, (640, 480)) > 0.6
    assert "box_fit" in pred.depth_sources
    assert pred.depth > 0


def test_a_box_of_a_category_the_heads_never_learnt_uses_the_size_table(
    grounder: Grounder,
) -> None:
    """Vans are not in the synthetic world the heads learnt: wherever their box lands, the
    size is the table's van and the heads' box is not used."""
    K = intrinsics(1242, 375, 721.5)
    box = (600.0, 170.0, 700.0, 250.0)
    for seed in range(6):
        item = GroundingInput(image(375, 1242, seed), K, "the van", box_2d=box)
        (pred,) = grounder.ground([grounder.prepare(item)])
        assert "model" not in pred.depth_sources
        np.testing.assert_allclose(pred.size, ALL_PRIORS["van"])


@pytest.mark.parametrize(("caption", "trusted"), [("the car", True), ("the van", False)])
def test_the_heads_box_is_trusted_only_for_categories_they_learnt(
    grounder: Grounder, caption: str, trusted: bool
) -> None:
    """A heads' box whose projection is the prompt box is used (size, yaw, depth) for a car,
    which the synthetic world has, and never for a van, which it has not."""
    K = intrinsics(1242, 375, 721.5)
    R = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
    heads = Box3DPrediction("x", (0.0, 0.0), 12.0, (1.0, 1.2, 12.0), (4.2, 1.5, 1.8), R)
    t = [torch.tensor(np.asarray(a, dtype=np.float64)) for a in (heads.center, heads.size, R)]
    box = tuple(float(v) for v in geometry.bbox_2d_from_box(*t, torch.from_numpy(K), 1242, 375))
    item = grounder.prepare(GroundingInput(image(375, 1242, 0), K, caption, box_2d=box))
    (pred,) = grounder.use_prompt_geometry([item], [heads])
    assert ("model" in pred.depth_sources) is trusted
    expected = (4.2, 1.5, 1.8) if trusted else ALL_PRIORS["van"]
    if trusted or grounder.region is None:
        np.testing.assert_allclose(pred.size, expected, atol=1e-9)


def test_a_heads_size_outside_the_categorys_spread_is_not_trusted(grounder: Grounder) -> None:
    """A far nuScenes car the heads read as a 1.56 × 0.66 × 0.87 m one (issue 24): its
    projection is the prompt box, the category is learnt, yet the size is no car's, so neither
    it nor the depth it implies is used; the same box at a car's size is."""
    K = intrinsics(1600, 900, 1266.0)
    R = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
    for size, trusted in (((1.56, 0.66, 0.87), False), ((4.73, 1.96, 1.91), True)):
        center = (2.0, 0.8, 16.2 if not trusted else 37.6)
        heads = Box3DPrediction("x", (0.0, 0.0), center[2], center, size, R)
        t = [torch.tensor(np.asarray(a, dtype=np.float64)) for a in (center, size, R)]
        extent = geometry.bbox_2d_from_box(*t, torch.from_numpy(K), 1600, 900)
        box = tuple(float(v) for v in extent)
        item = grounder.prepare(GroundingInput(image(900, 1600, 0), K, "the car", box_2d=box))
        (pred,) = grounder.use_prompt_geometry([item], [heads])
        assert ("model" in pred.depth_sources) is trusted
        if not trusted and grounder.region is None:
            np.testing.assert_allclose(pred.size, ALL_PRIORS["car"])
            assert pred.depth > 16.2 * 1.5  # the car's height puts it much further


def test_a_caption_of_an_unseen_category_gets_the_table_size(grounder: Grounder) -> None:
    item = GroundingInput(image(375, 1242, 0), intrinsics(1242, 375, 721.5), "the pedestrian")
    (pred,) = grounder.ground([grounder.prepare(item)])
    np.testing.assert_allclose(pred.size, ALL_PRIORS["pedestrian"])
    seen = grounder.prepare(
        GroundingInput(image(375, 1242, 0), intrinsics(1242, 375, 721.5), "the chair")
    )
    R = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
    for size, kept in (((0.6, 0.9, 0.5), True), ((0.6, 3.5, 0.5), False)):
        heads = Box3DPrediction("x", (0.0, 0.0), 5.0, (0.0, 0.0, 5.0), size, R)
        (pred,) = grounder.use_prompt_geometry([seen], [heads])
        # a trained category: the heads' size where it is a plausible chair's, else the table's
        np.testing.assert_allclose(pred.size, size if kept else ALL_PRIORS["chair"])


def test_a_box_prompt_reaches_the_read_out_on_the_canvas(grounder: Grounder) -> None:
    """collate carries a user's box prompt to the heads in canvas coordinates (NaN for a
    caption), and `query_region` changes the box prompt's read-out but not the caption's."""
    import dataclasses

    K = intrinsics(640, 480, 500.0)
    boxed = grounder.prepare(
        GroundingInput(image(480, 640, 1), K, "the chair", box_2d=(0, 0, 320, 240))
    )
    caption = grounder.prepare(GroundingInput(image(480, 640, 1), K, "the chair"))
    detected = dataclasses.replace(boxed, detected=True)
    batch = grounder.model.collate([boxed, caption, detected])
    sx, sy, px, py = boxed.letterbox
    side = grounder.config.hr_size
    expected = torch.tensor([px, py, 320 * sx + px, 240 * sy + py]) / side
    torch.testing.assert_close(batch.prompt_box[0].float(), expected.float())
    assert torch.isnan(batch.prompt_box[1:]).all()
    assert grounder.config.query_readout  # tiny reads the map with the 3D Query
    before = grounder.model(batch)["heads"]
    grounder.reconfigure(query_region=True)
    try:
        after = grounder.model(batch)["heads"]
    finally:
        grounder.reconfigure(query_region=False)
    assert any(not torch.allclose(before[k][0], after[k][0]) for k in before)
    assert all(torch.allclose(before[k][1:], after[k][1:]) for k in before)


def test_a_box_prompt_takes_the_prior_of_the_category_its_caption_names() -> None:
    """The size prior a box prompt is read with is the caption's category as captions are read:
    "the bike rider" is a cyclist (not a bicycle), "the footstool" an ottoman."""
    grounder = Grounder.from_pretrained("tiny")
    K = intrinsics(64, 48, 50.0)
    for text, category in (("the bike rider", "cyclist"), ("the footstool", "ottoman")):
        item = grounder.prepare(GroundingInput(image(48, 64, 0), K, text, box_2d=(10, 10, 30, 40)))
        assert item.size_prior == ALL_PRIORS[category], text
