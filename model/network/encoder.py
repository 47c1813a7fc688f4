"""Spatial-Enhanced Local Feature Mining: LLMI3D's image encoder (DESIGN section 2.1).

    F_local         = ConvNeXt(HR image)                       (B, C, h, w)
    F_spatial       = Conv_spatial(F_local)    1×1 → GELU → 3×3
    F_rgb           = Conv_rgb(F_local)        1×1 → GELU → 3×3
    M_depth         = Conv_depth(F_spatial)                    (B, 1, h, w)
    F_spatial_local = F_spatial + F_rgb
    T_vit           = ViT(LR image)                            (B, N, D)
    T               = LayerNorm(T_vit + SECBA(T_vit, F_spatial_local))     (B, N, D)

SECBA (spatial-enhanced cross-branch attention) is multi-head cross attention with queries from
the ViT tokens and keys/values from the flattened HR map: Q = T_vit W_Q, K = F_sl W_K,
V = F_sl W_V, softmax(QKᵀ/√d)V. Our choices where the paper leaves room: a learned 2D position
embedding is added to F_sl before W_K/W_V (the HR keys would otherwise carry no position), and
the attention output enters a residual on T_vit followed by LayerNorm.

M_depth is predicted as log virtual depth (metres in the virtual camera of the model config, see
model/geometry/camera.py `real_to_virtual_depth`): the same camera-normalised quantity as the depth
head,
so one canvas scale means one depth scale whatever the focal length.

Ablations (section 2.6), chosen by the config:
- `use_hr_branch=False`: tokens = T_vit, no depth map.
- `use_depth_branch=False`: no Conv_spatial / Conv_depth, F_sl = F_rgb, no depth map.
- `use_secba=False`: tokens = T_vit + Linear(F_sl average-pooled to the ViT grid).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from model.network.config import LLMI3DConfig


class LayerNorm2d(nn.LayerNorm):
    """LayerNorm over the channels of a (B, C, H, W) map (ConvNeXt's channels-first norm)."""

    def forward(self, x: Tensor) -> Tensor:
        x = x.permute(0, 2, 3, 1)  # (B, H, W, C)
        x = F.layer_norm(x, self.normalized_shape, self.weight, self.bias, self.eps)
        return x.permute(0, 3, 1, 2)  # (B, C, H, W)


class ConvNeXtBlock(nn.Module):
    """Depthwise 7×7 → LayerNorm → 4× pointwise MLP (GELU) → layer scale → residual."""

    def __init__(self, dim: int, layer_scale_init: float = 1e-6) -> None:
        super().__init__()
        self.dwconv = nn.Conv2d(dim, dim, kernel_size=7, padding=3, groups=dim)
        self.norm = nn.LayerNorm(dim, eps=1e-6)
        self.fc1 = nn.Linear(dim, 4 * dim)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(4 * dim, dim)
        self.gamma = nn.Parameter(torch.full((dim,), layer_scale_init))

    def forward(self, x: Tensor) -> Tensor:
        y = self.dwconv(x).permute(0, 2, 3, 1)  # (B, H, W, C)
        y = self.fc2(self.act(self.fc1(self.norm(y))))  # (B, H, W, C)
        return x + (self.gamma * y).permute(0, 3, 1, 2)  # (B, C, H, W)


class ConvNeXt(nn.Module):
    """A ConvNeXt trunk: 4×4 stride-4 stem, stages of blocks, 2×2 stride-2 downsampling between.

    Output stride is 4 · 2^(stages-1); returns the last stage's map, normalised.
    """

    def __init__(self, dims: tuple[int, ...], depths: tuple[int, ...]) -> None:
        super().__init__()
        self.stem = nn.Sequential(
            nn.Conv2d(3, dims[0], 4, stride=4), LayerNorm2d(dims[0], eps=1e-6)
        )
        self.downsample = nn.ModuleList(
            nn.Sequential(
                LayerNorm2d(dims[i], eps=1e-6), nn.Conv2d(dims[i], dims[i + 1], 2, stride=2)
            )
            for i in range(len(dims) - 1)
        )
        self.stages = nn.ModuleList(
            nn.Sequential(*(ConvNeXtBlock(d) for _ in range(n)))
            for d, n in zip(dims, depths, strict=True)
        )
        self.norm = LayerNorm2d(dims[-1], eps=1e-6)

    def forward(self, x: Tensor) -> Tensor:
        x = self.stages[0](self.stem(x))  # (B, C0, H/4, W/4)
        for down, stage in zip(self.downsample, self.stages[1:], strict=True):
            x = stage(down(x))  # (B, Ci, H/4/2^i, W/4/2^i)
        return self.norm(x)  # (B, C, h, w)


def conv_branch(channels: int, out_channels: int) -> nn.Sequential:
    """The 1×1 → GELU → 3×3 branch used for Conv_spatial and Conv_rgb."""
    return nn.Sequential(
        nn.Conv2d(channels, channels, 1),
        nn.GELU(),
        nn.Conv2d(channels, out_channels, 3, padding=1),
    )


class Attention(nn.Module):
    """Multi-head attention; `context=None` is self attention, otherwise cross attention."""

    def __init__(self, dim: int, n_head: int, context_dim: int | None = None) -> None:
        super().__init__()
        self.n_head = n_head
        self.q = nn.Linear(dim, dim)
        self.k = nn.Linear(context_dim or dim, dim)
        self.v = nn.Linear(context_dim or dim, dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: Tensor, context: Tensor | None = None) -> Tensor:
        context = x if context is None else context
        B, N, D = x.shape
        M = context.shape[1]
        hs = D // self.n_head
        q = self.q(x).view(B, N, self.n_head, hs).transpose(1, 2)  # (B, nh, N, hs)
        k = self.k(context).view(B, M, self.n_head, hs).transpose(1, 2)  # (B, nh, M, hs)
        v = self.v(context).view(B, M, self.n_head, hs).transpose(1, 2)  # (B, nh, M, hs)
        y = F.scaled_dot_product_attention(q, k, v)  # softmax(QKᵀ/√hs)V: (B, nh, N, hs)
        return self.proj(y.transpose(1, 2).reshape(B, N, D))  # (B, N, D)


class Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(self.act(self.fc1(x)))


class ViTBlock(nn.Module):
    """Pre-norm transformer block (timm naming: norm1, attn, norm2, mlp)."""

    def __init__(self, dim: int, n_head: int, mlp_ratio: float = 4.0) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = Attention(dim, n_head)
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))

    def forward(self, x: Tensor) -> Tensor:
        x = x + self.attn(self.norm1(x))
        return x + self.mlp(self.norm2(x))


