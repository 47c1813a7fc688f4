"""The server on a model built from a LLaVA-1.5-format folder (tiny, random): the same batcher,
/ground and /chat, the model in bfloat16 (`llmi3d serve --model CKPT --dtype bfloat16`)."""

from __future__ import annotations

import asyncio
import json
from collections.abc import Iterator
from pathlib import Path

import pytest
import websockets
from servicekit import KITTI_K, LiveServer, serve, tiny_settings

from tests.hf_folders import WORDS, needs_transformers, tiny_llava_folder

pytestmark = needs_transformers


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One training step of `tiny` on the folder: the checkpoint + peft adapter a user serves."""
    from model.training.settings import TrainSettings
    from model.training.train import Trainer

    root = tmp_path_factory.mktemp("pretrained")
    folder = tiny_llava_folder(root / "llava")
    settings = TrainSettings(
        config="tiny",
        overrides={"base": str(folder), "trainable": ["lora", "encoder_fusion", "heads", "query"]},
        data="synthetic:0:4",
        steps=1,
        batch_size=2,
        out=str(root / "run"),
        progress=False,
        plot=False,
        threads=1,
    )
    Trainer(settings).train()
    return root / "run" / "checkpoint.safetensors"


@pytest.fixture(scope="module")
def server(checkpoint: Path) -> Iterator[LiveServer]:
    settings = tiny_settings(model=str(checkpoint), dtype="bfloat16", chat_max_new_tokens=6)
    with serve(settings) as live:  # the lifespan loads it, as `llmi3d serve` does
        yield live


def test_ground_through_the_folder_built_model(server: LiveServer, kitti_url: str) -> None:
    body = {"image": kitti_url, "camera": KITTI_K, "prompt": {"text": "the red car"}}
    with server.client() as client:
        r = client.post("/ground", json=body)
        bad = client.post("/ground", json={**body, "camera": {**KITTI_K, "fx": -1}})
    assert r.status_code == 200, r.text
    (det,) = r.json()["detections"]
    assert det["depth"] > 0 and len(det["box_3d"]["center"]) == 3
    assert server.app.state.grounder.dtype.__repr__() == "torch.bfloat16"
    assert bad.status_code == 422 and bad.headers["content-type"].startswith("application/problem")


def test_chat_answers_through_the_folder_built_model(server: LiveServer, kitti_url: str) -> None:
    async def chat() -> list[dict]:
        url = server.url.replace("http://", "ws://") + "/chat"
        async with websockets.connect(url, max_size=None) as ws:
            assert json.loads(await ws.recv())["type"] == "session.created"
            await ws.send(
                json.dumps({"type": "session.update", "image": kitti_url, "camera": KITTI_K})
            )
            assert json.loads(await ws.recv())["type"] == "session.updated"
            await ws.send(
                json.dumps({"type": "chat.message", "text": "where is the car", "request_id": "1"})
            )
            frames = []
            while not frames or frames[-1]["type"] not in ("response.done", "error"):
                frames.append(json.loads(await asyncio.wait_for(ws.recv(), 60)))
            return frames

    frames = asyncio.run(chat())
    assert frames[-1]["type"] == "response.done", frames[-1]
    assert all(f.get("request_id") == "1" for f in frames)
    answer = frames[-1]["answer"]
    deltas = "".join(f["delta"] for f in frames if f["type"] == "response.text.delta")
    assert answer == deltas and answer.strip()
    assert set(answer.split()) <= set(WORDS)  # decoded by the folder's tokenizer
