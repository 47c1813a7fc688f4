"""Camera and 3D box geometry (LLMI3D paper, "Geometry Projection-Based 3D Reasoning").

Conventions, stated once (DESIGN.md section 3):

- Camera frame: +x right, +y down, +z forward, metres. Column vectors: ``p_cam = R p_obj + t``.
- Pixels ``(u, v)``: origin at the top-left *corner* of the top-left pixel, u right, v down.
  So resizing an image by ``s`` maps ``u -> s u`` exactly (no half-pixel terms).
- Intrinsics ``K = [[fx, s, cx], [0, fy, cy], [0, 0, 1]]`` (skew ``s`` normally 0), in pixels of
  the image as uploaded.
- A box: ``center`` (geometric centre, camera frame), ``size`` ordered (length, height, width)
  = extents along the object's local (x, y, z), ``rotation`` R mapping object axes to camera
  axes: ``corner = R · local + center``.
- Corner order (Omni3D / pytorch3d), local signs (x, y, z):
  v0=(-,-,-) v1=(+,-,-) v2=(+,+,-) v3=(-,+,-) v4=(-,-,+) v5=(+,-,+) v6=(+,+,+) v7=(-,+,+).
- 6D rotation: the first two *rows* of R (pytorch3d convention), Gram–Schmidt back.
- Quaternions ``(w, x, y, z)``, unit, canonical ``w >= 0``.
- Euler angles: ``R = Ry(yaw) @ Rx(pitch) @ Rz(roll)``, yaw about camera +y as KITTI's ``ry``:
  ``Ry = [[c, 0, s], [0, 1, 0], [-s, 0, c]]``.
- Allocentric rotation: relative to the ray through the box centre. ``R_ego = R_ray · R_allo``
  where ``R_ray`` is the smallest rotation taking the optical axis (0, 0, 1) to that ray.

Every function is torch only, batched over leading dims and works in float32 and float64;
all but the boolean/clipping helpers are differentiable.
"""

from __future__ import annotations

import functools
import math

import torch
import torch.nn.functional as F
from torch import Tensor

from model.geometry.iou3d import box3d_iou, box3d_iou_axis_aligned, box3d_volume

__all__ = [
    "BOX_EDGES",
    "CORNER_SIGNS",
    "allocentric_to_egocentric",
    "back_project",
    "bbox_2d_from_box",
    "bbox_2d_from_corners",
    "box3d_iou",
    "box3d_iou_axis_aligned",
    "box3d_volume",
    "box_corners",
    "corners_in_front",
    "default_intrinsics",
    "egocentric_to_allocentric",
    "euler_to_matrix",
    "height_depth",
    "letterbox_intrinsics",
    "matrix_to_euler",
    "matrix_to_quaternion",
    "matrix_to_rotation_6d",
    "project_points",
    "quaternion_to_matrix",
    "real_to_virtual_depth",
    "rotation_6d_to_matrix",
    "scale_intrinsics",
    "virtual_to_real_depth",
    "yaw_to_matrix",
]

Number = float | int
Scalar = Tensor | float | int

# (8, 3) local corner signs in the order v0..v7 above.
CORNER_SIGNS = (
    (-1.0, -1.0, -1.0),
    (1.0, -1.0, -1.0),
    (1.0, 1.0, -1.0),
    (-1.0, 1.0, -1.0),
    (-1.0, -1.0, 1.0),
    (1.0, -1.0, 1.0),
    (1.0, 1.0, 1.0),
    (-1.0, 1.0, 1.0),
)
# The 12 box edges as corner index pairs (4 along local x, 4 along y, 4 along z).
BOX_EDGES = (
    (0, 1),
    (3, 2),
    (4, 5),
    (7, 6),
    (0, 3),
    (1, 2),
    (4, 7),
    (5, 6),
    (0, 4),
    (1, 5),
    (2, 6),
    (3, 7),
)


