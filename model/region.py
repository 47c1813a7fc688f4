"""The prompted region read at high resolution by a pretrained CNN: yaw and size (issue 14).

A box prompt says where the object is; what the box cannot say is which way the object faces
and how big it is. Those are read from the pixels inside it: the region is cut out of the
*original* image (not the letterboxed canvas, where a KITTI car is a few pixels tall), resized to
a `CROP`×`CROP` square and run through the ImageNet EfficientNet-Lite0 (`model/efficientnet.py`,
frozen: its features are what transfers from synthetic scenes to photographs). The paper's HR
branch role, restricted to the prompted region.

    crop            = square around the box, side = CONTEXT · max(w, h), zero outside the image
    F               = Lite0(crop)                               (B, 1280, 4, 4)
    g               = GELU(Conv1×1(F))                          (B, 64, 4, 4): layout kept (which
                                                                 side the front is)
    b               = box in the virtual camera: (u−cx)/fx, (v−cy)/fy, log w/fx, log h/fy,
                      log w/h  (focal-invariant numbers), and the category's log prior size
    head(g, b)      → allocentric yaw bins (BINS over [0, π): a box turned by π is the same box)
                      + log-size residual over the category prior (`model/size_priors.py`)

`RegionHead` is the only trained part; a checkpoint of it stores only these weights and names the
pretrained part it was built on (`PRETRAINED_NAME` and the weights' SHA-256).

Training (`python -m model.region train`): crops of synthetic objects (`model/data/synthetic.py`)
with box jitter, mirror flips (α → −α), colour / blur / noise randomisation; the frozen
backbone's features are computed once and cached, then the head trains for many epochs.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from model.box_fit import allocentric_yaw
from model.efficientnet import PRETRAINED_NAME, WEIGHTS_SHA256, EfficientNetLite, load_pretrained

if TYPE_CHECKING:
    from model.data.synthetic import SyntheticConfig

logger = logging.getLogger(__name__)

CROP = 128  # side of the region crop, px (Lite0 stride 32 → a 4×4 map)
CONTEXT = 1.2  # crop side / longest box side: a margin of context around the object
BINS = 24  # allocentric yaw bins over [0, π): 7.5° each
PEAK_HALF_WIDTH = 2  # bins each side of the top bin that `decode_yaw(peak=True)` averages
FALLBACK_SIZE = (1.0, 1.0, 1.0)  # (L, H, W) m when the caption names no known category
TRUNK_CHANNELS = 320  # Lite0's last block, before the head convolution
N_BOX_NUMBERS = 9  # 5 box numbers + 3 log prior sizes + 1 "prior known" flag
# How the yaw is read at inference (chosen on synthetic validation crops, bench/region_decode.py).
FLIP_AVERAGE = True
PEAK_DECODE = True
BACKBONE_CHUNK = 16  # crops per backbone call (the fastest per crop on one CPU thread)
# A left-right mirror of the image negates the box centre's x (the first box number).
MIRROR_NUMBERS = torch.tensor([-1.0] + [1.0] * (N_BOX_NUMBERS - 1))
SIZE_RESIDUAL_GAIN = 0.95  # the size head must cut the prior's held-out log-size error by 5 %


def crop_region(
    image: np.ndarray, box: Sequence[float], side: int = CROP, nearest: bool = False
) -> np.ndarray:
    """(side, side, ...) square crop centred on `box` (x1, y1, x2, y2), side = CONTEXT·max
    extent, bilinear (nearest: for label maps), zeros outside the image."""
    x1, y1, x2, y2 = (float(v) for v in box)
    extent = CONTEXT * max(x2 - x1, y2 - y1, 1.0)
    scale = side / extent
    cx, cy = (x1 + x2) / 2, (y1 + y2) / 2
    # crop pixel = scale · (image pixel − (cx, cy)) + side / 2
    M = np.array([[scale, 0, side / 2 - scale * cx], [0, scale, side / 2 - scale * cy]])
    interp = cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR
    if nearest:
        interp = cv2.INTER_NEAREST
    return cv2.warpAffine(image, M, (side, side), flags=interp, borderValue=0)


def box_numbers(box: Sequence[float], K: np.ndarray, prior: Sequence[float] | None) -> np.ndarray:
    """(N_BOX_NUMBERS,) float32: the box in the virtual camera and the category's prior."""
    x1, y1, x2, y2 = (float(v) for v in box)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    w, h = max(x2 - x1, 1e-3), max(y2 - y1, 1e-3)
    known = prior is not None
    size = np.asarray(prior if known else FALLBACK_SIZE, dtype=np.float64)
    return np.array(
        [
            ((x1 + x2) / 2 - cx) / fx,
            ((y1 + y2) / 2 - cy) / fy,
            math.log(w / fx),
            math.log(h / fy),
            math.log(w / h),
            *np.log(size),
            float(known),
        ],
        dtype=np.float32,
    )


