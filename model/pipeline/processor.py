"""The processor: an image, its camera and a prompt → network input, with no weights in it (as
transformers' `processing_llava.py` beside `modeling_llava.py`).

`prepare_input` (what `Grounder.prepare` runs; CPU only, thread-safe, touches no model state):
validates the prompt, draws the visual prompt (box / point) on a copy of the image, letterboxes
it to the HR and LR canvases (cv2.INTER_AREA), maps K into the HR canvas, tokenizes the chat
prompt and, for a caption or point with no box, asks the 2D detector for one
(`model/pipeline/detector.py`), or with `detect_later` leaves that to `detect_pending`, which
`Grounder.ground` runs over a whole batch: one batched detector forward for all its prompts
(model/pipeline/coco_detector.py `detect_batch`). The preprocessing pool's processes run only
`prepare_input`.
"""

from __future__ import annotations

import dataclasses
import hashlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Any

import cv2
import numpy as np
import torch

from model import geometry
from model.geometry.ground_plane import GroundEstimate, depth_at_height, normalise_plane
from model.language.referring import ReferringExpression, parse_caption
from model.language.vocabulary import prompt_category, prompt_size_prior
from model.network.config import LLMI3DConfig
from model.network.inputs import PendingDetection, PreparedInput, Task
from model.network.tokenizer import Tokenizer
from model.pipeline.detector import (
    ALSO_MATCHES,
    Detection,
    Detector,
    choose_detection,
    ground_from_detections,
    ground_least_score,
    prompt_choice,
    prompt_least_score,
    prompted_box,
    refine_pairs,
)
from model.pipeline.indoor_finder import FindRequest, IndoorFinder, missing_categories
from model.pipeline.referring import ReferringPlan, keep_candidates, plan_caption
from model.pipeline.region_reader import FALLBACK_SIZE, box_numbers, crop_region
from model.pipeline.visual_prompt import check_box, check_point, draw_box_prompt, draw_point_prompt

# A request without a ground plane gets one estimated from the 2D detector's ground-standing
# objects (model/geometry/ground_plane.py) wherever the detector reads the image anyway (caption
# and point prompts), and from the box prompts of one image in one batch (`share_ground`); a
# lone box prompt runs the detector for it only with this on: its pass makes a box prompt ~4x
# slower (~2x read at a quarter of the pixels, which finds fewer objects; bench/box_latency.py).
ESTIMATE_GROUND_FOR_BOXES = False
# The most of an image's detections (any class) the indoor finder verifies beside its own
# activation regions (model/pipeline/indoor_finder.py): each is one crop (a priori, not tuned).
MAX_DETECTOR_PROPOSALS = 8


def image_digest(image: np.ndarray) -> str:
    """A digest of an image's shape and pixels: the prompts of one image in a batch share its
    detector read and its ground plane (`detect_pending`, `share_ground`), whichever request
    or process prepared them."""
    digest = hashlib.blake2b(digest_size=16)
    digest.update(np.asarray(image.shape, dtype=np.int64).tobytes())
    digest.update(np.ascontiguousarray(image).data)
    return digest.hexdigest()


# A point prompt that no detection contains is read as a box prompt around the point
# (`point_region`): the category's prior size at the depth where the point's ray is half the
# object's height above the ground (the request's plane, else the image's estimated one). With
# no plane the heads read the point alone: assuming a level camera 1.6 m above the ground
# instead took synthetic held-out point Acc@0.25 from 0.30 to 0.12
# (bench/results/synthetic_eval-van.json).
MIN_POINT_REGION_PX = 2.0  # a region narrower or lower than this is no box to read


@dataclass(frozen=True)
class GroundingInput:
    image: np.ndarray  # (H, W, 3) uint8 RGB, as uploaded
    K: np.ndarray  # (3, 3) float64 intrinsics of `image`
    text: str  # caption (task "ground") or question (task "vqa")
    box_2d: tuple[float, float, float, float] | None = None  # x1, y1, x2, y2, image pixels
    point_2d: tuple[float, float] | None = None  # x, y, image pixels
    task: Task = "ground"
    history: tuple[tuple[str, str], ...] = ()  # earlier (user, assistant) turns
    # a X + b Y + c Z + d = 0, camera frame, metres: the ground the objects stand on, if known
    # (model/geometry/ground_plane.py); the boxes are then moved along their rays to rest on it
    ground_plane: tuple[float, float, float, float] | None = None


