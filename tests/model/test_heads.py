"""The 3D Query readout and the dense heads (model/network/heads.py): soft-argmax, read-outs,
targets."""

from __future__ import annotations

import math

import pytest
import torch

from model.network.config import LLMI3DConfig
from model.network.heads import (
    BoxHeads,
    DenseHeads,
    QueryReadout,
    cell_rays,
    dense_readout,
    dense_targets,
    head_l1,
    peak_window,
)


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


# --------------------------------------------------------------------------------------------
# Dense heads (config.dense_heads)
# --------------------------------------------------------------------------------------------


def test_dense_targets_put_each_centre_in_its_cell_with_a_sub_cell_offset() -> None:
    g = 16
    uv = torch.tensor([[0.0, 0.0], [0.5, 0.25], [0.999, 0.031], [0.37, 0.81], [1.2, -0.1]])
    head = {"uv": uv, "size": torch.arange(15.0).reshape(5, 3)}
    cell, at = dense_targets(head, g)
    col, row = cell % g, cell // g
    assert cell.tolist()[:4] == [0, 4 * g + 8, 0 * g + 15, 12 * g + 5]
    assert (col[-1], row[-1]) == (g - 1, 0)  # off the canvas: clamped to the border cell
    inside = slice(0, 4)
    assert bool((at["uv"][inside].abs() <= 0.5).all())
    centres = torch.stack([col, row], dim=-1).float() + 0.5
    torch.testing.assert_close((centres + at["uv"]) / g, uv)  # the offset is exact, even outside
    torch.testing.assert_close(at["size"], head["size"])  # other keys pass through


