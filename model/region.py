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
from collections.abc import Sequence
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
FALLBACK_SIZE = (1.0, 1.0, 1.0)  # (L, H, W) m when the caption names no known category
N_BOX_NUMBERS = 9  # 5 box numbers + 3 log prior sizes + 1 "prior known" flag
SIZE_RESIDUAL_GAIN = 0.95  # the size head must cut the prior's held-out log-size error by 5 %


def crop_region(image: np.ndarray, box: Sequence[float], side: int = CROP) -> np.ndarray:
    """(side, side, 3) uint8 square crop centred on `box` (x1, y1, x2, y2), side = CONTEXT·max
    extent, bilinear, zeros outside the image."""
    x1, y1, x2, y2 = (float(v) for v in box)
    extent = CONTEXT * max(x2 - x1, y2 - y1, 1.0)
    scale = side / extent
    cx, cy = (x1 + x2) / 2, (y1 + y2) / 2
    # crop pixel = scale · (image pixel − (cx, cy)) + side / 2
    M = np.array([[scale, 0, side / 2 - scale * cx], [0, scale, side / 2 - scale * cy]])
    interp = cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR
    return cv2.warpAffine(image, M, (side, side), flags=interp, borderValue=(0, 0, 0))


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
    """The trained part: Lite0 head map + box numbers → yaw-bin logits and log-size residual."""

    def __init__(self, channels: int = 1280, grid: int = CROP // 32, width: int = 256) -> None:
        super().__init__()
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


def decode_yaw(logits: Tensor) -> Tensor:
    """(B, BINS) → (B,) α in [0, π): the circular mean (period π) of the softmax over bins."""
    p = logits.double().softmax(-1)  # (B, BINS)
    two = 2 * bin_centres()
    mean = torch.stack([(p * two.cos()).sum(-1), (p * two.sin()).sum(-1)], -1)  # (B, 2)
    return torch.atan2(mean[:, 1], mean[:, 0]).remainder(2 * math.pi) / 2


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


class RegionModel(nn.Module):
    """Frozen Lite0 backbone + trained `RegionHead` (the backbone is never saved)."""

    def __init__(
        self, backbone: EfficientNetLite | None = None, size_residual: bool = True
    ) -> None:
        super().__init__()
        self.backbone = backbone if backbone is not None else load_pretrained()
        self.head = RegionHead()
        # False: sizes are the table's category means (the head's residual is not applied).
        self.size_residual = size_residual

    @torch.inference_mode()
    def estimate(
        self,
        crops: Sequence[np.ndarray],
        numbers: Sequence[np.ndarray],
        priors: Sequence[tuple[float, float, float] | None],
    ) -> RegionEstimate:
        """Prepared crops (`crop_region`), their `box_numbers` and size priors → yaw and size."""
        device = next(self.head.parameters()).device
        x = crop_tensor(crops).to(device)
        features = self.backbone.forward_features(x)[1]  # (B, 1280, 4, 4)
        logits, log_residual = self.head(features, torch.from_numpy(np.stack(numbers)).to(device))
        base = np.array([p if p is not None else FALLBACK_SIZE for p in priors], dtype=np.float64)
        size = base
        if self.size_residual:
            size = base * np.exp(log_residual.double().cpu().numpy().clip(-1.0, 1.0))
        return RegionEstimate(
            alpha=decode_yaw(logits.cpu()).numpy(),
            size=size,
            prior_known=np.array([p is not None for p in priors]),
        )


def region_card() -> dict[str, object]:
    return {
        "pretrained": {"name": PRETRAINED_NAME, "sha256": WEIGHTS_SHA256, "frozen": True},
        "crop": CROP,
        "context": CONTEXT,
        "bins": BINS,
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
    model = RegionModel(size_residual=bool(useful))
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
    features: Tensor  # (N, 1280, 4, 4) float16
    numbers: Tensor  # (N, N_BOX_NUMBERS)
    alpha: Tensor  # (N,) allocentric yaw in [0, π)
    log_size: Tensor  # (N, 3) log (L, H, W) − log prior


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
    seeds: range, rng: np.random.Generator, min_visible: float = 0.5, min_height_px: float = 12.0
) -> list[tuple[np.ndarray, np.ndarray, float, np.ndarray]]:
    """(crop, numbers, α, log-size residual) for the well-visible objects of synthetic scenes.

    The residual is over the *generator's* category size (`ALL_CATEGORY_SIZES`, what the scenes
    are drawn around): the head learns how an object departs from its category's typical size,
    and inference applies that to the real-world table."""
    from model.data.synthetic import ALL_CATEGORY_SIZES, generate_scene

    out = []
    for seed in seeds:
        scene = generate_scene(seed, region_scene_config(seed))
        for obj in scene.objects:
            x1, y1, x2, y2 = (float(v) for v in obj.bbox_2d)
            if obj.visible_fraction < min_visible or y2 - y1 < min_height_px:
                continue
            w, h = x2 - x1, y2 - y1
            box = np.array([x1, y1, x2, y2]) + rng.normal(0, 0.03, 4) * [w, h, w, h]
            if box[2] - box[0] < 4 or box[3] - box[1] < 4:
                continue
            prior = ALL_CATEGORY_SIZES[obj.category]
            alpha = float(
                allocentric_yaw(torch.from_numpy(obj.rotation), torch.from_numpy(obj.center))
            )
            crop = crop_region(scene.image, box)
            numbers = box_numbers(box, scene.K, prior)
            if rng.uniform() < 0.5:  # mirror: the image flips left-right, α → −α
                crop = crop[:, ::-1].copy()
                numbers = numbers.copy()
                numbers[0] = -numbers[0]
                alpha = -alpha
            crop = _randomise(crop, rng)
            residual = np.log(np.asarray(obj.size) / np.asarray(prior))
            out.append((crop, numbers, alpha % math.pi, residual))
    return out


def build_region_data(
    n_scenes: int, seed: int, backbone: EfficientNetLite, batch: int = 64
) -> RegionData:
    from tqdm import tqdm

    rng = np.random.default_rng(seed)
    feats, nums, alphas, sizes = [], [], [], []
    chunk = 50
    for start in tqdm(range(seed, seed + n_scenes, chunk), desc="region crops", unit="50 scenes"):
        samples = synthetic_region_samples(range(start, min(start + chunk, seed + n_scenes)), rng)
        for i in range(0, len(samples), batch):
            part = samples[i : i + batch]
            with torch.inference_mode():
                f = backbone.forward_features(crop_tensor([s[0] for s in part]))[1]
            feats.append(f.half())
            nums.append(torch.from_numpy(np.stack([s[1] for s in part])))
            alphas += [s[2] for s in part]
            sizes.append(torch.from_numpy(np.stack([s[3] for s in part])).float())
    return RegionData(torch.cat(feats), torch.cat(nums), torch.tensor(alphas), torch.cat(sizes))


def region_loss(head: RegionHead, data: RegionData, idx: Tensor) -> tuple[Tensor, dict[str, float]]:
    logits, residual = head(data.features[idx].float(), data.numbers[idx])
    yaw = -(yaw_targets(data.alpha[idx]) * logits.log_softmax(-1)).sum(-1).mean()
    size = F.smooth_l1_loss(residual, data.log_size[idx], beta=0.05)
    return yaw + size, {"yaw": float(yaw), "size": float(size)}


def yaw_error_deg(head: RegionHead, data: RegionData) -> tuple[float, float]:
    """(median, mean) |α error| in degrees modulo 180°, over `data`."""
    with torch.no_grad():
        logits, _ = head(data.features.float(), data.numbers)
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
) -> tuple[RegionHead, dict[str, float]]:
    from tqdm import tqdm

    torch.manual_seed(seed)
    head = RegionHead()
    opt = torch.optim.AdamW(head.parameters(), lr=lr, weight_decay=1e-4)
    n = len(train.alpha)
    steps = epochs * math.ceil(n / batch_size)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, lr, total_steps=steps, pct_start=0.1)
    bar = tqdm(range(epochs), desc="region head", unit="epoch")
    for _ in bar:
        head.train()
        for idx in torch.randperm(n).split(batch_size):
            loss, parts = region_loss(head, train, idx)
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
        head.eval()
        bar.set_postfix(yaw=f"{parts['yaw']:.3f}", val_med_deg=f"{yaw_error_deg(head, val)[0]:.1f}")
    median, mean = yaw_error_deg(head, val)
    with torch.no_grad():
        _, residual = head(val.features.float(), val.numbers)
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
    return head, metrics


