"""A known ground plane fixes monocular depth up to the model's 2D accuracy.

A camera on a robot, a car or a tripod usually knows where the ground is: its height above the
floor or road and which way is down (KITTI ships exactly this as one plane per frame). An object
that stands on that plane touches it with the lowest corner of its box, so the ray through that
corner meets the plane at the depth the object really has. That is the cue a monocular
network cannot get from one image alone: its depth is only as good as its size prior (about 8 %
on our synthetic scenes), while the contact point is as good as the box's 2D geometry.

`ground_contact_scale` fuses the two. A box scaled about the camera centre by λ projects to the
same image, so the correction is one factor per box, applied to its centre and size alike
(`scale_boxes`). With x = log λ and the contact measurement m = log(d / (n · b)) (b the
predicted box's lowest corner, n · X = d the plane):

- the model's own depth is a prior x ~ N(0, σ_depth²);
- the contact is a measurement x ~ N(m, σ_c²) with σ_c = σ_angle / (n · b̂): a small error
  σ_angle in that corner ray's angle to the plane costs more the more grazing the ray is (a far
  object), so far objects lean on the model and near ones on the contact;
- x̂ = m σ_depth² / (σ_depth² + σ_c²), the posterior mean.

Objects whose contact disagrees with the model by more than `gate` (a factor e^gate) are taken to
stand on something else (a bottle on a table) and keep the model's depth, as do boxes whose
corner ray does not point at the plane.

Plane convention: ``(a, b, c, d)`` with ``a X + b Y + c Z + d = 0`` in the camera frame (metres),
as KITTI's road planes; any scale and sign. `normalise_plane` turns it into a unit normal n
pointing from the camera towards the plane and the camera's distance to it, d > 0.

## The plane estimated (issue 24)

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
height's is the category's log-size spread s_i (`model/geometry/size_priors.py`), which moves ỹ_i by
g · x_i · s_i. Outliers (a person on a balcony, a car on a transporter) are down-weighted by
Huber's iteratively reweighted least squares (k = 1.345, the 95 %-efficiency constant).

The estimate's own uncertainty goes with it (`GroundEstimate.sigma_angle`): a contact ray at
depth Z meets the estimated ground at an angle error √(σ_t² + σ_g² / Z² − 2 cov_gt / Z), which
is how loosely `ground_contact_scale` then weighs that contact against the box (`estimate_ground`;
`model.pipeline.detector.ground_from_detections` feeds it the 2D detector's boxes). A camera
well above its objects' tops sees their top faces, which makes their boxes taller: the height it
estimates is then low (an 8 % shortfall for a camera 2.4 m up among cars).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from model import geometry
from model.geometry.size_priors import ALL_PRIORS, size_log_spread

SIGMA_DEPTH = 0.1  # the model's log-depth error, as weighed against the contact; these two
SIGMA_ANGLE = 0.006  # radians: the contact ray's angle error (both picked on the selection seeds)
GATE = math.log(2.0)  # contact and model disagree by more than 2x: not standing on this plane


def normalise_plane(plane: Tensor) -> tuple[Tensor, Tensor]:
    """(..., 4) planes ``a X + b Y + c Z + d = 0`` → unit normals n (..., 3) pointing from the
    camera to the plane and distances d (...) > 0, so the plane is ``n · X = d``.

    Raises ValueError for non-finite values, a zero normal or a plane through the camera."""
    if plane.shape[-1:] != (4,):
        raise ValueError(f"a ground plane is (a, b, c, d), got shape {tuple(plane.shape)}")
    if not torch.isfinite(plane).all():
        raise ValueError("a ground plane must be finite")
    norm = plane[..., :3].norm(dim=-1)  # (...)
    if (norm < 1e-9).any():
        raise ValueError("a ground plane needs a non-zero normal (a, b, c)")
    offset = -plane[..., 3] / norm  # n · X = offset, n = (a, b, c) / |.|
    if (offset.abs() < 1e-6).any():
        raise ValueError("the ground plane passes through the camera (d = 0)")
    sign = offset.sign()
    return plane[..., :3] / norm[..., None] * sign[..., None], offset.abs()


def depth_at_height(uv: Tensor, K: Tensor, plane: Tensor, height: Tensor) -> Tensor:
    """The depth Z along each pixel's ray at which the ray is `height` metres above the plane:
    (..., 2) pixels, (..., 3, 3) K, (..., 4) planes, (...) heights → (...) Z. With `height`
    half an object's, the depth of the centre of an object standing on the plane that the
    pixel sees. NaN where the ray is never that high (above that height's horizon, behind
    the camera).

    With the plane n · X = h (`normalise_plane`, n pointing down to it) and the ray
    X = Z · K⁻¹ (u, v, 1): h − Z (n · r) = height, so Z = (h − height) / (n · r)."""
    n, h = normalise_plane(plane)
    homogeneous = torch.cat([uv, torch.ones_like(uv[..., :1])], dim=-1)  # (..., 3)
    ray = torch.linalg.solve(K, homogeneous.unsqueeze(-1)).squeeze(-1)  # (..., 3), r_z = 1
    z = (h - height) / (n * ray).sum(-1)  # (...)
    return torch.where(torch.isfinite(z) & (z > 0), z, torch.full_like(z, math.nan))


def lowest_corners(center: Tensor, size: Tensor, rotation: Tensor, normal: Tensor) -> Tensor:
    """Each box's corner farthest along the ground normal, the one a box resting on the ground
    touches it with (any bottom corner of an upright box): (..., 3) × 2, (..., 3, 3), (..., 3)
    → (..., 3)."""
    corners = geometry.box_corners(center, size, rotation)  # (..., 8, 3)
    along = (corners * normal[..., None, :]).sum(-1)  # (..., 8)
    corners = corners.expand(*along.shape, 3)
    index = along.argmax(-1)[..., None, None].expand(*along.shape[:-1], 1, 3)
    return corners.gather(-2, index)[..., 0, :]


def ground_contact_scale(
    center: Tensor,
    size: Tensor,
    rotation: Tensor,
    plane: Tensor,
    sigma_depth: float = SIGMA_DEPTH,
    sigma_angle: float = SIGMA_ANGLE,
    gate: float = GATE,
) -> Tensor:
    """The factor λ (...) to scale each box about the camera centre by so that it rests on the
    ground plane, fused with the model's own depth (module docstring).

    center, size (..., 3), rotation (..., 3, 3), plane (..., 4) broadcastable. λ = 1 where the
    contact ray does not meet the plane in front of the camera or the contact is gated out."""
    if sigma_depth <= 0 or sigma_angle < 0:
        raise ValueError("sigma_depth must be > 0 and sigma_angle >= 0")
    normal, distance = normalise_plane(plane.to(center.dtype))
    bottom = lowest_corners(center, size, rotation, normal)  # (..., 3)
    reach = bottom.norm(dim=-1)  # (...)
    cosine = (normal * bottom).sum(-1) / reach.clamp_min(1e-12)  # n · b̂
    meets = (cosine > 1e-4) & (reach > 1e-9)
    safe = torch.where(meets, cosine, torch.ones_like(cosine))
    m = torch.log(distance / (safe * reach.clamp_min(1e-12)))  # contact's log λ
    sigma_c = sigma_angle / safe
    x = m * sigma_depth**2 / (sigma_depth**2 + sigma_c**2)
    keep = meets & (m.abs() <= gate)
    return torch.where(keep, x, torch.zeros_like(x)).exp()


def scale_boxes(center: Tensor, size: Tensor, scale: Tensor) -> tuple[Tensor, Tensor]:
    """Boxes scaled about the camera centre by ``scale`` (...): same projection, same
    rotation; → (center, size)."""
    return center * scale[..., None], size * scale[..., None]


def rest_on_plane(
    center: Tensor, size: Tensor, rotation: Tensor, plane: Tensor
) -> tuple[Tensor, Tensor]:
    """The boxes moved along their rays onto the ground plane with the default weights:
    `scale_boxes` by `ground_contact_scale`; → (center, size)."""
    return scale_boxes(center, size, ground_contact_scale(center, size, rotation, plane))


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
    known_height: float | None = None,
) -> GroundEstimate | None:
    """The ground plane from the 2D boxes (x1, y1, x2, y2, pixels) of detections of
    `categories` (table names) in one image with intrinsics K, or None when fewer than two stand
    on the ground (`GROUND_CATEGORIES`, boxes not cut by the image's top or bottom edge), they
    do not constrain both unknowns, or the fit is not a camera's (height outside
    MIN_HEIGHT..MAX_HEIGHT, |pitch| > MAX_PITCH).

    With `known_height` (a rig's camera height, metres) only the pitch is fitted, the height
    held (`_fit_pitch`): a fixed rig knows its height to a centimetre or so but not the road's
    slope or the car's pitch under it, which are what move a far contact."""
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
    sigma_row = SIGMA_ROW_PX / fy
    if known_height is not None:
        return _fit_pitch(x, y, spread, sigma_row, known_height)
    A = np.stack([x, -np.ones_like(x)], axis=1)  # (N, 2) for (g, t)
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
        robust = _huber(np.abs(y - A @ np.array([g, t])) / sigma)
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


def standing_height(
    box: Sequence[float], K: np.ndarray, estimate: GroundEstimate, image_height: int
) -> tuple[float, float] | None:
    """The height (metres) of an upright object standing on `estimate`'s ground whose 2D box
    (x1, y1, x2, y2, pixels) is `box`, and its log-height standard deviation: `estimate_ground`'s
    row equation ỹ = g η / H − t solved for H, its error from the plane's (g, t) covariance
    and SIGMA_ROW_PX on both box rows. None where the box is cut by the image's top or bottom
    edge (its height is not the object's) or its bottom lies at or above the plane's horizon
    (it stands on something else, or on ground the plane does not describe)."""
    y1, y2 = float(box[1]), float(box[3])
    if not y2 > y1 or y1 <= BORDER_PX or y2 >= image_height - BORDER_PX:
        return None
    fy, cy = float(K[1, 1]), float(K[1, 2])
    g = estimate.height / math.cos(estimate.pitch)
    t = math.tan(estimate.pitch)
    below = (y2 - cy) / fy + t  # the bottom row's angle below the horizon
    if below <= 0.0:
        return None
    height = g * (y2 - y1) / fy / below
    (vgg, vgt), (_, vtt) = estimate.covariance
    jg, jt = 1.0 / g, -1.0 / below  # ∂ log H / ∂ (g, t)
    plane = jg * jg * vgg + 2.0 * jg * jt * vgt + jt * jt * vtt
    rows = SIGMA_ROW_PX**2 * ((1.0 / (y2 - y1) - 1.0 / (fy * below)) ** 2 + 1.0 / (y2 - y1) ** 2)
    return height, math.sqrt(max(plane, 0.0) + rows)


def _huber(r: np.ndarray) -> np.ndarray:
    """Huber's IRLS weights of normalised residuals r (N,) → (N,)."""
    return np.where(r <= HUBER_K, 1.0, HUBER_K / np.maximum(r, 1e-12))


def _fit_pitch(
    x: np.ndarray, y: np.ndarray, spread: np.ndarray, sigma_row: float, height: float
) -> GroundEstimate | None:
    """`estimate_ground`'s rows (x_i = η_i / H_i, ỹ_i, log-height spreads) fitted for the pitch
    alone with the camera `height` held: t_i = g x_i − ỹ_i with g = h √(1 + t²), a weighted
    Huber mean iterated with g; (g, t)'s covariance is t's variance carried to g by dg/dt."""
    if not MIN_HEIGHT <= height <= MAX_HEIGHT:
        return None
    robust = np.ones_like(x)
    t, var_t = 0.0, 0.0
    for _ in range(ITERATIONS):
        g = height * math.hypot(1.0, t)
        sigma = np.sqrt(sigma_row**2 + (g * x * spread) ** 2)  # (N,)
        w = robust / sigma**2
        var_t = 1.0 / float(w.sum())
        t = float((w * (g * x - y)).sum()) * var_t
        robust = _huber(np.abs(g * x - y - t) / sigma)
    if len(x) > 1:
        dof = max(float(robust.sum()) - 1.0, 1.0)
        var_t *= max(float((w * (g * x - y - t) ** 2).sum()) / dof, 1.0)
    pitch = math.atan(t)
    if abs(pitch) > MAX_PITCH:
        return None
    dg = height * t / math.hypot(1.0, t)  # dg/dt
    return GroundEstimate(
        height=height,
        pitch=pitch,
        covariance=((dg * dg * var_t, dg * var_t), (dg * var_t, var_t)),
        n_used=int((robust > 0.5).sum()),
    )