def test_dense_readout_under_one_hot_attention_returns_the_targets_it_was_trained_on() -> None:
    """If the dense maps hold `dense_targets` at a cell and the attention picks that cell, the
    read-out is the object's head space again, (u, v) included."""
    g, n = 8, 3
    uv = torch.tensor([[0.1, 0.9], [0.55, 0.5], [0.73, 0.2]])
    head = {"uv": uv, "depth": torch.tensor([[0.2], [-1.0], [0.7]])}
    cell, at = dense_targets(head, g)
    maps = {k: torch.randn(n, v.shape[1], g, g) for k, v in at.items()}
    for b in range(n):
        for k in maps:
            maps[k][b, :, cell[b] // g, cell[b] % g] = at[k][b]
    attn = torch.nn.functional.one_hot(cell, g * g).float()
    grid = QueryReadout(4, 4, 4).grid(g, g, attn)
    out = dense_readout(maps, attn, grid)
    torch.testing.assert_close(out["uv"], uv)
    torch.testing.assert_close(out["depth"], head["depth"])


def _zero_residual_heads(
    config: LLMI3DConfig,
) -> tuple[BoxHeads, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Dense BoxHeads whose MLP residual is exactly zero (output = read-out), and seeded
    inputs: F_3D (2, n_embd), spatial map (2, C, g, g), M_depth (2, 1, g, g)."""
    heads = BoxHeads(config, map_dim=config.convnext_dims[-1])
    for mlp in heads.heads.values():
        torch.nn.init.zeros_(mlp[2].weight)  # the bias starts at zero with dense heads
    g, c = config.hr_grid, config.convnext_dims[-1]
    torch.manual_seed(0)
    f_3d, spatial = torch.randn(2, config.n_embd), torch.randn(2, c, g, g)
    return heads, f_3d, spatial, torch.randn(2, 1, g, g)


def test_dense_box_heads_add_a_residual_that_starts_near_zero() -> None:
    config = LLMI3DConfig.from_name("tiny", dense_heads=True)
    for mlp in BoxHeads(config, map_dim=config.convnext_dims[-1]).heads.values():
        assert bool((mlp[2].bias == 0).all())
    heads, f_3d, spatial, depth_map = _zero_residual_heads(config)
    g, c = config.hr_grid, config.convnext_dims[-1]
    out, logits = heads.predict(f_3d, spatial, depth_map)
    assert logits is not None and logits.shape == (2, g * g)
    maps = heads.dense_maps(spatial, depth_map)
    attn = torch.softmax(logits, dim=-1)
    want = dense_readout(maps, attn, heads.readout.grid(g, g, attn))
    for key in out:
        torch.testing.assert_close(out[key], want[key])
    # M_depth enters the dense depth map: a farther map reads out a farther depth.
    far, _ = heads.predict(f_3d, spatial, depth_map + math.log(3.0))
    torch.testing.assert_close(far["depth"] - out["depth"], torch.full((2, 1), math.log(3.0)))
    with pytest.raises(ValueError, match="dense_heads is off"):
        BoxHeads(LLMI3DConfig.from_name("tiny"), c).dense_maps(spatial, depth_map)


def test_peak_window_keeps_the_peak_object_when_attention_is_split() -> None:
    """60 % of the attention on one object, 40 % on another far away: the soft read-out lands
    between them, the windowed one on the peak object."""
    g = 8
    attn = torch.zeros(2, g * g)
    attn[0, 1 * g + 1], attn[0, 1 * g + 2], attn[0, 6 * g + 6] = 0.45, 0.15, 0.4
    attn[1, 0], attn[1, g * g - 1] = 0.7, 0.3  # the peak in a corner: its window is clipped
    depth = torch.zeros(2, 1, g, g)
    depth[:, 0, :4, :4], depth[:, 0, 4:, 4:] = 2.0, -3.0
    windowed = peak_window(attn, g, g, 1)
    torch.testing.assert_close(windowed.sum(-1), torch.ones(2))
    assert windowed[0, 6 * g + 6] == 0 and windowed[1, g * g - 1] == 0
    torch.testing.assert_close(windowed[0, 1 * g + 1], torch.tensor(0.45 / 0.6))
    grid = QueryReadout(4, 4, 4).grid(g, g, attn)
    soft = dense_readout({"depth": depth}, attn, grid)["depth"]
    peak = dense_readout({"depth": depth}, windowed, grid)["depth"]
    torch.testing.assert_close(peak, torch.full((2, 1), 2.0))
    assert bool((soft < 1.0).all())  # blended with the other object's -3
    assert peak_window(attn, g, g, 0) is attn


def test_dense_window_reads_the_maps_around_the_attention_peak() -> None:
    config = LLMI3DConfig.from_name("tiny", dense_heads=True, dense_window=1)
    heads, f_3d, spatial, depth_map = _zero_residual_heads(config)
    g = config.hr_grid
    out, logits = heads.predict(f_3d, spatial, depth_map)
    assert logits is not None
    maps = heads.dense_maps(spatial, depth_map)
    attn = peak_window(torch.softmax(logits, dim=-1), g, g, 1)
    assert int((attn > 0).sum(-1).max()) <= 9
    want = dense_readout(maps, attn, heads.readout.grid(g, g, attn))
    for key in out:
        torch.testing.assert_close(out[key], want[key])
    with pytest.raises(ValueError, match="dense_window"):
        config.replace(dense_window=-1)
    with pytest.raises(ValueError, match="dense_window"):
        config.replace(dense_window=True)


def test_cell_rays_are_the_back_projected_cell_centres() -> None:
    from model.geometry import back_project

    K = torch.tensor(
        [[[100.0, 0, 60], [0, 90.0, 70], [0, 0, 1]], [[50.0, 0, 64], [0, 50, 64], [0, 0, 1]]]
    )
    spatial = torch.zeros(2, 3, 4, 4)  # 4 × 4 cells on a 128 px canvas: centres at 16 + 32 k
    rays = cell_rays(K, spatial, 128)
    assert rays.shape == (2, 2, 4, 4)
    centres = (torch.arange(4) + 0.5) * 32
    v, u = torch.meshgrid(centres, centres, indexing="ij")
    for b in range(2):
        uv = torch.stack([u, v], -1).reshape(-1, 2).double()
        want = back_project(uv, torch.ones(16, dtype=torch.float64), K[b].double())[:, :2]
        torch.testing.assert_close(rays[b].flatten(1).T.double(), want, atol=1e-6, rtol=0)


def test_dense_context_lets_the_maps_depend_on_the_camera_and_the_scene() -> None:
    config = LLMI3DConfig.from_name("tiny", dense_heads=True, dense_context=True)
    c, g = config.convnext_dims[-1], config.hr_grid
    heads = DenseHeads(config, c)
    torch.nn.init.normal_(heads.net[-1].weight)  # non-trivial output layer
    torch.manual_seed(0)
    spatial = torch.randn(1, c, g, g)
    K = torch.tensor([[[80.0, 0, 48], [0, 80, 48], [0, 0, 1]]])
    base = heads(spatial, None, K)["depth"]
    longer = heads(spatial, None, K * torch.tensor([[2.0], [2.0], [1.0]]))["depth"]
    assert not torch.allclose(base, longer)  # another focal length: other rays
    elsewhere = spatial.clone()
    elsewhere[..., : g // 2, :] = torch.randn(1, c, g // 2, g)  # change the top half only
    bottom = heads(elsewhere, None, K)["depth"][..., -1, :]
    assert not torch.allclose(bottom, base[..., -1, :])  # seen through the scene's mean
    with pytest.raises(ValueError, match="needs the HR canvas intrinsics"):
        heads(spatial, None)
    with pytest.raises(ValueError, match="dense_context needs dense_heads"):
        LLMI3DConfig.from_name("tiny", dense_context=True)


def test_rotation_loss_treats_a_box_and_its_half_turn_as_the_same() -> None:
    from model import geometry

    yaw = torch.tensor([0.3, -2.0, 1.2], dtype=torch.float64)
    R = geometry.euler_to_matrix(
        yaw, torch.zeros(3, dtype=torch.float64), torch.zeros(3, dtype=torch.float64)
    )
    turned = R @ torch.diag(torch.tensor([-1.0, 1.0, -1.0], dtype=torch.float64))
    # the same cuboid: every corner of one is a corner of the other
    size = torch.tensor([2.0, 1.0, 0.5], dtype=torch.float64)
    a = geometry.box_corners(torch.zeros(3, 3, dtype=torch.float64), size.expand(3, 3), R)
    b = geometry.box_corners(torch.zeros(3, 3, dtype=torch.float64), size.expand(3, 3), turned)
    assert float(torch.cdist(a, b).min(-1).values.max()) < 1e-9
    target, pred = geometry.matrix_to_rotation_6d(R), geometry.matrix_to_rotation_6d(turned)
    config = LLMI3DConfig.from_name("tiny")
    assert float(head_l1("rotation", pred, target, config)) < 1e-12
    plain = config.replace(rotation_flip_symmetric=False)
    assert float(head_l1("rotation", pred, target, plain)) > 0.1
    # a wrong rotation still costs, and other keys are a plain L1
    off = geometry.matrix_to_rotation_6d(geometry.euler_to_matrix(yaw + 0.5, yaw * 0, yaw * 0))
    assert float(head_l1("rotation", off, target, config)) > 0.05
    torch.testing.assert_close(head_l1("size", pred, target, config), (pred - target).abs().mean())


def test_the_read_out_restricted_to_a_prompt_box_keeps_only_its_cells() -> None:
    from model.network.heads import QueryReadout, restrict_to_region

    h, w = 4, 8
    grid = QueryReadout.grid(None, h, w, torch.zeros(1))  # type: ignore[arg-type]
    logits = torch.randn(3, h * w)
    region = torch.tensor(
        [
            [0.0, 0.0, 0.5, 0.5],  # the top-left quarter: 4 × 2 cells
            [0.30, 0.30, 0.31, 0.31],  # smaller than a cell: the nearest cell alone
            [float("nan")] * 4,  # no box prompt: unrestricted
        ]
    )
    out = restrict_to_region(logits, grid, region, h, w)
    kept = out > torch.finfo(out.dtype).min
    inside = (grid[:, 0] < 0.5) & (grid[:, 1] < 0.5)
    assert kept[0].tolist() == inside.tolist() and int(kept[0].sum()) == 8
    assert int(kept[1].sum()) == 1
    assert torch.allclose(grid[kept[1]][0], torch.tensor([0.3125, 0.375]))
    assert torch.equal(out[2], logits[2]) and torch.equal(out[0][kept[0]], logits[0][kept[0]])
