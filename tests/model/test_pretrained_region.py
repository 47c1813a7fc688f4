"""The pretrained region reader (model/network/efficientnet.py, model/pipeline/region_reader.py),
the size table
(model/geometry/size_priors.py) and the real-photo loader (model/data/real.py)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from model.data.real import load_real, scene_source
from model.geometry.size_priors import ALL_PRIORS, canonical_category, size_prior
from model.network.efficientnet import SameConv2d, load_pretrained, weights_path
from model.pipeline.region_reader import (
    BINS,
    CROP,
    RegionHead,
    RegionModel,
    box_numbers,
    crop_region,
    decode_yaw,
)
from model.training.region import yaw_targets
from tests.shared_data import shared_data_dir

# ImageNet classes of road vehicles and their parts (beach wagon, cab, convertible, grille,
# jeep, limousine, minivan, moving van, pickup, police van, racer, sports car, car wheel, ...).
VEHICLES = {407, 436, 468, 479, 511, 555, 569, 581, 609, 627, 654, 656, 661, 675, 705, 717}
VEHICLES |= {734, 751, 757, 817, 864, 867}


@pytest.fixture(scope="module")
def lite0():
    return load_pretrained()


def test_same_padding_gives_ceil_of_input_over_stride() -> None:
    conv = SameConv2d(1, 1, 5, stride=2, bias=False)
    for side in (7, 8, 33):
        assert conv(torch.zeros(1, 1, side, side)).shape[-1] == math.ceil(side / 2)


def real_dev_path() -> Path:
    path = shared_data_dir() / "real_dev" / "annotations.json"
    if not path.is_file():
        pytest.skip(f"real_dev data not found at {path}")
    return path


def test_pretrained_lite0_recognises_a_real_car(lite0) -> None:
    """The wiring check: ImageNet's classifier on the packaged weights calls a real car (the
    113 px car of real_dev's kitti_000003) a vehicle; a wrong padding, norm or order gives noise."""
    scene = load_real(real_dev_path())[0]
    crop = crop_region(scene.image, scene.objects[0].bbox_2d, side=224)
    with torch.inference_mode():
        logits = lite0.classify(torch.from_numpy(crop).permute(2, 0, 1)[None].float() / 255)
    top5 = set(logits[0].topk(5).indices.tolist())
    assert top5 & VEHICLES, top5


