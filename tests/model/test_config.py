"""LLMI3DConfig: registry, serialisation and self-checks (model/network/config.py)."""

from __future__ import annotations

import json

import pytest

from model.network.config import CONFIGS, OPTIONAL_LOSS_WEIGHTS, LLMI3DConfig


def test_registry_has_the_named_variants() -> None:
    assert {"tiny", "small", "default", "llmi3d-7b"} <= set(CONFIGS)
    for name in CONFIGS:
        assert LLMI3DConfig.from_name(name).name == name


def test_unknown_name_lists_known_ones() -> None:
    with pytest.raises(ValueError, match="tiny"):
        LLMI3DConfig.from_name("huge")


def test_default_matches_the_shipped_card_and_paper_scale_numbers() -> None:
    import json
    from pathlib import Path

    card = Path(__file__).resolve().parents[2] / "model" / "checkpoints" / "default.json"
    # what `from_pretrained` rebuilds from the card (keys newer than the card at their defaults)
    shipped = LLMI3DConfig.from_dict(json.loads(card.read_text())["config"]).to_dict()
    registry = LLMI3DConfig.from_name("default").to_dict()
    differ = {k: (registry[k], shipped[k]) for k in registry if registry[k] != shipped[k]}
    assert differ == {}, f"registry `default` differs from the shipped checkpoint: {differ}"
    paper = LLMI3DConfig.from_name("llmi3d-7b")
    assert (paper.n_layer, paper.n_embd, paper.n_head) == (32, 4096, 32)
    assert (paper.lora_rank, paper.lora_alpha) == (64, 16.0)
    assert paper.n_img_tokens == (336 // 14) ** 2 == 576
    assert "llm" not in paper.trainable and "lora" in paper.trainable


def test_derived_fields() -> None:
    c = LLMI3DConfig.from_name("small")
    assert c.n_img_tokens == (c.lr_size // c.vit_patch) ** 2
    assert c.hr_grid * c.hr_stride == c.hr_size
    assert c.prompt_budget >= c.max_text_bytes


def test_dict_and_json_round_trip(tmp_path) -> None:
    c = LLMI3DConfig.from_name("tiny", depth_mode="metric", rotation="euler")
    assert LLMI3DConfig.from_dict(json.loads(json.dumps(c.to_dict()))) == c
    path = tmp_path / "card.json"
    path.write_text(json.dumps({"config": c.to_dict(), "metrics": {}}))
    assert LLMI3DConfig.from_file(path) == c


def test_from_dict_rejects_unknown_keys() -> None:
    data = LLMI3DConfig().to_dict() | {"n_layers": 3}
    with pytest.raises(ValueError, match="n_layers"):
        LLMI3DConfig.from_dict(data)


def test_replace_rechecks() -> None:
    c = LLMI3DConfig().replace(n_layer=3)
    assert c.n_layer == 3
    with pytest.raises(ValueError, match="n_layer"):
        LLMI3DConfig().replace(n_layer=0)


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"hr_size": 60}, "hr_size 60"),
        ({"lr_size": 30}, "lr_size 30"),
        ({"depth_mode": "stereo"}, "stereo"),
        ({"rotation": "quaternion"}, "quaternion"),
        ({"box_decoding": "regex"}, "regex"),
        ({"max_text_bytes": 5000}, "max_text_bytes=5000"),
        ({"lora_rank": 0}, "lora_rank=0"),
        ({"trainable": ("heads", "everything")}, "everything"),
        ({"n_embd": 60, "n_head": 8}, "n_embd=60"),
        ({"virtual_fx": -1.0}, "virtual_fx"),
        ({"size_prior": (1.0, 0.0, 1.0)}, "size_prior"),
        ({"loss_weights": {"uv": 1.0}}, "missing"),
        ({"dense_heads": True, "query_readout": False}, "dense_heads needs"),
        ({"dense_heads": True, "depth_mode": "direct_xyz"}, "dense_heads needs"),
        ({"dense_heads": 1}, "dense_heads must be a bool"),
        ({"convnext_dims": (16,), "convnext_depths": (1, 1)}, "equally long"),
        ({"use_secba": "yes"}, "use_secba"),
        ({"seed": -1}, "seed"),
    ],
)
def test_bad_values_raise_naming_them(changes: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        LLMI3DConfig(**changes)


def test_good_variants_of_the_same_fields_pass() -> None:
    c = LLMI3DConfig(hr_size=128, lr_size=48, depth_mode="direct_xyz", rotation="euler")
    assert c.hr_grid == 128 // 8 and c.n_img_tokens == 36
    assert LLMI3DConfig(lora_rank=0, trainable=("heads",)).lora_rank == 0


def test_cards_from_before_the_dense_heads_get_their_loss_weights() -> None:
    old = LLMI3DConfig.from_name("tiny").to_dict()
    old["loss_weights"] = {
        k: v for k, v in old["loss_weights"].items() if k not in OPTIONAL_LOSS_WEIGHTS
    }
    del old["dense_heads"]
    config = LLMI3DConfig.from_dict(old)
    assert config.dense_heads is False
    assert {k: config.loss_weights[k] for k in OPTIONAL_LOSS_WEIGHTS} == OPTIONAL_LOSS_WEIGHTS
