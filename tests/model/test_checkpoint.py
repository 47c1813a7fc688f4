"""Checkpoints: save -> load reproduces outputs; bad files are refused, never unpickled."""

from __future__ import annotations

import json
import pickle
import zipfile
from pathlib import Path

import pytest
import torch
from torch import nn

from model.loaders.checkpoint import (
    CHECKPOINT_FORMAT,
    CheckpointError,
    load_checkpoint,
    load_state_dict_strict,
    read_model_card,
    save_checkpoint,
)
from model.network.decoder import Decoder
from model.network.tokenizer import ByteTokenizer

CONFIG = {"vocab_size": 263, "n_layer": 2, "n_head": 4, "n_embd": 32, "max_seq_len": 32}


def card() -> dict:
    return {
        "config": dict(CONFIG),
        "config_name": "tiny",
        "tokenizer": ByteTokenizer().to_dict(),
        "training": {"data": "synthetic:0:10", "steps": 0},
        "metrics": {"iou3d@0.25": 0.0},
    }


def model(seed: int = 0, **kw) -> Decoder:
    torch.manual_seed(seed)
    return Decoder(**{**CONFIG, **kw}).eval()


def outputs(dec: Decoder) -> torch.Tensor:
    ids = torch.tensor([list(b"save me")])
    with torch.no_grad():
        hidden, _ = dec(dec.embed(ids), torch.arange(7)[None], torch.ones(1, 7, dtype=torch.bool))
        return dec.logits(hidden)


@pytest.fixture
def saved(tmp_path: Path) -> Path:
    save_checkpoint(tmp_path / "tiny", model(lora_rank=2), card())
    return tmp_path / "tiny"


def test_save_load_round_trip_reproduces_outputs_exactly(tmp_path: Path) -> None:
    src = model(lora_rank=2)
    with torch.no_grad():
        for p in src.parameters():
            p.add_(torch.randn_like(p) * 0.01)  # LoRA B non-zero too
    weights, card_path = save_checkpoint(tmp_path / "ckpt.safetensors", src, card())
    assert weights.name == "ckpt.safetensors" and card_path.name == "ckpt.json"
    state, loaded_card = load_checkpoint(tmp_path / "ckpt")
    assert loaded_card["format"] == CHECKPOINT_FORMAT
    assert loaded_card["config"] == CONFIG and loaded_card["config_name"] == "tiny"
    assert loaded_card["num_parameters"] == sum(p.numel() for p in src.parameters())
    assert read_model_card(card_path) == loaded_card
    dst = model(seed=1, lora_rank=2)
    assert not torch.equal(outputs(dst), outputs(src))
    load_state_dict_strict(dst, state)
    assert torch.equal(outputs(dst), outputs(src))
    into = model(seed=2, lora_rank=2)
    load_checkpoint(weights, into)  # the same, loading straight into a model
    assert torch.equal(outputs(into), outputs(src))
    with pytest.raises(ValueError, match="unexpected keys"):
        load_checkpoint(weights, model())  # twin: a model without the LoRA keys


def test_tied_weights_are_stored_once_and_restored(tmp_path: Path) -> None:
    net = nn.Sequential(nn.Embedding(10, 4), nn.Linear(4, 10, bias=False))
    net[1].weight = net[0].weight  # tied
    save_checkpoint(tmp_path / "tied", net, card())
    state, c = load_checkpoint(tmp_path / "tied")
    assert c["shared_tensors"] == {"1.weight": "0.weight"}
    torch.testing.assert_close(state["1.weight"], net[0].weight.detach())


def test_save_refuses_incomplete_card(tmp_path: Path) -> None:
    bad = card()
    del bad["metrics"]
    with pytest.raises(ValueError, match="metrics"):
        save_checkpoint(tmp_path / "x", model(), bad)
    with pytest.raises(ValueError, match="pickle"):
        save_checkpoint(tmp_path / "x.pt", model(), card())


@pytest.mark.parametrize("suffix", [".pt", ".bin", ".pth", ".ckpt"])
def test_refuses_pickle_suffixes(tmp_path: Path, suffix: str) -> None:
    path = tmp_path / f"weights{suffix}"
    path.write_bytes(pickle.dumps({"w": [1.0]}))
    with pytest.raises(CheckpointError, match="pickle"):
        load_checkpoint(path)


def test_refuses_pickle_bytes_under_a_safetensors_name(saved: Path) -> None:
    weights = saved.with_suffix(".safetensors")
    weights.write_bytes(pickle.dumps({"w": [1.0]}, protocol=4))
    with pytest.raises(CheckpointError, match="pickle"):
        load_checkpoint(saved)


def test_refuses_zip_archives_under_a_safetensors_name(saved: Path) -> None:
    weights = saved.with_suffix(".safetensors")
    with zipfile.ZipFile(weights, "w") as z:
        z.writestr("archive/data.pkl", b"\x80\x02}q\x00.")
    with pytest.raises(CheckpointError, match="zip"):
        load_checkpoint(saved)


