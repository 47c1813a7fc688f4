"""`llmi3d ground` and `llmi3d chat` (clients/commands.py) through `clients.cli.main`.

(Named after clients/commands.py: tests/service/test_cli.py already holds the basename.)
"""

from __future__ import annotations

import io
import json

import numpy as np
import pytest

from clients.cli import main
from clients.images import to_rgb_array
from tests.service.servicekit import free_port


def test_ground_in_process_writes_overlay_and_json(kitti_frame, tmp_path, capsys):
    out = tmp_path / "overlay.png"
    args = ["ground", str(kitti_frame.image_path), "--text", "the car", "--model", "tiny"]
    K = kitti_frame.K
    camera = ["--fx", str(K[0, 0].item()), "--cy", str(K[1, 2].item()), "--cx", "609.5593"]
    assert main([*args, *camera, "--out", str(out), "--json"]) == 0
    response = json.loads(capsys.readouterr().out)
    assert response["model"] == "llmi3d-tiny"
    assert response["image"] == {"width": kitti_frame.width, "height": kitti_frame.height}
    assert response["camera"]["source"] == "provided"
    assert response["camera"]["fy"] == pytest.approx(K[0, 0].item())  # fy defaults to fx
    (detection,) = response["detections"]
    assert detection["label"] and len(detection["corners_3d"]) == 8
    overlay = to_rgb_array(out)
    assert overlay.shape == kitti_frame.image.shape
    assert (np.abs(overlay.astype(int) - kitti_frame.image.astype(int)).sum(axis=2) > 30).sum() > 50


def test_ground_in_process_with_a_ground_plane(kitti_frame, capsys):
    argv = ["ground", str(kitti_frame.image_path), "--text", "this car", "--model", "tiny",
            "--box", "565,175,617,225", "--fov", "80", "--json"]  # fmt: skip
    depths = []
    for plane in ([], ["--ground-plane", "0", "-1", "0", "1.65"]):
        assert main([*argv, *plane]) == 0
        response = json.loads(capsys.readouterr().out)
        depths.append(response["detections"][0]["depth"])
    assert response["camera"]["ground_plane"] == pytest.approx([0, 1, 0, -1.65])
    assert depths[0] != pytest.approx(depths[1], rel=1e-3)


def test_ground_in_process_summary_with_prompt(kitti_frame, capsys):
    code = main(
        ["ground", str(kitti_frame.image_path), "--text", "this car", "--model", "tiny",
         "--box", "565,175,617,225", "--fov", "80"]
    )  # fmt: skip
    assert code == 0
    text = capsys.readouterr().out
    assert "llmi3d-tiny · 1 detection(s)" in text and "depth" in text


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--box", "1,2,3"], "x1,y1,x2,y2"),
        (["--point", "a,b"], "x,y"),
        (["--fx", "-5"], "positive"),
        (["--fov", "60", "--fx", "700"], "not both"),
        (["--fy", "700"], "need --fx"),
        (["--box", "1,2,3,4", "--point", "1,2"], "not allowed with"),
        (["--url", "http://x", "--model", "tiny"], "--model"),
        (["--url", "127.0.0.1:8000"], "http://"),
        (["--box", "10,10,5,5"], "x1 < x2"),
        (["--ground-plane", "0", "-1", "0", "nan"], "finite"),
    ],
)
def test_ground_usage_errors_exit_2(kitti_frame, capsys, extra, message):
    model = [] if "--url" in extra else ["--model", "tiny"]
    argv = ["ground", str(kitti_frame.image_path), "--text", "the car", *model, *extra]
    try:
        code = main(argv)
    except SystemExit as exc:  # argparse's own errors
        code = exc.code
    assert code == 2
    assert message in capsys.readouterr().err


def test_ground_plane_the_model_cannot_use_is_the_servers_422(kitti_frame, capsys):
    """A zero normal is well-formed JSON; the server (here in-process) refuses it, exit 1."""
    argv = ["ground", str(kitti_frame.image_path), "--text", "the car", "--model", "tiny"]
    assert main([*argv, "--ground-plane", "0", "0", "0", "1.65"]) == 1
    err = capsys.readouterr().err
    assert "422" in err and "non-zero normal" in err and "camera.ground_plane" in err


