"""The 3D Query readout (model/heads.py `QueryReadout`): soft-argmax and depth read-out."""

from __future__ import annotations

import math

import pytest
import torch

from model.config import LLMI3DConfig
from model.heads import BoxHeads, QueryReadout


def _peaked_readout(dim: int) -> QueryReadout:
    """q = F_3D and k = map (identity projections, no position term): attention follows the map."""
    readout = QueryReadout(n_embd=dim, map_dim=dim, dim=dim)
    with torch.no_grad():
        for layer in (readout.q, readout.k, readout.v):
            layer.weight.copy_(torch.eye(dim))
            layer.bias.zero_()
        readout.pos.weight.zero_()
        readout.pos.bias.zero_()
    return readout


@pytest.mark.parametrize(("row", "col"), [(0, 0), (2, 5), (5, 1)])
def test_readout_soft_argmax_lands_on_the_attended_cell(row: int, col: int) -> None:
    dim, h, w = 8, 6, 7
    spatial = torch.zeros(1, dim, h, w)
    spatial[0, :, row, col] = 60.0  # the only cell that matches the query
    depth_map = torch.full((1, 1, h, w), 1.0)
    depth_map[0, 0, row, col] = math.log(25.0)
    uv, attended, log_dv = _peaked_readout(dim)(torch.ones(1, dim), spatial, depth_map)
    expected = torch.tensor([[(col + 0.5) / w, (row + 0.5) / h]])
    torch.testing.assert_close(uv, expected, atol=1e-4, rtol=0)
    torch.testing.assert_close(log_dv, torch.tensor([[math.log(25.0)]]), atol=1e-4, rtol=0)
    assert attended.shape == (1, dim)


def test_readout_with_flat_attention_reads_the_canvas_centre() -> None:
    dim, h, w = 8, 4, 4
    uv, _, log_dv = _peaked_readout(dim)(torch.ones(2, dim), torch.zeros(2, dim, h, w), None)
    torch.testing.assert_close(uv, torch.full((2, 2), 0.5))
    assert log_dv is None


def test_heads_with_readout_need_the_spatial_map() -> None:
    config = LLMI3DConfig.from_name("tiny")
    heads = BoxHeads(config, map_dim=config.convnext_dims[-1])
    with pytest.raises(ValueError, match="spatial map"):
        heads(torch.zeros(2, config.n_embd))


def test_paper_heads_ignore_the_map_and_start_at_the_image_centre() -> None:
    config = LLMI3DConfig.from_dict(
        {**LLMI3DConfig.from_name("tiny").to_dict(), "query_readout": False}
    )
    heads = BoxHeads(config)
    assert heads.readout is None
    out = heads(torch.zeros(3, config.n_embd))
    torch.testing.assert_close(out["uv"], torch.full((3, 2), 0.5), atol=0.05, rtol=0)


def test_readout_depth_moves_the_virtual_depth_head() -> None:
    """d_v in head space = offset + (M_depth under the attention) - log(depth_prior)."""
    config = LLMI3DConfig.from_name("tiny")
    heads = BoxHeads(config, map_dim=config.convnext_dims[-1])
    f_3d = torch.zeros(1, config.n_embd)
    spatial = torch.zeros(1, config.convnext_dims[-1], config.hr_grid, config.hr_grid)
    near = heads(f_3d, spatial, torch.full((1, 1, config.hr_grid, config.hr_grid), math.log(2.0)))
    far = heads(f_3d, spatial, torch.full((1, 1, config.hr_grid, config.hr_grid), math.log(40.0)))
    torch.testing.assert_close(far["depth"] - near["depth"], torch.tensor([[math.log(20.0)]]))