def main(argv: list[str] | None = None) -> int:
    from model.checkpoint import save_checkpoint

    p = argparse.ArgumentParser(prog="python -m model.region", description=__doc__.split("\n")[0])
    p.add_argument("--scenes", type=int, default=4000, help="synthetic training scenes")
    p.add_argument("--val-scenes", type=int, default=300)
    p.add_argument("--seed", type=int, default=0, help="first training scene seed")
    p.add_argument("--epochs", type=int, default=30)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--out", required=True, help="checkpoint path (X → X.safetensors + X.json)")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    if args.threads:
        torch.set_num_threads(args.threads)
    backbone = load_pretrained()
    # Validation scenes come from the selection seed range, disjoint from training and test.
    val = build_region_data(args.val_scenes, 2_000_000, backbone)
    train = build_region_data(args.scenes, args.seed, backbone)
    head, metrics = train_region(train, val, args.epochs, args.lr)
    card = {
        "config": {"name": "region"},
        "config_name": "region",
        "tokenizer": {},
        "training": {
            "data": f"synthetic:{args.seed}:{args.scenes} scenes (crops of visible objects)",
            "epochs": args.epochs,
            "lr": args.lr,
            "val": f"synthetic:2000000:{args.val_scenes} scenes",
        },
        "metrics": metrics,
        "region": region_card(),
    }
    save_checkpoint(args.out, head, card)
    sys.stdout.write(f"{metrics}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