def crop_tensor(crops: Sequence[np.ndarray]) -> Tensor:
    """(B, side, side, 3) uint8 crops → (B, 3, side, side) float RGB in [0, 1]."""
    x = torch.from_numpy(np.stack(crops)).permute(0, 3, 1, 2)  # (B, 3, S, S)
    return x.float() / 255.0


class RegionHead(nn.Module):
    """The trained part: Lite0 head map + box numbers → yaw-bin logits and log-size residual.

    With `tune_head_conv`, it also holds a fine-tuned copy of the backbone's last layer (the
    1×1 head convolution, 320 → 1280), which then replaces the pretrained one."""

    def __init__(
        self,
        channels: int = 1280,
        grid: int = CROP // 32,
        width: int = 256,
        tune_head_conv: bool = False,
    ) -> None:
        super().__init__()
        self.head_conv = (
            nn.Conv2d(TRUNK_CHANNELS, channels, 1, bias=False) if tune_head_conv else None
        )
        self.drop = nn.Dropout(0.2)  # a few 10k synthetic crops: keep the head from memorising
        self.reduce = nn.Conv2d(channels, 64, 1)
        self.fc1 = nn.Linear(64 * grid * grid + N_BOX_NUMBERS, width)
        self.fc2 = nn.Linear(width, width)
        self.out = nn.Linear(width, BINS + 3)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, features: Tensor, numbers: Tensor) -> tuple[Tensor, Tensor]:
        """features (B, 1280, g, g), numbers (B, N_BOX_NUMBERS) →
        (yaw logits (B, BINS), log-size residual (B, 3))."""
        g = self.drop(F.gelu(self.reduce(features)).flatten(1))  # (B, 64·g·g)
        x = torch.cat([g, numbers], dim=1)  # (B, 64·g·g + N)
        x = self.drop(F.gelu(self.fc2(F.gelu(self.fc1(x)))))  # (B, width)
        y = self.out(x)  # (B, BINS + 3)
        return y[:, :BINS], y[:, BINS:]


def bin_centres() -> Tensor:
    return (torch.arange(BINS, dtype=torch.float64) + 0.5) * (math.pi / BINS)


def decode_yaw(logits: Tensor, peak: bool = False) -> Tensor:
    """(B, BINS) → (B,) α in [0, π): the circular mean (period π) of the softmax over bins,
    or with `peak` over the highest bin and its two neighbours each side only (a two-peaked
    distribution, such as a mirror ambiguity, then gives one of its peaks, not the middle)."""
    return decode_yaw_probs(logits.double().softmax(-1), peak)