def test_ground_missing_image_and_missing_text_exit_2(tmp_path, capsys):
    assert main(["ground", str(tmp_path / "nope.png"), "--text", "x"]) == 2
    assert "not found" in capsys.readouterr().err
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"not an image")
    assert main(["ground", str(bad), "--text", "x"]) == 2
    with pytest.raises(SystemExit) as info:
        main(["ground", str(bad)])  # --text is required
    assert info.value.code == 2


def test_ground_help_has_examples(capsys):
    with pytest.raises(SystemExit) as info:
        main(["ground", "--help"])
    assert info.value.code == 0
    text = capsys.readouterr().out
    assert "examples:" in text and "exit codes" in text and "--fov" in text


def test_ground_unreachable_url_exits_3(kitti_frame, capsys):
    url = f"http://127.0.0.1:{free_port()}"
    assert main(["ground", str(kitti_frame.image_path), "--text", "x", "--url", url]) == 3
    assert "could not reach" in capsys.readouterr().err


def test_ground_against_server(live_server, kitti_frame, capsys, monkeypatch):
    base = ["ground", str(kitti_frame.image_path), "--text", "the car", "--url", live_server.url]
    monkeypatch.setenv("LLMI3D_API_KEY", live_server.api_key)
    assert main([*base, "--json"]) == 0  # the key comes from the environment
    response = json.loads(capsys.readouterr().out)
    assert response["camera"]["source"] == "default_fov" and response["detections"]
    assert main([*base, "--api-key", "wrong"]) == 1
    assert "401" in capsys.readouterr().err
    assert main([*base, "--box", "0,0,5000,10"]) == 1  # the server's 422
    assert "422" in capsys.readouterr().err


def test_chat_against_server(live_server, kitti_frame, capsys, monkeypatch):
    monkeypatch.setattr("sys.stdin", io.StringIO("how far is the car?\n/history\n/quit\n"))
    argv = ["chat", str(kitti_frame.image_path), "--url", live_server.url]
    assert main([*argv, "--api-key", live_server.api_key]) == 0
    text = capsys.readouterr().out
    assert "connected to ws://" in text and "[box]" in text
    assert "you: how far is the car?" in text  # /history


def test_chat_errors(live_server, kitti_frame, capsys, monkeypatch):
    monkeypatch.setattr("sys.stdin", io.StringIO("/quit\n"))
    argv = ["chat", str(kitti_frame.image_path)]
    assert main([*argv, "--url", live_server.url, "--api-key", "wrong"]) == 1
    assert "401" in capsys.readouterr().err
    assert main([*argv, "--url", f"http://127.0.0.1:{free_port()}"]) == 3
    assert main([*argv, "--url", "ftp://x"]) == 2
    assert main([*argv, "--url", live_server.url, "--fov", "60", "--fx", "1"]) == 2


def test_ground_unknown_model_exits_1(kitti_frame, capsys):
    argv = ["ground", str(kitti_frame.image_path), "--text", "x", "--model", "no-such-model"]
    assert main(argv) == 1
    assert "Model Unavailable" in capsys.readouterr().err


def test_the_cli_says_how_a_caption_was_chosen_or_why_nothing_was() -> None:
    from clients.commands import describe_resolution
    from service.protocol import Resolution

    chosen = Resolution(category="car", relation="2nd from the left", n_candidates=4)
    assert describe_resolution(chosen) == (
        "chosen: 1. the 2nd from the left of 4 car candidate(s) (the others follow)"
    )
    boxed = Resolution(
        category="car", relation="nearest", n_candidates=3, box_2d=(10.2, 20.0, 110.7, 90.0)
    )
    assert describe_resolution(boxed) == (
        "chosen: 1. the nearest of 3 car candidate(s), fitted to the 2D box (10, 20, 111, 90) px"
        " (the others follow)"
    )
    missing = Resolution(
        category="bus", relation="nearest", n_candidates=0, reason="no bus was detected"
    )
    assert describe_resolution(missing).startswith("not found (0 bus candidate(s))")
    assert describe_resolution(missing).endswith("no bus was detected")