def _check(t: Tensor, name: str, trailing: tuple[int, ...], layout: str) -> None:
    """Raise ValueError unless ``t`` is a floating tensor whose last dims are ``trailing``."""
    if not isinstance(t, Tensor):
        raise ValueError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    if t.ndim < len(trailing) or tuple(t.shape[t.ndim - len(trailing) :]) != trailing:
        raise ValueError(f"{name} must have shape {layout}, got {tuple(t.shape)}")
    if not t.is_floating_point():
        raise ValueError(f"{name} must be a floating-point tensor, got {t.dtype}")


def _batch(*shapes: torch.Size, names: str) -> torch.Size:
    if shapes and all(s == shapes[0] for s in shapes[1:]):  # the common case: no broadcasting
        return shapes[0]
    try:
        return torch.broadcast_shapes(*shapes)
    except RuntimeError as err:
        dims = ", ".join(str(tuple(s)) for s in shapes)
        raise ValueError(f"leading dims of {names} do not broadcast: {dims}") from err


def _promote(*tensors: Tensor) -> tuple[Tensor, ...]:
    """Cast tensors to their common floating dtype (e.g. float32 points with a float64 K)."""
    dtype = functools.reduce(torch.promote_types, (t.dtype for t in tensors))
    return tuple(t.to(dtype) for t in tensors)


# --------------------------------------------------------------------------------------------
# Boxes and projection
# --------------------------------------------------------------------------------------------


def box_corners(center: Tensor, size: Tensor, rotation: Tensor) -> Tensor:
    """The 8 corners of oriented boxes, in the order v0..v7.

    center: (..., 3), size: (..., 3) as (length, height, width), rotation: (..., 3, 3)
    -> (..., 8, 3) with ``corner_k = R · (signs_k ⊙ size / 2) + center``.
    """
    _check(center, "center", (3,), "(..., 3)")
    _check(size, "size", (3,), "(..., 3)")
    _check(rotation, "rotation", (3, 3), "(..., 3, 3)")
    _batch(center.shape[:-1], size.shape[:-1], rotation.shape[:-2], names="center, size, rotation")
    center, size, rotation = _promote(center, size, rotation)
    signs = torch.tensor(CORNER_SIGNS, dtype=size.dtype, device=size.device)  # (8, 3)
    local = signs * (size[..., None, :] / 2)  # (..., 8, 3)
    return local @ rotation.transpose(-1, -2) + center[..., None, :]  # (..., 8, 3): (R x)ᵀ = xᵀRᵀ


def project_points(points: Tensor, K: Tensor) -> Tensor:
    """Pinhole projection ``u = (fx X + s Y)/Z + cx``, ``v = fy Y/Z + cy``.

    points: (..., N, 3) camera frame, K: (..., 3, 3) -> (..., N, 2). Points with ``Z <= 0`` give
    meaningless pixels (see ``corners_in_front`` / ``bbox_2d_from_box``).
    """
    _check(points, "points", (3,), "(..., N, 3)")
    _check(K, "K", (3, 3), "(..., 3, 3)")
    if points.ndim < 2:
        raise ValueError(f"points must have shape (..., N, 3), got {tuple(points.shape)}")
    _batch(points.shape[:-2], K.shape[:-2], names="points, K")
    points, K = _promote(points, K)
    homogeneous = points @ K.transpose(-1, -2)  # (..., N, 3): (K p)ᵀ
    return homogeneous[..., :2] / homogeneous[..., 2:3]  # (..., N, 2)


def back_project(uv: Tensor, depth: Tensor, K: Tensor) -> Tensor:
    """Pixel + depth to camera-frame point: ``X = Z/fx (u − cx)``, ``Y = Z/fy (v − cy)``.

    uv: (..., 2), depth: (...) the Z coordinate, K: (..., 3, 3) -> (..., 3).
    """
    _check(uv, "uv", (2,), "(..., 2)")
    _check(K, "K", (3, 3), "(..., 3, 3)")
    if not isinstance(depth, Tensor) or not depth.is_floating_point():
        raise ValueError(
            f"depth must be a floating-point torch.Tensor of shape (...), got {depth!r}"
        )
    _batch(uv.shape[:-1], depth.shape, K.shape[:-2], names="uv, depth, K")
    fx, skew, cx = K[..., 0, 0], K[..., 0, 1], K[..., 0, 2]
    fy, cy = K[..., 1, 1], K[..., 1, 2]
    y_n = (uv[..., 1] - cy) / fy  # normalised image coords: v = fy y_n + cy
    x_n = (uv[..., 0] - cx - skew * y_n) / fx  # u = fx x_n + s y_n + cx
    return torch.stack(torch.broadcast_tensors(x_n * depth, y_n * depth, depth), dim=-1)  # (..., 3)