def letterbox(image: np.ndarray, side: int) -> tuple[np.ndarray, tuple[float, float, int, int]]:
    """Resize (INTER_AREA) to fit a side×side canvas, centred, zero padding.

    Returns the canvas and (sx, sy, pad_x, pad_y) with canvas pixel = (sx u + pad_x, sy v + pad_y).
    """
    height, width = image.shape[:2]
    scale = side / max(width, height)
    new_w, new_h = max(1, round(width * scale)), max(1, round(height * scale))
    resized = cv2.resize(image, (new_w, new_h), interpolation=cv2.INTER_AREA)
    pad_x, pad_y = (side - new_w) // 2, (side - new_h) // 2
    canvas = np.zeros((side, side, 3), dtype=np.uint8)
    canvas[pad_y : pad_y + new_h, pad_x : pad_x + new_w] = resized.reshape(new_h, new_w, 3)
    return canvas, (new_w / width, new_h / height, pad_x, pad_y)


def check_K(K: np.ndarray) -> np.ndarray:
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise ValueError(f"K must be a finite (3, 3) matrix, got {K.tolist()}")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(f"K must have positive focal lengths, got fx={K[0, 0]}, fy={K[1, 1]}")
    if not np.allclose(K[2], (0.0, 0.0, 1.0)) or K[1, 0] != 0:
        raise ValueError(f"K must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]], got {K.tolist()}")
    return K


def _check_image(image: np.ndarray) -> None:
    if not isinstance(image, np.ndarray) or image.ndim != 3 or image.shape[2] != 3:
        shape = getattr(image, "shape", type(image).__name__)
        raise ValueError(f"image must be an (H, W, 3) uint8 RGB array, got {shape}")
    if image.dtype != np.uint8 or min(image.shape[:2]) < 1:
        raise ValueError(f"image must be non-empty uint8 RGB, got {image.dtype} {image.shape}")


def _text_bytes(tokenizer: Tokenizer, text: str, what: str, limit: int) -> list[int]:
    if not isinstance(text, str):
        raise ValueError(f"{what} must be a str, got {type(text).__name__}")
    n = len(text.encode("utf-8"))
    if n > limit:
        raise ValueError(f"{what} is {n} UTF-8 bytes, longer than this model's limit of {limit}")
    return tokenizer.encode(text)


@dataclass(frozen=True)
class Canvas:
    hr: np.ndarray
    lr: np.ndarray
    K: np.ndarray
    letterbox: tuple[float, float, float, float]


def prepare_canvas(
    image: np.ndarray,
    K: np.ndarray,
    box_2d: Sequence[float] | None,
    point_2d: Sequence[float] | None,
    config: LLMI3DConfig,
) -> Canvas:
    _check_image(image)
    K = check_K(K)
    if box_2d is not None:
        check_box(image, box_2d)
    if point_2d is not None:
        check_point(image, point_2d)
    drawn = image
    if box_2d is not None:
        drawn = draw_box_prompt(drawn, box_2d)
    if point_2d is not None:
        drawn = draw_point_prompt(drawn, point_2d)
    hr, (sx, sy, pad_x, pad_y) = letterbox(drawn, config.hr_size)
    lr, _ = letterbox(drawn, config.lr_size)
    K_canvas = geometry.letterbox_intrinsics(
        geometry.scale_intrinsics(torch.from_numpy(K), sx, sy), 1.0, pad_x, pad_y
    ).numpy()
    return Canvas(hr=hr, lr=lr, K=K_canvas, letterbox=(sx, sy, float(pad_x), float(pad_y)))


