"""The convolutional occupancy network (gacgn.nets.occupancy_network): lookups, pooling, shapes and gradients."""

import torch
from torch.nn import functional as F

from gacgn.nets.occupancy_network import (
    PLANES,
    ConvOccupancyNetwork,
    OccupancyConfig,
    bilinear_lookup,
    plane_cells,
    scatter_max,
)


def test_bilinear_lookup_matches_grid_sample():
    torch.manual_seed(0)
    B, C, R, Q = 2, 5, 8, 300
    planes = torch.randn(B, 3, C, R, R)
    q = torch.rand(B, Q, 3) * 2.4 - 1.2  # some outside the cube: border padding
    expected = 0
    for k, (a, b) in enumerate(PLANES):
        grid = torch.stack([q[..., b], q[..., a]], dim=-1)[:, :, None, :]
        expected = expected + F.grid_sample(planes[:, k], grid, mode="bilinear", padding_mode="border", align_corners=False)[..., 0]
    table = planes.permute(0, 1, 3, 4, 2).reshape(B * 3 * R * R, C)
    got = bilinear_lookup(table, q, R)
    torch.testing.assert_close(got, expected.transpose(1, 2), atol=1e-5, rtol=1e-5)


def test_scatter_max_matches_a_loop():
    torch.manual_seed(1)
    B, N, C, R = 2, 200, 4, 4
    xyz = torch.rand(B, N, 3) * 2 - 1
    feats = torch.randn(B, N, C)
    cells = plane_cells(xyz, R)
    got = scatter_max(feats, cells, B * 3 * R * R)
    expected = torch.zeros(B * 3 * R * R, C)
    seen = torch.zeros(B * 3 * R * R, dtype=torch.bool)
    for b in range(B):
        for n in range(N):
            for k in range(3):
                row = int(cells[b, n, k])
                expected[row] = feats[b, n] if not seen[row] else torch.maximum(expected[row], feats[b, n])
                seen[row] = True
    torch.testing.assert_close(got, expected)
    assert cells.min() >= 0 and cells.max() < B * 3 * R * R


def test_network_shapes_and_gradients():
    model = ConvOccupancyNetwork(OccupancyConfig(resolution=16, unet_depth=2))
    pts, q = torch.rand(2, 100, 3) * 2 - 1, torch.rand(2, 50, 3) * 2 - 1
    logits = model(pts, q)
    assert logits.shape == (2, 50)
    logits.sum().backward()
    assert model.fc_pos.weight.grad.abs().sum() > 0  # through index_reduce and the lookup
