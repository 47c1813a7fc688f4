"""The model-facing inference API: batched 3D grounding and step-wise VQA (DESIGN sections 2, 7).

`Grounder` wraps an `LLMI3D` for serving (docs/ARCHITECTURE.md, "Model-facing inference API"):

- `prepare(item)`: CPU only, thread-safe, touches no model state. Validates the prompt, draws the
  visual prompt (box / point) on a copy of the image, letterboxes it to the HR and LR canvases
  (cv2.INTER_AREA), maps K into the HR canvas and tokenizes the chat prompt.
- `ground(batch)`: one forward pass for the whole batch; boxes come back in the original image's
  pixels and camera (a letterbox is a 2D similarity: the 3D box is the same, (u, v) maps back).
- `start` / `step` / `answer`: greedy VQA generation with one KV cache per `Generation`; `step`
  stacks the live caches (`KVCache.stack`), runs one batched decoding step and splits them back,
  so sessions join and leave between steps (continuous batching). When a generation emits
  `<pos>`, its next input is the 3D Query and that step's hidden state gives the box.

`prepare` is the processor's `prepare_input` (model/pipeline/processor.py); training inputs with
their targets are `model/training/targets.py`'s `prepare_training_input`.

With `box_decoding="text"` (the Text3D baseline) the box is generated as text after `<pos>` and
parsed (model/network/text3d.py); `ground` then runs the generation loop.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from torch import Tensor

from model import geometry
from model.geometry.box_fit import (
    SIGMA_BOX,
    allocentric_yaw,
    box_iou_2d,
    box_residual,
    clip_extent,
    fit_box,
    projected_extent,
)
from model.geometry.ground_plane import (
    SIGMA_ANGLE,
    ground_contact_scale,
    rest_on_plane,
    scale_boxes,
)
from model.geometry.size_priors import SYNTHETIC_SIZES, plausible_size
from model.language.vocabulary import prompt_category
from model.loaders.checkpoint import CHECKPOINT_DIR, resolve_checkpoint
from model.network.config import CONFIGS, LLMI3DConfig
from model.network.heads import decode_boxes, head_dims
from model.network.inputs import PreparedInput
from model.network.llmi3d import LLMI3D
from model.network.lora import merge_lora
from model.network.tokenizer import Tokenizer
from model.pipeline.detector import Detection, Detector, batch_detection, refine_pairs
from model.pipeline.detectors import load_detector
from model.pipeline.generation import GenerationMixin
from model.pipeline.imagenet_kinds import classify
from model.pipeline.indoor_finder import IndoorFinder, finder_classes
from model.pipeline.prediction import Box3DPrediction
from model.pipeline.processor import (
    ESTIMATE_GROUND_FOR_BOXES,
    GroundingInput,
    detect_pending,
    detected_read,
    moved_to,
    prepare_input,
    share_ground,
)
from model.pipeline.referring import (
    ReferringPlan,
    Resolution,
    lands_on_another,
    resolve_plan,
)
from model.pipeline.region_reader import BINS, RegionModel, load_region, yaw_hypotheses

logger = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class CaptionChoice:
    """A caption resolved among its candidates (`Grounder._choose`)."""

    resolution: Resolution
    order: list[int]  # the candidates to return, the chosen first (empty: none is)
    predictions: list[Box3DPrediction]  # each candidate's box, the chosen one's read again
    detection: Detection | None  # the chosen candidate's 2D box, read again zoomed


# Config fields that change no weight and may differ from the card at inference time.
INFERENCE_SETTINGS = ("dense_window", "query_region")
# Box prompts (`Grounder._fit_boxes`, model/geometry/box_fit.py), chosen on the synthetic selection
# seeds: the heads' own box is trusted when its projection overlaps the prompt box at least
# TRUST_IOU, their depth then weighs with log-sigma SIGMA_DEPTH_TRUSTED against the box; a fit
# that overlaps its prompt less than MIN_PROMPT_IOU is refitted with a tight width.
TRUST_IOU = 0.3
SIGMA_DEPTH_TRUSTED = 0.15
MIN_PROMPT_IOU = 0.5
SIGMA_WIDTH = (
    0.3  # the box width is fitted loosely: it depends on the yaw (model/geometry/box_fit.py)
)
# A box prompt's yaw: the region reader's hypothesis that fits the prompt box best
# (`Grounder._choose_yaw`).
YAW_HYPOTHESES = True
Task = Literal["ground", "vqa"]


class Grounder(GenerationMixin):
    """Batched 3D grounding and step-wise VQA over one `LLMI3D` (see the module docstring)."""

    def __init__(
        self,
        model: LLMI3D,
        name: str | None = None,
        device: str | torch.device = "cpu",
        num_threads: int | None = None,
        dtype: str | torch.dtype | None = None,
    ) -> None:
        """`dtype` bfloat16 / float16: the model runs under autocast in it (the paper-scale
        model's backbones and LLM are also stored in it, model/loaders/build.py)."""
        if num_threads is not None:
            if isinstance(num_threads, bool) or not isinstance(num_threads, int) or num_threads < 1:
                raise ValueError(f"num_threads must be a positive int, got {num_threads!r}")
            torch.set_num_threads(num_threads)
        self.device = torch.device(device)
        self.model = model.to(self.device)
        # The prompted region's pretrained reader (model/pipeline/region_reader.py): yaw and size
        # for box
        # prompts, whose translation then fits the prompt box (model/geometry/box_fit.py).
        self.region: RegionModel | None = None
        # The 2D detector that gives captions and points a box to fit (model/pipeline/detector.py).
        self.detector: Detector | None = None
        # Boxes of indoor categories the detector lacks, from the region reader's ImageNet head
        # (model/pipeline/indoor_finder.py), for captions naming one.
        self.finder: IndoorFinder | None = None
        # Whether a box prompt without a plane also runs the detector to estimate one
        # (`prepare_input`'s estimate_ground).
        self.estimate_ground = ESTIMATE_GROUND_FOR_BOXES
        # Whether the prompts of one image in a batch share its ground plane, their box prompts
        # standing as its ground contacts (`share_ground`): one request's boxes then move
        # another's plane, so only for a single-tenant server (one robot's frames); off.
        self.share_ground = False
        self.config: LLMI3DConfig = model.config
        self.tokenizer: Tokenizer = model.tokenizer
        self.name = name or f"llmi3d-{self.config.name}"
        self.dtype = parse_dtype(dtype)
        # How VQA answers are written (the model card's `vqa_answers`): "generated" by the LLM,
        # or "structured" from the 3D boxes of the objects the question names
        # (model/pipeline/scene_qa.py; needs the 2D detector).
        self.vqa_answers: str = "generated"

    @contextlib.contextmanager
    def _inference(self) -> Iterator[None]:
        """inference_mode, under autocast when the Grounder runs in a 16-bit dtype."""
        half = self.dtype != torch.float32
        with torch.inference_mode(), torch.autocast(self.device.type, self.dtype, enabled=half):
            yield

    @classmethod
    def from_pretrained(
        cls,
        name_or_path: str | Path,
        device: str = "cpu",
        num_threads: int | None = None,
        dtype: str | torch.dtype | None = None,
        detector_threads: int = 1,
    ) -> Grounder:
        """A registry name (`tiny`, `small`: seeded random init; a name with a shipped checkpoint
        `model/checkpoints/<name>.safetensors`: its weights), a path to a .safetensors file, or
        a LLaVA-1.5 folder (served as `llmi3d-7b` built from it, model/loaders).

        The model is put in eval mode with LoRA merged, ready to serve. A model with a region
        reader also gets the 2D detector, reading `detector_threads` windows of an image at once
        (`model.pipeline.detector.Detector`).
        """
        from model.loaders.build import build_model, config_for_folder, load_served_checkpoint
        from model.loaders.llava import is_llava_folder

        path = Path(name_or_path)
        name_or_path = str(name_or_path)
        shipped = CHECKPOINT_DIR / f"{name_or_path}.safetensors"
        storage = parse_dtype(dtype)
        region, answers = None, None
        if (checkpoint := resolve_checkpoint(name_or_path)) is not None:
            model, name, region, answers = load_served_checkpoint(checkpoint, storage)
        elif path.is_dir() and is_llava_folder(path):
            config = config_for_folder(path)
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(config.seed)
                model = build_model(config, dtype=storage)
            name = config.name  # "llmi3d-7b"
        elif name_or_path in ("tiny", "small"):
            config = LLMI3DConfig.from_name(name_or_path)
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(config.seed)
                model = LLMI3D(config)
            name = f"llmi3d-{config.name}"
        elif name_or_path in CONFIGS:
            raise FileNotFoundError(
                f"model {name_or_path!r} has no checkpoint at {shipped}; train one "
                "(`llmi3d train`), pass a .safetensors path, or use 'tiny' / 'small' "
                "(random init)"
            )
        else:
            known = sorted({*CONFIGS, *(p.stem for p in CHECKPOINT_DIR.glob("*.safetensors"))})
            raise ValueError(f"unknown model {name_or_path!r}: not a file and not one of {known}")
        model.eval()
        merge_lora(model)
        for p in model.parameters():
            p.requires_grad_(False)
        grounder = cls(model, name=name, device=device, num_threads=num_threads, dtype=storage)
        if region is not None:
            grounder.region = load_region(region).to(grounder.device)
            grounder.detector = load_detector(parallel=detector_threads)
            classes = finder_classes(grounder.detector)
            grounder.finder = IndoorFinder(grounder.region.backbone, classes=classes)
        if answers == "structured" and grounder.detector is not None:
            grounder.vqa_answers = "structured"
        return grounder

    # ------------------------------------------------------------------------- preparation

    def reconfigure(self, **changes: Any) -> None:
        """Change inference-only settings (`INFERENCE_SETTINGS`: they alter no weight), e.g.
        `reconfigure(dense_window=0)` to compare read-outs of one trained model."""
        bad = sorted(set(changes) - set(INFERENCE_SETTINGS))
        if bad:
            raise ValueError(f"{bad} cannot change after training; these can: {INFERENCE_SETTINGS}")
        new = self.config.replace(**changes)
        holders = [m for m in self.model.modules() if getattr(m, "config", None) is self.config]
        for module in holders:
            module.config = new
        self.config = new

    def prepare(self, item: GroundingInput) -> PreparedInput:
        """Validate, draw the visual prompt, letterbox, tokenize (CPU, thread-safe). A detector
        that reads in batches (`detect_batch`: the COCO one) is left to `ground`, which looks
        for all of a batch's caption and point boxes in one batched forward."""
        later = self.detects_in_batches
        detector = None if later else self.detector
        finder = None if detector is None else self.finder
        return prepare_input(
            item, self.config, self.tokenizer, detector, later, self.estimate_ground, finder
        )

    @property
    def detects_in_batches(self) -> bool:
        """Whether `ground` runs the 2D detector over each batch (`detect_pending`): a detector
        with `detect_batch`, unless $LLMI3D_BATCH_DETECTION is 0 (then each prompt is detected
        in `prepare`, in the preprocessing pool when serving: bench/caption_batching.py)."""
        return hasattr(self.detector, "detect_batch") and batch_detection()

    # ------------------------------------------------------------------------- grounding

    def ground(self, batch: list[PreparedInput]) -> list[Box3DPrediction]:
        """One box per input, in the original image's pixels and camera frame.

        A caption with candidates (`PreparedInput.referring`) is grounded as its candidates'
        box-prompt reads, in the same forward pass as the rest of the batch, and resolved
        (`model.pipeline.referring.resolve_plan`): its box is the chosen candidate's, with the
        others of the category as `alternatives` and the explanation as `resolution`."""
        if not batch:
            return []
        for item in batch:
            if item.task != "ground":
                raise ValueError(f"ground() takes task 'ground' inputs, got {item.task!r}")
        batch = self.detect_pending(batch)
        rows: list[PreparedInput] = []
        spans: list[tuple[int, int]] = []
        for item in batch:
            reads = item.referring.reads if item.referring is not None else ()
            if item.ground_estimate is not None:  # the caption's image's plane, for each read
                reads = tuple(
                    dataclasses.replace(r, ground_estimate=item.ground_estimate) for r in reads
                )
            spans.append((len(rows), len(reads) or 1))
            rows += reads or (item,)
        predictions, heads = self._grounded(rows)
        captions = [i for i, item in enumerate(batch) if item.referring is not None]
        choices = iter(
            self._choose(
                [batch[i].referring for i in captions],  # type: ignore[misc]
                [rows[spans[i][0] : sum(spans[i])] for i in captions],
                [predictions[spans[i][0] : sum(spans[i])] for i in captions],
                None if heads is None else [heads[spans[i][0] : sum(spans[i])] for i in captions],
            )
        )
        return [
            self._resolved(item, next(choices))
            if item.referring is not None
            else predictions[start]
            for item, (start, _) in zip(batch, spans, strict=True)
        ]

    def _choose(
        self,
        plans: Sequence[ReferringPlan],
        reads: Sequence[Sequence[PreparedInput]],
        predictions: Sequence[Sequence[Box3DPrediction]],
        heads: Sequence[Sequence[Box3DPrediction]] | None = None,
    ) -> list[CaptionChoice]:
        """Each caption plan resolved on its reads' boxes (`resolve_plan`: the candidates as
        the whole image's read found them); then each chosen candidate alone read again zoomed
        (`refine_pairs`, all of them in one detector call) and, where that moved its box, its
        box fitted again to the zoomed box (`_refit`): the box returned is the zoomed read's,
        the others stand as read. The choice is not revisited on the new box. `heads`: each
        read's box from the heads before the prompt geometry (`_heads`); without them (boxes
        decoded as text) the moved reads go through the network again."""
        resolved = [
            resolve_plan(plan, boxes if plan.reads else [])
            for plan, boxes in zip(plans, predictions, strict=True)
        ]
        again = [
            k
            for k, (plan, (_, order)) in enumerate(zip(plans, resolved, strict=True))
            if order and plan.image is not None and self.detector is not None
        ]
        found = [plans[k].detections[resolved[k][1][0]] for k in again]
        # Requests of one image share its detections (`detect_pending`): each detection is
        # read again once, and each distinct read of it grounded once.
        pairs = {id(d): (plans[k].image, d) for k, d in zip(again, found, strict=True)}
        zoomed = dict(zip(pairs, refine_pairs(self.detector, list(pairs.values())), strict=True))
        # A re-read onto another candidate's object keeps the whole image's box: the caption
        # chose this object, not that one.
        refined = [
            d if lands_on_another(zoomed[id(d)], d, plans[k].detections) else zoomed[id(d)]
            for k, d in zip(again, found, strict=True)
        ]
        rows: dict[tuple[object, ...], PreparedInput] = {}
        fitted_from: list[Box3DPrediction] = []  # each row's heads' box, where there are heads
        keys: dict[int, tuple[object, ...]] = {}
        for k, d, old in zip(again, refined, found, strict=True):
            if d.box == old.box:
                continue
            index = resolved[k][1][0]
            read, image = reads[k][index], plans[k].image
            assert image is not None
            keys[k] = key = (id(old), *_read_key(read))
            if key in rows:
                continue
            if heads is None:
                rows[key] = self._read_again(read, image, d)
            else:
                rows[key] = moved_to(read, image, d.box)
                fitted_from.append(heads[k][index])
        moved = list(rows.values())
        if not moved:
            refits: list[Box3DPrediction] = []
        elif heads is None:
            refits = self._ground_rows(moved)
        else:
            refits = self._geometry(moved, fitted_from)
        by_key = dict(zip(rows, refits, strict=True))
        boxes = {k: by_key[key] for k, key in keys.items()}
        detections = dict(zip(again, refined, strict=True))
        out = []
        for k, ((resolution, order), grounded) in enumerate(
            zip(resolved, predictions, strict=True)
        ):
            grounded = list(grounded)
            if k in boxes:
                grounded[order[0]] = boxes[k]
            out.append(CaptionChoice(resolution, order, grounded, detections.get(k)))
        return out

    def _read_again(
        self, read: PreparedInput, image: np.ndarray, found: Detection
    ) -> PreparedInput:
        """`read` (a caption candidate's box prompt) on `found`'s box instead, its visual
        prompt drawn again."""
        plane = None if read.ground_plane is None else tuple(float(v) for v in read.ground_plane)
        item = GroundingInput(image=image, K=read.K_image, text=read.label, ground_plane=plane)
        return detected_read(
            item, found.box, read.label, self.config, self.tokenizer, read.ground_estimate
        )

    def detect_pending(self, batch: list[PreparedInput]) -> list[PreparedInput]:
        """The batch's pending prompts' 2D boxes and caption candidates
        (`model.pipeline.processor.detect_pending`), then the vehicle kinds its captions ask
        for (`read_kinds`): what `ground` runs before its forward pass. With `share_ground`
        the prompts of one image also share its ground plane (`share_ground`)."""
        batch = detect_pending(
            batch, self.detector, self.config, self.tokenizer, self.finder, self.share_ground
        )
        if self.share_ground:
            batch = share_ground(batch)
        return self.read_kinds(batch)

    def read_kinds(self, batch: list[PreparedInput]) -> list[PreparedInput]:
        """Every caption plan's vehicle crops (`ReferringPlan.kind_crops`: a caption naming a
        vehicle kind) classified by the region reader's ImageNet head, all the batch's crops in
        one forward (`model.pipeline.imagenet_kinds.classify`), into `ReferringPlan.kinds`.
        Without a region reader the kinds stay unread (the detector's labels decide)."""
        todo = [i for i, item in enumerate(batch) if _unread_kinds(item.referring)]
        if not todo or self.region is None:
            return batch
        plans = [batch[i].referring for i in todo]
        crops = [c for p in plans for c in p.kind_crops if c is not None]  # type: ignore[union-attr]
        scores = iter(classify(self.region.backbone, crops))
        out = list(batch)
        for i, plan in zip(todo, plans, strict=True):
            assert plan is not None
            kinds = tuple(None if c is None else next(scores) for c in plan.kind_crops)
            read = dataclasses.replace(plan, kind_crops=(), kinds=kinds)
            out[i] = dataclasses.replace(batch[i], referring=read)
        return out

    @staticmethod
    def _resolved(item: PreparedInput, choice: CaptionChoice) -> Box3DPrediction:
        """A caption's box from its candidates' boxes (or, with none, its own marked not
        found)."""
        explained = choice.resolution.as_dict()
        if choice.detection is not None:  # the 2D box the chosen object was grounded from
            explained["box_2d"] = choice.detection.box
        if not choice.order:
            return dataclasses.replace(
                choice.predictions[0], label=item.label, resolution=explained, found=False
            )
        chosen, *others = (choice.predictions[i] for i in choice.order)
        return dataclasses.replace(
            chosen, label=item.label, resolution=explained, alternatives=tuple(others)
        )

    def _ground_rows(self, batch: list[PreparedInput]) -> list[Box3DPrediction]:
        """One box per prepared row (the forward pass, then the prompt geometry)."""
        return self._grounded(batch)[0]

    def _grounded(
        self, batch: list[PreparedInput]
    ) -> tuple[list[Box3DPrediction], list[Box3DPrediction] | None]:
        """`_ground_rows`' boxes and the heads' boxes they were fitted from (`_heads`)."""
        heads = self._heads(batch)
        boxes = self._ground_text(batch) if heads is None else self._geometry(batch, heads)
        return boxes, heads

    def _heads(self, batch: list[PreparedInput]) -> list[Box3DPrediction] | None:
        """Each row's box as the heads decode it (the forward pass), before the prompt
        geometry; None where the boxes are generated as text (`_ground_text`)."""
        if self.config.box_decoding == "text":
            return None
        with self._inference():
            b = self.model.collate(batch)
            heads = self.model(b)["heads"]
            boxes = self._decode(heads, b.K)
        return [self._prediction(item, boxes, i, item.label) for i, item in enumerate(batch)]

    def _geometry(
        self, batch: list[PreparedInput], heads: list[Box3DPrediction]
    ) -> list[Box3DPrediction]:
        with torch.inference_mode():  # float64 geometry: no autocast
            return self.use_prompt_geometry(batch, heads)

    def use_prompt_geometry(
        self, batch: list[PreparedInput], predictions: list[Box3DPrediction]
    ) -> list[Box3DPrediction]:
        """Apply what the prompt's geometry and the size table know to the heads' boxes.

        - a box prompt: the translation that fits the prompt box, with the heads' size, yaw
          and depth where their own box meets the prompt, else the region reader's yaw and
          size (`_fit_boxes`);
        - a point prompt is any pixel of the object (not its centre): the heads' box stands;
        - a caption or point prompt the 2D detector found a box for (`PreparedInput.detected`):
          that box, fitted as a box prompt's, with "detector" among the depth sources;
        - a caption naming a category the model was not trained on, or a size outside its
          category's real-world spread (`_plausible`): the size table's prior.
        """
        out = list(predictions)
        boxed = [i for i, item in enumerate(batch) if item.box_2d is not None]
        if boxed:
            for i, pred in zip(
                boxed,
                self._fit_boxes([batch[i] for i in boxed], [out[i] for i in boxed]),
                strict=True,
            ):
                detected = ("detector",) if batch[i].detected else ()
                if batch[i].point_region:  # no detection: a region read around the point
                    detected = ("point_region",)
                out[i] = dataclasses.replace(pred, depth_sources=(*pred.depth_sources, *detected))
        for i, item in enumerate(batch):
            learnt = self._knows(item) and self._plausible(item, out[i])
            if item.box_2d is None and item.size_prior is not None and not learnt:
                out[i] = dataclasses.replace(out[i], size=_lhw(item.size_prior))
        return out

    def _knows(self, item: PreparedInput) -> bool:
        """Whether the caption's category is one the model was trained on."""
        return prompt_category(item.label) in SYNTHETIC_SIZES

    def _plausible(self, item: PreparedInput, prediction: Box3DPrediction) -> bool:
        """Whether the heads' size lies within the caption's category's real-world spread
        (`model.geometry.size_priors.plausible_size`)."""
        return plausible_size(prediction.size, prompt_category(item.label))

    @staticmethod
    def _choose_yaw(
        hypotheses: tuple[Tensor, Tensor], size: Tensor, box: Tensor, K: Tensor, wh: Tensor
    ) -> Tensor:
        """The reader's yaw hypotheses (`model.pipeline.region_reader.yaw_hypotheses`: its top
        peaks and their mirrors, (B, M) with their log probabilities), each fitted to the prompt
        box with the width held as tightly as the other sides and the yaw near the hypothesis
        (a bin's width); → (B,) the fitted yaw of the one with the least χ² against the prompt
        box (`box_residual`) minus twice the reader's log probability: both −2 log
        likelihoods."""
        hyp, log_p = hypotheses
        B, M = hyp.shape
        rep = lambda t: t.repeat_interleave(M, dim=0)  # noqa: E731
        fits = fit_box(
            rep(size),
            rep(box),
            rep(K),
            hyp.reshape(-1),
            image_size=rep(wh),
            sigma_yaw=math.pi / BINS,
            sigma_width=SIGMA_BOX,
        )
        score = box_residual(fits, rep(size), rep(box), rep(K), rep(wh)) - 2 * log_p.reshape(-1)
        best = score.view(B, M).argmin(-1)  # (B,)
        fitted = allocentric_yaw(fits.rotation, fits.center).view(B, M)
        return fitted.gather(-1, best[:, None])[:, 0]

    def _fit_boxes(
        self, items: list[PreparedInput], predictions: list[Box3DPrediction]
    ) -> list[Box3DPrediction]:
        """The box-prompt step of `use_prompt_geometry` (model/geometry/box_fit.py).

        The heads' box is *trusted* when its projection already overlaps the prompt box
        (2D IoU >= TRUST_IOU) and the caption names a category they were trained on: the scene
        looks like the ones they learnt, and their size, yaw,
        tilt and depth (as a prior, SIGMA_DEPTH_TRUSTED) go into the fit, which only moves the
        translation to fit the box. Otherwise (a photograph unlike their training scenes) the
        size and yaw come from the region reader (or the size table and the heads' yaw without
        one), the object stands upright, and the prompt box alone sets the translation."""
        K = torch.from_numpy(np.stack([it.K_image for it in items]))  # (B, 3, 3)
        box = torch.tensor([it.box_2d for it in items], dtype=torch.float64)  # (B, 4)
        wh = torch.tensor([it.image_size for it in items], dtype=torch.float64)  # (B, 2)
        center = torch.tensor([p.center for p in predictions], dtype=torch.float64)
        rotation = torch.tensor([p.rotation for p in predictions], dtype=torch.float64)
        size = torch.tensor([p.size for p in predictions], dtype=torch.float64)
        alpha = allocentric_yaw(rotation, center)
        own = clip_extent(projected_extent(center, size, rotation, K), wh)
        # The heads learnt sizes only for the synthetic world's categories (CATEGORY_SIZES):
        # for any other category their box is never trusted, however well it overlaps.
        # Nor is a size outside the category's real-world spread (a 1.6 m "car": the heads read
        # a far car as a small near one), which would drag the fitted depth with it.
        known = torch.tensor(
            [
                self._knows(it) and self._plausible(it, p)
                for it, p in zip(items, predictions, strict=True)
            ]
        )
        trusted = (box_iou_2d(own, box) >= TRUST_IOU) & known  # (B,)
        up = rotation[:, :, 1]
        level = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64).expand_as(up)
        up = torch.where(trusted[:, None], up, level)
        region_size, region_alpha = size.clone(), alpha.clone()
        hypotheses = None
        if self.region is not None and not bool(trusted.all()):
            est = self.region.estimate(
                [it.region_crop for it in items],  # type: ignore[misc]
                [it.region_numbers for it in items],  # type: ignore[misc]
                [it.size_prior for it in items],
            )
            region_size, region_alpha = torch.from_numpy(est.size), torch.from_numpy(est.alpha)
            if YAW_HYPOTHESES and est.probs is not None:
                hypotheses = yaw_hypotheses(torch.from_numpy(est.probs))
        elif self.region is None:
            table = [it.size_prior or p.size for it, p in zip(items, predictions, strict=True)]
            region_size = torch.tensor(table, dtype=torch.float64)
        if hypotheses is not None:  # only the rows that use the reader's yaw
            rows = (~trusted).nonzero()[:, 0]
            chosen = self._choose_yaw(
                (hypotheses[0][rows], hypotheses[1][rows]),
                *(t[rows] for t in (region_size, box, K, wh)),
            )
            region_alpha = region_alpha.index_copy(0, rows, chosen)
        size = torch.where(trusted[:, None], size, region_size)
        alpha = torch.where(trusted, alpha, region_alpha)
        sigma = torch.where(trusted, SIGMA_DEPTH_TRUSTED, math.inf)
        fits = fit_box(
            size,
            box,
            K,
            alpha,
            depth=center[:, 2],
            sigma_depth=sigma,
            image_size=wh,
            up=up,
            sigma_width=SIGMA_WIDTH,
        )
        # A box prompt never comes back off its box: where the loose-width fit overlaps the
        # prompt less than MIN_PROMPT_IOU (a size or yaw the box's shape contradicts), the
        # width is fitted as tightly as the rest, the yaw free of the model.
        off = fits.box_iou < MIN_PROMPT_IOU
        if bool(off.any()):
            rows = off.nonzero()[:, 0]  # refit only those (each row's fit is independent)
            part = fit_box(
                *(t[rows] for t in (size, box, K, alpha)),
                image_size=wh[rows],
                up=up[rows],
                sigma_yaw=math.inf,
                sigma_width=SIGMA_BOX,
            )
            tight = fits.where(off, fits.scatter(rows, part))
            fits = fits.where(off & (tight.box_iou > fits.box_iou), tight)
        out = []
        for i, (item, pred) in enumerate(zip(items, predictions, strict=True)):
            if bool(trusted[i]):
                used: tuple[str, ...] = ("model", "box_fit")
            else:
                used = ("box_fit", "region") if self.region is not None else ("box_fit",)
            center_i, size_i = fits.center[i], size[i]
            # Scaling about the camera centre keeps the projection on the prompt box.
            center_i, size_i, on = _rest(item, center_i, size_i, fits.rotation[i])
            used = (*used, *on)
            estimated = _estimated_plane(item, on)
            c = center_i.numpy()
            uv = geometry.project_points(center_i[None], K[i]).numpy()[0]
            out.append(
                dataclasses.replace(
                    pred,
                    center_2d=(float(uv[0]), float(uv[1])),
                    depth=float(c[2]),
                    center=(float(c[0]), float(c[1]), float(c[2])),
                    size=tuple(float(v) for v in size_i),  # type: ignore[arg-type]
                    rotation=tuple(
                        tuple(float(r) for r in row) for row in fits.rotation[i].numpy()
                    ),  # type: ignore[arg-type]
                    depth_sources=used,
                    estimated_plane=estimated,
                )
            )
        return out

    def _decode(self, heads: dict[str, Tensor], K: Tensor) -> dict[str, np.ndarray]:
        side = float(self.config.hr_size)
        boxes = decode_boxes(heads, K.to(torch.float64), (side, side), self.config)
        return {k: v.detach().cpu().numpy() for k, v in boxes.items()}

    @staticmethod
    def _prediction(
        item: PreparedInput, boxes: dict[str, np.ndarray], i: int, label: str
    ) -> Box3DPrediction:
        center_t, size_t, on = _rest(
            item, *(torch.from_numpy(boxes[k][i]) for k in ("center", "size", "rotation"))
        )
        center, size = center_t.numpy(), size_t.numpy()
        uv = item.to_image_pixels(boxes["center_2d"][i])
        return Box3DPrediction(
            label=label,
            center_2d=(float(uv[0]), float(uv[1])),
            depth=float(center[2]),
            center=(float(center[0]), float(center[1]), float(center[2])),
            size=tuple(float(s) for s in size),  # type: ignore[arg-type]
            rotation=tuple(tuple(float(r) for r in row) for row in boxes["rotation"][i]),
            depth_sources=("model", *on),
            estimated_plane=_estimated_plane(item, on),
        )

    def _ground_text(self, batch: list[PreparedInput]) -> list[Box3DPrediction]:
        live = self.start(batch)
        while not all(g.done for g in live):
            self.step([g for g in live if not g.done])
        out = []
        for g in live:
            if g.detection is None:
                logger.warning("Text3D box text did not parse; returning the prior box")
                g.detection = self._prior_box(g.item)
            out.append(g.detection)
        return out

    def _prior_box(self, item: PreparedInput) -> Box3DPrediction:
        """The box the heads' initial biases decode to (image centre, prior depth and size)."""
        zeros = {k: torch.zeros(1, v) for k, v in head_dims(self.config).items()}
        zeros["uv"] = torch.full((1, 2), 0.5)
        if self.config.rotation_dim == 6:
            zeros["rotation"] = torch.tensor([[1.0, 0, 0, 0, 1, 0]])
        boxes = self._decode(zeros, torch.from_numpy(item.K)[None])
        return self._prediction(item, boxes, 0, item.label)