def prompt_ids(
    tokenizer: Tokenizer,
    config: LLMI3DConfig,
    text: str,
    history: Sequence[tuple[str, str]],
) -> list[int]:
    """<bos> <image>×N [history turns] "USER: {text}\\nASSISTANT: " as ids."""
    ids = [tokenizer.bos_id, *([tokenizer.image_id] * config.n_img_tokens)]
    for turn in history:
        if len(turn) != 2:
            raise ValueError(f"history turns must be (user, assistant) pairs, got {turn!r}")
        user, assistant = turn
        ids += tokenizer.encode(f"USER: {user}\nASSISTANT: {assistant}\n")
    ids += tokenizer.encode("USER: ")
    ids += _text_bytes(tokenizer, text, "prompt text", config.max_text_bytes)
    ids += tokenizer.encode("\nASSISTANT: ")
    return ids


def check_length(n_tokens: int, reserve: int, config: LLMI3DConfig) -> None:
    if n_tokens + reserve > config.max_seq_len:
        raise ValueError(
            f"prompt with history is {n_tokens} tokens; with {reserve} reserved for the answer it "
            f"exceeds this model's context of {config.max_seq_len} tokens"
        )


def _box_tail_ids(tokenizer: Tokenizer, config: LLMI3DConfig, task: Task) -> list[int]:
    """The inference-time tail after the prompt (see model/network/llmi3d.py's layout table)."""
    if task == "vqa":
        return []
    if config.box_decoding == "query":
        return [tokenizer.pos_id, tokenizer.query_id]
    return [tokenizer.pos_id]


def prepare_input(
    item: GroundingInput,
    config: LLMI3DConfig,
    tokenizer: Tokenizer,
    detector: Detector | None = None,
    detect_later: bool = False,
    estimate_ground: bool | None = None,
    finder: IndoorFinder | None = None,
) -> PreparedInput:
    """`Grounder.prepare` without a Grounder (thread-safe, CPU only).

    With a `detector`, a caption or point prompt to ground with no box gets the detector's box
    for it (`model.pipeline.detector.prompted_box`), if it finds one, as its geometry. With
    `detect_later` (and no `detector`) such a prompt is marked `pending` instead, for
    `detect_pending` to look for its box with the rest of its batch. With no ground plane in the
    request, the detector's ground-standing objects estimate one (with a rig's plane, no roll:
    its pitch, the height held, `ground_from_detections`' `known_height`)
    (`model.pipeline.detector.ground_from_detections`): wherever the detector runs for the
    prompt's box (here or in `detect_pending`), and for a box prompt here with `estimate_ground`
    (default `ESTIMATE_GROUND_FOR_BOXES`). With a `finder`, a caption naming an indoor
    category the detector did not find also gets the finder's boxes of it
    (model/pipeline/indoor_finder.py)."""
    if item.task not in ("ground", "vqa"):
        raise ValueError(f"task must be 'ground' or 'vqa', got {item.task!r}")
    if not item.text.strip() and item.box_2d is None and item.point_2d is None:
        raise ValueError("the prompt is empty: give a caption, a question, a box or a point")
    canvas = prepare_canvas(item.image, item.K, item.box_2d, item.point_2d, config)
    box_estimate = ESTIMATE_GROUND_FOR_BOXES if estimate_ground is None else estimate_ground
    box, found, pending, plan, estimate = item.box_2d, None, None, None, None
    region = None  # a point prompt's `point_region`, where no detection contains the point
    height, width = item.image.shape[:2]
    plane = None
    if item.ground_plane is not None:
        plane = np.asarray(item.ground_plane, dtype=np.float64)
        normalise_plane(torch.from_numpy(plane))  # raises ValueError on a degenerate plane
    # The ground the detections can give: the whole plane, or a rig plane's pitch
    unplaned, known = plane is None, None if plane is None else _rig_height(plane)
    estimable = unplaned or known is not None
    wanted = box is None or (box_estimate and estimable)
    if detector is not None and item.task == "ground" and wanted:
        detections = detector.detect(item.image)  # read once: the box and the ground
        estimate = image_ground(detections, check_K(item.K), height, plane, detector)
        if box is None:
            if item.point_2d is None:
                found, plan = _caption_candidates(
                    item, config, tokenizer, detector, detections, estimate, finder
                )
            else:
                found = prompted_box(detector, item.image, item.text, item.point_2d, detections)
                if found is None:
                    on = plane if plane is not None else (estimate and estimate.plane)
                    region = point_region(
                        item.point_2d, check_K(item.K), item.text, (width, height), on
                    )
            box = None if found is None else found.box
            box = region if box is None else box
    elif detect_later and item.task == "ground" and wanted:
        point = (
            None if item.point_2d is None else (float(item.point_2d[0]), float(item.point_2d[1]))
        )
        pending = PendingDetection(item.image, item.text, point, find_box=box is None)
    ids = prompt_ids(tokenizer, config, item.text, item.history)
    ids += _box_tail_ids(tokenizer, config, item.task)
    generates = item.task == "vqa" or config.box_decoding == "text"
    check_length(len(ids), config.max_new_tokens + 1 if generates else 0, config)
    return PreparedInput(
        hr_image=canvas.hr,
        lr_image=canvas.lr,
        K=canvas.K,
        K_image=check_K(item.K),
        image_size=(width, height),
        letterbox=canvas.letterbox,
        token_ids=np.asarray(ids, dtype=np.int64),
        task=item.task,
        label=item.text,
        ground_plane=plane,
        detected=found is not None or region is not None,
        point_region=region is not None,
        pending=pending,
        referring=plan,
        ground_estimate=estimate,
        image_key=image_digest(item.image),
        **_prompt_geometry(item.image, item.K, box, item.point_2d, item.text),
    )