def corners_in_front(corners_3d: Tensor, near: float = 1e-3) -> Tensor:
    """Which points lie in front of the near plane ``Z > near``. (..., N, 3) -> bool (..., N)."""
    _check(corners_3d, "corners_3d", (3,), "(..., N, 3)")
    return corners_3d[..., 2] > near


def bbox_2d_from_corners(corners_2d: Tensor, width: Number, height: Number) -> Tensor:
    """Extent ``x1, y1, x2, y2`` of projected points, clipped to ``[0, W] x [0, H]``.

    corners_2d: (..., N, 2) -> (..., 4). Only meaningful when every point is in front of the
    camera: a point behind it projects through the centre to the wrong side. For boxes that
    cross the camera plane use ``bbox_2d_from_box``.
    """
    _check(corners_2d, "corners_2d", (2,), "(..., N, 2)")
    if corners_2d.ndim < 2 or corners_2d.shape[-2] == 0:
        raise ValueError(f"corners_2d must have shape (..., N>0, 2), got {tuple(corners_2d.shape)}")
    if not (width > 0 and height > 0):
        raise ValueError(f"image size must be positive, got width={width}, height={height}")
    lo, hi = corners_2d.amin(dim=-2), corners_2d.amax(dim=-2)  # (..., 2)
    box = torch.cat((lo, hi), dim=-1)  # (..., 4)
    limit = torch.tensor([width, height, width, height], dtype=box.dtype, device=box.device)
    return torch.minimum(box.clamp(min=0), limit)


def bbox_2d_from_box(
    center: Tensor,
    size: Tensor,
    rotation: Tensor,
    K: Tensor,
    width: Number,
    height: Number,
    near: float = 1e-3,
) -> Tensor:
    """2D box of a 3D box's image, correct also when the box crosses the camera plane.

    The box is first clipped by the half-space ``Z >= near``: the clipped solid's vertices are
    the corners in front plus the points where the 12 edges cross ``Z = near``. Their projected
    extent, clipped to ``[0, W] x [0, H]``, is returned as (..., 4) ``x1, y1, x2, y2``. Boxes
    lying wholly behind the near plane have no image: their row is NaN.

    center: (..., 3), size: (..., 3), rotation: (..., 3, 3), K: (..., 3, 3) -> (..., 4)
    """
    _check(K, "K", (3, 3), "(..., 3, 3)")
    if not (width > 0 and height > 0):
        raise ValueError(f"image size must be positive, got width={width}, height={height}")
    if not near > 0:
        raise ValueError(f"near must be positive, got {near}")
    corners = box_corners(center, size, rotation)  # (..., 8, 3)
    edges = torch.tensor(BOX_EDGES, device=corners.device)  # (12, 2)
    p, q = corners[..., edges[:, 0], :], corners[..., edges[:, 1], :]  # (..., 12, 3) each
    zp, zq = p[..., 2], q[..., 2]  # (..., 12)
    crosses = (zp > near) != (zq > near)
    t = torch.where(crosses, (near - zp) / torch.where(crosses, zq - zp, 1.0), 0.0)
    cut = p + t[..., None] * (q - p)  # (..., 12, 3): Z = near on crossing edges
    points = torch.cat((corners, cut), dim=-2)  # (..., 20, 3)
    keep = torch.cat((corners[..., 2] > near, crosses), dim=-1)  # (..., 20)
    # Park unused points at Z = 1 on the optical axis, then mask them out of the min / max.
    safe = torch.where(
        keep[..., None], points, torch.zeros_like(points) + points.new_tensor([0, 0, 1])
    )
    uv = project_points(safe, K)  # (..., 20, 2)
    inf = torch.finfo(uv.dtype).max
    lo = torch.where(keep[..., None], uv, inf).amin(dim=-2)  # (..., 2)
    hi = torch.where(keep[..., None], uv, -inf).amax(dim=-2)  # (..., 2)
    box = torch.cat((lo, hi), dim=-1)  # (..., 4)
    limit = torch.tensor([width, height, width, height], dtype=box.dtype, device=box.device)
    box = torch.minimum(box.clamp(min=0), limit)
    return torch.where(keep.any(dim=-1, keepdim=True), box, math.nan)


