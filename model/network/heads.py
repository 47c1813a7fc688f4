"""3D Query heads and box decoding (DESIGN sections 2.2 and 2.3).

The final-layer hidden state of the 3D Query, F_3D (B, n_embd), feeds one small MLP per box
quantity. The heads predict in a normalised "head space"; `decode_boxes` turns head space into a
metric box with model/geometry/camera.py and `encode_targets` is its exact inverse (the training
targets).

Frame: the heads see the letterboxed HR canvas, so (u, v) and h are in that canvas: `K` and
`image_size` passed here are the canvas intrinsics and size (model/pipeline/grounder.py maps
results back
to the original image; a letterbox is a 2D similarity, so the 3D box is the same).

Head space (the L1 losses are taken here; `depth_prior`, `size_prior`, `height_prior`, the
virtual camera `virtual_fx`/`virtual_width` come from the config):

- `uv`: (u / W, v / H), the projected 3D centre in normalised canvas coordinates.
- `depth`: log(d_v / depth_prior), d_v the virtual depth (depth_mode "metric": log(Z / prior)).
- `height`: log(h / H_img / height_prior), h = f_y · H / Z, the pixel height that the object's
  height H projects to at its centre depth (the pinhole form that makes Z2 exact; the visible
  2D box is taller or shorter by the object's rotation and perspective).
- `size`: log((L, H, W) / size_prior).
- `rotation`: 6D (first two rows of R; allocentric or egocentric) or Euler (yaw, pitch, roll)
  of the egocentric R (model/geometry/camera.py `euler_to_matrix`).
- `xyz` (depth_mode "direct_xyz"): (X / depth_prior, Y / depth_prior, log(Z / depth_prior)).

Decoding (section 2.3): Z1 = virtual_to_real_depth(d_v), Z2 = height_depth(H, h, f_y),
Z = (Z1 + Z2) / 2. h is unusable, and Z = Z1 alone, where h or Z2 is non-finite or h is below
`min_height_px` canvas pixels. X, Y by back-projection of (u, v) at Z; R = allocentric →
egocentric(rotation_6d_to_matrix(x6), (u, v), K).
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from model import geometry
from model.network.config import LLMI3DConfig


def head_keys(config: LLMI3DConfig) -> tuple[str, ...]:
    """The head-space quantities the config's depth mode predicts (and the losses it takes)."""
    if config.depth_mode == "direct_xyz":
        return ("xyz", "size", "rotation")
    if config.depth_mode in ("virtual", "metric"):
        return ("uv", "depth", "size", "rotation")
    return ("uv", "depth", "height", "size", "rotation")  # "virtual+height", "height"


def head_dims(config: LLMI3DConfig) -> dict[str, int]:
    dims = {"uv": 2, "depth": 1, "height": 1, "size": 3, "rotation": config.rotation_dim, "xyz": 3}
    return {k: dims[k] for k in head_keys(config)}


def _initial_bias(key: str, config: LLMI3DConfig) -> list[float]:
    """Head outputs at init: the image centre, the priors, and the identity rotation.

    With the query readout, (u, v) is the readout's soft-argmax plus this head's offset, so the
    offset starts at zero."""
    if key == "uv":
        return [0.0, 0.0] if config.query_readout else [0.5, 0.5]
    if key == "rotation" and config.rotation_dim == 6:
        return [1.0, 0.0, 0.0, 0.0, 1.0, 0.0]  # first two rows of I
    return [0.0] * head_dims(config)[key]


def reads_depth_map(config: LLMI3DConfig) -> bool:
    """Whether the readout adds M_depth (log virtual depth) at its attention to the d_v head."""
    return (
        config.query_readout
        and config.use_hr_branch
        and config.use_depth_branch
        and config.depth_mode in ("virtual", "virtual+height")
    )