def detect_pending(
    batch: list[PreparedInput],
    detector: Any,
    config: LLMI3DConfig,
    tokenizer: Tokenizer,
    finder: IndoorFinder | None = None,
    share: bool = False,
) -> list[PreparedInput]:
    """`batch` with every `pending` prompt's 2D box looked for, in two batched detector calls:
    ALL their images in one `detector.detect_batch`, then every box to read again (a point
    prompt's chosen detection, `prompt_choice`; a caption's top detection where it has no
    candidates: its candidates are read again once it is resolved, `Grounder._choose`) in one
    `refine_batch`. A caption is then planned as `prepare_input`
    plans it (`caption_candidates`) and each found box becomes the prompt's geometry as
    `prepare_input` makes it; where the request gave no ground plane (or a rig's: its pitch),
    each image's detections
    also estimate it (`ground_from_detections`), for a box prompt that waits only for that
    (`PendingDetection.find_box` False) too. Without a detector the prompts stay boxless.
    With a `finder`, the captions naming indoor categories the detector did not find get its
    boxes of them as candidates (model/pipeline/indoor_finder.py: all of the batch's in one
    `find_batch`), which are not read again. A request's plane stands on its image's detections
    and its own prompt box only; with `share` (`Grounder.share_ground`, off by default) the
    box prompts of every request of the same image and intrinsics in the batch are its ground
    contacts too, so one request's boxes move another's plane."""
    waiting = [i for i, item in enumerate(batch) if item.pending is not None]
    if not waiting:
        return batch
    out = list(batch)
    if detector is None:
        for i in waiting:
            out[i] = replace(batch[i], pending=None)
        return out
    prompts = [p for i in waiting if (p := batch[i].pending) is not None]
    keys = [batch[i].image_key or f"#{i}" for i in waiting]  # one read per image
    images = dict(zip(keys, (p.image for p in prompts), strict=True))
    found_in = dict(zip(images, detector.detect_batch(list(images.values())), strict=True))
    detections = [found_in[key] for key in keys]
    least = prompt_least_score(detector, "caption")
    scored: dict[int, list[Detection]] = {}
    expressions: dict[int, ReferringExpression] = {}
    chosen: dict[int, Detection | None] = {}  # a point prompt's detection
    to_refine: dict[int, tuple[np.ndarray, Detection]] = {}
    for k, p in enumerate(prompts):
        if p.find_box and p.point_2d is None:
            scored[k] = [d for d in detections[k] if d.score >= least]
            expressions[k] = parse_caption(p.text)
    closer = _look_closer(detector, prompts, scored, expressions, least, keys)
    found_indoors = _find_indoors(finder, prompts, scored, expressions)
    for k, p in enumerate(prompts):
        if not p.find_box:  # a box prompt: its own box stands
            continue
        if p.point_2d is not None:
            chosen[k] = found = prompt_choice(detector, detections[k], p.text, p.point_2d)
            wanted = [] if found is None else [found]
        else:  # its candidates are read again once it is resolved; only a lone pick here
            top = choose_detection(scored[k], p.text)
            alone = top is not None and not keep_candidates(expressions[k], scored[k])
            wanted = [top] if alone else []
        for d in wanted:
            if id(d) not in found_indoors:
                to_refine[id(d)] = (p.image, d)
    refined = dict(zip(to_refine, detector.refine_batch(list(to_refine.values())), strict=True))
    refined |= found_indoors

    def already(found: Sequence[Detection]) -> list[Detection]:
        return [refined.get(id(d), d) for d in found]

    ground_least = ground_least_score(detector)
    shared = prompt_boxes(batch) if share else {}
    estimates: dict[tuple[object, ...], GroundEstimate | None] = {}
    for k, i in enumerate(waiting):
        p, item = prompts[k], batch[i]
        plan, box, estimate, region = None, None, None, False
        known = None if item.ground_plane is None else _rig_height(item.ground_plane)
        if item.ground_plane is None or known is not None:  # the image's ground (or pitch) too
            camera = (keys[k], item.K_image.tobytes())
            # Without `share`, a request's plane comes from its image and its own box alone.
            key = (camera, known) if share else (i,)
            if key not in estimates:
                given = shared if share else prompt_boxes([item])
                estimates[key] = ground_from_detections(
                    detections[k],
                    item.K_image,
                    item.image_size[1],
                    ground_least,
                    given.get(camera, ()),
                    known,
                )
            estimate = estimates[key]
        if not p.find_box:
            out[i] = replace(item, pending=None, ground_estimate=estimate)
            continue
        if p.point_2d is None:
            caption = GroundingInput(
                image=p.image,
                K=item.K_image,
                text=p.text,
                ground_plane=None if item.ground_plane is None else tuple(item.ground_plane),
            )
            top, plan = caption_candidates(
                caption,
                scored[k],
                already,
                config,
                tokenizer,
                estimate,
                expressions[k],
                looked_closer=k in closer,
            )
            box = None if top is None else top.box
        elif (found := chosen[k]) is not None:
            box = refined[id(found)].box
        else:
            plane = item.ground_plane
            plane = (estimate.plane if estimate is not None else None) if plane is None else plane
            box = point_region(p.point_2d, item.K_image, p.text, item.image_size, plane)
            region = box is not None
        if box is None:
            out[i] = replace(item, pending=None, referring=plan, ground_estimate=estimate)
            continue
        geometry_ = _prompt_geometry(p.image, item.K_image, box, p.point_2d, p.text)
        out[i] = replace(
            item,
            pending=None,
            detected=True,
            point_region=region,
            referring=plan,
            ground_estimate=estimate,
            **geometry_,
        )
    return out