def test_refuses_missing_card(saved: Path) -> None:
    saved.with_suffix(".json").unlink()
    with pytest.raises(CheckpointError, match="missing model card"):
        load_checkpoint(saved)


def test_refuses_missing_weights(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError):
        load_checkpoint(tmp_path / "nothing")


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        ({"format": "llmi3d-checkpoint/0"}, "format"),
        ({"config": "tiny"}, "config"),
        ({"sha256": "abc"}, "sha256"),
        ({"tokenizer": None}, "tokenizer"),
    ],
)
def test_refuses_invalid_card(saved: Path, edit: dict, match: str) -> None:
    card_path = saved.with_suffix(".json")
    data = json.loads(card_path.read_text())
    card_path.write_text(json.dumps({**data, **edit}))
    with pytest.raises(CheckpointError, match=match):
        load_checkpoint(saved)


def test_refuses_card_that_is_not_json(saved: Path) -> None:
    saved.with_suffix(".json").write_text("{not json")
    with pytest.raises(CheckpointError, match="not valid JSON"):
        load_checkpoint(saved)


def test_refuses_sha256_mismatch(saved: Path) -> None:
    weights = saved.with_suffix(".safetensors")
    data = bytearray(weights.read_bytes())
    data[-1] ^= 0xFF  # flip bits in the last tensor's bytes: same size, valid header
    weights.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="sha256"):
        load_checkpoint(saved)
    load_checkpoint(saved, verify_sha256=False)  # twin: the file itself is still well-formed


@pytest.mark.parametrize("keep", [4, 20, -10])
def test_refuses_truncated_file(saved: Path, keep: int) -> None:
    weights = saved.with_suffix(".safetensors")
    data = weights.read_bytes()
    weights.write_bytes(data[:keep])
    with pytest.raises(CheckpointError, match=r"truncated|not a safetensors"):
        load_checkpoint(saved)


def test_load_state_dict_strict_lists_every_problem() -> None:
    dec = model()
    state = dict(dec.state_dict())
    del state["norm_f.weight"]
    state["extra.weight"] = torch.zeros(1)
    state["lm_head.weight"] = torch.zeros(10, 32)
    with pytest.raises(ValueError) as info:
        load_state_dict_strict(model(), state)
    message = str(info.value)
    assert "1 missing keys: norm_f.weight" in message
    assert "1 unexpected keys: extra.weight" in message
    assert "lm_head.weight: checkpoint (10, 32) vs model (263, 32)" in message


def test_load_state_dict_strict_allows_missing_lora_keys_when_asked() -> None:
    base = model(seed=3)
    adapted = model(seed=4, lora_rank=2)
    with pytest.raises(ValueError, match="missing keys"):
        load_state_dict_strict(adapted, base.state_dict())
    load_state_dict_strict(adapted, base.state_dict(), allow_missing=["lora_"])
    assert torch.equal(outputs(adapted), outputs(base))  # B = 0: adapter is the identity


def test_one_resolver_for_files_run_directories_and_shipped_names(tmp_path, monkeypatch):
    from model.loaders import checkpoint

    run = tmp_path / "run"
    run.mkdir()
    (run / "checkpoint.safetensors").write_bytes(b"")
    shipped = tmp_path / "shipped"
    shipped.mkdir()
    (shipped / "mine.safetensors").write_bytes(b"")
    monkeypatch.setattr(checkpoint, "CHECKPOINT_DIR", shipped)
    assert checkpoint.resolve_checkpoint(run) == run / "checkpoint.safetensors"
    assert checkpoint.resolve_checkpoint(str(run / "checkpoint.safetensors")) == (
        run / "checkpoint.safetensors"
    )
    assert checkpoint.resolve_checkpoint("mine") == shipped / "mine.safetensors"
    assert checkpoint.resolve_checkpoint("tiny") is None  # a registry config, no file
    assert checkpoint.resolve_checkpoint("gone.safetensors") == Path("gone.safetensors")


def test_model_cards_migrate_one_version_at_a_time():
    from model.loaders.checkpoint import CARD_VERSION, CheckpointError, migrate_card

    v1 = {"config": {"name": "tiny"}}
    migrated = migrate_card(v1)
    assert migrated["card_version"] == CARD_VERSION
    assert migrated["config"]["query_readout"] is False  # v1 cards had the plain heads
    current = {"card_version": CARD_VERSION, "config": {"name": "tiny", "query_readout": True}}
    assert migrate_card(current)["config"]["query_readout"] is True  # nothing to change
    for bad in (0, CARD_VERSION + 1, "2"):
        with pytest.raises(CheckpointError, match="version"):
            migrate_card({"card_version": bad, "config": {}})