# --------------------------------------------------------------------------------------------
# Depth (paper: virtual depth Z1 and height depth Z2)
# --------------------------------------------------------------------------------------------


def _check_broadcast(**values: Scalar) -> None:
    shapes = [v.shape for v in values.values() if isinstance(v, Tensor)]
    _batch(*shapes, names=", ".join(values))


def virtual_to_real_depth(
    d_v: Scalar, fx: Scalar, width: Scalar, virtual_fx: Scalar, virtual_width: Scalar
) -> Scalar:
    """Real depth from the virtual camera's depth: ``Z1 = d_v · (fx / fx^v) · (w^v / w)``.

    Elementwise; tensors and Python numbers broadcast. ``fx``, ``width`` of the real image.
    """
    _check_broadcast(
        d_v=d_v, fx=fx, width=width, virtual_fx=virtual_fx, virtual_width=virtual_width
    )
    return d_v * (fx / virtual_fx) * (virtual_width / width)


def real_to_virtual_depth(
    depth: Scalar, fx: Scalar, width: Scalar, virtual_fx: Scalar, virtual_width: Scalar
) -> Scalar:
    """Inverse of ``virtual_to_real_depth``: ``d_v = Z · (fx^v / fx) · (w / w^v)``. Elementwise."""
    _check_broadcast(
        depth=depth, fx=fx, width=width, virtual_fx=virtual_fx, virtual_width=virtual_width
    )
    return depth * (virtual_fx / fx) * (width / virtual_width)


def height_depth(H: Scalar, h: Scalar, fy: Scalar) -> Scalar:
    """Depth from metric height ``H`` and projected pixel height ``h``: ``Z2 = H / h · fy``.

    Elementwise. ``h -> 0`` gives ``inf``; callers fall back to ``Z1`` where ``h`` is unusable.
    """
    _check_broadcast(H=H, h=h, fy=fy)
    return H / h * fy


# --------------------------------------------------------------------------------------------
# Rotations
# --------------------------------------------------------------------------------------------


def rotation_6d_to_matrix(d6: Tensor) -> Tensor:
    """6D representation (first two rows of R) to a rotation matrix by Gram–Schmidt.

    d6: (..., 6) -> (..., 3, 3) with rows
    ``b1 = a1/|a1|``, ``b2 ∝ a2 − (b1·a2) b1``, ``b3 = b1 × b2``.
    """
    _check(d6, "d6", (6,), "(..., 6)")
    a1, a2 = d6[..., :3], d6[..., 3:]  # (..., 3) each
    b1 = F.normalize(a1, dim=-1)
    b2 = F.normalize(a2 - (b1 * a2).sum(-1, keepdim=True) * b1, dim=-1)
    b3 = torch.cross(b1, b2, dim=-1)
    return torch.stack((b1, b2, b3), dim=-2)  # (..., 3, 3) rows


def matrix_to_rotation_6d(R: Tensor) -> Tensor:
    """First two rows of R, flattened. (..., 3, 3) -> (..., 6)."""
    _check(R, "R", (3, 3), "(..., 3, 3)")
    return R[..., :2, :].flatten(-2)  # (..., 6)


def _skew(v: Tensor) -> Tensor:
    """Cross-product matrix ``[v]x`` with ``[v]x w = v × w``. (..., 3) -> (..., 3, 3)."""
    x, y, z = v.unbind(-1)
    zero = torch.zeros_like(x)
    rows = (
        torch.stack((zero, -z, y), -1),
        torch.stack((z, zero, -x), -1),
        torch.stack((-y, x, zero), -1),
    )
    return torch.stack(rows, dim=-2)


