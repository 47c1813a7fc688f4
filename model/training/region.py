"""Training the region reader (model/pipeline/region_reader.py) on synthetic crops.

Crops of synthetic objects (`model/data/synthetic.py`) with box jitter, mirror flips (α → −α),
colour / blur / noise randomisation, real-photo backgrounds, textures and occluders
(`model/data/photos.py`) and image-edge truncation; the frozen backbone's features are computed
once and cached, then the head trains for many epochs.

    python -m model.training.region train --out model/checkpoints/default_region.safetensors
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from model.geometry.box_fit import allocentric_yaw
from model.network.efficientnet import (
    EfficientNetLite,
    load_pretrained,
)
from model.pipeline.region_reader import (
    BINS,
    CROP,
    MIRROR_NUMBERS,
    RegionHead,
    RegionModel,
    bin_centres,
    box_numbers,
    crop_region,
    crop_tensor,
    decode_yaw,
    region_checkpoint_card,
)

if TYPE_CHECKING:
    from model.data.synthetic import SyntheticConfig

logger = logging.getLogger(__name__)


def yaw_targets(alpha: Tensor, sigma_bins: float = 1.0) -> Tensor:
    """(B,) α → (B, BINS) soft labels: a wrapped Gaussian over the bins (period π)."""
    d = alpha.double()[:, None] - bin_centres()[None]  # (B, BINS)
    d = torch.remainder(d + math.pi / 2, math.pi) - math.pi / 2
    w = torch.exp(-0.5 * (d / (sigma_bins * math.pi / BINS)) ** 2)
    return (w / w.sum(-1, keepdim=True)).float()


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
    from model.data.photos import PHOTO_FILES, PHOTO_PACKAGE, load_photos
    from model.loaders.checkpoint import save_checkpoint

    p = argparse.ArgumentParser(
        prog="python -m model.training.region", description=__doc__.split("\n")[0]
    )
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