def test_lite0_features_have_the_documented_strides(lite0) -> None:
    mid, head = lite0.forward_features(torch.rand(2, 3, CROP, CROP))
    assert mid.shape == (2, 112, CROP // 16, CROP // 16)
    assert head.shape == (2, 1280, CROP // 32, CROP // 32)
    assert not any(p.requires_grad for p in lite0.parameters())


def test_weights_with_another_sha256_are_refused(tmp_path: Path) -> None:
    forged = tmp_path / "lite0.pth"
    data = bytearray(weights_path().read_bytes())
    data[len(data) // 2] ^= 0xFF  # one byte of one tensor changed
    forged.write_bytes(bytes(data))
    with pytest.raises(ValueError, match="SHA-256"):
        load_pretrained(forged)


def test_size_table_names_categories_and_synonyms() -> None:
    assert canonical_category("the white car on the left") == "car"
    assert canonical_category("a person crossing") == "pedestrian"
    assert canonical_category("the traffic cones") == "traffic cone"  # longest name, plural
    assert canonical_category("night_stand") == "night stand"
    assert canonical_category("the cupboard") is None  # whole words only ("cup" is not in it)
    assert size_prior("the thing over there") is None
    length, height, width = size_prior("the car")  # type: ignore[misc]
    assert length > width and 1.3 < height < 1.8
    assert all(min(s) > 0 for s in ALL_PRIORS.values())


def test_crop_puts_the_box_in_the_middle() -> None:
    image = np.zeros((200, 300, 3), dtype=np.uint8)
    image[50:100, 100:200] = 255  # the box x 100..200, y 50..100
    crop = crop_region(image, (100, 50, 200, 100), side=120)
    # side = 1.2 × 100 px: the box spans 100 of 120 crop px across, 50 down, centred
    rows, cols = np.nonzero(crop[..., 0] > 127)
    assert cols.min() == pytest.approx(10, abs=1) and cols.max() == pytest.approx(109, abs=1)
    assert rows.min() == pytest.approx(35, abs=1) and rows.max() == pytest.approx(84, abs=1)


def test_box_numbers_do_not_move_with_the_image_scale() -> None:
    K = np.array([[700.0, 0, 600], [0, 700, 180], [0, 0, 1]])
    box = (500.0, 150.0, 640.0, 260.0)
    half = np.diag([0.5, 0.5, 1.0]) @ K
    a = box_numbers(box, K, (3.9, 1.5, 1.6))
    b = box_numbers(tuple(v / 2 for v in box), half, (3.9, 1.5, 1.6))
    np.testing.assert_allclose(a, b, atol=1e-6)
    assert box_numbers(box, K, None)[-1] == 0.0 and a[-1] == 1.0


def test_yaw_bins_round_trip_modulo_pi() -> None:
    alpha = torch.tensor([0.01, 0.7, 1.6, 3.1])
    logits = yaw_targets(alpha).log().clamp(min=-50)
    decoded = decode_yaw(logits)
    d = torch.remainder(decoded - alpha.double(), math.pi)
    assert torch.minimum(d, math.pi - d).max() < 0.02
    assert yaw_targets(alpha).shape == (4, BINS)


def test_region_model_estimates_every_item(lite0) -> None:
    model = RegionModel(lite0)
    crops = [np.full((CROP, CROP, 3), v, np.uint8) for v in (0, 128)]
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    numbers = [box_numbers((10, 10, 60, 40), K, p) for p in ((3.9, 1.5, 1.6), None)]
    est = model.estimate(crops, numbers, [(3.9, 1.5, 1.6), None])
    assert est.alpha.shape == (2,) and np.all((est.alpha >= 0) & (est.alpha < math.pi))
    # an untrained head leaves the prior: the table's size, and 1 m for no category
    np.testing.assert_allclose(est.size[0], (3.9, 1.5, 1.6))
    np.testing.assert_allclose(est.size[1], (1.0, 1.0, 1.0))
    assert est.prior_known.tolist() == [True, False]
    assert isinstance(model.head, RegionHead)


def test_real_dev_loads_in_the_project_conventions() -> None:
    scenes = load_real(real_dev_path())
    assert {scene_source(s) for s in scenes} >= {"kitti", "sunrgbd"}
    assert sum(len(s.objects) for s in scenes) == 74
    obj = scenes[0].objects[0]
    assert obj.category == "car" and obj.size[0] > obj.size[2]  # (L, H, W): length first
    x1, y1, x2, y2 = obj.bbox_2d  # the projected centre lies in the dataset's 2D box
    assert x1 <= obj.center_2d[0] <= x2 and y1 <= obj.center_2d[1] <= y2


def test_real_loader_refuses_other_formats(tmp_path: Path) -> None:
    bad = tmp_path / "a.json"
    bad.write_text('{"images": [{"file": "x.png"}]}')
    with pytest.raises(ValueError, match="real_dev format"):
        load_real(bad)


def test_a_region_checkpoint_stores_only_the_head_and_names_its_backbone(tmp_path, lite0) -> None:
    from model.loaders.checkpoint import read_model_card, save_checkpoint
    from model.pipeline.region_reader import load_region, region_card, region_checkpoint_card

    head = RegionHead()
    card = region_checkpoint_card({}, {})
    save_checkpoint(tmp_path / "region", head, card)
    stored = read_model_card(tmp_path / "region")
    assert stored["num_parameters"] == sum(p.numel() for p in head.parameters())  # no backbone
    assert stored["region"]["pretrained"]["sha256"] == card["region"]["pretrained"]["sha256"]
    model = load_region(tmp_path / "region.safetensors")
    assert not model.training and not any(p.requires_grad for p in model.parameters())
    assert not model.size_residual  # no held-out evidence that the size head helps
    card["metrics"] = {"val_log_size_l1": 0.08, "val_log_size_l1_prior_only": 0.10}
    save_checkpoint(tmp_path / "useful", head, card)
    assert load_region(tmp_path / "useful.safetensors").size_residual
    card["region"] = {**region_card(), "pretrained": {"name": "other", "sha256": "0" * 64}}
    save_checkpoint(tmp_path / "other", head, card)
    with pytest.raises(ValueError, match="built on"):
        load_region(tmp_path / "other.safetensors")


# ------------------------------------------------------------------ training that transfers


def test_the_texture_photos_load_from_the_installed_wheel() -> None:
    from model.data.photos import PHOTO_FILES, load_photos, photo_patch

    photos = load_photos()
    assert len(photos) == len(PHOTO_FILES)  # `make setup` installs the train extra
    patch = photo_patch(photos, np.random.default_rng(0), 40, 90)
    assert patch.shape == (40, 90, 3) and patch.dtype == np.uint8 and patch.std() > 5


def test_photo_augmentation_keeps_the_image_edge_black_and_changes_the_object() -> None:
    from model.data.photos import load_photos
    from model.training.region import _photo_augment

    crop = np.full((CROP, CROP, 3), 120, np.uint8)
    crop[:, :20] = 0  # outside the image
    ids = np.zeros((CROP, CROP), np.uint8)
    ids[40:90, 40:90] = 1
    changed = np.zeros((CROP, CROP), bool)
    for seed in range(20):
        out = _photo_augment(crop, ids, load_photos(), np.random.default_rng(seed))
        assert out.shape == crop.shape and out.dtype == np.uint8
        changed |= (out != crop).any(-1)
    assert changed[40:90, 40:90].any() and changed[:, 20:][ids[:, 20:] == 0].any()


def test_truncation_cuts_the_image_and_ends_the_box_at_the_cut() -> None:
    from model.training.region import _truncate

    image = np.full((100, 200, 3), 50, np.uint8)
    box = np.array([40.0, 20.0, 140.0, 80.0])
    for seed in range(12):
        cut, new = _truncate(image, box, np.random.default_rng(seed))
        assert (new[:2] >= box[:2]).all() and (new[2:] <= box[2:]).all()
        assert (new[2] - new[0]) * (new[3] - new[1]) < 0.9 * 100 * 60  # 15-50 % cut off
        x1, y1, x2, y2 = (round(v) for v in new)
        assert (cut[y1 + 1 : y2 - 1, x1 + 1 : x2 - 1] == 50).all()  # the box keeps its pixels
        assert (cut == 0).any() and (image == 50).all()  # the input is not touched


def test_a_fine_tuned_head_conv_replaces_the_pretrained_one_and_round_trips(
    tmp_path, lite0
) -> None:
    from model.loaders.checkpoint import read_model_card, save_checkpoint
    from model.pipeline.region_reader import TRUNK_CHANNELS, load_region, region_checkpoint_card

    model = RegionModel(lite0)
    generator = torch.Generator().manual_seed(0)
    with torch.no_grad():  # the last block's map of two crops, as the reader sees it
        last = lite0.trunk(torch.rand(2, 3, CROP, CROP, generator=generator))[1].contiguous()
    assert last.shape[1] == TRUNK_CHANNELS
    frozen = model.features(last)
    assert frozen.abs().sum() > 0
    torch.testing.assert_close(frozen, lite0.head_map(last), rtol=1e-4, atol=1e-4)
    model.head = RegionHead(tune_head_conv=True)
    model.head.head_conv.weight.data.copy_(lite0._conv_head.weight)
    torch.testing.assert_close(model.features(last), frozen, rtol=1e-4, atol=1e-4)
    model.head.head_conv.weight.data.mul_(1.5)
    tuned = model.features(last)
    assert not torch.allclose(tuned, frozen)
    card = region_checkpoint_card({}, {}, tune_head_conv=True)
    save_checkpoint(tmp_path / "tuned", model.head, card)
    stored = read_model_card(tmp_path / "tuned")
    assert stored["region"]["pretrained"]["frozen"] is False
    assert stored["region"]["pretrained"]["fine_tuned"] == ["_conv_head"]
    loaded = load_region(tmp_path / "tuned.safetensors")
    torch.testing.assert_close(loaded.features(last), tuned)
    torch.testing.assert_close(lite0.head_map(last), frozen, rtol=1e-4, atol=1e-4)  # untouched


def test_region_crops_cache_round_trips(tmp_path) -> None:
    from model.training.region import RegionData

    data = RegionData(
        torch.rand(3, 320, 4, 4).half(), torch.rand(3, 9), torch.rand(3), torch.rand(3, 3)
    )
    data.save(tmp_path / "d.safetensors")
    back = RegionData.load(tmp_path / "d.safetensors")
    for k, v in vars(data).items():
        torch.testing.assert_close(getattr(back, k), v)


def test_peak_decoding_picks_one_peak_of_a_two_peaked_yaw() -> None:
    from model.pipeline.region_reader import bin_centres

    probs = torch.zeros(1, BINS, dtype=torch.float64)
    probs[0, 3], probs[0, 9] = 0.55, 0.45  # two peaks 45° apart: the mean lies between them
    logits = probs.clamp(min=1e-9).log()
    peak = float(decode_yaw(logits, peak=True))
    assert abs(peak - float(bin_centres()[3])) < 1e-6
    assert abs(float(decode_yaw(logits)) - float(bin_centres()[3])) > 0.2


def test_mirror_averaging_is_mirror_symmetric(lite0) -> None:
    """Reading a crop with its mirror averaged in, and reading the mirrored crop the same
    way, give yaws that mirror each other (α ↔ −α mod π), whatever the head's weights."""
    torch.manual_seed(0)
    model = RegionModel(lite0).eval()
    for p in model.head.parameters():
        p.data.normal_(0, 0.05)
    rng = np.random.default_rng(0)
    crops = [rng.integers(0, 255, (CROP, CROP, 3), dtype=np.uint8) for _ in range(3)]
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    numbers = [box_numbers((10 + 40 * i, 10, 90, 70), K, (3.9, 1.5, 1.6)) for i in range(3)]
    mirrored = [c[:, ::-1].copy() for c in crops]
    mirrored_numbers = [n * np.array([-1.0] + [1.0] * (len(n) - 1), np.float32) for n in numbers]
    a = model.estimate(crops, numbers, [None] * 3, flip=True).alpha
    b = model.estimate(mirrored, mirrored_numbers, [None] * 3, flip=True).alpha
    d = np.remainder(a + b, math.pi)
    assert np.minimum(d, math.pi - d).max() < 1e-4
    plain = model.estimate(crops, numbers, [None] * 3, flip=False).alpha
    d = np.remainder(plain - a, math.pi)
    assert np.minimum(d, math.pi - d).max() > 1e-3  # the mirror does change the reading


def test_same_padding_without_a_padded_copy_matches_the_padded_convolution() -> None:
    import torch.nn.functional as F

    torch.manual_seed(0)
    for kernel, stride, size in [(3, 1, 9), (5, 1, 8), (3, 2, 8), (3, 2, 9), (1, 1, 4)]:
        conv = SameConv2d(4, 6, kernel, stride=stride, bias=False)
        x = torch.rand(2, 4, size, size)
        total = max((math.ceil(size / stride) - 1) * stride + kernel - size, 0)
        pads = [total // 2, total - total // 2] * 2
        padded = F.conv2d(F.pad(x, pads), conv.weight, None, conv.stride)
        torch.testing.assert_close(conv(x), padded)


def test_folding_the_batch_norms_keeps_the_trunk_function() -> None:
    folded = load_pretrained().fold_batch_norms()
    plain = load_pretrained()
    x = torch.rand(2, 3, 64, 64, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        for a, b in zip(plain.trunk(x), folded.trunk(x), strict=True):
            torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-4)
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in folded._blocks.modules())
    assert isinstance(folded._bn1, torch.nn.BatchNorm2d)  # the head's BN stays
