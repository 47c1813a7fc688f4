"""Heads, box decoding, Text3D and the whole network's forward/loss (model/network/heads.py,
model/network/text3d.py, model/network/llmi3d.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from model import geometry
from model.data.types import GroundingSample, ObjectAnnotation, Scene
from model.network.config import DEPTH_MODES, ROTATION_MODES, LLMI3DConfig
from model.network.heads import decode_boxes, encode_targets, head_keys
from model.network.llmi3d import LLMI3D
from model.network.text3d import format_box_text, parse_box_text
from model.training.targets import prepare_training_input

# KITTI 000007, the car of annotation id 2: bbox_cam3d = [x, y, z, l, h, w, ry] (centre moved up by
# h/2 from KITTI's bottom centre is already done in the mono3d file: it is the geometric centre).
KITTI_K = torch.tensor(
    [[721.5377, 0.0, 609.5593], [0.0, 721.5377, 172.854], [0.0, 0.0, 1.0]], dtype=torch.float64
)
KITTI_SIZE = (1242.0, 375.0)


def kitti_boxes() -> dict[str, torch.Tensor]:
    cam3d = torch.tensor(
        [[-0.6278, 0.885, 25.01, 3.2, 1.61, 1.66, -1.59], [-8.0, 1.5, 12.0, 4.0, 1.5, 1.7, 0.6]],
        dtype=torch.float64,
    )
    return {
        "center": cam3d[:, :3],
        "size": cam3d[:, 3:6],
        "rotation": geometry.yaw_to_matrix(cam3d[:, 6]),
    }


@pytest.mark.parametrize("rotation", ROTATION_MODES)
@pytest.mark.parametrize("depth_mode", DEPTH_MODES)
def test_encode_then_decode_recovers_the_box(depth_mode: str, rotation: str) -> None:
    config = LLMI3DConfig(depth_mode=depth_mode, rotation=rotation)
    boxes = kitti_boxes()
    head = encode_targets(boxes, KITTI_K, KITTI_SIZE, config)
    assert tuple(head) == head_keys(config)
    out = decode_boxes(head, KITTI_K, KITTI_SIZE, config)
    for key in ("center", "size", "rotation"):
        torch.testing.assert_close(out[key], boxes[key], atol=1e-4, rtol=0)
    uv = geometry.project_points(boxes["center"][:, None], KITTI_K)[:, 0]
    torch.testing.assert_close(out["center_2d"], uv, atol=1e-4, rtol=0)
    torch.testing.assert_close(out["depth"], boxes["center"][:, 2], atol=1e-4, rtol=0)


def test_decode_of_hand_made_head_values_gives_the_kitti_car() -> None:
    """Head values written from the formulas (not by encode_targets) decode to the KITTI car."""
    config = LLMI3DConfig()
    X, Y, Z, L, H, W, ry = -0.6278, 0.885, 25.01, 3.2, 1.61, 1.66, -1.59
    fx, cx, cy = 721.5377, 609.5593, 172.854
    width, height = KITTI_SIZE
    u, v = fx * X / Z + cx, fx * Y / Z + cy  # u = fx X / Z + cx
    d_v = Z * (config.virtual_fx / fx) * (width / config.virtual_width)
    h_px = fx * H / Z
    # Allocentric yaw: the egocentric yaw minus the ray's yaw (rotation about +y only: Y ≈ 0 here
    # is not exact, so build the allocentric matrix with geometry and check the 6D values).
    R_ego = geometry.yaw_to_matrix(torch.tensor(ry, dtype=torch.float64))
    R_allo = geometry.egocentric_to_allocentric(
        R_ego, torch.tensor([u, v], dtype=torch.float64), KITTI_K
    )
    head = {
        "uv": torch.tensor([[u / width, v / height]]),
        "depth": torch.tensor([[math.log(d_v / config.depth_prior)]]),
        "height": torch.tensor([[math.log(h_px / height / config.height_prior)]]),
        "size": torch.tensor([[math.log(L / 1.5), math.log(H / 1.5), math.log(W / 1.5)]]),
        "rotation": geometry.matrix_to_rotation_6d(R_allo)[None].float(),
    }
    out = decode_boxes(head, KITTI_K[None], KITTI_SIZE, config)
    torch.testing.assert_close(
        out["center"][0], torch.tensor([X, Y, Z], dtype=torch.float64), atol=2e-4, rtol=1e-5
    )
    torch.testing.assert_close(
        out["size"][0], torch.tensor([L, H, W], dtype=torch.float64), atol=1e-5, rtol=1e-5
    )
    torch.testing.assert_close(out["rotation"][0], R_ego, atol=1e-5, rtol=0)


def test_z1_scales_with_fx_as_the_formula_says() -> None:
    config = LLMI3DConfig(depth_mode="virtual")
    head = encode_targets(kitti_boxes(), KITTI_K, KITTI_SIZE, config)
    K2 = KITTI_K.clone()
    K2[0, 0] *= 1.5
    z_a = decode_boxes(head, KITTI_K, KITTI_SIZE, config)["depth"]
    z_b = decode_boxes(head, K2, KITTI_SIZE, config)["depth"]
    torch.testing.assert_close(z_b, 1.5 * z_a)  # Z1 = d_v · fx / fx^v · w^v / w
    z_c = decode_boxes(head, KITTI_K, (2 * KITTI_SIZE[0], KITTI_SIZE[1]), config)["depth"]
    torch.testing.assert_close(z_c, z_a / 2)  # ... and inversely with the image width


def test_fused_depth_is_the_mean_of_z1_and_z2_and_falls_back_to_z1() -> None:
    config = LLMI3DConfig()
    head = encode_targets(kitti_boxes(), KITTI_K, KITTI_SIZE, config)
    z_true = kitti_boxes()["center"][:, 2]
    head["height"] = head["height"] + math.log(2.0)  # h twice as tall: Z2 = Z / 2
    z = decode_boxes(head, KITTI_K, KITTI_SIZE, config)["depth"]
    torch.testing.assert_close(z, (z_true + z_true / 2) / 2, atol=1e-4, rtol=0)
    head["height"][0] = -1e4  # h ≈ 0 px: unusable, Z = Z1
    head["height"][1] = float("nan")
    z = decode_boxes(head, KITTI_K, KITTI_SIZE, config)["depth"]
    torch.testing.assert_close(z, z_true, atol=1e-4, rtol=0)


def test_decode_and_encode_reject_bad_inputs() -> None:
    config = LLMI3DConfig()
    head = encode_targets(kitti_boxes(), KITTI_K, KITTI_SIZE, config)
    with pytest.raises(ValueError, match="K must"):
        decode_boxes(head, KITTI_K[:2], KITTI_SIZE, config)
    with pytest.raises(ValueError, match="lack"):
        decode_boxes({"uv": head["uv"]}, KITTI_K, KITTI_SIZE, config)
    behind = kitti_boxes()
    behind["center"][0, 2] = -3.0
    with pytest.raises(ValueError, match="in front"):
        encode_targets(behind, KITTI_K, KITTI_SIZE, config)


@pytest.mark.parametrize("rotation", ROTATION_MODES)
@pytest.mark.parametrize("depth_mode", DEPTH_MODES)
def test_text3d_box_text_round_trips(depth_mode: str, rotation: str) -> None:
    config = LLMI3DConfig(depth_mode=depth_mode, rotation=rotation, box_decoding="text")
    head = {k: v[0] for k, v in encode_targets(kitti_boxes(), KITTI_K, KITTI_SIZE, config).items()}
    text = format_box_text(head, config)
    parsed = parse_box_text(text, config)
    for key in head_keys(config):
        torch.testing.assert_close(parsed[key][0], head[key], atol=5.01e-4, rtol=0)  # 3 decimals
    out = decode_boxes(parsed, KITTI_K[None], KITTI_SIZE, config)
    assert abs(float(out["depth"][0]) - 25.01) < 0.05


def test_text3d_rejects_malformed_text() -> None:
    config = LLMI3DConfig(box_decoding="text")
    head = {k: v[0] for k, v in encode_targets(kitti_boxes(), KITTI_K, KITTI_SIZE, config).items()}
    text = format_box_text(head, config)
    with pytest.raises(ValueError, match="size"):
        parse_box_text(text.replace("size=", "sz="), config)
    with pytest.raises(ValueError, match="rotation"):
        parse_box_text(text.rsplit(",", 1)[0], config)  # one rotation value short
    with pytest.raises(ValueError, match="finite"):
        format_box_text({**head, "uv": torch.tensor([float("nan"), 0.5])}, config)


# --------------------------------------------------------------------------------------------
# The network
# --------------------------------------------------------------------------------------------


def make_sample(kind: str = "caption", seed: int = 0) -> GroundingSample:
    rng = np.random.default_rng(seed)
    image = rng.integers(0, 255, (48, 80, 3), dtype=np.uint8)
    K = np.array([[60.0, 0, 40.0], [0, 60.0, 24.0], [0, 0, 1]])
    center = np.array([0.5, 0.3, 6.0])
    size = np.array([1.8, 1.2, 0.9])
    R = geometry.yaw_to_matrix(torch.tensor(0.4, dtype=torch.float64)).numpy()
    corners = geometry.box_corners(*(torch.from_numpy(a) for a in (center, size, R)))
    uv = geometry.project_points(corners, torch.from_numpy(K)).numpy()
    bbox = np.array([uv[:, 0].min(), uv[:, 1].min(), uv[:, 0].max(), uv[:, 1].max()])
    obj = ObjectAnnotation("chair", center, size, R, bbox, uv.mean(0), colour="red")
    scene = Scene(image=image, K=K, objects=[obj])
    if kind == "vqa":
        return GroundingSample(scene, 0, "vqa", "what is red?", answer="the chair")
    if kind == "box":
        return GroundingSample(scene, 0, "box", "this one", box_2d=tuple(bbox.tolist()))
    return GroundingSample(scene, 0, "caption", "the red chair")


ABLATIONS = [
    {},
    {"use_hr_branch": False},
    {"use_depth_branch": False},
    {"use_secba": False},
    {"depth_mode": "virtual"},
    {"depth_mode": "height"},
    {"depth_mode": "metric"},
    {"depth_mode": "direct_xyz"},
    {"rotation": "euler"},
    {"rotation": "6d_egocentric"},
    {"box_decoding": "text"},
    {"mlp": "gelu", "lora_rank": 0, "trainable": ("llm", "heads", "query", "projector")},
    {"dense_heads": True},
]


@pytest.mark.parametrize(
    "changes", ABLATIONS, ids=lambda c: ",".join(f"{k}={v}" for k, v in c.items()) or "paper"
)
def test_ablation_builds_trains_and_its_loss_decreases(changes: dict) -> None:
    config = LLMI3DConfig(hr_size=32, lr_size=16, **changes)  # tinier than tiny: 4 image tokens
    torch.manual_seed(0)
    model = LLMI3D(config)
    items = [
        prepare_training_input(make_sample(k), config, model.tokenizer) for k in ("caption", "vqa")
    ]
    batch = model.collate(items)
    losses = model.loss(batch)
    expected = {"total", "text"} | (
        {"depth_map"} if config.use_hr_branch and config.use_depth_branch else set()
    )
    if config.box_decoding == "query":
        expected |= set(head_keys(config))
    if config.dense_heads:
        expected |= {"dense", "select"}
    assert set(losses) == expected
    losses["total"].backward()
    grads = [p.grad for p in model.parameters() if p.requires_grad]
    assert grads and all(g is not None and torch.isfinite(g).all() for g in grads if g is not None)
    optimizer = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=5e-3)
    first = float(losses["total"].detach())
    for _ in range(6):
        optimizer.zero_grad()
        loss = model.loss(batch)["total"]
        loss.backward()
        optimizer.step()
    with torch.no_grad():
        assert float(model.loss(batch)["total"]) < 0.8 * first


def test_forward_outputs_have_documented_shapes() -> None:
    config = LLMI3DConfig()
    model = LLMI3D(config)
    batch = model.collate(
        [
            prepare_training_input(make_sample(k), config, model.tokenizer)
            for k in ("caption", "box")
        ]
    )
    out = model(batch, with_logits=True)
    B, T = batch.ids.shape
    assert out["heads"]["uv"].shape == (B, 2) and out["heads"]["rotation"].shape == (B, 6)
    assert out["depth_map"].shape == (B, 1, config.hr_grid, config.hr_grid)
    assert out["logits"].shape == (B, T, config.vocab_size)
    # The depth-map target is finite exactly inside the object's box and masked elsewhere.
    assert batch.depth_mask.any() and not batch.depth_mask.all()


def test_training_labels_supervise_answer_and_pos_only() -> None:
    config = LLMI3DConfig()
    model = LLMI3D(config)
    tok = model.tokenizer
    item = prepare_training_input(make_sample("vqa"), config, tok)
    labels, ids = item.targets.text_labels, item.token_ids
    supervised = labels != -100
    assert tok.decode(labels[supervised][:-1].tolist()) == "the chair"
    assert labels[supervised][-1] == tok.pos_id and ids[-1] == tok.query_id
    np.testing.assert_array_equal(labels[:-1][supervised[:-1]], ids[1:][supervised[:-1]])
    ground = prepare_training_input(make_sample("caption"), config, tok)
    assert (ground.targets.text_labels == -100).all()
    assert ground.token_ids[-2:].tolist() == [tok.pos_id, tok.query_id]


def test_loss_needs_targets() -> None:
    config = LLMI3DConfig()
    model = LLMI3D(config)
    item = prepare_training_input(make_sample(), config, model.tokenizer)
    bare = type(item)(**{**item.__dict__, "targets": None})
    with pytest.raises(ValueError, match="targets"):
        model.loss(model.collate([bare]))


def test_lora_only_trainable_where_config_says() -> None:
    config = LLMI3DConfig(
        lora_rank=4, trainable=("lora", "encoder_fusion", "projector", "heads", "query")
    )
    model = LLMI3D(config)
    for name, p in model.named_parameters():
        part = model.parameter_part(name)
        assert p.requires_grad == (part in config.trainable), name
    trainable = {n for n, p in model.named_parameters() if p.requires_grad}
    assert any(n.endswith("lora_A") for n in trainable)
    assert not any(n.startswith("decoder.") and "lora_" not in n for n in trainable)
    assert not any(n.startswith(("encoder.vit.", "encoder.convnext.")) for n in trainable)
    assert 0 < model.num_parameters(trainable_only=True) < model.num_parameters()
    full = LLMI3D(LLMI3DConfig())
    assert full.num_parameters(trainable_only=True) == full.num_parameters()


def _three_object_scene() -> tuple[Scene, ObjectAnnotation, ObjectAnnotation, ObjectAnnotation]:
    """A far car hidden right behind a near chair (one ray), and a lamp off to the side."""
    sample = make_sample()
    K = torch.from_numpy(sample.scene.K)

    def annotate(category, center, size, R):
        corners = geometry.box_corners(*(torch.from_numpy(a) for a in (center, size, R)))
        uv = geometry.project_points(corners, K).numpy()
        box = np.array([uv[:, 0].min(), uv[:, 1].min(), uv[:, 0].max(), uv[:, 1].max()])
        return ObjectAnnotation(category, center, size, R, box, uv.mean(0))

    R = sample.scene.objects[0].rotation
    near = annotate("chair", np.array([0.25, 0.15, 3.0]), np.array([0.9, 1.2, 0.9]), R)
    far = annotate("car", near.center * 4.0, np.array([4.0, 1.5, 1.8]), R)
    aside = annotate("lamp", np.array([-2.5, 0.0, 8.0]), np.array([0.3, 1.6, 0.3]), np.eye(3))
    return (
        Scene(image=sample.scene.image, K=sample.scene.K, objects=[far, near, aside]),
        far,
        near,
        aside,
    )


@pytest.mark.parametrize("assign", ["center", "box"])
def test_dense_targets_cover_every_object_and_the_nearest_wins_a_shared_cell(assign: str) -> None:
    config = LLMI3DConfig(hr_size=128, dense_heads=True, dense_assign=assign)  # 16 × 16 cells
    scene, far, near, aside = _three_object_scene()
    tok = LLMI3D(config).tokenizer
    by_target = {
        target: prepare_training_input(GroundingSample(scene, target, "caption", "it"), config, tok)
        for target in range(3)
    }
    t = by_target[1].targets  # the near chair
    assert t is not None and t.dense_cells is not None and t.dense_head is not None
    assert t.dense_target is not None and len(set(t.dense_cells.tolist())) == len(t.dense_cells)
    log_size = {
        o.category: np.log(o.size / np.array(config.size_prior)) for o in (far, near, aside)
    }
    owners = [
        min(log_size, key=lambda c: np.abs(log_size[c] - row).sum()) for row in t.dense_head["size"]
    ]
    # the chair's cells carry the chair's targets; the lamp owns its own cells
    assert {o for o, mine in zip(owners, t.dense_target, strict=True) if mine} == {"chair"}
    assert "lamp" in owners
    # every owned cell's (u, v) offset points back to its owner's projected centre
    g = config.hr_grid
    cell_xy = np.stack([t.dense_cells % g, t.dense_cells // g], -1) + 0.5
    uv = (cell_xy + t.dense_head["uv"]) / g
    np.testing.assert_allclose(
        uv[t.dense_target], np.broadcast_to(t.head["uv"], uv[t.dense_target].shape), atol=1e-5
    )
    n_chair = int(t.dense_target.sum())
    if assign == "center":
        assert len(t.dense_cells) == 2 and n_chair == 1  # the car's centre cell went to the chair
    else:
        assert n_chair > 1 and len(t.dense_cells) > 2  # a whole patch of cells per object
    far_item = by_target[0].targets
    assert far_item is not None and far_item.dense_target is not None
    if assign == "center":
        assert not far_item.dense_target.any()  # hidden: the car owns no cell, no select loss
    # the prompted (far) object's own head target is still its own box
    np.testing.assert_allclose(far_item.head["size"], log_size["car"], rtol=1e-5)


def test_select_loss_is_minus_log_attention_mass_on_the_prompted_objects_cells() -> None:
    config = LLMI3DConfig(dense_heads=True, dense_assign="box")
    model = LLMI3D(config)
    scene, *_ = _three_object_scene()
    item = prepare_training_input(
        GroundingSample(scene, 1, "caption", "it"), config, model.tokenizer
    )
    batch = model.collate([item])
    g2 = config.hr_grid**2
    logits = torch.randn(1, g2)
    owned = torch.from_numpy(item.targets.dense_cells[item.targets.dense_target])
    want = -torch.log(torch.softmax(logits, -1)[0, owned].sum())
    got = model._select_loss(logits, batch, torch.tensor([0]))
    torch.testing.assert_close(got, want)