def _ray_rotation(uv: Tensor, K: Tensor) -> Tensor:
    """Smallest rotation taking the optical axis ``e_z`` to the ray ``r ∝ K⁻¹ [u, v, 1]``.

    Rodrigues without normalising the axis: with ``w = e_z × r`` (|w| = sin θ) and
    ``c = e_z · r = cos θ``, ``R = I + [w]x + [w]x² / (1 + c)``. This is smooth at ``r = e_z``
    (R = I, finite gradients) and only singular at ``c = −1``, which a pixel ray (Z > 0)
    never reaches. uv: (..., 2), K: (..., 3, 3) -> (..., 3, 3).
    """
    ray = back_project(uv, torch.ones_like(uv[..., 0]), K)  # (..., 3) = (x_n, y_n, 1), |ray| >= 1
    ray = ray / ray.norm(dim=-1, keepdim=True)
    w = torch.stack((-ray[..., 1], ray[..., 0], torch.zeros_like(ray[..., 0])), dim=-1)  # e_z × r
    W = _skew(w)  # (..., 3, 3)
    eye = torch.eye(3, dtype=ray.dtype, device=ray.device)
    return eye + W + (W @ W) / (1 + ray[..., 2])[..., None, None]


def allocentric_to_egocentric(R: Tensor, uv: Tensor, K: Tensor) -> Tensor:
    """``R_ego = R_ray(u, v) · R_allo``.

    R: (..., 3, 3), uv: (..., 2) box-centre pixel, K: (..., 3, 3) -> (..., 3, 3)
    """
    _check(R, "R", (3, 3), "(..., 3, 3)")
    ray_rotation, R = _promote(_ray_rotation(uv, K), R)
    return ray_rotation @ R


def egocentric_to_allocentric(R: Tensor, uv: Tensor, K: Tensor) -> Tensor:
    """``R_allo = R_ray(u, v)ᵀ · R_ego``.

    R: (..., 3, 3), uv: (..., 2) box-centre pixel, K: (..., 3, 3) -> (..., 3, 3)
    """
    _check(R, "R", (3, 3), "(..., 3, 3)")
    ray_rotation, R = _promote(_ray_rotation(uv, K), R)
    return ray_rotation.transpose(-1, -2) @ R


def _sqrt_positive(x: Tensor) -> Tensor:
    """``sqrt(max(x, 0))`` with zero gradient where ``x <= 0`` (instead of inf/NaN)."""
    positive = x > 0
    return torch.where(positive, torch.sqrt(torch.where(positive, x, 1.0)), 0.0)


def matrix_to_quaternion(R: Tensor) -> Tensor:
    """Rotation matrix to unit quaternion ``(w, x, y, z)`` with ``w >= 0``.

    Four candidate solutions, each dividing by one of ``4|w|, 4|x|, 4|y|, 4|z|``; the one with
    the largest divisor (always >= 2) is chosen, so no branch loses precision.
    R: (..., 3, 3) -> (..., 4)
    """
    _check(R, "R", (3, 3), "(..., 3, 3)")
    m00, m01, m02, m10, m11, m12, m20, m21, m22 = R.flatten(-2).unbind(-1)
    # (2|w|, 2|x|, 2|y|, 2|z|) from the diagonal: 4w² = 1 + tr(R), 4x² = 1 + m00 − m11 − m22, ...
    two_abs = _sqrt_positive(
        torch.stack(
            (1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22), -1
        )
    )  # (..., 4)
    candidates = torch.stack(
        (
            torch.stack((two_abs[..., 0] ** 2, m21 - m12, m02 - m20, m10 - m01), -1),  # 4w · q
            torch.stack((m21 - m12, two_abs[..., 1] ** 2, m10 + m01, m02 + m20), -1),  # 4x · q
            torch.stack((m02 - m20, m10 + m01, two_abs[..., 2] ** 2, m12 + m21), -1),  # 4y · q
            torch.stack((m10 - m01, m20 + m02, m21 + m12, two_abs[..., 3] ** 2), -1),  # 4z · q
        ),
        dim=-2,
    )  # (..., 4 candidates, 4)
    candidates = candidates / (2 * two_abs.clamp(min=0.1))[..., None]  # unselected rows stay finite
    best = two_abs.argmax(dim=-1)  # (...)
    q = candidates.gather(-2, best[..., None, None].expand(*best.shape, 1, 4)).squeeze(
        -2
    )  # (..., 4)
    return torch.where(q[..., :1] < 0, -q, q)