def decode_yaw_probs(p: Tensor, peak: bool = False) -> Tensor:
    """`decode_yaw` from bin probabilities (B, BINS)."""
    p = p.double()
    if peak:
        top = p.argmax(-1, keepdim=True)  # (B, 1)
        offset = torch.arange(BINS, device=p.device)[None] - top  # (B, BINS)
        offset = torch.remainder(offset + BINS // 2, BINS) - BINS // 2
        p = p * (offset.abs() <= PEAK_HALF_WIDTH)
    two = 2 * bin_centres().to(p.device)
    mean = torch.stack([(p * two.cos()).sum(-1), (p * two.sin()).sum(-1)], -1)  # (B, 2)
    return torch.atan2(mean[:, 1], mean[:, 0]).remainder(2 * math.pi) / 2


def yaw_hypotheses(p: Tensor, peaks: int = 2) -> tuple[Tensor, Tensor]:
    """(B, BINS) bin probabilities → the yaws worth fitting (B, 2·peaks) and their log
    probabilities: the `peaks` highest local maxima (circular, period π) and the mirror of each
    (α → π − α, the left-right flip a crop barely tells apart), each mirror scored by the bin it
    falls in."""
    p = p.double()
    local = (p >= p.roll(1, -1)) & (p >= p.roll(-1, -1))
    top = torch.where(local, p, torch.zeros_like(p)).topk(peaks, dim=-1).indices  # (B, peaks)
    centres = bin_centres().to(p.device)
    alpha = centres[top]
    mirror = math.pi - alpha
    mirror_bin = (mirror / (math.pi / BINS)).long().clamp(0, BINS - 1)
    hyp = torch.cat([alpha, mirror], -1)  # (B, 2 peaks)
    log_p = torch.cat([p.gather(-1, top), p.gather(-1, mirror_bin)], -1).clamp_min(1e-6).log()
    return hyp, log_p


def yaw_targets(alpha: Tensor, sigma_bins: float = 1.0) -> Tensor:
    """(B,) α → (B, BINS) soft labels: a wrapped Gaussian over the bins (period π)."""
    d = alpha.double()[:, None] - bin_centres()[None]  # (B, BINS)
    d = torch.remainder(d + math.pi / 2, math.pi) - math.pi / 2
    w = torch.exp(-0.5 * (d / (sigma_bins * math.pi / BINS)) ** 2)
    return (w / w.sum(-1, keepdim=True)).float()


@dataclass(frozen=True)
class RegionEstimate:
    alpha: np.ndarray  # (B,) allocentric yaw in [0, π)
    size: np.ndarray  # (B, 3) (L, H, W) metres
    prior_known: np.ndarray  # (B,) bool: the caption named a category of the size table
    probs: np.ndarray | None = None  # (B, BINS) the yaw bins' probabilities (flip-averaged)


class RegionModel(nn.Module):
    """Frozen Lite0 backbone + trained `RegionHead` (the backbone is never saved)."""

    def __init__(
        self, backbone: EfficientNetLite | None = None, size_residual: bool = True
    ) -> None:
        super().__init__()
        # channels-last: its depthwise convolutions run ~1.3x faster on CPU (set once here)
        backbone = backbone if backbone is not None else load_pretrained()
        self.backbone = backbone.to(memory_format=torch.channels_last)
        self.head = RegionHead()
        # False: sizes are the table's category means (the head's residual is not applied).
        self.size_residual = size_residual

    def features(self, last: Tensor) -> Tensor:
        """The backbone's last-block map (B, 320, g, g) → the head map (B, 1280, g, g), through
        the head's fine-tuned head convolution where it has one."""
        return self.backbone.head_map(last, conv=self.head.head_conv)

    @torch.inference_mode()
    def estimate(
        self,
        crops: Sequence[np.ndarray],
        numbers: Sequence[np.ndarray],
        priors: Sequence[tuple[float, float, float] | None],
        flip: bool = FLIP_AVERAGE,
        peak: bool = PEAK_DECODE,
    ) -> RegionEstimate:
        """Prepared crops (`crop_region`), their `box_numbers` and size priors → yaw and size.

        `flip`: also read the mirrored crop (α → −α, which reverses the bins) and average the
        two; `peak`: decode the yaw around its most likely bin (`decode_yaw`)."""
        device = next(self.head.parameters()).device
        x = crop_tensor(crops).to(device)
        nums = torch.from_numpy(np.stack(numbers)).to(device)
        if flip:
            x = torch.cat([x, x.flip(-1)])
            nums = torch.cat([nums, nums * MIRROR_NUMBERS.to(device)])
        # chunks of BACKBONE_CHUNK crops: larger batches run slower per crop (cache)
        x = x.contiguous(memory_format=torch.channels_last)
        last = torch.cat([self.backbone.trunk(c)[1] for c in x.split(BACKBONE_CHUNK)])
        features = self.features(last).contiguous()  # (B, 1280, 4, 4)
        logits, log_residual = self.head(features, nums)
        probs = logits.double().softmax(-1).cpu()
        log_residual = log_residual.double().cpu()
        if flip:
            b = len(crops)
            probs = (probs[:b] + probs[b:].flip(-1)) / 2
            log_residual = (log_residual[:b] + log_residual[b:]) / 2
        base = np.array([p if p is not None else FALLBACK_SIZE for p in priors], dtype=np.float64)
        size = base
        if self.size_residual:
            size = base * np.exp(log_residual.numpy().clip(-1.0, 1.0))
        return RegionEstimate(
            alpha=decode_yaw_probs(probs, peak).numpy(),
            size=size,
            prior_known=np.array([p is not None for p in priors]),
            probs=probs.numpy(),
        )


def region_card(tune_head_conv: bool = False) -> dict[str, object]:
    pretrained: dict[str, object] = {"name": PRETRAINED_NAME, "sha256": WEIGHTS_SHA256}
    pretrained["frozen"] = not tune_head_conv
    if tune_head_conv:
        pretrained["fine_tuned"] = ["_conv_head"]  # stored in the checkpoint as head_conv
    return {
        "pretrained": pretrained,
        "crop": CROP,
        "context": CONTEXT,
        "bins": BINS,
    }


def region_checkpoint_card(
    training: dict[str, object], metrics: dict[str, float], tune_head_conv: bool = False
) -> dict[str, object]:
    """The model card a region reader checkpoint is saved with (`save_checkpoint`)."""
    return {
        "config": {"name": "region"},
        "config_name": "region",
        "tokenizer": {},
        "training": training,
        "metrics": metrics,
        "region": region_card(tune_head_conv),
    }


def load_region(path: str | Path) -> RegionModel:
    """A `RegionModel` from a region checkpoint (head weights + card naming the backbone)."""
    from model.checkpoint import load_checkpoint

    state, card = load_checkpoint(path)
    pretrained = card.get("region", {}).get("pretrained", {})
    if pretrained.get("sha256") != WEIGHTS_SHA256:
        raise ValueError(
            f"region checkpoint {path} was built on {pretrained.get('name')!r} "
            f"(sha256 {pretrained.get('sha256')}), not the installed {PRETRAINED_NAME}"
        )
    # The size residual is applied only where it beat the category mean on the held-out
    # synthetic crops by SIZE_RESIDUAL_GAIN; otherwise a head that does not help in its own
    # domain is not trusted in another.
    metrics = card.get("metrics", {})
    useful = metrics.get("val_log_size_l1", math.inf) < SIZE_RESIDUAL_GAIN * metrics.get(
        "val_log_size_l1_prior_only", 0.0
    )
    model = RegionModel(load_pretrained().fold_batch_norms(), size_residual=bool(useful))
    model.head = RegionHead(tune_head_conv="head_conv.weight" in state)
    model.head.load_state_dict(state, strict=True)
    model.eval()
    for p in model.parameters():
        p.requires_grad_(False)
    return model


# --------------------------------------------------------------------------------------------
# Training on synthetic crops
# --------------------------------------------------------------------------------------------


@dataclass
class RegionData:
    last: Tensor  # (N, 320, 4, 4) float16: the backbone's last-block map (before the head conv)
    numbers: Tensor  # (N, N_BOX_NUMBERS)
    alpha: Tensor  # (N,) allocentric yaw in [0, π)
    log_size: Tensor  # (N, 3) log (L, H, W) − log prior

    def save(self, path: Path) -> None:
        import safetensors.torch

        path.parent.mkdir(parents=True, exist_ok=True)
        safetensors.torch.save_file({k: v.contiguous() for k, v in vars(self).items()}, str(path))

    @classmethod
    def load(cls, path: Path) -> RegionData:
        import safetensors.torch

        return cls(**safetensors.torch.load_file(str(path)))


def _randomise(crop: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Photometric domain randomisation: gain / bias / colour cast, blur, noise, JPEG-like loss."""
    x = crop.astype(np.float32)
    x = x * rng.uniform(0.6, 1.4) * rng.uniform(0.85, 1.15, 3) + rng.uniform(-30, 30)
    if rng.uniform() < 0.5:
        x = cv2.GaussianBlur(x, (0, 0), sigmaX=rng.uniform(0.3, 1.5))
    if rng.uniform() < 0.5:  # low resolution: down and up again
        small = max(16, int(CROP * rng.uniform(0.25, 0.7)))
        x = cv2.resize(cv2.resize(x, (small, small)), (CROP, CROP))
    x = x + rng.normal(0, rng.uniform(0, 8), x.shape)
    return np.clip(x, 0, 255).astype(np.uint8)


def _photo_augment(
    crop: np.ndarray,
    ids: np.ndarray,
    photos: tuple[np.ndarray, ...],
    rng: np.random.Generator,
) -> np.ndarray:
    """Real pixels in a synthetic crop (`model/data/photos.py`), with the crop's object-ID map
    `ids` (0 = background): a photo behind the objects, a photo's texture on their surfaces,
    and a photo patch occluding part of the crop. The labels do not change."""
    from model.data.photos import photo_patch

    out = crop.astype(np.float32)
    side = crop.shape[0]
    if rng.uniform() < 0.6:  # background (pixels outside the image stay black)
        background = (ids == 0) & crop.any(axis=-1)
        weight = rng.uniform(0.6, 1.0)
        patch = photo_patch(photos, rng, side, side).astype(np.float32)
        out[background] = weight * patch[background] + (1 - weight) * out[background]
    if rng.uniform() < 0.5:  # surface texture: the photo's luminance modulates the shading
        objects = ids > 0
        luma = photo_patch(photos, rng, side, side).astype(np.float32).mean(axis=-1)
        luma = (luma / max(float(luma.mean()), 1.0)) ** rng.uniform(0.3, 1.0)
        out[objects] *= luma[objects, None]
    if rng.uniform() < 0.3:  # occluder: a patch over a side or the bottom of the object
        h, w = (int(side * rng.uniform(0.15, 0.45)) for _ in range(2))
        y = int(rng.uniform(0.3, 1.0) * (side - h))
        x = int(rng.uniform(0.0, 1.0) * (side - w))
        out[y : y + h, x : x + w] = photo_patch(photos, rng, h, w)
    return np.clip(out, 0, 255).astype(np.uint8)


def _truncate(
    image: np.ndarray, box: np.ndarray, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """An image border through the object: the pixels beyond a cut across its box (left,
    right or bottom side) are set to zero and the box ends at the cut, as at a photo's edge."""
    x1, y1, x2, y2 = (float(v) for v in box)
    f = float(rng.uniform(0.15, 0.5))
    image = image.copy()
    side = int(rng.integers(3))
    if side == 0:
        cut = x1 + f * (x2 - x1)
        image[:, : round(cut)] = 0
        return image, np.array([cut, y1, x2, y2])
    if side == 1:
        cut = x2 - f * (x2 - x1)
        image[:, round(cut) :] = 0
        return image, np.array([x1, y1, cut, y2])
    cut = y2 - f * (y2 - y1)
    image[round(cut) :] = 0
    return image, np.array([x1, y1, x2, cut])


def region_scene_config(index: int) -> SyntheticConfig:
    """Scenes for the region reader: every other one composite (cars with glass and wheels,
    people, tables with legs) over all the generator's categories, at photo-like resolutions."""
    from model.data.synthetic import ALL_CATEGORY_SIZES, SyntheticConfig

    return SyntheticConfig(
        width_range=(240, 640),
        max_side=640,
        categories=tuple(ALL_CATEGORY_SIZES),
        shapes="composite" if index % 2 == 0 else "cuboid",
    )


def synthetic_region_samples(
    seeds: range,
    rng: np.random.Generator,
    min_visible: float = 0.5,
    min_height_px: float = 12.0,
    photos: tuple[np.ndarray, ...] = (),
    truncation: float = 0.0,
) -> list[tuple[np.ndarray, np.ndarray, float, np.ndarray]]:
    """(crop, numbers, α, log-size residual) for the well-visible objects of synthetic scenes.

    The residual is over the *generator's* category size (`ALL_CATEGORY_SIZES`, what the scenes
    are drawn around): the head learns how an object departs from its category's typical size,
    and inference applies that to the real-world table. With `photos`, real pixels go into the
    crops (`_photo_augment`); a fraction `truncation` of the objects is cut by an image border."""
    from model.data.synthetic import ALL_CATEGORY_SIZES, generate_scene

    out = []
    for seed in seeds:
        scene = generate_scene(seed, region_scene_config(seed))
        for obj in scene.objects:
            x1, y1, x2, y2 = (float(v) for v in obj.bbox_2d)
            if obj.visible_fraction < min_visible or y2 - y1 < min_height_px:
                continue
            image, box = scene.image, np.array([x1, y1, x2, y2])
            if rng.uniform() < truncation:
                image, box = _truncate(image, box, rng)
            w, h = box[2] - box[0], box[3] - box[1]
            box = box + rng.normal(0, 0.03, 4) * [w, h, w, h]
            if box[2] - box[0] < 4 or box[3] - box[1] < 4:
                continue
            prior = ALL_CATEGORY_SIZES[obj.category]
            alpha = float(
                allocentric_yaw(torch.from_numpy(obj.rotation), torch.from_numpy(obj.center))
            )
            crop = crop_region(image, box)
            if photos:
                ids = crop_region(scene.instance_mask, box, nearest=True)
                crop = _photo_augment(crop, ids, photos, rng)
            numbers = box_numbers(box, scene.K, prior)
            if rng.uniform() < 0.5:  # mirror: the image flips left-right, α → −α
                crop = crop[:, ::-1].copy()
                numbers = numbers * MIRROR_NUMBERS.numpy()
                alpha = -alpha
            crop = _randomise(crop, rng)
            residual = np.log(np.asarray(obj.size) / np.asarray(prior))
            out.append((crop, numbers, alpha % math.pi, residual))
    return out


def build_region_data(
    n_scenes: int,
    seed: int,
    backbone: EfficientNetLite,
    batch: int = 64,
    photos: tuple[np.ndarray, ...] = (),
    truncation: float = 0.0,
) -> RegionData:
    from tqdm import tqdm

    rng = np.random.default_rng(seed)
    lasts, nums, alphas, sizes = [], [], [], []
    chunk = 50
    for start in tqdm(range(seed, seed + n_scenes, chunk), desc="region crops", unit="50 scenes"):
        seeds = range(start, min(start + chunk, seed + n_scenes))
        samples = synthetic_region_samples(seeds, rng, photos=photos, truncation=truncation)
        for i in range(0, len(samples), batch):
            part = samples[i : i + batch]
            with torch.inference_mode():
                last = backbone.trunk(crop_tensor([s[0] for s in part]))[1]
            lasts.append(last.half())
            nums.append(torch.from_numpy(np.stack([s[1] for s in part])))
            alphas += [s[2] for s in part]
            sizes.append(torch.from_numpy(np.stack([s[3] for s in part])).float())
    return RegionData(torch.cat(lasts), torch.cat(nums), torch.tensor(alphas), torch.cat(sizes))


def region_loss(
    model: RegionModel, data: RegionData, idx: Tensor, features: Tensor | None
) -> tuple[Tensor, dict[str, float]]:
    """Yaw-bin cross-entropy + log-size smooth L1 on the samples `idx`; `features`: the frozen
    head maps of all samples, precomputed (None: through the head's own head convolution)."""
    f = features[idx].float() if features is not None else model.features(data.last[idx].float())
    logits, residual = model.head(f, data.numbers[idx])
    yaw = -(yaw_targets(data.alpha[idx]) * logits.log_softmax(-1)).sum(-1).mean()
    size = F.smooth_l1_loss(residual, data.log_size[idx], beta=0.05)
    return yaw + size, {"yaw": float(yaw), "size": float(size)}


@torch.no_grad()
def _val_outputs(model: RegionModel, data: RegionData) -> tuple[Tensor, Tensor]:
    out = [
        model.head(model.features(last.float()), n)
        for last, n in zip(data.last.split(1024), data.numbers.split(1024), strict=True)
    ]
    return torch.cat([o[0] for o in out]), torch.cat([o[1] for o in out])


def yaw_error_deg(model: RegionModel, data: RegionData) -> tuple[float, float]:
    """(median, mean) |α error| in degrees modulo 180°, over `data`."""
    logits, _ = _val_outputs(model, data)
    d = (decode_yaw(logits) - data.alpha.double()).remainder(math.pi)
    d = torch.minimum(d, math.pi - d) * 180 / math.pi
    return float(d.median()), float(d.mean())


def train_region(
    train: RegionData,
    val: RegionData,
    epochs: int,
    lr: float = 1e-3,
    batch_size: int = 256,
    seed: int = 0,
    backbone: EfficientNetLite | None = None,
    tune_head_conv: bool = False,
) -> tuple[RegionModel, dict[str, float]]:
    """Train the head (and, with `tune_head_conv`, the backbone's last 1×1 convolution, from
    its pretrained weights at a tenth of the learning rate) on cached last-block maps."""
    from tqdm import tqdm

    torch.manual_seed(seed)
    model = RegionModel(backbone, size_residual=True)
    model.head = RegionHead(tune_head_conv=tune_head_conv)
    model.backbone.eval().requires_grad_(False)
    features = None
    groups: list[dict[str, object]] = []
    if model.head.head_conv is not None:
        model.head.head_conv.weight.data.copy_(model.backbone._conv_head.weight)
        groups.append({"params": list(model.head.head_conv.parameters()), "lr": lr / 10})
    else:
        with torch.no_grad():
            features = torch.cat(
                [model.backbone.head_map(x.float()).half() for x in train.last.split(1024)]
            )
    rest = [p for n, p in model.head.named_parameters() if not n.startswith("head_conv.")]
    groups.append({"params": rest, "lr": lr})
    opt = torch.optim.AdamW(groups, lr=lr, weight_decay=1e-4)  # type: ignore[arg-type]
    n = len(train.alpha)
    steps = epochs * math.ceil(n / batch_size)
    peaks = [float(g["lr"]) for g in groups]  # type: ignore[arg-type]
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, peaks, total_steps=steps, pct_start=0.1)
    bar = tqdm(range(epochs), desc="region head", unit="epoch")
    for _ in bar:
        model.head.train()
        for idx in torch.randperm(n).split(batch_size):
            loss, parts = region_loss(model, train, idx, features)
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
        model.head.eval()
        bar.set_postfix(
            yaw=f"{parts['yaw']:.3f}", val_med_deg=f"{yaw_error_deg(model, val)[0]:.1f}"
        )
    median, mean = yaw_error_deg(model, val)
    _, residual = _val_outputs(model, val)
    size_err = float((residual - val.log_size).abs().mean())
    prior_err = float(val.log_size.abs().mean())
    metrics = {
        "val_yaw_median_deg": median,
        "val_yaw_mean_deg": mean,
        "val_log_size_l1": size_err,
        "val_log_size_l1_prior_only": prior_err,
        "n_train": n,
        "n_val": len(val.alpha),
    }
    return model, metrics


def _region_data(cache: Path | None, name: str, build: Callable[[], RegionData]) -> RegionData:
    """`build()`, or its copy in the cache folder (safetensors) when one was saved before."""
    path = cache / f"{name}.safetensors" if cache else None
    if path is not None and path.exists():
        logger.info("region crops from %s", path)
        return RegionData.load(path)
    data = build()
    if path is not None:
        data.save(path)
    return data


def main(argv: list[str] | None = None) -> int:
    from model.checkpoint import save_checkpoint
    from model.data.photos import PHOTO_FILES, PHOTO_PACKAGE, load_photos

    p = argparse.ArgumentParser(prog="python -m model.region", description=__doc__.split("\n")[0])
    p.add_argument("--scenes", type=int, default=4000, help="synthetic training scenes")
    p.add_argument("--val-scenes", type=int, default=300)
    p.add_argument("--seed", type=int, default=0, help="first training scene seed")
    p.add_argument("--epochs", type=int, default=30)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--threads", type=int, default=None)
    p.add_argument(
        "--photos",
        action=argparse.BooleanOptionalAction,
        default=True,
        help=f"real-photo backgrounds, textures and occluders from {PHOTO_PACKAGE} (default on)",
    )
    p.add_argument("--truncation", type=float, default=0.15, help="fraction cut by an image edge")
    p.add_argument(
        "--tune-head-conv",
        action="store_true",
        help="fine-tune the backbone's last 1x1 convolution too (default: backbone frozen)",
    )
    p.add_argument("--cache", type=Path, default=None, help="folder to keep the crops' features in")
    p.add_argument("--out", required=True, help="checkpoint path (X → X.safetensors + X.json)")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    if args.threads:
        torch.set_num_threads(args.threads)
    if not 0 <= args.truncation <= 1:
        p.error(f"--truncation must be in [0, 1], got {args.truncation}")
    photos = load_photos() if args.photos else ()
    if args.photos and not photos:
        p.error(f"--photos needs {PHOTO_PACKAGE} installed (pip install 'llmi3d[train]')")
    backbone = load_pretrained()
    aug = f"photos{len(photos)}-trunc{args.truncation:g}"
    # Validation scenes come from the selection seed range, disjoint from training and test:
    # plain crops (comparable over versions) and crops with the training's augmentation.
    val = _region_data(
        args.cache,
        f"val-{args.val_scenes}",
        lambda: build_region_data(args.val_scenes, 2_000_000, backbone),
    )
    val_aug = _region_data(
        args.cache,
        f"val-{args.val_scenes}-{aug}",
        lambda: build_region_data(
            args.val_scenes, 2_000_000, backbone, photos=photos, truncation=args.truncation
        ),
    )
    train = _region_data(
        args.cache,
        f"train-{args.seed}-{args.scenes}-{aug}",
        lambda: build_region_data(
            args.scenes, args.seed, backbone, photos=photos, truncation=args.truncation
        ),
    )
    model, metrics = train_region(
        train, val, args.epochs, args.lr, backbone=backbone, tune_head_conv=args.tune_head_conv
    )
    median, mean = yaw_error_deg(model, val_aug)
    metrics |= {"val_augmented_yaw_median_deg": median, "val_augmented_yaw_mean_deg": mean}
    training = {
        "data": f"synthetic:{args.seed}:{args.scenes} scenes (crops of visible objects)",
        "photos": [f"{PHOTO_PACKAGE}/data/{f}" for f in PHOTO_FILES] if photos else [],
        "truncation": args.truncation,
        "epochs": args.epochs,
        "lr": args.lr,
        "val": f"synthetic:2000000:{args.val_scenes} scenes",
    }
    card = region_checkpoint_card(training, metrics, args.tune_head_conv)
    save_checkpoint(args.out, model.head, card)
    sys.stdout.write(f"{metrics}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
