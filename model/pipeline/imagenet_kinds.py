"""Which kind of object a detected box holds, read by the ImageNet classifier (issue 25).

The 2D detector (model/pipeline/detector.py) calls every road vehicle "Car" or "Vehicle", so
"the van", "is there a bus?" or "which vehicle could carry the cargo?" cannot be told from its
labels. The EfficientNet-Lite0 the region reader runs (model/network/efficientnet.py) keeps its
ImageNet-1000 classifier `_fc`, whose classes name vehicle kinds (minivan, moving van, trailer
truck, school bus, ...). `kinds` crops each box (`crop_region` of
model/pipeline/region_reader.py, at the classifier's 224 px), classifies it and sums the softmax
over each project category's ImageNet classes (indices in the standard ImageNet-1k order).
`kind_crops` (CPU, no weights: the processor's) and `classify` (the backbone) are its two halves,
so a caption's candidates are cropped where it is planned and classified with the batch's
others in one backbone call (`Grounder.read_kinds`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import torch

from model.network.efficientnet import EfficientNetLite
from model.pipeline.region_reader import crop_region, crop_tensor

IMAGENET_SIDE = 224  # the classifier's training resolution
# "The van" presupposes a van: when no candidate's ImageNet kind is a van, the vehicle most likely
# to be one is taken if the classifier gives it at least this chance (one in ten; not tuned).
PRESUPPOSED_KIND = 0.1
# Project vehicle categories → their ImageNet-1k classes.
VEHICLE_CLASSES: dict[str, tuple[int, ...]] = {
    # beach wagon, cab, convertible, jeep, limousine, Model T, racer, sports car, car wheel, grille
    "car": (436, 468, 511, 609, 627, 661, 751, 817, 479, 581),
    # ambulance, minibus, minivan, moving van, police van, recreational vehicle
    "van": (407, 654, 656, 675, 734, 757),
    # fire engine, garbage truck, pickup, tow truck, trailer truck
    "truck": (555, 569, 717, 864, 867),
    # school bus, trolleybus
    "bus": (779, 874),
    # streetcar
    "tram": (829,),
}

# Indoor categories the 2D detector does not know → their ImageNet-1k classes (no ImageNet class
# names a mirror, an ottoman or a night stand).
INDOOR_CLASSES: dict[str, tuple[int, ...]] = {
    "lamp": (846, 619),  # table lamp, lampshade
    "bed": (564, 831, 750),  # four-poster, studio couch, quilt
    "sofa": (831,),  # studio couch
    "bookshelf": (453,),  # bookcase
    "projector": (745,),
    "switch": (844,),  # switch, electric switch
    "television": (851,),
    "monitor": (664, 782),  # monitor, screen
    "refrigerator": (760,),
    "microwave": (651,),
    "oven": (827,),  # stove
    "toilet": (861,),  # toilet seat
    "bathtub": (435, 876),  # bathtub, tub
    "sink": (896,),  # washbasin
    "dresser": (493,),  # chiffonier
    "cabinet": (495, 553, 648),  # china cabinet, file cabinet, medicine chest
    "pillow": (721,),
    "bin": (412,),  # ashcan
    "door": (799,),  # sliding door
}


def kinds(
    backbone: EfficientNetLite,
    image: np.ndarray,
    boxes: Sequence[Sequence[float]],
    classes: Mapping[str, tuple[int, ...]] = VEHICLE_CLASSES,
) -> list[dict[str, float]]:
    """For each (x1, y1, x2, y2) box of `image` ((H, W, 3) uint8 RGB): each category's summed
    ImageNet probability."""
    return classify(backbone, kind_crops(image, boxes), classes)


def kind_crops(image: np.ndarray, boxes: Sequence[Sequence[float]]) -> list[np.ndarray]:
    """The classifier's (224, 224, 3) uint8 crop of each (x1, y1, x2, y2) box of `image`."""
    return [crop_region(image, box, side=IMAGENET_SIDE) for box in boxes]


def classify(
    backbone: EfficientNetLite,
    crops: Sequence[np.ndarray],
    classes: Mapping[str, tuple[int, ...]] = VEHICLE_CLASSES,
) -> list[dict[str, float]]:
    """For each crop (`kind_crops`, of any images): each category's summed ImageNet
    probability, all crops in one forward."""
    if not crops:
        return []
    device = next(backbone.parameters()).device
    with torch.inference_mode():
        logits = backbone.classify(crop_tensor(crops).to(device))  # (N, 1000)
        probs = logits.float().softmax(-1).cpu().numpy()
    return [{name: float(p[list(ids)].sum()) for name, ids in classes.items()} for p in probs]


def kind_of(scores: Mapping[str, float]) -> str:
    """The category with the highest summed probability."""
    return max(scores, key=lambda name: scores[name])
