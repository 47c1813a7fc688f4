"""Training inputs: one sample → `PreparedInput` with its `TrainingTargets` (head-space targets,
the object-level depth map and the text labels `LLMI3D.loss` compares against), through the same
canvas and tokenizer path as serving (`model/pipeline/processor.py`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import cv2
import numpy as np
import torch
from torch import Tensor

from model.data.types import GroundingSample, ObjectAnnotation
from model.network.config import LLMI3DConfig
from model.network.heads import cell_offsets, centre_cells, encode_targets
from model.network.inputs import PreparedInput, Task, TrainingTargets
from model.network.llmi3d import IGNORE_INDEX
from model.network.text3d import format_box_text
from model.network.tokenizer import Tokenizer
from model.pipeline.processor import Canvas, check_K, check_length, prepare_canvas, prompt_ids


def _object_depth_canvas(
    objects: Sequence[ObjectAnnotation],
    depth_map: np.ndarray | None,
    image_size: tuple[int, int],
    canvas: Canvas,
    side: int,
) -> np.ndarray:
    """Object-level metric depth on the HR canvas (side, side), 0 where no object.

    From the scene's depth map when it has one (nearest-neighbour letterbox), else painted from
    the objects' 2D boxes, far to near so the nearer object wins where boxes overlap.
    """
    sx, sy, pad_x, pad_y = canvas.letterbox
    width, height = image_size
    new_w, new_h = round(width * sx), round(height * sy)
    out = np.zeros((side, side), dtype=np.float32)
    px, py = int(pad_x), int(pad_y)
    if depth_map is not None:
        if depth_map.shape != (height, width):
            raise ValueError(f"depth_map must be {(height, width)}, got {depth_map.shape}")
        resized = cv2.resize(
            depth_map.astype(np.float32), (new_w, new_h), interpolation=cv2.INTER_NEAREST
        )
        out[py : py + new_h, px : px + new_w] = resized
        return out
    for obj in sorted(objects, key=lambda o: -float(o.center[2])):
        if float(obj.center[2]) <= 0:
            continue
        x1, y1, x2, y2 = (float(v) for v in obj.bbox_2d)
        c1, r1 = math.floor(x1 * sx + pad_x), math.floor(y1 * sy + pad_y)
        c2, r2 = math.ceil(x2 * sx + pad_x), math.ceil(y2 * sy + pad_y)
        out[max(r1, 0) : max(r2, 0), max(c1, 0) : max(c2, 0)] = float(obj.center[2])
    return out


def prepare_training_input(
    sample: GroundingSample, config: LLMI3DConfig, tokenizer: Tokenizer
) -> PreparedInput:
    """Inputs + targets for one sample, through the same canvas/tokenizer path as `prepare`."""
    scene = sample.scene
    if not 0 <= sample.target < len(scene.objects):
        raise ValueError(
            f"target {sample.target} is not an object index (0..{len(scene.objects) - 1})"
        )
    task: Task = "vqa" if sample.kind == "vqa" else "ground"
    if task == "vqa" and sample.answer is None:
        raise ValueError("a vqa sample needs an answer")
    canvas = prepare_canvas(scene.image, scene.K, sample.box_2d, sample.point_2d, config)
    obj = sample.object
    K_canvas = torch.from_numpy(canvas.K)[None]  # (1, 3, 3) float64
    boxes = {
        "center": torch.as_tensor(np.asarray(obj.center, dtype=np.float64))[None],
        "size": torch.as_tensor(np.asarray(obj.size, dtype=np.float64))[None],
        "rotation": torch.as_tensor(np.asarray(obj.rotation, dtype=np.float64))[None],
    }
    canvas_size = (float(config.hr_size), float(config.hr_size))
    head = {
        k: v[0].numpy() for k, v in encode_targets(boxes, K_canvas, canvas_size, config).items()
    }

    prompt = prompt_ids(tokenizer, config, sample.text, ())
    answer = tokenizer.encode(sample.answer) if task == "vqa" else []
    if config.box_decoding == "query":
        generated = [*answer, tokenizer.pos_id]  # supervised next tokens
        ids = [*prompt, *generated, tokenizer.query_id]
    else:
        box_text = tokenizer.encode(format_box_text(head, config))
        generated = [*answer, tokenizer.pos_id, *box_text, tokenizer.eos_id]
        ids = [*prompt, *generated]
    if task == "ground":
        generated = [] if config.box_decoding == "query" else generated[1:]  # <pos> is an input
    check_length(len(ids), 0, config)
    labels = np.full(len(ids), IGNORE_INDEX, dtype=np.int64)
    # Position t predicts ids[t + 1]: the generated span ends one before the tail's last input.
    end = len(ids) - 1 if config.box_decoding == "query" else len(ids)
    start = end - len(generated)
    labels[start - 1 : end - 1] = generated

    depth_canvas = _object_depth_canvas(
        scene.objects,
        scene.depth_map,
        (scene.image.shape[1], scene.image.shape[0]),
        canvas,
        config.hr_size,
    )
    grid = cv2.resize(
        depth_canvas, (config.hr_grid, config.hr_grid), interpolation=cv2.INTER_NEAREST
    )
    fx = float(canvas.K[0, 0])
    with np.errstate(divide="ignore", invalid="ignore"):
        d_v = grid * (config.virtual_fx / fx) * (config.hr_size / config.virtual_width)
        depth_target = np.where(grid > 0, np.log(d_v), np.nan).astype(np.float32)

    dense: dict[str, object] = {}
    if config.dense_heads:
        dense = _dense_training_targets(
            scene.objects, sample.target, K_canvas, canvas.letterbox, config
        )
    height, width = scene.image.shape[:2]
    return PreparedInput(
        hr_image=canvas.hr,
        lr_image=canvas.lr,
        K=canvas.K,
        K_image=check_K(scene.K),
        image_size=(width, height),
        letterbox=canvas.letterbox,
        token_ids=np.asarray(ids, dtype=np.int64),
        task=task,
        label=sample.text,
        targets=TrainingTargets(
            head=head,
            depth_map=depth_target,
            text_labels=labels,
            **dense,  # type: ignore[arg-type]
        ),
    )


# With dense_assign="box", the cells inside this central fraction of an object's 2D box (per
# side) are its cells, as FCOS's centre sampling: border cells see mostly background.
_INNER_BOX = 0.7


def _dense_training_targets(
    objects: Sequence[ObjectAnnotation],
    target: int,
    K_canvas: Tensor,
    letterbox_params: tuple[float, float, float, float],
    config: LLMI3DConfig,
) -> dict[str, object]:
    """`TrainingTargets` fields for the dense heads.

    Every object in front of the camera owns its centre cell (`dense_assign="center"`) or the
    cells whose centres lie in the inner part of its 2D box (`"box"`; the centre cell when
    none does); objects are painted far to near, so the nearest wins a shared cell. At each
    owned cell the target is the owner's head space, (u, v) as the offset from that cell."""
    g = config.hr_grid
    keep = [i for i, o in enumerate(objects) if float(o.center[2]) > 0 and np.all(o.size > 0)]
    kept = [objects[i] for i in keep]
    boxes = {
        name: torch.from_numpy(np.stack([getattr(o, name) for o in kept]).astype(np.float64))
        for name in ("center", "size", "rotation")
    }
    canvas_size = (float(config.hr_size), float(config.hr_size))
    head = encode_targets(boxes, K_canvas.expand(len(keep), 3, 3), canvas_size, config)
    centre = centre_cells(head["uv"], g)  # (N,)
    sx, sy, pad_x, pad_y = letterbox_params
    centres = (np.arange(g) + 0.5) * (config.hr_size / g)  # cell centres, canvas px
    owner = np.full((g, g), -1, dtype=np.int64)  # row in `keep` per cell
    for row in sorted(range(len(keep)), key=lambda r: -float(boxes["center"][r, 2])):
        inside = np.zeros((g, g), dtype=bool)
        if config.dense_assign == "box":
            x1, y1, x2, y2 = (float(v) for v in kept[row].bbox_2d)
            mx, my = (x1 + x2) / 2, (y1 + y2) / 2
            hw, hh = (x2 - x1) * _INNER_BOX / 2, (y2 - y1) * _INNER_BOX / 2
            cols = np.abs(centres - ((mx * sx) + pad_x)) <= hw * sx
            rows_in = np.abs(centres - ((my * sy) + pad_y)) <= hh * sy
            inside = rows_in[:, None] & cols[None, :]
        if not inside.any():
            inside.flat[int(centre[row])] = True
        owner[inside] = row
    cells = np.flatnonzero(owner >= 0)  # (M,) h·w indices
    rows = owner.flat[cells]
    at_cell = {k: v[rows].float().numpy() for k, v in head.items()}
    at_cell["uv"] = cell_offsets(head["uv"][rows], torch.from_numpy(cells), g).float().numpy()
    owned_by_target = rows == keep.index(target) if target in keep else np.zeros(len(cells), bool)
    return {
        "dense_cells": cells.astype(np.int64),
        "dense_head": at_cell,
        "dense_target": owned_by_target,
    }