class ViT(nn.Module):
    """Patch embedding + learned position embedding + pre-norm blocks → (B, N, D) tokens."""

    def __init__(self, image_size: int, patch: int, dim: int, depth: int, n_head: int) -> None:
        super().__init__()
        self.grid = image_size // patch
        self.patch_embed = nn.Conv2d(3, dim, patch, stride=patch)
        self.pos_embed = nn.Parameter(torch.randn(1, self.grid * self.grid, dim) * 0.02)
        self.blocks = nn.Sequential(*(ViTBlock(dim, n_head) for _ in range(depth)))
        self.norm = nn.LayerNorm(dim, eps=1e-6)

    def forward(self, x: Tensor) -> Tensor:
        x = self.patch_embed(x).flatten(2).transpose(1, 2)  # (B, N, D)
        return self.norm(self.blocks(x + self.pos_embed))  # (B, N, D)


class SECBA(nn.Module):
    """Cross attention from ViT tokens (queries) to the HR map (keys/values), residual + norm."""

    def __init__(self, dim: int, hr_channels: int, hr_tokens: int, n_head: int) -> None:
        super().__init__()
        self.hr_pos_embed = nn.Parameter(torch.randn(1, hr_tokens, hr_channels) * 0.02)
        self.norm_context = nn.LayerNorm(hr_channels, eps=1e-6)
        self.attn = Attention(dim, n_head, context_dim=hr_channels)
        self.norm = nn.LayerNorm(dim, eps=1e-6)

    def forward(self, t_vit: Tensor, f_sl: Tensor) -> Tensor:
        context = f_sl.flatten(2).transpose(1, 2) + self.hr_pos_embed  # (B, h·w, C)
        return self.norm(t_vit + self.attn(t_vit, self.norm_context(context)))  # (B, N, D)


class PooledFusion(nn.Module):
    """The no-SECBA ablation: T_vit + Linear(F_sl average-pooled to the ViT grid)."""

    def __init__(self, dim: int, hr_channels: int, grid: int) -> None:
        super().__init__()
        self.grid = grid
        self.proj = nn.Linear(hr_channels, dim)

    def forward(self, t_vit: Tensor, f_sl: Tensor) -> Tensor:
        pooled = F.adaptive_avg_pool2d(f_sl, self.grid).flatten(2).transpose(1, 2)  # (B, N, C)
        return t_vit + self.proj(pooled)  # (B, N, D)


