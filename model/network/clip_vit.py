"""The LR branch at paper scale: a CLIP ViT as LLaVA-1.5 reads it (DESIGN sections 2.1 and 7).

CLIP's vision transformer (Radford et al. 2021) differs from the small `encoder.ViT` in four
ways that a pretrained checkpoint fixes, so it is a module of its own:

    x = [class token; patch_embed(image)] + pos_embed          (B, 1 + N, D), conv without bias
    x = norm_pre(x)                                            CLIP's "pre_layrnorm"
    x = blocks[:k](x)                                          pre-norm, quick-GELU MLP
    T_vit = x[:, 1:]                                           (B, N, D), class token dropped

LLaVA takes the hidden state of `vision_feature_layer` (-2: the second-to-last layer, so only
k = depth - 1 blocks run and the last block and `post_layernorm` are never used) and, with
`vision_feature_select_strategy = "default"`, drops the class token (the only strategy whose
N tokens fill LLMI3D's (S / patch)² image slots).

The encoder hands every branch ImageNet-normalised pixels; CLIP was trained on its own
statistics, so the tower re-normalises first: x_clip = (x · σ_in + μ_in − μ_clip) / σ_clip.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from model.network.encoder import Attention

CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class QuickGELU(nn.Module):
    """x · sigmoid(1.702 x): the GELU approximation the OpenAI CLIP weights were trained with."""

    def forward(self, x: Tensor) -> Tensor:
        return x * torch.sigmoid(1.702 * x)


class CLIPMlp(nn.Module):
    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = QuickGELU()
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(self.act(self.fc1(x)))  # (B, T, D)


class CLIPBlock(nn.Module):
    """Pre-norm transformer block (timm naming: norm1, attn, norm2, mlp)."""

    def __init__(self, dim: int, n_head: int, mlp_hidden: int, eps: float) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=eps)
        self.attn = Attention(dim, n_head)
        self.norm2 = nn.LayerNorm(dim, eps=eps)
        self.mlp = CLIPMlp(dim, mlp_hidden)

    def forward(self, x: Tensor) -> Tensor:
        x = x + self.attn(self.norm1(x))
        return x + self.mlp(self.norm2(x))


class CLIPVisionTower(nn.Module):
    """CLIP ViT up to `feature_layer`, as LLaVA uses it (see the module docstring).

    Drop-in for `encoder.ViT`: `forward(lr)` → (B, N, D) tokens, `grid` = image_size / patch.
    """

    def __init__(
        self,
        image_size: int,
        patch: int,
        dim: int,
        depth: int,
        n_head: int,
        mlp_hidden: int,
        eps: float = 1e-5,
        feature_layer: int = -2,
        input_mean: tuple[float, float, float] = IMAGENET_MEAN,
        input_std: tuple[float, float, float] = IMAGENET_STD,
    ) -> None:
        super().__init__()
        if image_size % patch:
            raise ValueError(f"image_size {image_size} must be a multiple of patch {patch}")
        # HF hidden_states[i] is the output of block i (0 = the embeddings after norm_pre).
        used = feature_layer if feature_layer >= 0 else depth + 1 + feature_layer
        if not 0 <= used <= depth:
            raise ValueError(f"feature_layer {feature_layer} is outside a {depth}-layer tower")
        self.depth, self.feature_layer = depth, feature_layer
        self.grid = image_size // patch
        self.patch_embed = nn.Conv2d(3, dim, patch, stride=patch, bias=False)
        self.class_embedding = nn.Parameter(torch.randn(dim) * 0.02)  # (D,)
        self.pos_embed = nn.Parameter(torch.randn(1, self.grid**2 + 1, dim) * 0.02)
        self.norm_pre = nn.LayerNorm(dim, eps=eps)
        self.blocks = nn.Sequential(*(CLIPBlock(dim, n_head, mlp_hidden, eps) for _ in range(used)))
        # ImageNet-normalised in → CLIP-normalised: x · scale + shift, per channel.
        mean_in, std_in = torch.tensor(input_mean), torch.tensor(input_std)
        mean_clip, std_clip = torch.tensor(CLIP_MEAN), torch.tensor(CLIP_STD)
        scale = (std_in / std_clip).view(1, 3, 1, 1)
        shift = ((mean_in - mean_clip) / std_clip).view(1, 3, 1, 1)
        self.register_buffer("input_scale", scale, persistent=False)
        self.register_buffer("input_shift", shift, persistent=False)

    def forward(self, x: Tensor) -> Tensor:
        x = x * self.input_scale + self.input_shift  # (B, 3, S, S) CLIP-normalised
        x = self.patch_embed(x.to(self.patch_embed.weight.dtype)).flatten(2).transpose(1, 2)
        cls = self.class_embedding.to(x.dtype).expand(x.shape[0], 1, -1)  # (B, 1, D)
        x = torch.cat([cls, x], dim=1) + self.pos_embed  # (B, 1 + N, D)
        x = self.blocks(self.norm_pre(x))  # (B, 1 + N, D)
        return x[:, 1:]  # (B, N, D): the class token dropped
