"""`llmi3d train` / `llmi3d eval`: exit codes, outputs, the --json contract."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pytest

from model.cli import add_eval_command, add_train_command, main
from model.training.evaluate import REQUIRED_KEYS
from tests.shared_data import shared_data_dir

KITTI_MONO3D = shared_data_dir() / "kitti_000007" / "annotations_mono3d.json"


def _train(tmp_path: Path, *extra: str) -> list[str]:
    return [
        "train",
        "--config",
        "tiny",
        "--data",
        "synthetic:0:4",
        "--steps",
        "2",
        "--batch-size",
        "2",
        "--threads",
        "1",
        "--out",
        str(tmp_path / "run"),
        "--no-progress",
        *extra,
    ]


def test_commands_register_on_a_shared_parser():
    parser = argparse.ArgumentParser(prog="llmi3d")
    sub = parser.add_subparsers(dest="command", required=True)
    add_train_command(sub)
    add_eval_command(sub)
    args = parser.parse_args(["eval", "--data", "synthetic:1:2", "--prompt", "point"])
    assert args.prompt == "point" and args.model == "default" and callable(args.func)
    with pytest.raises(SystemExit):
        parser.parse_args(["eval", "--data", "synthetic:1:2", "--prompt", "poem"])


def test_eval_json_last_line_has_the_required_keys(capsys):
    code = main(
        ["eval", "--model", "tiny", "--data", "synthetic:1000000:3", "--json", "--threads", "1"]
    )
    assert code == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) > 1  # a human table first
    result = json.loads(lines[-1])
    assert set(REQUIRED_KEYS) <= set(result)
    assert result["n"] == 3 and 0.0 <= result["Acc@0.25"] <= 1.0
    assert {"mean_iou", "per_category", "latency_ms_per_box"} <= set(result)


def test_eval_vqa_reports_answer_accuracy(capsys):
    argv = ["eval", "--model", "tiny", "--data", "synthetic:1000000:1", "--prompt", "vqa"]
    code = main([*argv, "--json", "--threads", "1"])
    assert code == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert 0.0 <= result["answer_accuracy"] <= 1.0 and result["n"] == 1


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["eval", "--model", "tiny", "--data", "synthetic:1:zero"], "must be an integer"),
        (["eval", "--model", "tiny", "--data", "nowhere.json"], "bad data spec"),
        (["eval", "--model", "/nonexistent/x.safetensors", "--data", "synthetic:1:2"], "x."),
        (["eval", "--model", "huge", "--data", "synthetic:1:2"], "unknown model"),
        (["eval", "--model", "tiny", "--data", "synthetic:1:2", "--batch-size", "0"], "batch"),
        (
            ["eval", "--model", "tiny", "--data", "synthetic:1:2", "--set", "depth_mode=height"],
            "cannot change after training",
        ),
        (
            ["eval", "--data", "synthetic:1:2", "--record", "--set", "dense_window=1"],
            "drop --set",
        ),
        (
            ["eval", "--model", "tiny", "--data", str(KITTI_MONO3D), "--ground-plane"],
            "have no ground plane",
        ),
        (
            ["eval", "--model", "tiny", "--data", "synthetic:1:2", "--ground-plane", "0", "1"],
            "no values or four",
        ),
        (
            [
                "eval",
                "--model",
                "tiny",
                "--data",
                "synthetic:1:2",
                "--ground-plane",
                "0",
                "0",
                "0",
                "1",
            ],
            "non-zero normal",
        ),
    ],
)
def test_eval_bad_input_exits_2(capsys, argv, message):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("llmi3d eval: error:") and message in err


def test_eval_set_changes_the_read_out_of_a_trained_model(tmp_path, capsys):
    assert main(_train(tmp_path, "--set", "dense_heads=true")) == 0
    ckpt = str(tmp_path / "run" / "checkpoint.safetensors")
    results = []
    for window in ("0", "1"):
        argv = ["eval", "--model", ckpt, "--data", "synthetic:1000000:4", "--prompt", "box"]
        capsys.readouterr()
        assert main([*argv, "--set", f"dense_window={window}", "--json", "--threads", "1"]) == 0
        results.append(json.loads(capsys.readouterr().out.strip().splitlines()[-1]))
    assert [r["settings"] for r in results] == [{"dense_window": 0}, {"dense_window": 1}]
    assert results[0]["DepthError"] != results[1]["DepthError"]


def test_eval_ground_plane_gives_the_scenes_plane_and_says_so(tmp_path, capsys):
    assert main(_train(tmp_path, "--set", "dense_heads=true")) == 0
    ckpt = str(tmp_path / "run" / "checkpoint.safetensors")
    argv = ["eval", "--model", ckpt, "--data", "synthetic:1000000:4", "--prompt", "box"]
    results = []
    for extra in ([], ["--ground-plane"]):
        capsys.readouterr()
        assert main([*argv, *extra, "--json", "--threads", "1", "--record"]) == 0
        results.append(json.loads(capsys.readouterr().out.strip().splitlines()[-1]))
    assert [r["ground_plane"] for r in results] == [False, True]
    assert results[0]["DepthError"] != results[1]["DepthError"]
    card = json.loads((tmp_path / "run" / "checkpoint.json").read_text())
    assert {"box", "box+ground_plane"} <= set(card["metrics"])  # recorded apart


def test_eval_on_the_shared_kitti_frame(capsys):
    if not KITTI_MONO3D.is_file():
        pytest.skip(f"shared KITTI frame not at {KITTI_MONO3D}")
    code = main(["eval", "--model", "tiny", "--data", str(KITTI_MONO3D), "--json"])
    assert code == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["n"] >= 1 and set(REQUIRED_KEYS) <= set(result)
    # KITTI's rig: the camera 1.65 m over a level road, one plane for every frame
    rig = ["--ground-plane", "0", "-1", "0", "1.65"]
    code = main(["eval", "--model", "tiny", "--data", str(KITTI_MONO3D), *rig, "--json"])
    assert code == 0
    on_plane = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert on_plane["ground_plane"] == [0, -1, 0, 1.65]
    assert on_plane["DepthError"] != pytest.approx(result["DepthError"])


def test_train_writes_checkpoint_metrics_and_curve(tmp_path, capsys):
    assert main(_train(tmp_path)) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["steps"] == 2 and summary["samples"] == 4
    assert summary["ema_checkpoint"] is None  # no EMA unless asked
    run = tmp_path / "run"
    for name in ("checkpoint.safetensors", "checkpoint.json", "optimizer.safetensors"):
        assert (run / name).is_file(), name
    assert (run / "loss_curve.png").stat().st_size > 1000
    assert len((run / "metrics.jsonl").read_text().splitlines()) == 2
    # the run directory evaluates like a checkpoint, and --record writes into its card
    assert main(["eval", "--model", str(run), "--data", "synthetic:1000000:2", "--record"]) == 0
    card = json.loads((run / "checkpoint.json").read_text())
    assert card["metrics"]["caption"]["n"] == 2
    # resume with a longer budget continues from step 2
    assert main(["train", "--resume", str(run), "--steps", "3", "--no-progress"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["steps"] == 3


def test_train_with_ema_writes_a_second_checkpoint_that_evaluates(tmp_path, capsys):
    assert main(_train(tmp_path, "--ema-decay", "0.9")) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    ema = Path(summary["ema_checkpoint"])
    assert ema.is_file() and ema.with_suffix(".json").is_file()
    assert main(["eval", "--model", str(ema), "--data", "synthetic:1000000:2", "--json"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["n"] == 2


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--config", "huge"], "unknown model config"),
        (["--data", "synthetic:0"], "synthetic:SEED:N"),
        (["--set", "n_layers=3"], "unknown config keys"),
        (["--set", "depth_mode=sideways"], "depth_mode"),
        (["--steps", "0"], "steps"),
        (["--ema-decay", "1.5"], "ema_decay"),
        (["--synthetic", "fov=3"], "unknown synthetic data settings"),
        (["--from", "/nonexistent/ckpt.safetensors"], "ckpt"),
        (["--resume", "/nonexistent/run"], "trainer_state.json"),
    ],
)
def test_train_bad_input_exits_2(tmp_path, capsys, extra, message):
    assert main(_train(tmp_path, *extra)) == 2
    err = capsys.readouterr().err
    assert err.startswith("llmi3d train: error:") and message in err
