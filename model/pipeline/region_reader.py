"""The prompted region read at high resolution by a pretrained CNN: yaw and size (issue 14).

A box prompt says where the object is; what the box cannot say is which way the object faces
and how big it is. Those are read from the pixels inside it: the region is cut out of the
*original* image (not the letterboxed canvas, where a KITTI car is a few pixels tall), resized to
a `CROP`×`CROP` square and run through the ImageNet EfficientNet-Lite0
(`model/network/efficientnet.py`,
frozen: its features are what transfers from synthetic scenes to photographs). The paper's HR
branch role, restricted to the prompted region.

    crop            = square around the box, side = CONTEXT · max(w, h), zero outside the image
    F               = Lite0(crop)                               (B, 1280, 4, 4)
    g               = GELU(Conv1×1(F))                          (B, 64, 4, 4): layout kept (which
                                                                 side the front is)
    b               = box in the virtual camera: (u−cx)/fx, (v−cy)/fy, log w/fx, log h/fy,
                      log w/h  (focal-invariant numbers), and the category's log prior size
    head(g, b)      → allocentric yaw bins (BINS over [0, π): a box turned by π is the same box)
                      + log-size residual over the category prior (`model/geometry/size_priors.py`)

`RegionHead` is the only trained part; a checkpoint of it stores only these weights and names the
pretrained part it was built on (`PRETRAINED_NAME` and the weights' SHA-256).

Training (`python -m model.training.region train`, model/training/region.py): crops of synthetic
objects (`model/data/synthetic.py`)
with box jitter, mirror flips (α → −α), colour / blur / noise randomisation; the frozen
backbone's features are computed once and cached, then the head trains for many epochs.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from model.network.efficientnet import (
    PRETRAINED_NAME,
    WEIGHTS_SHA256,
    EfficientNetLite,
    load_pretrained,
)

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
    alpha = bin_centres().to(p.device)[top]
    mirror = math.pi - alpha
    mirror_bin = (mirror / (math.pi / BINS)).long().clamp(0, BINS - 1)
    hyp = torch.cat([alpha, mirror], -1)  # (B, 2 peaks)
    log_p = torch.cat([p.gather(-1, top), p.gather(-1, mirror_bin)], -1).clamp_min(1e-6).log()
    return hyp, log_p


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
    from model.loaders.checkpoint import load_checkpoint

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