def quaternion_to_matrix(q: Tensor) -> Tensor:
    """Quaternion ``(w, x, y, z)`` of any non-zero norm to a rotation. (..., 4) -> (..., 3, 3)."""
    _check(q, "q", (4,), "(..., 4)")
    w, x, y, z = q.unbind(-1)
    s = 2 / (q * q).sum(-1)  # 2 / |q|²
    rows = (
        torch.stack((1 - s * (y * y + z * z), s * (x * y - z * w), s * (x * z + y * w)), -1),
        torch.stack((s * (x * y + z * w), 1 - s * (x * x + z * z), s * (y * z - x * w)), -1),
        torch.stack((s * (x * z - y * w), s * (y * z + x * w), 1 - s * (x * x + y * y)), -1),
    )
    return torch.stack(rows, dim=-2)  # (..., 3, 3)


def _as_tensor(*values: Scalar) -> list[Tensor]:
    """Python numbers and tensors to tensors of one floating dtype, broadcast together."""
    tensors = [v for v in values if isinstance(v, Tensor)]
    floating = [t.dtype for t in tensors if t.is_floating_point()]
    dtype = (
        functools.reduce(torch.promote_types, floating) if floating else torch.get_default_dtype()
    )
    device = tensors[0].device if tensors else None
    out = [torch.as_tensor(v, dtype=dtype, device=device) for v in values]
    return list(torch.broadcast_tensors(*out))


def yaw_to_matrix(ry: Scalar) -> Tensor:
    """Rotation about camera +y (KITTI ``ry``): ``[[c, 0, s], [0, 1, 0], [-s, 0, c]]``.

    ry: (...) tensor or number -> (..., 3, 3)
    """
    (ry,) = _as_tensor(ry)
    c, s = torch.cos(ry), torch.sin(ry)
    zero, one = torch.zeros_like(ry), torch.ones_like(ry)
    rows = (
        torch.stack((c, zero, s), -1),
        torch.stack((zero, one, zero), -1),
        torch.stack((-s, zero, c), -1),
    )
    return torch.stack(rows, dim=-2)


def _pitch_to_matrix(a: Tensor) -> Tensor:
    c, s = torch.cos(a), torch.sin(a)
    zero, one = torch.zeros_like(a), torch.ones_like(a)
    rows = (
        torch.stack((one, zero, zero), -1),
        torch.stack((zero, c, -s), -1),
        torch.stack((zero, s, c), -1),
    )
    return torch.stack(rows, dim=-2)  # Rx


def _roll_to_matrix(a: Tensor) -> Tensor:
    c, s = torch.cos(a), torch.sin(a)
    zero, one = torch.zeros_like(a), torch.ones_like(a)
    rows = (
        torch.stack((c, -s, zero), -1),
        torch.stack((s, c, zero), -1),
        torch.stack((zero, zero, one), -1),
    )
    return torch.stack(rows, dim=-2)  # Rz


def euler_to_matrix(yaw: Scalar, pitch: Scalar, roll: Scalar) -> Tensor:
    """``R = Ry(yaw) @ Rx(pitch) @ Rz(roll)``, radians, broadcast. (...) -> (..., 3, 3)."""
    try:
        yaw, pitch, roll = _as_tensor(yaw, pitch, roll)
    except RuntimeError as err:
        raise ValueError(f"yaw, pitch, roll do not broadcast: {err}") from err
    return yaw_to_matrix(yaw) @ _pitch_to_matrix(pitch) @ _roll_to_matrix(roll)


