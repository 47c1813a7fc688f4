"""bench/model_gain.py: two checkpoints compared on the same objects."""

from __future__ import annotations

import json
import shutil

import pytest

import bench.model_gain as model_gain
import bench.prompt_gain as prompt_gain
from model.training.settings import TrainSettings
from model.training.train import Trainer


def test_model_names_stay_short_and_distinct() -> None:
    assert model_gain.model_names(["default", "runs/x/ema.safetensors"]) == ["default", "ema"]
    assert model_gain.model_names(["a/checkpoint", "b/checkpoint.safetensors"]) == [
        "a/checkpoint",
        "b/checkpoint",
    ]
    with pytest.raises(ValueError, match="distinct"):
        model_gain.model_names(["default", "default"])


def test_the_same_weights_twice_gain_exactly_nothing(tmp_path, monkeypatch, capsys) -> None:
    settings = TrainSettings(
        config="tiny",
        data="synthetic:0:4",
        steps=1,
        batch_size=2,
        out=str(tmp_path / "a"),
        progress=False,
        plot=False,
        threads=1,
    )
    Trainer(settings).train()
    shutil.copytree(tmp_path / "a", tmp_path / "b")
    monkeypatch.setattr(prompt_gain, "RESULTS", tmp_path / "results")  # where results go
    argv = ["--data", "synthetic:1000000:6", "--prompt", "caption", "--prompt", "box"]
    for run in ("a", "b"):
        argv += ["--model", str(tmp_path / run / "checkpoint.safetensors")]
    assert model_gain.main([*argv, "--threads", "1"]) == 0
    result = json.loads((tmp_path / "results" / "model_gain-b-checkpoint.json").read_text())
    assert result == json.loads(capsys.readouterr().out)
    for kind in ("caption", "box"):
        gain = result[kind]["gain_over_a/checkpoint"]["b/checkpoint"]["Acc@0.25"]
        # same samples, same weights: every object agrees, so the pairing is exact
        assert (gain["gain"], gain["better"], gain["worse"]) == (0.0, 0, 0)
        assert result[kind]["n"] == 6


def test_one_model_is_refused(capsys) -> None:
    with pytest.raises(SystemExit):
        model_gain.main(["--model", "default"])
    assert "at least twice" in capsys.readouterr().err
