"""White-box 2D–3D consistency: the 3D box whose projection fits the prompt box (issue 14).

The paper's geometry projection (DESIGN section 2.3) turns head outputs into a box; a box prompt
carries more geometry than the drawn pixels: the object's tight 2D extent. Given a size and an
allocentric yaw, the translation whose projected box's tight extent equals the prompt box is
determined (Deep3DBox, Mousavian et al. 2017: each side of the 2D box is touched by one corner of
the 3D box). We solve it as a small least-squares problem instead of enumerating corner
assignments, so it also weighs the measurements against the model's own estimates, the way
`model/geometry/ground_plane.py` weighs the ground plane:

    p = (u, v, log Z, α)        box centre pixel, log depth, allocentric yaw (about camera y)
    r = [ (x1'(p) − x1, y1'(p) − y1, x2'(p) − x2, y2'(p) − y2) / (s σ_box),  s = (w + h) / 2
          (log Z − log Z_model) / σ_depth,                               the model's depth
          sin(2 (α − α_model)) / (2 σ_yaw) ]                             the model's yaw (mod π)

with (x1', y1', x2', y2') the extent of the 8 projected corners. Levenberg–Marquardt on
finite-difference Jacobians, batched, float64; a handful of milliseconds for a batch.

The rotation is a yaw about the object's up axis: R = A(up) · R_y(θ), A the smallest rotation
taking camera y to `up` (identity for upright objects in a level camera), with the egocentric
yaw θ = α + atan2(X, Z) (KITTI's `rotation_y = alpha + atan2(x, z)`).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from model import geometry

SIGMA_BOX = 0.03  # a prompt box's side error, as a fraction of the box size (user-drawn boxes)
SIGMA_DEPTH = 0.5  # log-depth: the model's depth as a weak prior beside the box
SIGMA_YAW = 0.35  # radians: the model's yaw as a prior beside the box aspect
NEAR = 0.05  # metres: corners are kept in front of the camera while the solver moves
# The solver stops early once every row's proposed step is below this fraction of its
# finite-difference step (1 px, 1e-3 in log depth, 1e-4 rad): further steps change nothing
# the metrics or a drawn box can show.
STOP_STEP = 1e-5


@dataclass(frozen=True)
class BoxFit:
    center: Tensor  # (B, 3) camera frame, metres
    rotation: Tensor  # (B, 3, 3)
    box_iou: Tensor  # (B,) 2D IoU of the fitted box's projected extent with the prompt box

    def scatter(self, rows: Tensor, part: BoxFit) -> BoxFit:
        """These fits with rows `rows` (R,) replaced by `part`'s (R of them)."""
        return BoxFit(
            center=self.center.index_copy(0, rows, part.center),
            rotation=self.rotation.index_copy(0, rows, part.rotation),
            box_iou=self.box_iou.index_copy(0, rows, part.box_iou),
        )

    def where(self, mask: Tensor, other: BoxFit) -> BoxFit:
        """`other`'s fits where `mask` (B,) is True, these elsewhere."""
        return BoxFit(
            center=torch.where(mask[:, None], other.center, self.center),
            rotation=torch.where(mask[:, None, None], other.rotation, self.rotation),
            box_iou=torch.where(mask, other.box_iou, self.box_iou),
        )


def azimuth(center: Tensor) -> Tensor:
    """atan2(X, Z) of (..., 3) points: the ray's angle about camera y."""
    return torch.atan2(center[..., 0], center[..., 2])


def align_y(up: Tensor) -> Tensor:
    """(..., 3) unit vectors → (..., 3, 3) the smallest rotation taking camera +y to `up`
    (Rodrigues with w = e_y × up, c = e_y · up: R = I + [w]x + [w]x² / (1 + c))."""
    up = up / up.norm(dim=-1, keepdim=True)
    zero = torch.zeros_like(up[..., 0])
    w = torch.stack((up[..., 2], zero, -up[..., 0]), dim=-1)  # e_y × up
    W = torch.stack(
        (
            torch.stack((zero, -w[..., 2], w[..., 1]), -1),
            torch.stack((w[..., 2], zero, -w[..., 0]), -1),
            torch.stack((-w[..., 1], w[..., 0], zero), -1),
        ),
        dim=-2,
    )  # [w]x
    eye = torch.eye(3, dtype=up.dtype, device=up.device)
    return eye + W + (W @ W) / (1 + up[..., 1]).clamp(min=1e-6)[..., None, None]


def allocentric_yaw(rotation: Tensor, center: Tensor) -> Tensor:
    """α = θ − atan2(X, Z), θ the yaw of R's length axis about the object's up axis (R's y
    column, camera y for an upright object), in (−π, π]."""
    level = align_y(rotation[..., :, 1]).transpose(-1, -2) @ rotation  # R_y(θ)
    theta = torch.atan2(-level[..., 2, 0], level[..., 0, 0])  # R_y(θ)[:, 0] = (c, 0, −s)
    return _wrap(theta - azimuth(center))