def looks_closer_for(detector: Any, category: str | None) -> bool:
    """Whether `detector` has a close read (`detect_closely`) and a class that may be of
    `category` (its own, or one that hides it, `ALSO_MATCHES`: a van under "car")."""
    if category is None or getattr(detector, "detect_closely", None) is None:
        return False
    known = set(detector.categories())
    return category in known or any(category in ALSO_MATCHES.get(c, ()) for c in known)


def _look_closer(
    detector: Any,
    prompts: Sequence[PendingDetection],
    scored: dict[int, list[Detection]],
    expressions: dict[int, ReferringExpression],
    least: float,
    keys: Sequence[str] | None = None,
) -> set[int]:
    """Each caption whose category the detector has a class for (or may hide under one,
    `ALSO_MATCHES`: a van under "car") but whose image's read found no candidate of
    (`keep_candidates`) looked for again in the detector's close read (`detect_closely`: the
    image whole and in tiles, where a small far car keeps its pixels), every such image
    (one per `keys` entry, default one per prompt) in one call; its detections at `least` or
    more then stand for that caption's, in `scored` in place; → the captions they stand for.
    A detector without a close read leaves them as they are, and so does a close read that
    finds nothing of it."""
    asks = [
        k
        for k, expression in expressions.items()
        if looks_closer_for(detector, expression.category)
        and not keep_candidates(expression, scored[k])
    ]
    if not asks:
        return set()
    closely = detector.detect_closely
    key_of = {k: (keys[k] if keys is not None else f"#{k}") for k in asks}
    images = {key_of[k]: prompts[k].image for k in asks}
    seen = dict(zip(images, closely(list(images.values())), strict=True))
    closer = set()
    for k in asks:
        again = [d for d in seen[key_of[k]] if d.score >= least]
        if keep_candidates(expressions[k], again):
            scored[k] = again
            closer.add(k)
    return closer


