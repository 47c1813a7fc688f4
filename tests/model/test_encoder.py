"""The image encoder: ConvNeXt, branches, ViT, SECBA and their ablations
(model/network/encoder.py)."""

from __future__ import annotations

import math

import pytest
import torch

from model.network.config import LLMI3DConfig
from model.network.encoder import SECBA, ConvNeXt, SpatialEnhancedEncoder


def images(config: LLMI3DConfig, b: int = 2, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return (
        torch.randn(b, 3, config.hr_size, config.hr_size, generator=g),
        torch.randn(b, 3, config.lr_size, config.lr_size, generator=g),
    )


def test_forward_features_shapes_and_depth_map_at_the_prior() -> None:
    config = LLMI3DConfig()
    encoder = SpatialEnhancedEncoder(config)
    tokens, m_depth, spatial = encoder.forward_features(*images(config))
    assert tokens.shape == (2, config.n_img_tokens, config.vit_dim)
    assert m_depth.shape == (2, 1, config.hr_grid, config.hr_grid)
    # the map the 3D Query reads (query_readout) is F_spatial_local on the same grid
    assert spatial.shape == (2, config.convnext_dims[-1], config.hr_grid, config.hr_grid)
    # Conv_depth starts at log(depth_prior): log virtual depth of a typical object.
    torch.testing.assert_close(m_depth, torch.full_like(m_depth, math.log(config.depth_prior)))


def test_convnext_stride() -> None:
    trunk = ConvNeXt((8, 16, 24), (1, 1, 1))
    assert trunk(torch.randn(1, 3, 64, 96)).shape == (1, 24, 64 // 16, 96 // 16)


def test_hr_image_reaches_the_tokens_through_secba() -> None:
    config = LLMI3DConfig()
    torch.manual_seed(0)
    encoder = SpatialEnhancedEncoder(config)
    hr, lr = images(config)
    a, _, _ = encoder(hr, lr)
    b, _, _ = encoder(torch.roll(hr, 16, dims=-1), lr)
    assert (a - b).abs().max() > 1e-4


def test_secba_is_cross_attention_from_vit_tokens() -> None:
    secba = SECBA(dim=16, hr_channels=8, hr_tokens=4 * 4, n_head=2)
    t_vit, f_sl = torch.randn(2, 9, 16), torch.randn(2, 8, 4, 4)
    out = secba(t_vit, f_sl)
    assert out.shape == (2, 9, 16)
    # Permuting the ViT tokens permutes the output (queries are independent of each other).
    perm = torch.randperm(9)
    torch.testing.assert_close(secba(t_vit[:, perm], f_sl), out[:, perm], atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize(
    ("changes", "has_depth"),
    [
        ({"use_hr_branch": False}, False),
        ({"use_depth_branch": False}, False),
        ({"use_secba": False}, True),
    ],
)
def test_ablations_keep_token_shape(changes: dict, has_depth: bool) -> None:
    config = LLMI3DConfig(**changes)
    torch.manual_seed(0)
    encoder = SpatialEnhancedEncoder(config)
    hr, lr = images(config)
    tokens, m_depth, _ = encoder(hr, lr)
    assert tokens.shape == (2, config.n_img_tokens, config.vit_dim)
    assert (m_depth is not None) == has_depth
    b, _, _ = encoder(torch.roll(hr, 16, dims=-1), lr)
    hr_used = config.use_hr_branch
    assert ((tokens - b).abs().max() > 1e-4) == hr_used  # no HR branch: HR image ignored
    names = {n.split(".")[0] for n, _ in encoder.named_children()}
    assert ("convnext" in names) == hr_used


def test_wrong_image_sizes_raise() -> None:
    config = LLMI3DConfig()
    encoder = SpatialEnhancedEncoder(config)
    hr, lr = images(config)
    with pytest.raises(ValueError, match="hr must be"):
        encoder(hr[..., :32], lr)
    with pytest.raises(ValueError, match="lr must be"):
        encoder(hr, lr[:, :2])
    with pytest.raises(ValueError, match="batch sizes"):
        encoder(hr, lr[:1])