def _wrap(a: Tensor) -> Tensor:
    return torch.atan2(torch.sin(a), torch.cos(a))


def _pose(p: Tensor, K: Tensor, tilt: Tensor) -> tuple[Tensor, Tensor]:
    """(B, 4) parameters → centre (B, 3), rotation (B, 3, 3) = tilt · R_y(α + azimuth)."""
    center = geometry.back_project(p[:, :2], p[:, 2].exp(), K)  # (B, 3)
    rotation = tilt @ geometry.yaw_to_matrix(p[:, 3] + azimuth(center))  # (B, 3, 3)
    return center, rotation


def projected_extent(center: Tensor, size: Tensor, rotation: Tensor, K: Tensor) -> Tensor:
    """(B, 4) x1, y1, x2, y2 of the 8 projected corners (unclipped; corners kept in front)."""
    corners = geometry.box_corners(center, size, rotation)  # (B, 8, 3)
    z = corners[..., 2:].clamp(min=NEAR)
    uv = geometry.project_points(torch.cat([corners[..., :2], z], dim=-1), K)  # (B, 8, 2)
    return torch.cat([uv.amin(dim=-2), uv.amax(dim=-2)], dim=-1)


def clip_extent(extent: Tensor, image_size: Tensor) -> Tensor:
    """(B, 4) extents clipped to images of (B, 2) width, height, as a drawn box is."""
    return torch.minimum(extent.clamp(min=0), image_size.repeat(1, 2))


def box_iou_2d(a: Tensor, b: Tensor) -> Tensor:
    """IoU of (..., 4) x1, y1, x2, y2 boxes."""
    lo = torch.maximum(a[..., :2], b[..., :2])
    hi = torch.minimum(a[..., 2:], b[..., 2:])
    inter = (hi - lo).clamp(min=0).prod(-1)
    area = lambda x: (x[..., 2:] - x[..., :2]).clamp(min=0).prod(-1)  # noqa: E731
    return inter / (area(a) + area(b) - inter).clamp(min=1e-12)


def _residuals(
    p: Tensor,
    size: Tensor,
    box: Tensor,
    K: Tensor,
    log_z: Tensor,
    alpha: Tensor,
    w_depth: Tensor,
    w_yaw: Tensor,
    image_size: Tensor | None,
    tilt: Tensor,
    sigma_width: Tensor,
) -> Tensor:
    center, rotation = _pose(p, K, tilt)
    scale = ((box[:, 2] - box[:, 0]) + (box[:, 3] - box[:, 1])).clamp(min=1.0)[:, None] / 2
    # The prompt box of a truncated object is clipped at the image border: so is the extent.
    extent = projected_extent(center, size, rotation, K)
    if image_size is not None:
        extent = clip_extent(extent, image_size)
    # Centre x, top, bottom at the box's precision; the width loosely: it depends on the yaw,
    # which is the least certain input, and would otherwise drag the depth with it.
    centre = (extent[:, 0] + extent[:, 2] - box[:, 0] - box[:, 2]) / 2
    width = (extent[:, 2] - extent[:, 0]) - (box[:, 2] - box[:, 0])
    r_box = (
        torch.stack(
            [
                centre / SIGMA_BOX,
                (extent[:, 1] - box[:, 1]) / SIGMA_BOX,
                (extent[:, 3] - box[:, 3]) / SIGMA_BOX,
                width / sigma_width,
            ],
            dim=1,
        )
        / scale
    )  # (B, 4)
    r_depth = w_depth * (p[:, 2] - log_z)  # (B,)
    r_yaw = w_yaw * torch.sin(2 * (p[:, 3] - alpha)) / 2  # (B,)
    return torch.cat([r_box, r_depth[:, None], r_yaw[:, None]], dim=1)  # (B, 6)