def _find_indoors(
    finder: IndoorFinder | None,
    prompts: Sequence[PendingDetection],
    scored: dict[int, list[Detection]],
    expressions: dict[int, ReferringExpression],
) -> dict[int, Detection]:
    """The finder's detections of each caption's indoor categories that its detections lack
    (`missing_categories`), added to `scored` in place, all looked for in one `find_batch`;
    → those detections by id (they stand as found: nothing reads them again)."""
    if finder is None:
        return {}
    classes = getattr(finder, "classes", None)
    asks = {k: missing_categories(expressions[k], scored[k], classes) for k in expressions}
    asks = {k: c for k, c in asks.items() if c}
    if not asks:
        return {}
    found = finder.find_batch(
        [FindRequest(prompts[k].image, c, detector_proposals(scored[k])) for k, c in asks.items()]
    )
    out: dict[int, Detection] = {}
    for k, extra in zip(asks, found, strict=True):
        scored[k] = [*scored[k], *extra]
        out |= {id(d): d for d in extra}
    return out


def detector_proposals(
    detections: Sequence[Detection],
) -> tuple[tuple[float, float, float, float], ...]:
    """An image's detections of any class as the finder's class-agnostic proposals (a
    bookshelf may be detected as an oven), the likeliest `MAX_DETECTOR_PROPOSALS`."""
    ranked = sorted(detections, key=lambda d: -d.score)[:MAX_DETECTOR_PROPOSALS]
    return tuple(d.box for d in ranked)


def prompt_boxes(
    batch: Sequence[PreparedInput],
) -> dict[tuple[str, bytes], list[tuple[tuple[float, float, float, float], str]]]:
    """The box prompts of each image in `batch` (by `image_key` and intrinsics) whose caption
    names a table category: (box, category) pairs, the ground contacts the client gave."""
    out: dict[tuple[str, bytes], list[tuple[tuple[float, float, float, float], str]]] = {}
    for item in batch:
        category = prompt_category(item.label)
        if item.image_key is None or item.box_2d is None or item.detected or category is None:
            continue
        out.setdefault((item.image_key, item.K_image.tobytes()), []).append((item.box_2d, category))
    return out


def share_ground(batch: list[PreparedInput]) -> list[PreparedInput]:
    """`batch` with each image's ground plane shared among its prompts (the same `image_key`
    and intrinsics), after `detect_pending`:

    - without a plane in the request, a prompt gets the plane the detector estimated for
      another prompt of its image, else the one its image's box prompts estimate when two or
      more of them stand on the ground (`ground_from_detections` of the prompt boxes and the
      categories their captions name: the client's boxes are detections too);
    - with the request's plane, two or more ground-standing box prompts refit its pitch with
      its camera height held (`known_height`; the road's slope and the car's pitch under the
      camera are what a fixed rig's plane does not know), for a plane with no roll.

    Box prompts' own boxes, captions' candidates and everything else are unchanged."""
    given = prompt_boxes(batch)
    groups: dict[tuple[str, bytes, bytes], list[int]] = {}
    for i, item in enumerate(batch):
        if item.image_key is not None and item.task == "ground":
            plane = b"" if item.ground_plane is None else item.ground_plane.tobytes()
            groups.setdefault((item.image_key, item.K_image.tobytes(), plane), []).append(i)
    out = list(batch)
    for (key, camera, _), idx in groups.items():
        first = batch[idx[0]]
        found = [e for i in idx if (e := batch[i].ground_estimate) is not None]
        estimate = found[0] if found else None
        known = None if first.ground_plane is None else _rig_height(first.ground_plane)
        if estimate is None and (first.ground_plane is None or known is not None):
            estimate = ground_from_detections(
                [], first.K_image, first.image_size[1], 0.0, given.get((key, camera), ()), known
            )
        if estimate is None:
            continue
        for i in idx:
            if batch[i].ground_estimate is None:
                out[i] = replace(batch[i], ground_estimate=estimate)
    return out


