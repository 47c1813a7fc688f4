"""`preprocess_processes`: /ground decode + prepare in spawned processes (service/preprocess.py)."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
from pydantic import ValidationError
from servicekit import serve, tiny_settings

from service.errors import ProblemError
from service.settings import Settings, cores_per_worker, default_preprocess_processes

BODY = {
    "camera": {"fx": 721.54, "fy": 721.54, "cx": 609.56, "cy": 172.85},
    "prompt": {"text": "the car", "box_2d": [565, 175, 617, 225]},
    "include": ["corners_2d"],
}


def test_problem_errors_survive_pickling() -> None:
    error = ProblemError(422, detail="box outside", errors=[{"loc": ["x"]}], headers={"A": "b"})
    copy = pickle.loads(pickle.dumps(error))
    assert (copy.status, copy.title, copy.detail, copy.errors, copy.headers) == (
        422,
        "Unprocessable Entity",
        "box outside",
        [{"loc": ["x"]}],
        {"A": "b"},
    )


@pytest.mark.slow
def test_pool_gives_the_in_process_answer_and_its_errors(
    live_server, tiny_grounder, kitti_url
) -> None:
    with live_server.client() as client:
        expected = client.post("/ground", json={**BODY, "image": kitti_url})
    assert expected.status_code == 200
    with (
        serve(tiny_settings(preprocess_processes=1), grounder=tiny_grounder) as pooled,
        pooled.client() as client,
    ):
        pool = pooled.app.state.preprocess_pool
        assert pool is not None
        manager = pool._executor_manager_thread
        service = pooled.app.state.grounding
        submitted = []
        submit = pool.submit
        pool.submit = lambda *args: submitted.append(args) or submit(*args)
        alone = client.post("/ground", json={**BODY, "image": kitti_url})
        assert alone.status_code == 200 and submitted == []  # a lone request skips the pool
        service.in_flight += 1  # as if another request were in flight: the pool decodes
        got = client.post("/ground", json={**BODY, "image": kitti_url})
        bad = client.post(
            "/ground",
            json={**BODY, "image": kitti_url, "prompt": {"text": "x", "box_2d": [5, 5, 2, 2]}},
        )
        junk = client.post("/ground", json={**BODY, "image": "data:image/png;base64,AAAA"})
        service.in_flight -= 1
    assert len(submitted) == 1  # got went through the pool (bad and junk fail before it)
    assert type(submitted[0][1]).__name__ == "GroundParams"  # not the image a second time
    assert got.status_code == 200
    a, b = expected.json()["detections"][0], got.json()["detections"][0]
    assert np.allclose(a["corners_2d"], b["corners_2d"], atol=1e-4)
    assert bad.status_code == 422 and bad.headers["content-type"] == "application/problem+json"
    assert junk.status_code in (400, 415) and "detail" in junk.json()
    # The server stopped its pool and waited for the pool's manager thread (a shutdown that does
    # not wait races that thread at interpreter exit in CPython 3.11: an OSError traceback).
    assert manager is not None and not manager.is_alive()


def test_a_pool_process_prepares_with_the_serving_models_detector(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """What `_initialise` gives a pool process: a caption gets the detector's box there too."""
    import cv2

    from model.pipeline.detector import default_path
    from model.pipeline.grounder import Grounder
    from model.pipeline.processor import GroundingInput
    from service import preprocess
    from tests.shared_data import shared_data_dir

    monkeypatch.setattr(preprocess, "_prepare", None)
    tiny = Grounder.from_pretrained("tiny")
    preprocess._initialise(tiny.config.to_dict(), tiny.tokenizer.to_dict(), str(default_path()))
    frame = shared_data_dir() / "kitti_000007" / "000007.png"
    rgb = cv2.cvtColor(cv2.imread(str(frame)), cv2.COLOR_BGR2RGB)
    K = np.array([[721.54, 0, 609.56], [0, 721.54, 172.85], [0, 0, 1.0]])
    item = preprocess.prepare_in_pool(GroundingInput(rgb, K, "the car"))
    assert item.detected and item.box_2d is not None
    preprocess._initialise(tiny.config.to_dict(), tiny.tokenizer.to_dict())
    assert not preprocess.prepare_in_pool(GroundingInput(rgb, K, "the car")).detected
    # A serving model whose detector reads in batches (the COCO one) detects in its worker,
    # over each batch (`Grounder.ground`): the pool only marks the caption for it.
    preprocess._initialise(tiny.config.to_dict(), tiny.tokenizer.to_dict(), None, 1, True)
    item = preprocess.prepare_in_pool(GroundingInput(rgb, K, "the car"))
    assert item.pending is not None and item.pending.image is rgb
    assert not item.detected and item.box_2d is None


@pytest.mark.parametrize(
    ("cores", "workers", "expected"),
    [(1, 1, 0), (2, 1, 2), (2, 2, 1), (3, 2, 1), (8, 1, 4), (64, 4, 4)],
)
def test_derived_pool_size_follows_the_cores_per_worker(
    cores: int, workers: int, expected: int
) -> None:
    settings = Settings(preprocess_processes=0, workers=workers)
    assert default_preprocess_processes(settings, cores) == expected


def test_unset_pool_size_is_derived_and_a_set_one_kept() -> None:
    derived = Settings(preprocess_processes=-1)
    assert derived.preprocess_processes == default_preprocess_processes(derived)
    assert Settings(preprocess_processes=0).preprocess_processes == 0
    assert Settings(preprocess_processes=3).preprocess_processes == 3


def test_detector_threads_are_the_cores_per_worker_unless_set() -> None:
    derived = Settings(detector_threads=-1, workers=1)
    assert derived.detector_threads == cores_per_worker(derived) >= 1
    assert cores_per_worker(Settings(workers=2), cores=8) == 4
    assert Settings(detector_threads=3).detector_threads == 3
    with pytest.raises(ValidationError, match="detector_threads"):
        Settings(detector_threads=0)


def _thread_counts() -> tuple[int, int, int]:
    import cv2
    import torch

    from service import preprocess

    detector = preprocess._prepare.keywords["detector"]
    return torch.get_num_threads(), cv2.getNumThreads(), detector.parallel


@pytest.mark.slow
def test_pool_processes_prepare_on_one_thread_and_detect_on_detector_threads(
    tiny_grounder,
) -> None:
    from model.pipeline.detector import default_path
    from service.preprocess import start_pool

    config, tokenizer = tiny_grounder.config.to_dict(), tiny_grounder.tokenizer.to_dict()
    pool = start_pool(1, config, tokenizer, str(default_path()), 2)
    try:
        assert pool.submit(_thread_counts).result(timeout=60) == (1, 1, 2)
    finally:
        pool.shutdown()


@pytest.mark.slow
def test_the_servers_own_detector_reads_on_detector_threads(kitti_url: str) -> None:
    """A lone request prepares in the serving process (no pickling round trip): the detector
    it uses there is loaded with `detector_threads` too, and a caption gets its box."""
    from servicekit import KITTI_K

    settings = tiny_settings(model="default", detector_threads=2, preprocess_processes=0)
    with serve(settings) as live:
        assert live.app.state.grounder.detector.parallel == 2
        body = {"image": kitti_url, "camera": KITTI_K, "prompt": {"text": "the car"}}
        with live.client() as client:
            r = client.post("/ground", json=body)
    assert r.status_code == 200, r.text
    assert "detector" in r.json()["detections"][0]["depth_sources"]