class SpatialEnhancedEncoder(nn.Module):
    """HR ConvNeXt + spatial/rgb/depth branches + LR ViT + SECBA (see the module docstring)."""

    def __init__(self, config: LLMI3DConfig, vit: nn.Module | None = None) -> None:
        """`vit`: a prebuilt LR branch (e.g. `model.network.clip_vit.CLIPVisionTower` from a
        checkpoint,
        model/loaders) in place of the random `ViT`; it maps lr to (B, N, vit_dim), has `grid`."""
        super().__init__()
        self.config = config
        c = config.convnext_dims[-1]
        self.vit = (
            vit
            if vit is not None
            else ViT(
                config.lr_size, config.vit_patch, config.vit_dim, config.vit_depth, config.vit_heads
            )
        )
        self.convnext: nn.Module | None = None
        self.conv_spatial: nn.Module | None = None
        self.conv_rgb: nn.Module | None = None
        self.conv_depth: nn.Module | None = None
        self.fusion: nn.Module | None = None
        if config.use_hr_branch:
            self.convnext = ConvNeXt(config.convnext_dims, config.convnext_depths)
            self.conv_rgb = conv_branch(c, c)
            if config.use_depth_branch:
                self.conv_spatial = conv_branch(c, c)
                self.conv_depth = nn.Sequential(
                    nn.Conv2d(c, c, 3, padding=1), nn.GELU(), nn.Conv2d(c, 1, 1)
                )
                # Start the map at the prior depth: log virtual depth ≈ log(depth_prior).
                nn.init.zeros_(self.conv_depth[2].weight)
                nn.init.constant_(self.conv_depth[2].bias, math.log(config.depth_prior))
            if config.use_secba:
                self.fusion = SECBA(config.vit_dim, c, config.hr_grid**2, config.secba_heads)
            else:
                self.fusion = PooledFusion(config.vit_dim, c, self.vit.grid)

    def forward_features(self, hr: Tensor, lr: Tensor) -> tuple[Tensor, Tensor | None, Tensor]:
        """hr (B, 3, S_hr, S_hr), lr (B, 3, S_lr, S_lr) normalised images →
        (image tokens (B, N, D), M_depth (B, 1, h, w) log virtual depth or None,
        spatial map (B, C_map, h, w): F_spatial_local, or the ViT grid without the HR branch)."""
        c = self.config
        for name, x, side in (("hr", hr, c.hr_size), ("lr", lr, c.lr_size)):
            if x.ndim != 4 or x.shape[1:] != (3, side, side):
                raise ValueError(f"{name} must be (B, 3, {side}, {side}), got {tuple(x.shape)}")
        if hr.shape[0] != lr.shape[0]:
            raise ValueError(f"hr and lr batch sizes differ: {hr.shape[0]} vs {lr.shape[0]}")
        t_vit = self.vit(lr)  # (B, N, D)
        if self.convnext is None:
            g = self.vit.grid
            grid_map = t_vit.transpose(1, 2).reshape(t_vit.shape[0], -1, g, g)  # (B, D, g, g)
            return t_vit, None, grid_map
        f_local = self.convnext(hr)  # (B, C, h, w)
        f_rgb = self.conv_rgb(f_local)  # (B, C, h, w)
        m_depth = None
        f_sl = f_rgb
        if self.conv_spatial is not None:
            f_spatial = self.conv_spatial(f_local)  # (B, C, h, w)
            m_depth = self.conv_depth(f_spatial)  # (B, 1, h, w)
            f_sl = f_spatial + f_rgb  # F_spatial_local
        return self.fusion(t_vit, f_sl), m_depth, f_sl  # (B, N, D)

    forward = forward_features

    @property
    def map_dim(self) -> int:
        """Channels of the spatial map `forward_features` returns."""
        c = self.config
        return c.convnext_dims[-1] if c.use_hr_branch else c.vit_dim

    def fusion_modules(self) -> list[nn.Module]:
        """The parts the paper trains fully when the backbones are frozen (encoder fusion)."""
        parts = (self.conv_spatial, self.conv_rgb, self.conv_depth, self.fusion)
        return [m for m in parts if m is not None]