MAX_ROLL = 0.05  # sin of ~3°: a plane tilted sideways more than this keeps its own pitch


def _rig_height(plane: np.ndarray) -> float | None:
    """The camera's height above a request's plane (a, b, c, d), or None where the plane is
    rolled (its normal's x part above MAX_ROLL) and a pitch alone cannot describe it."""
    normal, distance = normalise_plane(torch.from_numpy(plane))
    if abs(float(normal[0])) > MAX_ROLL or float(normal[1]) <= 0:
        return None
    return float(distance)


def point_region(
    point: Sequence[float],
    K: np.ndarray,
    text: str,
    image_size: tuple[int, int],
    plane: Sequence[float] | np.ndarray | None,
) -> tuple[float, float, float, float] | None:
    """The box prompt read around a point prompt that no detection contains: centred on the
    point, as wide as the caption's category's prior (L + W) / 2 (the size table, or
    FALLBACK_SIZE; a mean over the views) and as tall as its H, both at the depth Z where the
    point's ray is H / 2 above the ground (`depth_at_height`: the request's or estimated
    `plane`): w = fx (L + W) / 2 / Z, h = fy H / Z, clipped to the image. None without a plane,
    where the ray never is that high, or where the box would
    be taller than the image (an object whose centre is near the camera's height: the depth is
    ill-posed) or under MIN_POINT_REGION_PX."""
    if plane is None:
        return None
    length, height, width = prompt_size_prior(text) or FALLBACK_SIZE
    ground = torch.tensor(tuple(plane), dtype=torch.float64)
    z = float(
        depth_at_height(
            torch.tensor(point, dtype=torch.float64),
            torch.as_tensor(K, dtype=torch.float64),
            ground,
            torch.tensor(height / 2, dtype=torch.float64),
        )
    )
    if not np.isfinite(z):
        return None
    u, v = (float(c) for c in point)
    half_w = K[0, 0] * (length + width) / 2 / z / 2
    half_h = K[1, 1] * height / z / 2
    if 2 * half_h > image_size[1]:  # nearer than the whole frame: the depth says nothing
        return None
    x1, x2 = max(u - half_w, 0.0), min(u + half_w, float(image_size[0]))
    y1, y2 = max(v - half_h, 0.0), min(v + half_h, float(image_size[1]))
    if x2 - x1 < MIN_POINT_REGION_PX or y2 - y1 < MIN_POINT_REGION_PX:
        return None
    return (x1, y1, x2, y2)


def _caption_candidates(
    item: GroundingInput,
    config: LLMI3DConfig,
    tokenizer: Tokenizer,
    detector: Detector,
    found_in: Sequence[Detection] | None = None,
    estimate: GroundEstimate | None = None,
    finder: IndoorFinder | None = None,
) -> tuple[Detection | None, ReferringPlan]:
    """`caption_candidates` of the detector's detections of `item`'s image (one read, or
    `found_in` where the image was read already), with the `finder`'s as `detect_pending`
    adds them."""
    found_in = detector.detect(item.image) if found_in is None else found_in
    least = prompt_least_score(detector, "caption")
    expression = parse_caption(item.text)
    scored = {0: [d for d in found_in if d.score >= least]}
    pending = PendingDetection(item.image, item.text, None)
    closer = _look_closer(detector, [pending], scored, {0: expression}, least)
    indoors = _find_indoors(finder, [pending], scored, {0: expression})

    def refine(found: Sequence[Detection]) -> list[Detection]:
        again = refine_pairs(detector, [(item.image, d) for d in found if id(d) not in indoors])
        read = iter(again)
        return [indoors[id(d)] if id(d) in indoors else next(read) for d in found]

    return caption_candidates(
        item, scored[0], refine, config, tokenizer, estimate, expression, bool(closer)
    )


