"""The camera's ground plane estimated from objects that stand on it (issue 24).

A camera that does not know its plane still sees it: every car, person or chair in the picture
touches the ground with the bottom of its 2D box, and its known real-world height says how far
away it is. Objects of known height at several distances fix the camera's height above the ground
and its pitch (Hoiem, Efros and Hebert, "Putting Objects in Perspective", CVPR 2006: the bottom
row of an object and its image height determine the horizon and the camera height).

For a camera pitched down by θ at height h above a flat ground, a point of the ground at depth Z
seen at the normalised image row ỹ = (v − c_y) / f_y satisfies

    ỹ = g / Z − t,        g = h / cos θ,   t = tan θ

and an upright object of height H whose 2D box is η = (y2 − y1) / f_y tall stands at 1 / Z ≈ η / H.
So each detection i gives one linear equation in (g, t), with x_i = η_i / H_i and ỹ_i its box's
bottom row:

    ỹ_i = g · x_i − t

solved by weighted least squares: the bottom row's error is a pixel or two (`SIGMA_ROW_PX`), the
height's is the category's log-size spread s_i (`model/size_priors.py`), which moves ỹ_i by
g · x_i · s_i. Outliers (a person on a balcony, a car on a transporter) are down-weighted by
Huber's iteratively reweighted least squares (k = 1.345, the 95 %-efficiency constant).

The estimate's own uncertainty goes with it (`GroundEstimate.sigma_angle`): a contact ray at
depth Z meets the estimated ground at an angle error √(σ_t² + σ_g² / Z² − 2 cov_gt / Z), which
is how loosely `model/ground.py` then weighs that contact against the box.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from model.size_priors import ALL_PRIORS, size_log_spread

if TYPE_CHECKING:
    from model.detector import Detection

# Categories whose 2D box bottom is where they touch the ground (their table height is the
# standing object's): road users and floor-standing furniture.
GROUND_CATEGORIES = frozenset(
    {
        "car",
        "van",
        "truck",
        "bus",
        "tram",
        "pedestrian",
        "cyclist",
        "bicycle",
        "motorcycle",
        "traffic cone",
        "chair",
        "table",
        "desk",
        "sofa",
        "bed",
        "cabinet",
        "bookshelf",
        "dresser",
        "refrigerator",
    }
)
SIGMA_ROW_PX = 2.0  # a detected box's bottom edge error, pixels
HUBER_K = 1.345
MIN_HEIGHT, MAX_HEIGHT = 0.2, 10.0  # metres: camera heights a request can plausibly come from
MAX_PITCH = math.radians(30.0)
BORDER_PX = 2.0  # a box this close to the image's top or bottom edge is cut: its height is not
ITERATIONS = 10


@dataclass(frozen=True)
class GroundEstimate:
    height: float  # metres, camera centre above the ground
    pitch: float  # radians, > 0: the camera looks down
    covariance: tuple[tuple[float, float], tuple[float, float]]  # of (g, t)
    n_used: int  # detections with a non-negligible final weight

    @property
    def plane(self) -> tuple[float, float, float, float]:
        """(a, b, c, d), a X + b Y + c Z + d = 0 in the camera frame (y down, z forward): the
        unit normal (0, cos θ, sin θ) pointing down from the camera, n · X = h."""
        return (0.0, math.cos(self.pitch), math.sin(self.pitch), -self.height)

    def sigma_angle(self, depth: float) -> float:
        """Radians: how far off a ground contact ray at `depth` metres may meet this plane."""
        (vgg, vgt), (_, vtt) = self.covariance
        inv = 1.0 / max(depth, 1e-3)
        return math.sqrt(max(vtt + vgg * inv * inv - 2.0 * vgt * inv, 0.0))


def estimate_ground(
    boxes: Sequence[Sequence[float]],
    categories: Sequence[str],
    K: np.ndarray,
    image_height: int,
) -> GroundEstimate | None:
    """The ground plane from the 2D boxes (x1, y1, x2, y2, pixels) of detections of
    `categories` (table names) in one image with intrinsics K, or None when fewer than two stand
    on the ground (`GROUND_CATEGORIES`, boxes not cut by the image's top or bottom edge), they
    do not constrain both unknowns, or the fit is not a camera's (height outside
    MIN_HEIGHT..MAX_HEIGHT, |pitch| > MAX_PITCH)."""
    if len(boxes) != len(categories):
        raise ValueError(f"{len(boxes)} boxes for {len(categories)} categories")
    K = np.asarray(K, dtype=np.float64)
    fy, cy = float(K[1, 1]), float(K[1, 2])
    rows = []
    for box, category in zip(boxes, categories, strict=True):
        y1, y2 = float(box[1]), float(box[3])
        if category not in GROUND_CATEGORIES or not y2 > y1:
            continue
        if y1 <= BORDER_PX or y2 >= image_height - BORDER_PX:
            continue
        height = ALL_PRIORS[category][1]
        rows.append(((y2 - y1) / fy / height, (y2 - cy) / fy, size_log_spread(category)[1]))
    if len(rows) < 2:
        return None
    x, y, spread = (np.array(c, dtype=np.float64) for c in zip(*rows, strict=True))
    A = np.stack([x, -np.ones_like(x)], axis=1)  # (N, 2) for (g, t)
    sigma_row = SIGMA_ROW_PX / fy
    robust = np.ones_like(x)
    g, t = 1.0, 0.0
    cov = np.zeros((2, 2))
    for _ in range(ITERATIONS):
        sigma = np.sqrt(sigma_row**2 + (max(g, 0.0) * x * spread) ** 2)  # (N,)
        w = robust / sigma**2
        normal = A.T @ (A * w[:, None])
        if np.linalg.cond(normal) > 1e12:
            return None  # all at one distance: the height and the pitch trade off
        cov = np.linalg.inv(normal)
        g, t = cov @ (A.T @ (w * y))
        r = np.abs(y - A @ np.array([g, t])) / sigma
        robust = np.where(r <= HUBER_K, 1.0, HUBER_K / np.maximum(r, 1e-12))
    if len(x) > 2:  # the residual scatter, where there is any to measure
        dof = max(float(robust.sum()) - 2.0, 1.0)
        chi2 = float((w * (y - A @ np.array([g, t])) ** 2).sum()) / dof
        cov = cov * max(chi2, 1.0)
    pitch = math.atan(float(t))
    height = float(g) * math.cos(pitch)
    if not (MIN_HEIGHT <= height <= MAX_HEIGHT and abs(pitch) <= MAX_PITCH):
        return None
    return GroundEstimate(
        height=height,
        pitch=pitch,
        covariance=((float(cov[0, 0]), float(cov[0, 1])), (float(cov[1, 0]), float(cov[1, 1]))),
        n_used=int((robust > 0.5).sum()),
    )


def estimate_from_detections(
    detections: Sequence[Detection], K: np.ndarray, image_height: int, least_score: float
) -> GroundEstimate | None:
    """`estimate_ground` from the 2D detector's boxes (model/detector.py) that score at least
    `least_score`; Open Images' "Vehicle" (a car, a bus or a tram: heights 1.5 to 3.5 m) is
    left out."""
    kept = [
        d
        for d in detections
        if d.score >= least_score and d.category is not None and d.label != "Vehicle"
    ]
    return estimate_ground(
        [d.box for d in kept],
        [d.category for d in kept],
        K,
        image_height,  # type: ignore[misc]
    )