def restrict_to_region(logits: Tensor, grid: Tensor, region: Tensor, h: int, w: int) -> Tensor:
    """Attention logits (B, h·w) masked outside each row's box: region (B, 4) normalised
    (x1, y1, x2, y2) on the canvas (NaN rows: unrestricted). A cell counts when it overlaps
    the box (its centre less than half a cell outside); a box smaller than a cell keeps the
    cell nearest its centre. grid (h·w, 2): the cell centres (`QueryReadout.grid`)."""
    r = region.to(grid.dtype)
    half = torch.tensor([0.5 / w, 0.5 / h], dtype=grid.dtype, device=grid.device)
    lo, hi = r[:, None, :2] - half, r[:, None, 2:] + half  # (B, 1, 2)
    inside = ((grid[None] > lo) & (grid[None] < hi)).all(-1)  # (B, hw): cells overlapping it
    centre = (r[:, :2] + r[:, 2:]) / 2  # (B, 2)
    nearest = ((grid[None] - centre[:, None]) ** 2).sum(-1).argmin(-1)  # (B,)
    inside[torch.arange(len(r), device=r.device), nearest] = True
    inside |= torch.isnan(r).any(-1, keepdim=True)
    return logits.masked_fill(~inside, torch.finfo(logits.dtype).min)


