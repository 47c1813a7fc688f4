"""The process pool for request preprocessing (image decode, 2D detection of a caption or
point prompt, visual prompt, letterbox, tokenize), so that this per-request CPU work does not
share the inference process's GIL.

On by default on a machine with more than one core (``preprocess_processes = -1``: one process
per core of each worker, at most 4; ``0``: the event loop's thread pool does it). With ``N > 0``
each of N spawned processes holds the model's config and tokenizer (never its weights)
and, when the model has one, its own copy of the 2D detector for caption and point prompts
(model/pipeline/detector.py, loaded from the same file, reading ``detector_threads`` windows of
an image at once: a lone request's passes use the cores the other processes leave idle), and runs
`service.preparation.prepare_request` (the caller takes its pixel lease). Only our own objects
cross the process boundary: request parameters, image bytes, prepared arrays, and
`ProblemError`s.
"""

from __future__ import annotations

import functools
import multiprocessing
from concurrent.futures import ProcessPoolExecutor
from typing import TYPE_CHECKING, Any

from service.preparation import prepare_request

if TYPE_CHECKING:
    from model.network.inputs import PreparedInput
    from model.pipeline.processor import GroundingInput

_prepare: Any = None  # in a pool process: GroundingInput -> PreparedInput


def _initialise(
    config: dict[str, Any],
    tokenizer: dict[str, Any],
    detector: str | None = None,
    detector_threads: int = 1,
    detect_later: bool = False,
    estimate_ground: bool = False,
) -> None:
    global _prepare
    from pathlib import Path

    import cv2
    import torch

    # One thread per process: the pool is the parallelism. Left at their defaults (a thread per
    # core each), torch's and OpenCV's thread pools spin on the cores the model and the other
    # preparing processes need.
    torch.set_num_threads(1)
    cv2.setNumThreads(1)

    from model.loaders.tokenizers import tokenizer_from_dict
    from model.network.config import LLMI3DConfig
    from model.pipeline.detectors import detector_at
    from model.pipeline.processor import prepare_input

    _prepare = functools.partial(
        prepare_input,
        config=LLMI3DConfig.from_dict(config),
        tokenizer=tokenizer_from_dict(tokenizer),
        detector=None if detector is None else detector_at(Path(detector), detector_threads),
        detect_later=detect_later,
        estimate_ground=estimate_ground,
    )


def prepare_in_pool(item: GroundingInput) -> PreparedInput:
    return _prepare(item)


def run_prepare_request(*args: Any) -> Any:
    """`prepare_request(params, image, settings, None, prepare=<this process's>)` in a pool
    process; the caller leased the pixels in the serving process, where the budget lives."""
    return prepare_request(*args, None, prepare=prepare_in_pool)


def start_pool(
    processes: int,
    config: dict[str, Any],
    tokenizer: dict[str, Any],
    detector: str | None = None,
    detector_threads: int = 1,
    detect_later: bool = False,
    estimate_ground: bool = False,
) -> ProcessPoolExecutor:
    """`detector`: the path of the serving model's 2D detector file, if it has one, read with
    `detector_threads` windows at once in each process; `detect_later`: the serving model
    detects in batches (the COCO detector, `Grounder.ground`), so captions and points are only
    marked `pending` here; `estimate_ground`: box prompts without a plane also wait for the
    detector, whose ground-standing objects estimate the camera's plane."""
    pool = ProcessPoolExecutor(
        max_workers=processes,
        mp_context=multiprocessing.get_context("spawn"),  # no fork of a process with threads
        initializer=_initialise,
        initargs=(config, tokenizer, detector, detector_threads, detect_later, estimate_ground),
    )
    # Start the processes now (imports take seconds), not on the first request.
    for future in [pool.submit(int, 0) for _ in range(processes)]:
        future.result()
    return pool
