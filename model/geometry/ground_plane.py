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
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from model import geometry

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