class QueryReadout(nn.Module):
    """F_3D looks back at the spatial map (our addition; `config.query_readout`).

    One attention head: q = F_3D W_q, k = map W_k + pos, v = map W_v + pos over the h·w cells of
    the HR canvas. Returns the soft-argmax of the cell centres (normalised canvas (u, v)), the
    attended features, and M_depth averaged under the same attention.
    """

    def __init__(self, n_embd: int, map_dim: int, dim: int, n_freq: int = 8) -> None:
        super().__init__()
        self.dim = dim
        self.q = nn.Linear(n_embd, dim)
        self.k = nn.Linear(map_dim, dim)
        self.v = nn.Linear(map_dim, dim)
        self.pos = nn.Linear(4 * n_freq, dim)  # Fourier features of the cell centre
        self.register_buffer("freqs", math.pi * 2.0 ** torch.arange(n_freq), persistent=False)

    def grid(self, h: int, w: int, like: Tensor) -> Tensor:
        """Cell centres in normalised canvas coordinates, (h·w, 2), row-major (index y·w + x)."""
        ys = (torch.arange(h, device=like.device, dtype=like.dtype) + 0.5) / h  # (h,)
        xs = (torch.arange(w, device=like.device, dtype=like.dtype) + 0.5) / w  # (w,)
        return torch.stack(torch.meshgrid(xs, ys, indexing="xy"), dim=-1).reshape(-1, 2)

    def attend(
        self, f_3d: Tensor, spatial: Tensor, region: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        """f_3d (B, n_embd), spatial (B, C, h, w), region (B, 4) or None → (attention logits
        (B, h·w), attended features (B, dim)); with `region` the logits outside each row's
        box are masked (`restrict_to_region`)."""
        h, w = spatial.shape[-2:]
        grid = self.grid(h, w, spatial)  # (hw, 2)
        angles = grid[..., None] * self.freqs.to(grid.dtype)  # (hw, 2, F)
        fourier = torch.cat([angles.sin(), angles.cos()], dim=-1).flatten(1)  # (hw, 4F)
        pos = self.pos(fourier)  # (hw, dim)
        cells = spatial.flatten(2).transpose(1, 2)  # (B, hw, C)
        k = self.k(cells) + pos  # (B, hw, dim)
        q = self.q(f_3d)  # (B, dim)
        logits = (k @ q[..., None])[..., 0] / math.sqrt(self.dim)  # (B, hw)
        if region is not None:
            logits = restrict_to_region(logits, grid, region, h, w)
        attended = (torch.softmax(logits, dim=-1)[:, None] @ (self.v(cells) + pos))[:, 0]
        return logits, attended  # (B, hw), (B, dim)

    def forward(
        self,
        f_3d: Tensor,
        spatial: Tensor,
        depth_map: Tensor | None,
        region: Tensor | None = None,
    ) -> tuple[Tensor, Tensor, Tensor | None]:
        """f_3d (B, n_embd), spatial (B, C, h, w), depth_map (B, 1, h, w) or None, region
        (B, 4) or None → (uv (B, 2), attended (B, dim), log virtual depth under the attention
        (B, 1) or None)."""
        h, w = spatial.shape[-2:]
        logits, attended = self.attend(f_3d, spatial, region)
        attn = torch.softmax(logits, dim=-1)  # (B, hw)
        uv = attn @ self.grid(h, w, spatial)  # (B, 2)
        depth = None
        if depth_map is not None:
            depth = (attn * depth_map.flatten(1)).sum(-1, keepdim=True)  # (B, 1)
        return uv, attended, depth


def dense_in_channels(config: LLMI3DConfig, map_dim: int) -> int:
    """Input channels of the dense heads' first conv: the map, and with `config.dense_context`
    the cell rays (2) and the map's mean (map_dim) too."""
    return 2 * map_dim + 2 if config.dense_context else map_dim


def cell_rays(K: Tensor, spatial: Tensor, canvas: int) -> Tensor:
    """The camera ray (x / z, y / z) through each cell centre of `spatial` (B, C, h, w) on a
    square canvas of side `canvas` px with intrinsics K (B, 3, 3) → (B, 2, h, w)."""
    h, w = spatial.shape[-2:]
    K = K.to(spatial.dtype)
    us = (torch.arange(w, device=spatial.device, dtype=spatial.dtype) + 0.5) * (canvas / w)
    vs = (torch.arange(h, device=spatial.device, dtype=spatial.dtype) + 0.5) * (canvas / h)
    x = (us[None, :] - K[:, 0, 2, None]) / K[:, 0, 0, None]  # (B, w)
    y = (vs[None, :] - K[:, 1, 2, None]) / K[:, 1, 1, None]  # (B, h)
    return torch.stack([x[:, None, :].expand(-1, h, -1), y[:, :, None].expand(-1, -1, w)], 1)


class DenseHeads(nn.Module):
    """Every head-space quantity at every cell of the spatial map (`config.dense_heads`).

    A small conv net (3×3, dilated 3×3, 1×1) on F_spatial_local. At a cell, "uv" is the offset
    of the object's projected centre from the cell centre in cell units, "depth" is a residual on
    M_depth when the readout reads it, and the other keys are the head space of `encode_targets`.
    Trained at the cells every object owns (`config.dense_assign`), not only the prompted one.
    """

    def __init__(self, config: LLMI3DConfig, map_dim: int) -> None:
        super().__init__()
        self.config = config
        self.dims = head_dims(config)
        width = max(map_dim, 96)
        self.net = nn.Sequential(
            nn.Conv2d(dense_in_channels(config, map_dim), width, 3, padding=1),
            nn.GELU(),
            nn.Conv2d(width, width, 3, padding=2, dilation=2),
            nn.GELU(),
            nn.Conv2d(width, sum(self.dims.values()), 1),
        )
        out = self.net[-1]
        nn.init.normal_(out.weight, std=0.01)
        bias = [v for key in self.dims for v in _initial_bias(key, config)]
        with torch.no_grad():
            out.bias.copy_(torch.tensor(bias))

    def forward(
        self, spatial: Tensor, depth_map: Tensor | None, K: Tensor | None = None
    ) -> dict[str, Tensor]:
        """spatial (B, C, h, w), M_depth (B, 1, h, w) or None, the HR canvas K (B, 3, 3)
        (`config.dense_context` only) → {key: (B, dim, h, w)}."""
        x = spatial
        if self.config.dense_context:
            if K is None:
                raise ValueError("config.dense_context needs the HR canvas intrinsics K")
            scene = spatial.mean(dim=(2, 3), keepdim=True).expand_as(spatial)
            x = torch.cat([spatial, cell_rays(K, spatial, self.config.hr_size), scene], dim=1)
        parts = self.net(x).split(list(self.dims.values()), dim=1)
        maps = dict(zip(self.dims, parts, strict=True))
        if depth_map is not None and "depth" in maps:
            maps["depth"] = maps["depth"] + depth_map - math.log(self.config.depth_prior)
        return maps


def dense_readout(maps: Mapping[str, Tensor], attn: Tensor, grid: Tensor) -> dict[str, Tensor]:
    """Dense maps {key: (B, dim, h, w)} averaged under attention (B, h·w) → {key: (B, dim)};
    "uv" becomes the normalised canvas position: cell centre (`grid`, (h·w, 2)) + offset."""
    h, w = next(iter(maps.values())).shape[-2:]
    out = {}
    for key, m in maps.items():
        cells = m.flatten(2).transpose(1, 2)  # (B, hw, dim)
        if key == "uv":
            cells = grid + cells / torch.tensor([w, h], dtype=cells.dtype, device=cells.device)
        out[key] = (attn[:, None] @ cells)[:, 0]  # (B, dim)
    return out


def peak_window(attn: Tensor, h: int, w: int, k: int) -> Tensor:
    """Attention (B, h·w) kept on the (2k+1)² cells around its peak and renormalised; k = 0
    returns it unchanged."""
    if k == 0:
        return attn
    peak = attn.argmax(-1, keepdim=True)  # (B, 1)
    cells = torch.arange(h * w, device=attn.device)
    near = ((cells // w - peak // w).abs() <= k) & ((cells % w - peak % w).abs() <= k)
    kept = attn * near
    return kept / kept.sum(-1, keepdim=True)


def centre_cells(uv: Tensor, grid_side: int) -> Tensor:
    """Normalised canvas (u, v) (N, 2) → the h·w index of the cell each falls in (N,); points
    off the canvas are clamped to the border cell."""
    col_row = (uv * grid_side).floor().clamp(0, grid_side - 1)  # (N, 2)
    return (col_row[:, 1] * grid_side + col_row[:, 0]).long()


def cell_offsets(uv: Tensor, cells: Tensor, grid_side: int) -> Tensor:
    """Offset of normalised canvas (u, v) (N, 2) from the centres of `cells` (N,), in cell
    units: what the dense "uv" map predicts at a cell."""
    cell_xy = torch.stack([cells % grid_side, cells // grid_side], dim=-1).to(uv.dtype) + 0.5
    return uv * grid_side - cell_xy


def dense_targets(head: Mapping[str, Tensor], grid_side: int) -> tuple[Tensor, dict[str, Tensor]]:
    """Per-object head-space targets {key: (N, dim)} → (centre cell index (N,), targets at
    that cell: "uv" turned into the offset from the cell centre in cell units). Centres off the
    canvas are clamped to the border cell."""
    cell = centre_cells(head["uv"], grid_side)
    return cell, {**head, "uv": cell_offsets(head["uv"], cell, grid_side)}


class BoxHeads(nn.Module):
    """One 2-layer MLP per head-space quantity on F_3D (and, with the readout, what it read).

    With `config.dense_heads` the MLPs predict a residual on the dense maps read out under the
    readout's attention (so their last layer starts at zero)."""

    def __init__(self, config: LLMI3DConfig, map_dim: int = 0) -> None:
        super().__init__()
        self.config = config
        self.readout = (
            QueryReadout(config.n_embd, map_dim, config.readout_dim)
            if config.query_readout
            else None
        )
        self.dense = DenseHeads(config, map_dim) if config.dense_heads else None
        d_in = config.n_embd + (config.readout_dim if config.query_readout else 0)
        d = config.n_embd
        self.heads = nn.ModuleDict()
        for key, out in head_dims(config).items():
            mlp = nn.Sequential(nn.Linear(d_in, d), nn.GELU(), nn.Linear(d, out))
            nn.init.normal_(mlp[2].weight, std=0.01)  # start near the priors, not at them
            with torch.no_grad():
                bias = [0.0] * out if config.dense_heads else _initial_bias(key, config)
                mlp[2].bias.copy_(torch.tensor(bias))
            self.heads[key] = mlp
        self.read_depth = reads_depth_map(config)

    def dense_maps(
        self, spatial: Tensor, depth_map: Tensor | None, K: Tensor | None = None
    ) -> dict[str, Tensor]:
        """{key: (B, dim, h, w)} from the dense heads (config.dense_heads only); K (B, 3, 3)
        the HR canvas intrinsics, needed with config.dense_context."""
        if self.dense is None:
            raise ValueError("config.dense_heads is off: there are no dense maps")
        return self.dense(spatial, depth_map if self.read_depth else None, K)

    def forward(
        self,
        f_3d: Tensor,
        spatial: Tensor | None = None,
        depth_map: Tensor | None = None,
        dense: Mapping[str, Tensor] | None = None,
        K: Tensor | None = None,
        region: Tensor | None = None,
    ) -> dict[str, Tensor]:
        """f_3d (B, n_embd); with the readout also spatial (B, C, h, w) and M_depth
        (B, 1, h, w); `dense` the rows' `dense_maps` if already computed; K (B, 3, 3) the HR
        canvas intrinsics (config.dense_context); `region` (B, 4) prompt boxes to read inside
        (`restrict_to_region`) → {key: (B, dim)} head-space values."""
        return self.predict(f_3d, spatial, depth_map, dense, K, region)[0]

    def predict(
        self,
        f_3d: Tensor,
        spatial: Tensor | None = None,
        depth_map: Tensor | None = None,
        dense: Mapping[str, Tensor] | None = None,
        K: Tensor | None = None,
        region: Tensor | None = None,
    ) -> tuple[dict[str, Tensor], Tensor | None]:
        """`forward` plus the readout's attention logits (B, h·w) (dense heads only, else None)."""
        if self.readout is None:
            return {key: mlp(f_3d) for key, mlp in self.heads.items()}, None
        if spatial is None:
            raise ValueError("config.query_readout needs the spatial map")
        if self.dense is not None:
            if dense is None:
                dense = self.dense_maps(spatial, depth_map, K)
            logits, attended = self.readout.attend(f_3d, spatial, region)
            h, w = spatial.shape[-2:]
            attn = torch.softmax(logits, dim=-1).to(f_3d.dtype)
            attn = peak_window(attn, h, w, self.config.dense_window)
            base = dense_readout(dense, attn, self.readout.grid(h, w, attn))
            feats = torch.cat([f_3d, attended.to(f_3d.dtype)], dim=-1)
            return {key: base[key] + mlp(feats) for key, mlp in self.heads.items()}, logits
        depth = depth_map if self.read_depth else None
        uv, attended, log_dv = self.readout(f_3d, spatial, depth, region)
        feats = torch.cat([f_3d, attended.to(f_3d.dtype)], dim=-1)  # (B, n_embd + dim)
        out = {key: mlp(feats) for key, mlp in self.heads.items()}
        if "uv" in out:
            out["uv"] = out["uv"] + uv.to(out["uv"].dtype)  # soft-argmax + offset
        if log_dv is not None:
            # head space is log(d_v / depth_prior); M_depth is log d_v
            out["depth"] = out["depth"] + log_dv - math.log(self.config.depth_prior)
        return out, None


# The 6D rotation (first two rows of R) of R · diag(-1, 1, -1): the box turned 180° about its
# own y axis, which maps the cuboid onto itself.
_FLIP_6D = (-1.0, 1.0, -1.0, -1.0, 1.0, -1.0)


def head_l1(key: str, pred: Tensor, target: Tensor, config: LLMI3DConfig) -> Tensor:
    """The L1 loss of one head-space quantity, pred and target (N, dim) → scalar.

    For "rotation" with a 6D parameterisation and `config.rotation_flip_symmetric`, each row
    takes the smaller of its L1 to the target and to the target's 180° flip."""
    if key != "rotation" or config.rotation_dim != 6 or not config.rotation_flip_symmetric:
        return F.l1_loss(pred, target)
    flip = target * torch.tensor(_FLIP_6D, dtype=target.dtype, device=target.device)
    per_row = torch.minimum((pred - target).abs().mean(-1), (pred - flip).abs().mean(-1))
    return per_row.mean()


def _image_wh(image_size: tuple[float, float] | Tensor, like: Tensor) -> tuple[Tensor, Tensor]:
    """(width, height) as tensors broadcastable against `like`'s leading dims."""
    size = torch.as_tensor(image_size, dtype=like.dtype, device=like.device)
    if size.shape[-1:] != (2,):
        raise ValueError(f"image_size must be (width, height) or (..., 2), got {tuple(size.shape)}")
    return size[..., 0], size[..., 1]


def _check_K(K: Tensor) -> None:
    if not isinstance(K, Tensor) or K.shape[-2:] != (3, 3):
        shape = tuple(K.shape) if isinstance(K, Tensor) else type(K).__name__
        raise ValueError(f"K must be a tensor of shape (..., 3, 3), got {shape}")


def decode_boxes(
    head_out: Mapping[str, Tensor],
    K: Tensor,
    image_size: tuple[float, float] | Tensor,
    config: LLMI3DConfig,
) -> dict[str, Tensor]:
    """Head space → boxes (section 2.3).

    head_out: {key: (B, dim)}; K (B, 3, 3) and image_size (width, height) of the frame the heads
    predict in. Returns center (B, 3), size (B, 3), rotation (B, 3, 3), center_2d (B, 2) pixels
    of that frame, depth (B,) = Z, metres.
    """
    _check_K(K)
    missing = [k for k in head_keys(config) if k not in head_out]
    if missing:
        raise ValueError(f"head outputs lack {missing} for depth_mode {config.depth_mode!r}")
    dtype = K.dtype
    out = {k: v.to(dtype) for k, v in head_out.items()}
    fx, fy = K[..., 0, 0], K[..., 1, 1]
    prior = config.depth_prior
    size = out["size"].exp() * torch.tensor(
        config.size_prior, dtype=dtype, device=K.device
    )  # (B, 3)

    if config.depth_mode == "direct_xyz":
        xyz = out["xyz"]
        z = xyz[..., 2].exp() * prior  # (B,)
        center = torch.stack([xyz[..., 0] * prior, xyz[..., 1] * prior, z], dim=-1)  # (B, 3)
        uv_px = geometry.project_points(center[..., None, :], K)[..., 0, :]  # (B, 2)
    else:
        width, height = _image_wh(image_size, K)
        uv_px = out["uv"] * torch.stack([width, height], dim=-1).expand_as(out["uv"])  # (B, 2)
        log_d = out["depth"][..., 0]  # (B,)
        if config.depth_mode == "metric":
            z = log_d.exp() * prior
        else:
            d_v = log_d.exp() * prior  # virtual depth
            z1 = geometry.virtual_to_real_depth(
                d_v, fx, width, config.virtual_fx, config.virtual_width
            )
            z = z1
            if config.depth_mode in ("virtual+height", "height"):
                h_px = out["height"][..., 0].exp() * config.height_prior * height  # canvas px
                z2 = geometry.height_depth(size[..., 1], h_px, fy)  # Z2 = H / h · f_y
                usable = (
                    torch.isfinite(h_px)
                    & (h_px >= config.min_height_px)
                    & torch.isfinite(z2)
                    & (z2 > 0)
                )
                z2_safe = torch.where(usable, z2, z1)
                fused = (z1 + z2_safe) / 2 if config.depth_mode == "virtual+height" else z2_safe
                z = torch.where(usable, fused, z1)
        center = geometry.back_project(uv_px, z, K)  # (B, 3)

    rot = out["rotation"]
    if config.rotation == "euler":
        rotation = geometry.euler_to_matrix(rot[..., 0], rot[..., 1], rot[..., 2])  # egocentric
    else:
        rotation = geometry.rotation_6d_to_matrix(rot)  # (B, 3, 3)
        if config.rotation == "6d_allocentric":
            rotation = geometry.allocentric_to_egocentric(rotation, uv_px, K)
    return {
        "center": center,
        "size": size,
        "rotation": rotation,
        "center_2d": uv_px,
        "depth": center[..., 2],
    }


def encode_targets(
    boxes: Mapping[str, Tensor],
    K: Tensor,
    image_size: tuple[float, float] | Tensor,
    config: LLMI3DConfig,
) -> dict[str, Tensor]:
    """Boxes → head space: the exact inverse of `decode_boxes` (the training targets).

    boxes: center (B, 3) with Z > 0, size (B, 3) > 0, rotation (B, 3, 3); K and image_size of
    the frame the heads predict in. Returns {key: (B, dim)} for `head_keys(config)`.
    """
    _check_K(K)
    center, size, rotation = boxes["center"], boxes["size"], boxes["rotation"]
    dtype = K.dtype
    center, size, rotation = center.to(dtype), size.to(dtype), rotation.to(dtype)
    if center.shape[-1:] != (3,) or size.shape[-1:] != (3,) or rotation.shape[-2:] != (3, 3):
        raise ValueError(
            "boxes need center (..., 3), size (..., 3), rotation (..., 3, 3); got "
            f"{tuple(center.shape)}, {tuple(size.shape)}, {tuple(rotation.shape)}"
        )
    z = center[..., 2]
    if not bool(torch.all(z > 0)) or not bool(torch.all(size > 0)):
        raise ValueError(
            f"boxes must be in front of the camera with positive size, got Z={z.tolist()}, "
            f"size={size.tolist()}"
        )
    fx, fy = K[..., 0, 0], K[..., 1, 1]
    prior = config.depth_prior
    uv_px = geometry.project_points(center[..., None, :], K)[..., 0, :]  # (B, 2)
    size_prior = torch.tensor(config.size_prior, dtype=dtype, device=K.device)
    all_targets: dict[str, Tensor] = {"size": (size / size_prior).log()}
    if config.depth_mode == "direct_xyz":
        all_targets["xyz"] = torch.stack(
            [center[..., 0] / prior, center[..., 1] / prior, (z / prior).log()], dim=-1
        )
    else:
        width, height = _image_wh(image_size, K)
        all_targets["uv"] = uv_px / torch.stack([width, height], dim=-1).expand_as(uv_px)
        if config.depth_mode == "metric":
            log_d = (z / prior).log()
        else:
            d_v = geometry.real_to_virtual_depth(
                z, fx, width, config.virtual_fx, config.virtual_width
            )
            log_d = (d_v / prior).log()
        all_targets["depth"] = log_d[..., None]
        h_px = fy * size[..., 1] / z  # the inverse of Z2 = H / h · f_y
        all_targets["height"] = (h_px / height / config.height_prior).log()[..., None]
    if config.rotation == "euler":
        yaw, pitch, roll = geometry.matrix_to_euler(rotation)
        all_targets["rotation"] = torch.stack([yaw, pitch, roll], dim=-1)
    elif config.rotation == "6d_allocentric":
        all_targets["rotation"] = geometry.matrix_to_rotation_6d(
            geometry.egocentric_to_allocentric(rotation, uv_px, K)
        )
    else:
        all_targets["rotation"] = geometry.matrix_to_rotation_6d(rotation)
    return {k: all_targets[k] for k in head_keys(config)}