def caption_candidates(
    item: GroundingInput,
    detections: Sequence[Detection],
    refine: Callable[[Sequence[Detection]], list[Detection]],
    config: LLMI3DConfig,
    tokenizer: Tokenizer,
    estimate: GroundEstimate | None = None,
    expression: ReferringExpression | None = None,
    looked_closer: bool = False,
) -> tuple[Detection | None, ReferringPlan]:
    """A caption's detections (those above the caption score): the one today's rule picks
    (`choose_detection`: the top-scoring of its category) and the plan that grounds every
    candidate as a box prompt (`model.pipeline.referring.plan_caption`). The candidates stand
    as the whole image's read found them: the one the caption resolves to is read again
    zoomed after its resolution (`Grounder._choose`). Only where the plan has no candidate
    does today's pick stand for the caption, and then `refine` reads it again (zoomed) here.
    A detector that reads a whole batch at once gives its detections of the image here too;
    `estimate` is the image's estimated ground plane, which every candidate's box then uses;
    `expression` the caption already parsed (`parse_caption`), if it was; `looked_closer`:
    the detections are the detector's close read (`_look_closer`)."""
    top = choose_detection(detections, item.text)

    def read(d: Detection, text: str) -> PreparedInput:
        return detected_read(item, d.box, text, config, tokenizer, estimate)

    expression = parse_caption(item.text) if expression is None else expression
    plan = plan_caption(expression, detections, item.image, read, looked_closer)
    found = top if top is None or plan.reads else refine([top])[0]
    return found, plan


def detected_read(
    item: GroundingInput,
    box: tuple[float, float, float, float],
    text: str,
    config: LLMI3DConfig,
    tokenizer: Tokenizer,
    estimate: GroundEstimate | None,
) -> PreparedInput:
    """A detection's `box` of `item`'s image read as a box prompt for `text`, as every caption
    and question candidate is read: the detector's box (`detected`: no client box for the
    network's prompt), on the image's estimated ground (`image_ground`), if any."""
    boxed = dataclasses.replace(item, text=text, box_2d=box, point_2d=None, history=())
    prepared = prepare_input(boxed, config, tokenizer)
    return dataclasses.replace(prepared, detected=True, ground_estimate=estimate)


def moved_to(
    read: PreparedInput, image: np.ndarray, box: tuple[float, float, float, float]
) -> PreparedInput:
    """`read` (a box prompt on `image`) with its prompt geometry on `box` instead: the box, its
    region crop and numbers; the network's inputs (its visual prompt) as they were."""
    return replace(read, **_prompt_geometry(image, read.K_image, box, None, read.label))


def image_ground(
    detections: Sequence[Detection],
    K: np.ndarray,
    image_height: int,
    plane: np.ndarray | None,
    detector: Any,
) -> GroundEstimate | None:
    """The ground an image's `detections` give a request whose plane is `plane`
    (`ground_from_detections`, at the detector's caption score): the whole plane where it
    gives none, a rig's plane's pitch (its height held, `_rig_height`), and None for a rolled
    plane, which a pitch alone cannot describe."""
    known = None if plane is None else _rig_height(plane)
    if plane is not None and known is None:
        return None
    least = ground_least_score(detector)
    return ground_from_detections(detections, K, image_height, least, known_height=known)


def _prompt_geometry(
    image: np.ndarray,
    K: np.ndarray,
    box_2d: Sequence[float] | None,
    point_2d: Sequence[float] | None,
    text: str,
) -> dict[str, Any]:
    """The `PreparedInput` fields that carry the prompt's geometry (already checked)."""
    prior = prompt_size_prior(text)
    out: dict[str, Any] = {"size_prior": prior}
    if point_2d is not None:
        out["point_2d"] = (float(point_2d[0]), float(point_2d[1]))
    if box_2d is not None:
        box = tuple(float(v) for v in box_2d)
        out["box_2d"] = box
        out["region_crop"] = crop_region(image, box)
        out["region_numbers"] = box_numbers(box, np.asarray(K, dtype=np.float64), prior)
    return out
