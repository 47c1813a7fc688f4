"""POST /ground through a real uvicorn server (DESIGN section 4): response fields and geometry."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest
import torch
from servicekit import KITTI_K, assert_problem, data_url

from model import geometry
from model.pipeline.processor import GroundingInput


def direct(tiny_grounder, png: bytes, K: np.ndarray, text: str, **prompt):
    """What the model says for the same input without the server (the reference)."""
    bgr = cv2.imdecode(
        np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION
    )
    rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    item = tiny_grounder.prepare(GroundingInput(image=rgb, K=K, text=text, **prompt))
    return tiny_grounder.ground([item])[0]


def kitti_K() -> np.ndarray:
    k = KITTI_K
    return np.array([[k["fx"], 0, k["cx"]], [0, k["fy"], k["cy"]], [0, 0, 1.0]])


def test_ground_json_matches_the_model_and_geometry(
    live_server, kitti_url, kitti_png, tiny_grounder
):
    body = {
        "image": kitti_url,
        "camera": KITTI_K,
        "prompt": {"text": "the white car on the left"},
        "include": ["corners_2d", "corners_3d"],
    }
    with live_server.client() as client:
        r = client.post("/ground", json=body)
    assert r.status_code == 200, r.text
    out = r.json()
    assert out["model"] == "llmi3d-tiny"
    assert out["image"] == {"width": 1242, "height": 375}
    assert out["camera"] == {**KITTI_K, "source": "provided"}
    assert out["answer"] is None
    assert out["batch_size"] >= 1
    assert set(out["timing_ms"]) == {"queue", "preprocess", "model", "total"}
    assert out["timing_ms"]["total"] >= out["timing_ms"]["model"] > 0
    (det,) = out["detections"]

    ref = direct(tiny_grounder, kitti_png, kitti_K(), "the white car on the left")
    np.testing.assert_allclose(det["box_3d"]["center"], ref.center, atol=1e-5)
    np.testing.assert_allclose(det["center_2d"], ref.center_2d, atol=1e-3)
    assert det["depth"] == pytest.approx(ref.depth, abs=1e-5)
    size = det["box_3d"]["size"]
    np.testing.assert_allclose([size["length"], size["height"], size["width"]], ref.size, atol=1e-5)

    K = torch.tensor(kitti_K())
    R = torch.tensor(det["box_3d"]["rotation"]["matrix"], dtype=torch.float64)
    q = torch.tensor(det["box_3d"]["rotation"]["quaternion_wxyz"], dtype=torch.float64)
    torch.testing.assert_close(geometry.quaternion_to_matrix(q), R, atol=1e-9, rtol=0)
    corners_3d = torch.tensor(det["corners_3d"], dtype=torch.float64)  # (8, 3)
    expected = geometry.box_corners(
        torch.tensor(det["box_3d"]["center"], dtype=torch.float64),
        torch.tensor([size["length"], size["height"], size["width"]], dtype=torch.float64),
        R,
    )
    torch.testing.assert_close(corners_3d, expected, atol=1e-9, rtol=0)
    corners_2d = torch.tensor(det["corners_2d"], dtype=torch.float64)
    torch.testing.assert_close(
        corners_2d, geometry.project_points(corners_3d, K), atol=1e-9, rtol=0
    )
    assert det["corners_in_front"] == (corners_3d[:, 2] > 1e-3).tolist()
    if all(det["corners_in_front"]):  # then bbox_2d is the clipped extent of the corners
        torch.testing.assert_close(
            torch.tensor(det["bbox_2d"], dtype=torch.float64),
            geometry.bbox_2d_from_corners(corners_2d, 1242, 375),
            atol=1e-9,
            rtol=0,
        )


def test_ground_rejects_a_non_positive_focal(live_server, kitti_url):
    body = {"image": kitti_url, "camera": {**KITTI_K, "fx": 0}, "prompt": {"text": "car"}}
    with live_server.client() as client:
        problem = assert_problem(client.post("/ground", json=body), 422)
    assert problem["errors"][0]["loc"] == ["body", "camera", "fx"]


def test_default_camera_is_60_degrees_and_said_so(live_server, kitti_url):
    with live_server.client() as client:
        out = client.post("/ground", json={"image": kitti_url, "prompt": {"text": "car"}}).json()
    camera = out["camera"]
    assert camera["source"] == "default_fov"
    assert camera["fx"] == pytest.approx(621 / math.tan(math.radians(30)))
    assert (camera["cx"], camera["cy"]) == (621, 187.5)
    (det,) = out["detections"]
    assert "corners_2d" not in det and "corners_3d" not in det  # not requested
    assert len(det["bbox_2d"]) == 4


def test_fov_out_of_range_is_rejected(live_server, kitti_url):
    body = {"image": kitti_url, "camera": {"fov_deg": 180}, "prompt": {"text": "car"}}
    with live_server.client() as client:
        assert_problem(client.post("/ground", json=body), 422)


def test_K_and_pinhole_forms_agree(live_server, kitti_url):
    k = kitti_K().tolist()
    with live_server.client() as client:
        a = client.post(
            "/ground", json={"image": kitti_url, "camera": KITTI_K, "prompt": {"text": "car"}}
        )
        b = client.post(
            "/ground", json={"image": kitti_url, "camera": {"K": k}, "prompt": {"text": "car"}}
        )
    assert a.json()["detections"][0]["box_3d"] == b.json()["detections"][0]["box_3d"]


def test_K_with_a_bad_last_row_is_rejected(live_server, kitti_url):
    k = kitti_K().tolist()
    k[2] = [0, 0, 2]
    with live_server.client() as client:
        assert_problem(
            client.post(
                "/ground", json={"image": kitti_url, "camera": {"K": k}, "prompt": {"text": "car"}}
            ),
            422,
        )


def test_multipart_gives_the_json_result(live_server, kitti_url, kitti_png):
    params = {"camera": KITTI_K, "prompt": {"text": "the car"}, "include": ["corners_2d"]}
    with live_server.client() as client:
        a = client.post("/ground", json={"image": kitti_url, **params})
        b = client.post(
            "/ground",
            files={"image": ("000007.png", kitti_png, "image/png")},
            data={"request": json.dumps(params)},
        )
    assert b.status_code == 200, b.text
    assert a.json()["detections"][0]["box_3d"] == b.json()["detections"][0]["box_3d"]
    assert b.json()["detections"][0]["corners_2d"] == a.json()["detections"][0]["corners_2d"]


def test_multipart_request_part_may_be_a_file(live_server, kitti_png):
    request = json.dumps({"prompt": {"text": "the car"}}).encode()
    files = {
        "image": ("000007.png", kitti_png, "image/png"),
        "request": ("request.json", request, "application/json"),
    }
    with live_server.client() as client:
        r = client.post("/ground", files=files)
    assert r.status_code == 200, r.text
    assert r.json()["image"] == {"width": 1242, "height": 375}


def test_multipart_with_an_image_field_in_the_request_part_is_rejected(
    live_server, kitti_png, kitti_url
):
    params = {"prompt": {"text": "the car"}, "image": kitti_url}
    with live_server.client() as client:
        r = client.post(
            "/ground",
            files={"image": ("a.png", kitti_png, "image/png")},
            data={"request": json.dumps(params)},
        )
    problem = assert_problem(r, 422)
    assert problem["errors"][0]["loc"] == ["body", "request", "image"]


def test_box_and_point_prompts_change_the_answer(live_server, kitti_url, kitti_png, tiny_grounder):
    box = [387.6, 181.5, 423.8, 203.1]
    point = [405.0, 192.0]
    with live_server.client() as client:
        plain = client.post(
            "/ground", json={"image": kitti_url, "camera": KITTI_K, "prompt": {"text": "car"}}
        )
        boxed = client.post(
            "/ground",
            json={"image": kitti_url, "camera": KITTI_K, "prompt": {"text": "car", "box_2d": box}},
        )
        pointed = client.post(
            "/ground",
            json={
                "image": kitti_url,
                "camera": KITTI_K,
                "prompt": {"text": "car", "point_2d": point},
            },
        )
    assert boxed.status_code == pointed.status_code == 200
    centre = lambda r: r.json()["detections"][0]["box_3d"]["center"]  # noqa: E731
    assert centre(boxed) != centre(plain) and centre(pointed) != centre(plain)
    ref = direct(tiny_grounder, kitti_png, kitti_K(), "car", box_2d=tuple(box))
    np.testing.assert_allclose(centre(boxed), ref.center, atol=1e-5)


def test_box_outside_the_image_is_rejected(live_server, kitti_url):
    body = {"image": kitti_url, "prompt": {"text": "car", "box_2d": [1200, 300, 1300, 370]}}
    with live_server.client() as client:
        problem = assert_problem(client.post("/ground", json=body), 422)
    assert problem["errors"][0]["loc"] == ["body", "prompt", "box_2d"]


@pytest.mark.parametrize(
    ("encode", "shape"),
    [
        ((".jpg", []), (48, 64)),  # grayscale JPEG
        ((".png", []), (48, 64, 4)),  # RGBA PNG
        ((".webp", [cv2.IMWRITE_WEBP_QUALITY, 90]), (48, 64, 3)),
        ((".bmp", []), (48, 64, 3)),
    ],
)
def test_formats_grayscale_and_alpha_are_accepted(live_server, encode, shape):
    image = np.random.default_rng(0).integers(0, 255, shape, dtype=np.uint8)
    ok, data = cv2.imencode(encode[0], image, encode[1])
    assert ok
    with live_server.client() as client:
        r = client.post(
            "/ground", json={"image": data_url(data.tobytes()), "prompt": {"text": "x"}}
        )
    assert r.status_code == 200, r.text
    assert r.json()["image"] == {"width": 64, "height": 48}


def test_gif_is_unsupported(live_server):
    gif = b"GIF89a\x01\x00\x01\x00\x80\x00\x00" + bytes(30) + b";"  # header is enough
    with live_server.client() as client:
        r = client.post(
            "/ground", json={"image": data_url(gif, "image/gif"), "prompt": {"text": "x"}}
        )
    assert_problem(r, 415)


def test_vqa_answers_with_text(live_server, kitti_url):
    body = {
        "image": kitti_url,
        "camera": KITTI_K,
        "prompt": {"text": "what is left?"},
        "task": "vqa",
    }
    with live_server.client(timeout=120) as client:
        r = client.post("/ground", json=body)
    assert r.status_code == 200, r.text
    out = r.json()
    assert isinstance(out["answer"], str)
    assert len(out["detections"]) <= 1


def test_vqa_with_an_unknown_task_is_rejected(live_server, kitti_url):
    body = {"image": kitti_url, "prompt": {"text": "what?"}, "task": "caption"}
    with live_server.client() as client:
        assert_problem(client.post("/ground", json=body), 422)


def test_request_id_is_echoed_when_sane_and_replaced_when_not(live_server, kitti_url):
    body = {"image": kitti_url, "prompt": {"text": "car"}}
    with live_server.client() as client:
        ok = client.post("/ground", json=body, headers={"X-Request-ID": "abc-123"})
        bad = client.post("/ground", json={"prompt": {}}, headers={"X-Request-ID": "x" * 500})
    assert ok.headers["x-request-id"] == "abc-123"
    problem = assert_problem(bad, 422)
    assert problem["request_id"] != "x" * 500 and len(problem["request_id"]) == 32


def test_image_urls_are_not_fetched_by_default(live_server):
    body = {"image": "http://169.254.169.254/latest/meta-data", "prompt": {"text": "car"}}
    with live_server.client() as client:
        problem = assert_problem(client.post("/ground", json=body), 400)
    assert "disabled" in problem["detail"]


def test_openapi_docs_and_demo_page(live_server):
    with live_server.client() as client:
        spec = client.get("/openapi.json").json()
        docs = client.get("/docs")
        page = client.get("/")
    content = spec["paths"]["/ground"]["post"]["requestBody"]["content"]
    assert {"application/json", "multipart/form-data"} <= set(content)
    assert "GroundRequest" in spec["components"]["schemas"]
    assert "Camera" in spec["components"]["schemas"]
    assert docs.status_code == 200
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")


def test_unknown_route_and_method_are_problems(live_server):
    with live_server.client() as client:
        assert_problem(client.get("/nope"), 404)
        assert_problem(client.get("/ground"), 405)


def test_a_ground_plane_moves_the_box_onto_it_and_is_echoed(
    live_server, kitti_url, kitti_png, tiny_grounder
):
    plane = [0.0, -2.0, 0.0, 3.3]  # KITTI's level camera 1.65 m over the road, scaled by 2
    camera = {**KITTI_K, "ground_plane": plane}
    body = {"image": kitti_url, "camera": camera, "prompt": {"text": "the car"}}
    with live_server.client() as client:
        r = client.post("/ground", json=body)
        only_plane = client.post(
            "/ground",
            json={**body, "camera": {"ground_plane": plane}},
        )
    assert r.status_code == 200, r.text
    out = r.json()
    assert out["camera"]["ground_plane"] == pytest.approx([0.0, 1.0, 0.0, -1.65])
    assert out["camera"]["ground_plane_source"] == "provided"
    (det,) = out["detections"]
    ref = direct(tiny_grounder, kitti_png, kitti_K(), "the car", ground_plane=tuple(plane))
    np.testing.assert_allclose(det["box_3d"]["center"], ref.center, atol=1e-5)
    plain = direct(tiny_grounder, kitti_png, kitti_K(), "the car")
    assert det["depth"] != pytest.approx(plain.depth, rel=1e-3)  # the plane did something
    np.testing.assert_allclose(det["center_2d"], plain.center_2d, atol=1e-3)  # on the same ray
    # a plane alone means: default intrinsics, with the plane
    assert only_plane.status_code == 200, only_plane.text
    assert only_plane.json()["camera"]["source"] == "default_fov"
    assert only_plane.json()["camera"]["ground_plane"] == pytest.approx([0.0, 1.0, 0.0, -1.65])


def test_an_estimated_plane_is_reported_with_its_source() -> None:
    """A request without a plane whose image gave the model one (issue 24) gets it back as
    the camera's plane, source "estimated"; a request's own plane is never replaced, and no
    plane at all leaves both keys out."""
    from types import SimpleNamespace

    from service.protocol import CameraOut
    from service.responses import camera_with_estimate

    camera = CameraOut(fx=700.0, fy=700.0, cx=600.0, cy=180.0, source="provided")
    plane = (0.0, 0.999, 0.05, -1.5)
    moved = [SimpleNamespace(estimated_plane=None), SimpleNamespace(estimated_plane=plane)]
    out = camera_with_estimate(camera, moved).model_dump()
    assert out["ground_plane_source"] == "estimated"
    assert out["ground_plane"] == pytest.approx(plane)
    given = camera.model_copy(
        update={"ground_plane": (0.0, 1.0, 0.0, -1.65), "ground_plane_source": "provided"}
    )
    kept = camera_with_estimate(given, moved).model_dump()
    assert kept["ground_plane_source"] == "provided" and kept["ground_plane"][3] == -1.65
    bare = camera_with_estimate(camera, moved[:1]).model_dump()
    assert "ground_plane" not in bare and "ground_plane_source" not in bare


@pytest.mark.parametrize(
    ("plane", "message"),
    [
        ([0, 0, 0, 1.65], "non-zero normal"),
        ([0, 1, 0, 0], "through the camera"),
        ([0, 1, 0], "4"),
        ([0, 1, 0, "x"], "number"),
    ],
)
def test_a_degenerate_ground_plane_is_a_422(live_server, kitti_url, plane, message):
    body = {
        "image": kitti_url,
        "camera": {**KITTI_K, "ground_plane": plane},
        "prompt": {"text": "car"},
    }
    with live_server.client() as client:
        problem = assert_problem(client.post("/ground", json=body), 422)
    assert message in json.dumps(problem)
    assert problem["errors"][0]["loc"][:2] == ["body", "camera"]


@pytest.mark.anyio
async def test_the_estimate_ground_setting_reaches_the_served_grounder(make_app, tiny_grounder):
    """`LLMI3D_ESTIMATE_GROUND` (off by default) turns on the box prompts' plane estimate of
    the grounder the server loads (the grounder side: tests/model/test_detector.py)."""
    from servicekit import asgi_client

    before = tiny_grounder.estimate_ground, tiny_grounder.share_ground
    try:
        for setting in (True, False):
            app = make_app(estimate_ground=setting, share_ground=setting, preprocess_processes=0)
            async with asgi_client(app) as client:
                assert (await client.get("/health/ready")).status_code == 200
                assert tiny_grounder.estimate_ground is setting
                assert tiny_grounder.share_ground is setting  # LLMI3D_SHARE_GROUND
    finally:
        tiny_grounder.estimate_ground, tiny_grounder.share_ground = before
