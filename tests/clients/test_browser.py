"""The browser demo (`GET /`, service/static/) end to end in headless Chromium via selenium.

Needs Debian's `chromium` and `chromium-driver` (`make browser-deps`); skipped without them.
Screenshots go to ``artifacts/browser/`` (git-ignored).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

CHROMIUM = Path("/usr/bin/chromium")
CHROMEDRIVER = Path(shutil.which("chromedriver") or "/usr/bin/chromedriver")
REPO_ROOT = Path(__file__).resolve().parents[2]
ARTIFACTS = REPO_ROOT / "artifacts" / "browser"

pytestmark = [
    pytest.mark.browser,
    pytest.mark.skipif(
        not (CHROMIUM.is_file() and CHROMEDRIVER.is_file()),
        reason="headless Chromium not installed (/usr/bin/chromium + chromedriver): "
        "run `make browser-deps`",
    ),
]

# Pixels of the stage canvas that differ from the bare image, and pixels of the first palette
# colour (#00e676), counted in the page itself.
_COUNT_OVERLAY_JS = """
const stage = document.getElementById('stage');
const img = new Image();
const done = arguments[arguments.length - 1];
img.onload = () => {
  const bare = document.createElement('canvas');
  bare.width = stage.width; bare.height = stage.height;
  const b = bare.getContext('2d'); b.drawImage(img, 0, 0);
  const p = stage.getContext('2d').getImageData(0, 0, stage.width, stage.height).data;
  const q = b.getImageData(0, 0, stage.width, stage.height).data;
  let changed = 0, green = 0;
  for (let i = 0; i < p.length; i += 4) {
    const d = Math.abs(p[i] - q[i]) + Math.abs(p[i+1] - q[i+1]) + Math.abs(p[i+2] - q[i+2]);
    if (d > 60) changed++;
    if (Math.abs(p[i]) < 40 && Math.abs(p[i+1] - 230) < 40 && Math.abs(p[i+2] - 118) < 40) green++;
  }
  done({changed, green, width: stage.width, height: stage.height});
};
img.src = arguments[0];
"""

_COUNT_BEV_JS = """
const c = document.getElementById('bev');
const p = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
let coloured = 0;
for (let i = 0; i < p.length; i += 4) {
  const max = Math.max(p[i], p[i+1], p[i+2]), min = Math.min(p[i], p[i+1], p[i+2]);
  if (p[i+3] > 0 && max - min > 60) coloured++;  // saturated: a box, not the grey grid
}
return coloured;
"""


@pytest.fixture(scope="module")
def browser(tmp_path_factory):
    webdriver = pytest.importorskip("selenium.webdriver")
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = str(CHROMIUM)
    for flag in (
        "--headless=new",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-dev-shm-usage",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        "--no-first-run",
        "--window-size=1440,1000",
        f"--user-data-dir={tmp_path_factory.mktemp('chromium-profile')}",
    ):
        options.add_argument(flag)
    driver = webdriver.Chrome(service=Service(str(CHROMEDRIVER)), options=options)
    driver.set_script_timeout(20)
    yield driver
    driver.quit()


def _wait(driver, condition, timeout: float = 30):
    from selenium.webdriver.support.ui import WebDriverWait

    return WebDriverWait(driver, timeout, poll_frequency=0.1).until(condition)


def _open(driver, live_server, kitti_frame, api_key: str | None):
    from selenium.webdriver.common.by import By

    driver.get(live_server.url + "/")
    _wait(driver, lambda d: d.find_element(By.ID, "ground-btn"))
    if api_key is not None:
        driver.find_element(By.ID, "api-key").send_keys(api_key)
    driver.find_element(By.ID, "file-input").send_keys(str(kitti_frame.image_path))
    _wait(driver, lambda d: "empty" not in d.find_element(By.ID, "dropzone").get_attribute("class"))


def _screenshot(driver, name: str) -> Path:
    """A full-page PNG (beyond the viewport) under artifacts/browser/."""
    import base64

    ARTIFACTS.mkdir(parents=True, exist_ok=True)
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
    path = ARTIFACTS / name
    path.write_bytes(base64.b64decode(shot["data"]))
    return path


def test_ground_the_car(browser, live_server, kitti_frame):
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.by import By

    driver = browser
    _open(driver, live_server, kitti_frame, live_server.api_key)
    assert driver.find_element(By.ID, "image-info").text == "1242 × 375 px"
    # intrinsics of the KITTI camera
    driver.find_element(By.ID, "cam-intrinsics").click()
    K = kitti_frame.K
    for field, value in (("fx", K[0, 0]), ("fy", K[1, 1]), ("cx", K[0, 2]), ("cy", K[1, 2])):
        driver.find_element(By.ID, field).send_keys(f"{value.item():.4f}")
    # drag a box prompt around the nearest car (image px 565..617 x 175..225)
    stage = driver.find_element(By.ID, "stage")
    scale = stage.size["width"] / kitti_frame.width

    def offset(u: float, v: float) -> tuple[int, int]:  # from the element's centre, CSS px
        return (
            round((u - kitti_frame.width / 2) * scale),
            round((v - kitti_frame.height / 2) * scale),
        )

    ActionChains(driver).move_to_element_with_offset(stage, *offset(560, 170)).click_and_hold()\
        .move_to_element_with_offset(stage, *offset(620, 228)).release().perform()  # fmt: skip
    assert driver.find_element(By.ID, "prompt-info").text.startswith("Box prompt [")
    driver.find_element(By.ID, "text-input").send_keys("the car")
    driver.find_element(By.ID, "ground-btn").click()
    _wait(driver, lambda d: "ok" in d.find_element(By.ID, "status").get_attribute("class"))

    body = json.loads(driver.find_element(By.ID, "json-output").text)
    assert body["model"] == "llmi3d-tiny" and body["camera"]["source"] == "provided"
    assert body["camera"]["fx"] == pytest.approx(K[0, 0].item(), abs=1e-3)
    assert len(body["detections"]) == 1 and len(body["detections"][0]["corners_2d"]) == 8
    rows = driver.find_elements(By.CSS_SELECTOR, "#det-table tbody tr:not(.empty-row)")
    assert len(rows) == 1

    counts = driver.execute_async_script(_COUNT_OVERLAY_JS, _data_url(kitti_frame.image_path))
    assert counts["width"] == kitti_frame.width and counts["height"] == kitti_frame.height
    assert counts["changed"] > 300, counts  # wireframe + prompt box over the image
    assert counts["green"] > 100, counts  # the first detection's colour
    assert driver.execute_script(_COUNT_BEV_JS) > 50  # the box's footprint in the BEV

    _screenshot(driver, "ground.png")  # artifacts/browser/: tests never write tracked files

    # a level camera 1.65 m over the road: the request carries the plane, the reply echoes it
    driver.find_element(By.ID, "ground-height").send_keys("1.65")
    driver.find_element(By.ID, "ground-btn").click()
    _wait(
        driver,
        lambda d: "ground_plane" in json.loads(d.find_element(By.ID, "json-output").text)["camera"],
    )
    body = json.loads(driver.find_element(By.ID, "json-output").text)
    assert body["camera"]["ground_plane"] == pytest.approx([0, 1, 0, -1.65])
    driver.find_element(By.ID, "ground-height").clear()
    driver.find_element(By.ID, "ground-height").send_keys("-2")
    driver.find_element(By.ID, "ground-btn").click()
    assert "camera height" in driver.find_element(By.ID, "status").text


def test_ground_errors_are_shown(browser, live_server, kitti_frame):
    from selenium.webdriver.common.by import By

    driver = browser
    driver.get(live_server.url + "/")
    _wait(driver, lambda d: d.find_element(By.ID, "ground-btn"))
    driver.find_element(By.ID, "text-input").send_keys("the car")
    driver.find_element(By.ID, "ground-btn").click()
    status = driver.find_element(By.ID, "status")
    assert "error" in status.get_attribute("class") and "image first" in status.text
    _open(driver, live_server, kitti_frame, api_key=None)  # no key: the server says 401
    driver.find_element(By.ID, "ground-btn").click()
    assert "caption" in driver.find_element(By.ID, "status").text  # no text yet
    driver.find_element(By.ID, "text-input").send_keys("the car")
    driver.find_element(By.ID, "ground-btn").click()
    _wait(driver, lambda d: "401" in d.find_element(By.ID, "status").text)
    assert "error" in driver.find_element(By.ID, "status").get_attribute("class")
    assert json.loads(driver.find_element(By.ID, "json-output").text) == {}


def test_chat_streams_an_answer(browser, live_server, kitti_frame):
    from selenium.webdriver.common.by import By

    driver = browser
    _open(driver, live_server, kitti_frame, live_server.api_key)
    driver.find_element(By.ID, "chat-input").send_keys("How far away is the car?")
    driver.find_element(By.ID, "chat-send").click()
    _wait(driver, lambda d: d.find_elements(By.CSS_SELECTOR, ".msg.assistant:not(.streaming) .det"))
    answer = driver.find_element(By.CSS_SELECTOR, ".msg.assistant")
    assert answer.text.strip()
    assert "▣" in answer.find_element(By.CSS_SELECTOR, ".det").text
    assert driver.find_element(By.ID, "chat-state").text == "connected"
    assert driver.find_element(By.CSS_SELECTOR, ".msg.user").text == "How far away is the car?"
    # the grounded box is drawn and listed
    rows = driver.find_elements(By.CSS_SELECTOR, "#det-table tbody tr:not(.empty-row)")
    assert len(rows) == 1
    _screenshot(driver, "chat.png")


def test_chat_with_a_wrong_key_is_refused(browser, live_server, kitti_frame):
    from selenium.webdriver.common.by import By

    driver = browser
    _open(driver, live_server, kitti_frame, api_key="wrong-key")
    driver.find_element(By.ID, "chat-input").send_keys("hello?")
    driver.find_element(By.ID, "chat-send").click()
    _wait(driver, lambda d: d.find_element(By.ID, "chat-state").text == "unauthorized")
    assert "1008" in driver.find_element(By.CSS_SELECTOR, ".msg.error").text


def _data_url(path: Path) -> str:
    import base64

    return "data:image/png;base64," + base64.b64encode(path.read_bytes()).decode()


@pytest.fixture(scope="module")
def structured_server():
    """The shipped default: VQA answered from the 3D boxes (model/pipeline/scene_qa.py)."""
    from tests.service.servicekit import serve, tiny_settings

    with serve(tiny_settings(model="default", preprocess_processes=0, max_wait_ms=5)) as live:
        assert live.app.state.grounding.structured_vqa
        yield live


def test_the_demo_chat_answers_from_the_boxes_as_the_api_does(
    browser, structured_server, kitti_frame
):
    """The demo's chat, follow-up included, says what /v1/chat/completions says for the same
    image bytes and history (the page sends the file as it is, with no camera)."""
    import base64

    from selenium.webdriver.common.by import By

    driver = browser
    _open(driver, structured_server, kitti_frame, None)
    questions = ("How far away is the nearest car?", "And how tall is it?")
    for n, question in enumerate(questions, start=1):
        driver.find_element(By.ID, "chat-input").send_keys(question)
        driver.find_element(By.ID, "chat-send").click()
        _wait(
            driver,
            lambda d, n=n: (
                len(d.find_elements(By.CSS_SELECTOR, ".msg.user")) == n
                and not d.find_elements(By.CSS_SELECTOR, ".msg.assistant.streaming")
            ),
            timeout=120,
        )
    shown = driver.execute_script(
        "return [...document.querySelectorAll('.msg.user ~ .msg.assistant')]"
        ".map(b => b.firstChild.textContent);"
    )
    url = "data:image/png;base64," + base64.b64encode(kitti_frame.image_path.read_bytes()).decode()
    said: list[str] = []
    messages: list[dict] = []
    for question in questions:
        content: list[dict] = [{"type": "text", "text": question}]
        if not messages:
            content.insert(0, {"type": "image_url", "image_url": {"url": url}})
        messages.append({"role": "user", "content": content})
        with structured_server.client() as client:
            r = client.post("/v1/chat/completions", json={"model": "x", "messages": messages})
        assert r.status_code == 200, r.text
        said.append(r.json()["llmi3d"]["answer"])  # the content adds the detections' JSON
        messages.append(
            {"role": "assistant", "content": r.json()["choices"][0]["message"]["content"]}
        )
    assert shown == said
    assert " m" in said[0] and "tall" in said[1]  # a distance, then the same car's height
    _screenshot(driver, "chat-structured.png")
