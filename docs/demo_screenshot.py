"""Make docs/images/demo.png: the browser demo grounding a caption on a held-out synthetic scene.

Serves the shipped `default` model on a loopback port, opens the demo page in headless Chromium
(`make browser-deps`), uploads the first scene from INDEX on of the test split (dataset seed
1 000 000, caption prompts: never trained on) that is at least --min-width px wide, types its
camera intrinsics and caption, presses Ground and takes a full-page screenshot. Prints the
prediction's exact 3D IoU with the ground truth, so the picture is never mistaken for a typical
result.

    .venv/bin/python docs/demo_screenshot.py [--index 3] [--out docs/images/demo.png]
"""

from __future__ import annotations

import argparse
import base64
import json
import socket
import tempfile
import threading
import time
from pathlib import Path

import cv2
import httpx
import numpy as np
import uvicorn

from model.data.synthetic import SyntheticDataset
from model.training.evaluate import BoxArrays, box_ious
from service.main import create_app
from service.settings import Settings

ROOT = Path(__file__).resolve().parents[1]


def _serve() -> tuple[str, uvicorn.Server, threading.Thread]:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    server = uvicorn.Server(
        uvicorn.Config(
            create_app(settings=Settings(model="default")), port=port, log_level="warning"
        )
    )
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    url = f"http://127.0.0.1:{port}"
    for _ in range(600):
        try:
            if httpx.get(url + "/health/ready", timeout=1).status_code == 200:
                return url, server, thread
        except httpx.TransportError:
            pass
        time.sleep(0.1)
    raise RuntimeError("the server did not become ready in 60 s")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--index", type=int, default=3, help="sample of synthetic:1000000:N")
    parser.add_argument("--min-width", type=int, default=320, help="smallest image width, px")
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "images" / "demo.png")
    args = parser.parse_args(argv)

    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    # The first test scene from --index on that is wide enough to read in a screenshot; chosen
    # by size, not by how well the model does on it.
    dataset = SyntheticDataset(1_000_000, args.index + 200, prompt_kinds=("caption",))
    sample = next(
        s
        for s in (dataset[i] for i in range(args.index, len(dataset)))
        if s.scene.image.shape[1] >= args.min_width
    )
    scene = sample.scene
    image_path = Path(tempfile.mkdtemp()) / "scene.png"
    cv2.imwrite(str(image_path), cv2.cvtColor(scene.image, cv2.COLOR_RGB2BGR))

    url, server, thread = _serve()
    options = webdriver.ChromeOptions()
    options.binary_location = "/usr/bin/chromium"
    for flag in ("--headless=new", "--no-sandbox", "--disable-gpu", "--window-size=1440,1000"):
        options.add_argument(flag)
    driver = webdriver.Chrome(service=Service("/usr/bin/chromedriver"), options=options)
    try:
        driver.get(url + "/")
        wait = WebDriverWait(driver, 60, poll_frequency=0.1)
        wait.until(lambda d: d.find_element(By.ID, "ground-btn"))
        driver.find_element(By.ID, "file-input").send_keys(str(image_path))
        wait.until(
            lambda d: "empty" not in d.find_element(By.ID, "dropzone").get_attribute("class")
        )
        driver.find_element(By.ID, "cam-intrinsics").click()
        K = scene.K
        for field, value in (("fx", K[0, 0]), ("fy", K[1, 1]), ("cx", K[0, 2]), ("cy", K[1, 2])):
            driver.find_element(By.ID, field).send_keys(f"{value:.4f}")
        driver.find_element(By.ID, "text-input").send_keys(sample.text)
        driver.find_element(By.ID, "ground-btn").click()
        wait.until(lambda d: "ok" in d.find_element(By.ID, "status").get_attribute("class"))
        body = json.loads(driver.find_element(By.ID, "json-output").text)
        width, height = driver.execute_script(
            "const e = document.documentElement; return [e.scrollWidth, e.scrollHeight];"
        )
        shot = driver.execute_cdp_cmd(
            "Page.captureScreenshot",
            {
                "format": "png",
                "captureBeyondViewport": True,
                "clip": {"x": 0, "y": 0, "width": width, "height": height, "scale": 1},
            },
        )
        args.out.write_bytes(base64.b64decode(shot["data"]))
    finally:
        driver.quit()
        server.should_exit = True
        thread.join(timeout=30)

    box = body["detections"][0]["box_3d"]
    size = box["size"]
    pred = BoxArrays(
        center=np.array([box["center"]], dtype=np.float64),
        size=np.array([[size["length"], size["height"], size["width"]]], dtype=np.float64),
        rotation=np.array([box["rotation"]["matrix"]], dtype=np.float64),
    )
    iou = float(box_ious(pred, BoxArrays.from_annotations([sample.object]))[0])
    print(f"{args.out}: caption {sample.text!r}, 3D IoU with the ground truth {iou:.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