def matrix_to_euler(R: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Inverse of ``euler_to_matrix``: (..., 3, 3) -> ``(yaw, pitch, roll)`` each (...).

    From ``R = Ry Rx Rz``: ``R12 = −sin p``, ``(R02, R22) = cos p (sin y, cos y)``,
    ``(R10, R11) = cos p (sin r, cos r)``. pitch in [−π/2, π/2], yaw and roll in (−π, π]. At
    gimbal lock (cos p ≈ 0) only ``yaw ∓ roll`` is determined: roll is set to 0 and
    ``yaw = atan2(−R20, R00)``.
    """
    _check(R, "R", (3, 3), "(..., 3, 3)")
    cos_pitch = torch.hypot(R[..., 1, 0], R[..., 1, 1])  # (...) = |cos p|
    pitch = torch.atan2(-R[..., 1, 2], cos_pitch)
    locked = cos_pitch < 1e3 * torch.finfo(R.dtype).eps
    yaw = torch.where(
        locked, torch.atan2(-R[..., 2, 0], R[..., 0, 0]), torch.atan2(R[..., 0, 2], R[..., 2, 2])
    )
    roll = torch.where(locked, 0.0, torch.atan2(R[..., 1, 0], R[..., 1, 1]))
    return yaw, pitch, roll


# --------------------------------------------------------------------------------------------
# Intrinsics
# --------------------------------------------------------------------------------------------


def default_intrinsics(
    width: Number, height: Number, fov_deg: float = 60.0, dtype: torch.dtype = torch.float64
) -> Tensor:
    """Pinhole K for a horizontal FOV: ``fx = fy = (W/2) / tan(fov/2)``, ``c = (W/2, H/2)``.

    With the pixel-corner origin the image centre is exactly ``(W/2, H/2)``. -> (3, 3)
    """
    if not (width > 0 and height > 0):
        raise ValueError(f"image size must be positive, got width={width}, height={height}")
    if not 0 < fov_deg < 180:
        raise ValueError(f"fov_deg must be in (0, 180), got {fov_deg}")
    f = (width / 2) / math.tan(math.radians(fov_deg) / 2)
    return torch.tensor([[f, 0.0, width / 2], [0.0, f, height / 2], [0.0, 0.0, 1.0]], dtype=dtype)


def letterbox_intrinsics(K: Tensor, scale: Scalar, pad_x: Scalar, pad_y: Scalar) -> Tensor:
    """K after resizing by ``scale`` then padding ``pad_x`` left / ``pad_y`` top.

    Pixels map as ``u' = scale · u + pad_x``, ``v' = scale · v + pad_y``, so
    ``fx' = s fx``, ``skew' = s skew``, ``cx' = s cx + pad_x`` (likewise y).
    K: (..., 3, 3) -> (..., 3, 3)
    """
    _check(K, "K", (3, 3), "(..., 3, 3)")
    return _affine_intrinsics(K, scale, scale, pad_x, pad_y)


def scale_intrinsics(K: Tensor, sx: Scalar, sy: Scalar) -> Tensor:
    """K after resizing the image by ``(sx, sy)``: rows 0 and 1 scale, ``u' = sx u``, ``v' = sy v``.

    Exact with the pixel-corner origin (a W x H image resized to W' x H' has ``sx = W'/W``).
    (..., 3, 3) -> (..., 3, 3)
    """
    _check(K, "K", (3, 3), "(..., 3, 3)")
    return _affine_intrinsics(K, sx, sy, 0.0, 0.0)


def _affine_intrinsics(K: Tensor, sx: Scalar, sy: Scalar, tx: Scalar, ty: Scalar) -> Tensor:
    """``K' = A K`` with the pixel affine map ``A = [[sx, 0, tx], [0, sy, ty], [0, 0, 1]]``."""
    for name, value in (("sx", sx), ("sy", sy)):
        if not isinstance(value, Tensor) and not value > 0:
            raise ValueError(f"{name} must be positive, got {value}")
    sx, sy, tx, ty = (torch.as_tensor(v, dtype=K.dtype, device=K.device) for v in (sx, sy, tx, ty))
    zero, one = torch.zeros_like(sx), torch.ones_like(sx)
    sx, sy, tx, ty, zero, one = torch.broadcast_tensors(sx, sy, tx, ty, zero, one)
    rows = (
        torch.stack((sx, zero, tx), -1),
        torch.stack((zero, sy, ty), -1),
        torch.stack((zero, zero, one), -1),
    )
    return torch.stack(rows, dim=-2) @ K  # (..., 3, 3)