def fit_box(
    size: Tensor,
    box: Tensor,
    K: Tensor,
    alpha: Tensor,
    depth: Tensor | None = None,
    image_size: Tensor | None = None,
    up: Tensor | None = None,
    fit_yaw: bool = True,
    sigma_depth: float | Tensor = SIGMA_DEPTH,
    sigma_yaw: float | Tensor = SIGMA_YAW,
    sigma_width: float | Tensor = SIGMA_BOX,
    iterations: int = 40,
) -> BoxFit:
    """Centre (and yaw) of boxes of `size` (B, 3) = (L, H, W) whose projections fit `box` (B, 4).

    alpha (B,): the allocentric yaw to start from and weigh against (`sigma_yaw`), or to keep
    when `fit_yaw` is False; depth (B,) or None: the model's depth, weighed with `sigma_depth`
    (None: the box alone decides). K (B, 3, 3) intrinsics of the pixels of `box`. The sigmas
    are one number or one per row (B,).
    """
    if box.ndim != 2 or box.shape[-1] != 4:
        raise ValueError(f"box must be (B, 4), got {tuple(box.shape)}")
    B = box.shape[0]
    for name, t, shape in (("size", size, (B, 3)), ("K", K, (B, 3, 3)), ("alpha", alpha, (B,))):
        if tuple(t.shape) != shape:
            raise ValueError(f"{name} must be {shape}, got {tuple(t.shape)}")
    if torch.any(box[:, 2] <= box[:, 0]) or torch.any(box[:, 3] <= box[:, 1]):
        raise ValueError("box must have x2 > x1 and y2 > y1")
    dtype = torch.float64
    size, box, K, alpha = (t.to(dtype) for t in (size, box, K, alpha))
    h_box = box[:, 3] - box[:, 1]
    z0 = K[:, 1, 1] * size[:, 1] / h_box  # Z = H · fy / h: the height depth (DESIGN 2.3)
    log_z = z0.log() if depth is None else depth.to(dtype).clamp(min=NEAR).log()
    w_depth = torch.zeros(B, dtype=dtype)
    if depth is not None:
        w_depth = 1.0 / torch.as_tensor(sigma_depth, dtype=dtype).expand(B)
    w_yaw = 1.0 / torch.as_tensor(sigma_yaw, dtype=dtype).expand(B)  # inf: the box alone
    sigma_width = torch.as_tensor(sigma_width, dtype=dtype).expand(B)
    p = torch.stack([(box[:, 0] + box[:, 2]) / 2, (box[:, 1] + box[:, 3]) / 2, z0.log(), alpha], 1)
    free = torch.tensor([1.0, 1.0, 1.0, 1.0 if fit_yaw else 0.0], dtype=dtype)
    image_size = None if image_size is None else image_size.to(dtype)
    tilt = align_y(up.to(dtype)) if up is not None else torch.eye(3, dtype=dtype).expand(B, 3, 3)
    args = (size, box, K, log_z, alpha, w_depth, w_yaw, image_size, tilt, sigma_width)
    steps = torch.tensor([1.0, 1.0, 1e-3, 1e-4], dtype=dtype)  # finite-difference steps
    eye = torch.eye(4, dtype=dtype)
    # One residual call of 5B rows per iteration: rows 0..B-1 at the trial parameters, then
    # parameter j's finite difference at rows (j+1)·B ..., the Jacobian the next iteration
    # needs if the trial is accepted (the op count, not the arithmetic, is a small fit's cost).
    args5 = tuple(t.repeat(5, *([1] * (t.ndim - 1))) if isinstance(t, Tensor) else t for t in args)
    offsets = torch.cat(
        [torch.zeros(B, 4, dtype=dtype), (steps[:, None] * eye).repeat_interleave(B, dim=0)]
    )

    def evaluate(q: Tensor) -> tuple[Tensor, Tensor]:
        """Residuals (B, 6) at `q` and their Jacobian (B, 6, 4)."""
        r5 = _residuals(q.repeat(5, 1) + offsets, *args5).view(5, B, -1)  # (5, B, 6)
        return r5[0], ((r5[1:] - r5[0]) / steps[:, None, None]).permute(1, 2, 0) * free

    r, J = evaluate(p)
    cost = (r**2).sum(1)
    lam = torch.full((B,), 1e-2, dtype=dtype)
    for _ in range(iterations):
        JtJ = J.transpose(1, 2) @ J  # (B, 4, 4)
        g = (J.transpose(1, 2) @ r[..., None])[..., 0]  # (B, 4)
        damp = lam[:, None, None] * (torch.diag_embed(JtJ.diagonal(dim1=1, dim2=2)) + 1e-9 * eye)
        delta = -torch.linalg.solve(JtJ + damp + (1 - free).diag(), g) * free  # (B, 4)
        if bool(((delta / steps).abs() < STOP_STEP).all()):
            break  # every row's next step is far below its finite-difference step: converged
        p_new = p + delta
        r_new, J_new = evaluate(p_new)
        cost_new = (r_new**2).sum(1)
        better = cost_new < cost
        p = torch.where(better[:, None], p_new, p)
        r = torch.where(better[:, None], r_new, r)
        J = torch.where(better[:, None, None], J_new, J)
        cost = torch.where(better, cost_new, cost)
        lam = torch.where(better, lam / 3, lam * 4).clamp(1e-7, 1e7)
    center, rotation = _pose(p, K, tilt)
    extent = projected_extent(center, size, rotation, K)
    return BoxFit(center=center, rotation=rotation, box_iou=box_iou_2d(extent, box))


def box_residual(fit: BoxFit, size: Tensor, box: Tensor, K: Tensor, image_size: Tensor) -> Tensor:
    """(B,) Σ over the four sides of ((fitted extent − prompt box) / (s σ_box))², s the box's
    mean side: the fit's χ² against the prompt box alone (extent clipped to the image)."""
    extent = clip_extent(projected_extent(fit.center, size, fit.rotation, K), image_size)
    scale = ((box[:, 2] - box[:, 0]) + (box[:, 3] - box[:, 1])).clamp(min=1.0)[:, None] / 2
    return (((extent - box) / (scale * SIGMA_BOX)) ** 2).sum(-1)
