"""Exact intersection-over-union of arbitrarily oriented 3D boxes.

The metric behind the LLMI3D paper's evaluation ("Experiments": Acc@0.25 / Acc@0.5 are
thresholds on the 3D IoU of the predicted and ground-truth boxes).

Boxes arrive as their 8 corners in the corner order of ``model.geometry`` (Omni3D /
pytorch3d ``box3d_overlap``): with local signs ``(x, y, z)``

    v0=(-,-,-) v1=(+,-,-) v2=(+,+,-) v3=(-,+,-) v4=(-,-,+) v5=(+,-,+) v6=(+,+,+) v7=(-,+,+)

Method (exact up to floating point, any orientation, either handedness):

1. The boundary of the convex body ``A ∩ B`` is ``(∂A ∩ B) ∪ (∂B ∩ A)``. So each of the 6
   faces of A is clipped by the 6 half-spaces of B, and each face of B by those of A
   (Sutherland–Hodgman, one plane at a time, every face of every pair at once in fixed-size
   padded polygon arrays). No cap polygons need to be built.
2. Volume by the divergence theorem, as a sum of pyramids from a reference point ``r``
   (the centre of A):  ``V = 1/3 · Σ_f area_f · (o_f − n_f·r)``, where face f lies on the
   plane ``n_f·p = o_f`` with outward unit normal ``n_f``.
3. Coplanar faces: a face lying on a plane of the other box is not clipped by that plane.
   Where a face of B lies on a face of A with the same outward normal, their common part is
   counted once (B's copy is dropped); with opposite normals (boxes touching face to face)
   the two copies cancel, so touching boxes get IoU 0.

Pairs whose bounding spheres do not overlap are rejected before any clipping.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["box3d_iou", "box3d_iou_axis_aligned", "box3d_volume"]

# Faces as cyclic corner indices (any consistent cycle works: the area is taken unsigned).
_FACES = (
    (0, 3, 7, 4),  # x-
    (1, 5, 6, 2),  # x+
    (0, 4, 5, 1),  # y-
    (3, 2, 6, 7),  # y+
    (0, 1, 2, 3),  # z-
    (4, 7, 6, 5),  # z+
)
# A quadrilateral clipped by 6 planes has at most 4 + 6 = 10 vertices; 2 spare slots absorb
# spurious crossings from rounding on near-degenerate inputs.
_MAX_VERTICES = 12
# Pairs clipped per step: bounds the working memory (~1 MB per 1k pairs in float32) and keeps
# it in cache; throughput is flat from a few hundred pairs up.
_CHUNK_PAIRS = 1024


def _check_corners(corners: Tensor, name: str) -> None:
    if not isinstance(corners, Tensor):
        raise ValueError(f"{name} must be a torch.Tensor, got {type(corners).__name__}")
    if corners.ndim < 2 or corners.shape[-2:] != (8, 3):
        raise ValueError(f"{name} must have shape (..., 8, 3), got {tuple(corners.shape)}")
    if not corners.is_floating_point():
        raise ValueError(f"{name} must be a floating-point tensor, got {corners.dtype}")


def box3d_volume(corners: Tensor) -> Tensor:
    """Volume of boxes given by their corners: ``|det(v1 − v0, v3 − v0, v4 − v0)|``.

    corners: (..., 8, 3) -> (...)
    """
    _check_corners(corners, "corners")
    edges = corners[..., (1, 3, 4), :] - corners[..., :1, :]  # (..., 3, 3) rows ex, ey, ez
    return torch.linalg.det(edges).abs()  # (...)


def box3d_iou_axis_aligned(corners_a: Tensor, corners_b: Tensor) -> Tensor:
    """IoU of the camera-axis-aligned bounding boxes (AABBs) of each box's corners.

    This is a shortcut, not the oriented IoU: it is what Mono3DVG-style evaluation scripts
    compute, provided only to compare with numbers published that way. Use ``box3d_iou``.

    corners_a, corners_b: (..., 8, 3), broadcast over leading dims -> (...)
    """
    _check_corners(corners_a, "corners_a")
    _check_corners(corners_b, "corners_b")
    lo_a, hi_a = corners_a.amin(dim=-2), corners_a.amax(dim=-2)  # (..., 3)
    lo_b, hi_b = corners_b.amin(dim=-2), corners_b.amax(dim=-2)  # (..., 3)
    overlap = (torch.minimum(hi_a, hi_b) - torch.maximum(lo_a, lo_b)).clamp(min=0)  # (..., 3)
    inter = overlap.prod(dim=-1)  # (...)
    union = (hi_a - lo_a).prod(dim=-1) + (hi_b - lo_b).prod(dim=-1) - inter  # (...)
    return torch.where(union > 0, inter / union.clamp(min=torch.finfo(union.dtype).tiny), 0.0)


def _face_planes(corners: Tensor) -> tuple[Tensor, Tensor]:
    """Outward unit normals and offsets of the 6 faces: inside is ``n·p − o <= 0``.

    corners: (M, 8, 3) -> normals (M, 6, 3), offsets (M, 6)
    """
    ex = corners[:, 1] - corners[:, 0]  # (M, 3)
    ey = corners[:, 3] - corners[:, 0]  # (M, 3)
    ez = corners[:, 4] - corners[:, 0]  # (M, 3)
    # Normals from cross products of O(size) edges stay accurate even for very thin boxes;
    # the sign of det(ex, ey, ez) makes them point outward for either handedness.
    handed = torch.where(torch.linalg.det(torch.stack((ex, ey, ez), dim=-2)) < 0, -1.0, 1.0)
    axes = torch.stack(
        (torch.cross(ey, ez, dim=-1), torch.cross(ez, ex, dim=-1), torch.cross(ex, ey, dim=-1)),
        dim=1,
    )  # (M, 3, 3): +x, +y, +z face normals (unnormalised)
    axes = axes * handed[:, None, None].to(axes.dtype)
    axes = axes / axes.norm(dim=-1, keepdim=True).clamp(min=torch.finfo(axes.dtype).tiny)
    normals = torch.stack(
        (-axes[:, 0], axes[:, 0], -axes[:, 1], axes[:, 1], -axes[:, 2], axes[:, 2]), 1
    )
    faces = corners[:, torch.tensor(_FACES, device=corners.device)]  # (M, 6, 4, 3)
    offsets = (normals * faces.mean(dim=2)).sum(-1)  # (M, 6): o = n · face centroid
    return normals, offsets


def _clip_polygons(
    poly: Tensor, count: Tensor, normal: Tensor, offset: Tensor, skip: Tensor
) -> tuple[Tensor, Tensor]:
    """One Sutherland–Hodgman step: keep the part of each polygon with ``n·p − o <= 0``.

    poly: (M, F, V, 3) vertices, slots at and after ``count`` hold a copy of vertex 0, so the
    edge leaving the last vertex closes the polygon; count: (M, F); normal: (M, F, 3);
    offset, skip: (M, F). Where ``skip`` (the face lies on this plane) the polygon is kept.
    Returns the clipped (M, F, V, 3) polygons and their (M, F) vertex counts.
    """
    num_slots = poly.shape[2]
    dist = (poly * normal[:, :, None, :]).sum(-1) - offset[..., None]  # (M, F, V)
    dist = torch.where(skip[..., None], -1.0, dist)
    slot = torch.arange(num_slots, device=poly.device)  # (V,)
    valid = slot < count[..., None]  # (M, F, V)
    inside = dist <= 0
    poly_next, dist_next = poly.roll(-1, dims=2), dist.roll(-1, dims=2)  # edge i -> i+1
    crossing = valid & (inside != (dist_next <= 0))
    denom = torch.where(crossing, dist - dist_next, 1.0)
    t = torch.where(crossing, dist / denom, 0.0)  # (M, F, V): p + t (q − p) lies on the plane
    cut = poly + t[..., None] * (poly_next - poly)  # (M, F, V, 3)
    # Each vertex emits itself (if inside) then its edge's crossing point (if any).
    candidates = torch.stack((poly, cut), dim=3).flatten(2, 3)  # (M, F, 2V, 3)
    emit = torch.stack((valid & inside, crossing), dim=3).flatten(2, 3)  # (M, F, 2V)
    # Compact emitted candidates to the front: slot index for each, overflow/none -> dump.
    position = emit.cumsum(dim=-1) - 1  # (M, F, 2V)
    target = torch.where(emit & (position < num_slots), position, num_slots)
    source = torch.zeros(*emit.shape[:2], num_slots + 1, dtype=torch.long, device=poly.device)
    source.scatter_(-1, target, torch.arange(2 * num_slots, device=poly.device).expand_as(target))
    new_count = emit.sum(dim=-1).clamp(max=num_slots)  # (M, F)
    source = source[..., :num_slots]  # (M, F, V)
    source = torch.where(slot < new_count[..., None], source, source[..., :1])  # pad with v0
    clipped = candidates.gather(2, source[..., None].expand(-1, -1, -1, 3))  # (M, F, V, 3)
    return clipped, new_count


def _intersection_volume(corners_a: Tensor, corners_b: Tensor) -> Tensor:
    """Exact volume of ``A ∩ B``. corners_a, corners_b: (M, 8, 3), A centred at the origin."""
    num_pairs = corners_a.shape[0]
    dtype = corners_a.dtype
    normals_a, offsets_a = _face_planes(corners_a)  # (M, 6, 3), (M, 6)
    normals_b, offsets_b = _face_planes(corners_b)

    # Coplanarity of face i of A with face j of B (symmetric test), scale-aware tolerance.
    scale = torch.cat((corners_a, corners_b), dim=1).abs().amax(dim=(1, 2))  # (M,)
    tol = 64 * torch.finfo(dtype).eps
    cos = torch.einsum("mic,mjc->mij", normals_a, normals_b)  # (M, 6, 6)
    sin = torch.cross(normals_a[:, :, None, :].expand(-1, -1, 6, -1), normals_b[:, None], dim=-1)
    parallel = sin.norm(dim=-1) < tol
    sign = torch.where(cos >= 0, 1.0, -1.0).to(dtype)
    same_plane = (offsets_a[:, :, None] - sign * offsets_b[:, None, :]).abs() < tol * (
        1 + scale[:, None, None]
    )
    coplanar = parallel & same_plane  # (M, 6, 6)
    duplicate_b = (coplanar & (cos > 0)).any(dim=1)  # (M, 6): B face already counted via A

    # 12 polygons per pair: A's faces clipped by B's planes, then B's faces by A's planes.
    face_idx = torch.tensor(_FACES, device=corners_a.device)
    poly = torch.cat((corners_a[:, face_idx], corners_b[:, face_idx]), dim=1)  # (M, 12, 4, 3)
    pad = poly[:, :, :1].expand(-1, -1, _MAX_VERTICES - 4, -1)
    poly = torch.cat((poly, pad), dim=2)  # (M, 12, V, 3)
    count = torch.full((num_pairs, 12), 4, dtype=torch.long, device=poly.device)
    clip_normals = torch.cat(
        (normals_b[:, None].expand(-1, 6, -1, -1), normals_a[:, None].expand(-1, 6, -1, -1)), 1
    )
    clip_offsets = torch.cat(
        (offsets_b[:, None].expand(-1, 6, -1), offsets_a[:, None].expand(-1, 6, -1)), 1
    )
    skip = torch.cat((coplanar, coplanar.transpose(1, 2)), dim=1)  # (M, 12, 6)
    for k in range(6):
        poly, count = _clip_polygons(
            poly, count, clip_normals[:, :, k], clip_offsets[:, :, k], skip[:, :, k]
        )

    # Area of each planar polygon: |a · n| with a = 1/2 Σ (p_i − p_0) × (p_{i+1} − p_0).
    rel = poly - poly[:, :, :1]  # (M, 12, V, 3)
    area_vec = 0.5 * torch.cross(rel, rel.roll(-1, dims=2), dim=-1).sum(dim=2)  # (M, 12, 3)
    face_normals = torch.cat((normals_a, normals_b), dim=1)  # (M, 12, 3)
    area = (area_vec * face_normals).sum(-1).abs()  # (M, 12)
    # Pyramid heights from the reference point r = 0 (A's centre): h_f = o_f − n_f · r = o_f.
    height = torch.cat((offsets_a, offsets_b), dim=1)  # (M, 12)
    weight = torch.cat((torch.ones_like(duplicate_b), ~duplicate_b), dim=1).to(dtype)
    return (weight * area * height).sum(dim=1) / 3  # (M,)


def box3d_iou(corners_a: Tensor, corners_b: Tensor) -> Tensor:
    """Exact 3D IoU of oriented boxes given by their 8 corners.

    corners_a, corners_b: (..., 8, 3), leading dims broadcast -> (...). Any dtype of float32 /
    float64, differentiable almost everywhere. Degenerate (zero-volume) boxes give IoU 0.
    """
    _check_corners(corners_a, "corners_a")
    _check_corners(corners_b, "corners_b")
    try:
        batch = torch.broadcast_shapes(corners_a.shape[:-2], corners_b.shape[:-2])
    except RuntimeError as err:
        raise ValueError(
            f"corners_a {tuple(corners_a.shape)} and corners_b {tuple(corners_b.shape)} "
            "do not broadcast"
        ) from err
    dtype = torch.promote_types(corners_a.dtype, corners_b.dtype)
    a = corners_a.to(dtype).expand(*batch, 8, 3).reshape(-1, 8, 3)  # (N, 8, 3)
    b = corners_b.to(dtype).expand(*batch, 8, 3).reshape(-1, 8, 3)  # (N, 8, 3)

    # Work relative to A's centre: better conditioned far from the camera, and r = 0 there.
    centre_a = a.mean(dim=1, keepdim=True)  # (N, 1, 3)
    a, b = a - centre_a, b - centre_a
    centre_b = b.mean(dim=1)  # (N, 3)
    radius_a = a.norm(dim=-1).amax(dim=-1)  # (N,)
    radius_b = (b - centre_b[:, None]).norm(dim=-1).amax(dim=-1)  # (N,)
    volume_a, volume_b = box3d_volume(a), box3d_volume(b)  # (N,)
    tiny = torch.finfo(dtype).tiny
    candidate = (
        (centre_b.norm(dim=-1) < radius_a + radius_b) & (volume_a > tiny) & (volume_b > tiny)
    )

    iou = torch.zeros(a.shape[0], dtype=dtype, device=a.device)  # (N,)
    idx = candidate.nonzero().squeeze(1)  # (M,)
    if idx.numel() > 0:
        inter = torch.cat(
            [_intersection_volume(a[chunk], b[chunk]) for chunk in idx.split(_CHUNK_PAIRS)]
        )  # (M,)
        va, vb = volume_a[idx], volume_b[idx]
        inter = torch.minimum(inter.clamp(min=0), torch.minimum(va, vb))
        iou = iou.index_put((idx,), inter / (va + vb - inter).clamp(min=tiny))
    return iou.reshape(batch)