def _read_key(read: PreparedInput) -> tuple[object, ...]:
    """What a caption candidate's read depends on besides its box: its text, image,
    intrinsics and ground."""
    plane = None if read.ground_plane is None else read.ground_plane.tobytes()
    return (read.label, read.image_key, read.K_image.tobytes(), plane, read.ground_estimate)


def _unread_kinds(plan: ReferringPlan | None) -> bool:
    return plan is not None and bool(plan.kind_crops) and not plan.kinds


def _rest(
    item: PreparedInput, center: Tensor, size: Tensor, rotation: Tensor
) -> tuple[Tensor, Tensor, tuple[str, ...]]:
    """One box (3,), (3,), (3, 3) moved onto the request's ground plane, or onto the estimated
    one weighed by its uncertainty at the box's depth (`GroundEstimate.sigma_angle`), with the
    depth source it adds ("ground_plane" / "ground_plane_estimated"); unchanged without one."""
    est = item.ground_estimate
    if item.ground_plane is not None and est is None:
        moved = rest_on_plane(center, size, rotation, torch.from_numpy(item.ground_plane))
        return *moved, ("ground_plane",)
    if est is None:
        return center, size, ()
    sigma = math.hypot(SIGMA_ANGLE, est.sigma_angle(float(center[2])))
    plane = torch.tensor(est.plane, dtype=center.dtype)
    scale = ground_contact_scale(center, size, rotation, plane, sigma_angle=sigma)
    if item.ground_plane is not None:  # the request's plane, its pitch refitted (`share_ground`)
        return *scale_boxes(center, size, scale), ("ground_plane", "ground_pitch_estimated")
    return *scale_boxes(center, size, scale), ("ground_plane_estimated",)


def _estimated_plane(
    item: PreparedInput, sources: tuple[str, ...]
) -> tuple[float, float, float, float] | None:
    """The estimated plane `_rest` moved a box onto (its `sources`), else None."""
    if "ground_plane_estimated" not in sources or item.ground_estimate is None:
        return None
    return item.ground_estimate.plane


def _lhw(size: Sequence[float]) -> tuple[float, float, float]:
    return (float(size[0]), float(size[1]), float(size[2]))


DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}


def parse_dtype(dtype: str | torch.dtype | None) -> torch.dtype:
    """torch dtype of "float32" / "bfloat16" / "float16" (None: float32)."""
    if dtype is None:
        return torch.float32
    if isinstance(dtype, torch.dtype) and dtype in DTYPES.values():
        return dtype
    if isinstance(dtype, str) and dtype in DTYPES:
        return DTYPES[dtype]
    raise ValueError(f"dtype must be one of {sorted(DTYPES)}, got {dtype!r}")
