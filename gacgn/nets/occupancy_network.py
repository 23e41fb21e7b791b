"""A convolutional occupancy network (Peng et al., ECCV 2020) for single-view scene clouds.

Frame: the viewing frame of gacgn.core.pointcloud.viewing_frame (origin at the camera, z towards the
cloud's centroid, any roll); the network sees coordinates relative to the centroid, divided by
half the `extent` of the cube it covers, so that the cube maps to [-1, 1]^3.

Encoder (`pointnet_local_pool`): per-point ResNet-FC blocks; after each block the features are
max-pooled into the cells of three axis-aligned feature planes (xy, xz, yz) and gathered back to
the points. The final features are scatter-max'ed onto the planes, each refined by one shared U-Net.
Decoder: each query point samples the three planes bilinearly; the sum goes through ResNet-FC
blocks to an occupancy logit. Shapes: points (B, N, 3), queries (B, Q, 3), planes as one channels-last table (B * 3 * R * R, C).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn
from torch.nn import functional as F

PLANES = ((0, 1), (0, 2), (1, 2))
"""Coordinate pairs of the xy, xz and yz planes."""


@dataclass(frozen=True)
class OccupancyConfig:
    """Sizes. extent: side of the cube covered, m."""

    extent: float = 0.9
    resolution: int = 64
    channels: int = 32
    hidden: int = 32
    encoder_blocks: int = 4
    decoder_blocks: int = 3
    unet_depth: int = 4

    def as_dict(self) -> dict:
        return asdict(self)


class ResnetBlockFC(nn.Module):
    def __init__(self, size_in: int, size_out: int | None = None) -> None:
        super().__init__()
        size_out = size_out or size_in
        self.fc0 = nn.Linear(size_in, size_out)
        self.fc1 = nn.Linear(size_out, size_out)
        nn.init.zeros_(self.fc1.weight)
        self.shortcut = nn.Linear(size_in, size_out, bias=False) if size_in != size_out else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        dx = self.fc1(F.relu(self.fc0(F.relu(x))))
        return (x if self.shortcut is None else self.shortcut(x)) + dx


class UNet(nn.Module):
    """A small 2D U-Net keeping the channel count."""

    def __init__(self, channels: int, depth: int) -> None:
        super().__init__()
        self.down = nn.ModuleList()
        self.up = nn.ModuleList()
        widths = [channels * 2**i for i in range(depth)]
        cin = channels
        for w in widths:
            self.down.append(nn.Sequential(nn.Conv2d(cin, w, 3, padding=1), nn.ReLU(inplace=True), nn.Conv2d(w, w, 3, padding=1), nn.ReLU(inplace=True)))
            cin = w
        for w_skip, w in zip(widths[-2::-1], widths[:0:-1], strict=True):
            self.up.append(nn.ModuleDict({
                "up": nn.ConvTranspose2d(w, w_skip, 2, stride=2),
                "conv": nn.Sequential(nn.Conv2d(2 * w_skip, w_skip, 3, padding=1), nn.ReLU(inplace=True)),
            }))
        self.out = nn.Conv2d(widths[0], channels, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        skips = []
        for i, block in enumerate(self.down):
            x = block(x if i == 0 else F.max_pool2d(x, 2))
            skips.append(x)
        for stage, skip in zip(self.up, skips[-2::-1], strict=True):
            x = stage["conv"](torch.cat([stage["up"](x), skip], dim=1))
        return self.out(x)


def plane_cells(xyz: torch.Tensor, resolution: int) -> torch.Tensor:
    """(B, N, 3) normalised points -> (B, N, 3) row of each point's cell in the (B * 3 * R * R) plane table."""
    B, N, _ = xyz.shape
    R = resolution
    ij = ((xyz.clamp(-1.0, 1.0 - 1e-6) + 1.0) * 0.5 * R).long()
    offset = (torch.arange(B, device=xyz.device)[:, None] * 3 + torch.arange(3, device=xyz.device)) * R * R  # (B, 3)
    cells = torch.stack([ij[..., a] * R + ij[..., b] for a, b in PLANES], dim=-1)
    return cells + offset[:, None, :]


def scatter_max(features: torch.Tensor, cells: torch.Tensor, rows: int) -> torch.Tensor:
    """features (B, N, C), cells (B, N, 3) from plane_cells -> (rows, C) per-cell maxima, empty cells 0.

    scatter_reduce("amax") over a flat table: with torch 2.13 on this machine's CPU about 2.5x faster than
    index_reduce for 10,000 points of 32 channels, with the same values."""
    C = features.shape[-1]
    source = features[:, :, None, :].expand(-1, -1, 3, -1).reshape(-1, C)
    index = cells.reshape(-1, 1).expand(-1, C)
    return features.new_zeros(rows, C).scatter_reduce(0, index, source, "amax", include_self=False)


def bilinear_lookup(table: torch.Tensor, xyz: torch.Tensor, resolution: int) -> torch.Tensor:
    """Sum over the three planes of bilinearly sampled features.

    table (B * 3 * R * R, C) channels-last planes; xyz (B, Q, 3) normalised -> (B, Q, C). Same values as
    F.grid_sample(bilinear, border, align_corners=False) summed over planes, but as one weighted
    F.embedding_bag of 12 rows per query, about 4x faster on a CPU.
    """
    B, Q, _ = xyz.shape
    R = resolution
    u = (((xyz + 1.0) * R - 1.0) * 0.5).clamp(0.0, R - 1.0)  # continuous pixel coordinates
    i0 = u.floor().clamp(max=R - 2)
    f = u - i0
    i0 = i0.long()
    offset = (torch.arange(B, device=xyz.device)[:, None, None] * 3 + torch.arange(3, device=xyz.device)) * R * R  # (B, 1, 3)
    rows, weights = [], []
    for k, (a, b) in enumerate(PLANES):
        base = offset[..., k] + i0[..., a] * R + i0[..., b]
        fa, fb = f[..., a], f[..., b]
        rows += [base, base + 1, base + R, base + R + 1]
        weights += [(1 - fa) * (1 - fb), (1 - fa) * fb, fa * (1 - fb), fa * fb]
    rows_t = torch.stack(rows, dim=-1).reshape(B * Q, 12)
    weights_t = torch.stack(weights, dim=-1).reshape(B * Q, 12)
    return F.embedding_bag(rows_t, table, per_sample_weights=weights_t, mode="sum").reshape(B, Q, -1)


class ConvOccupancyNetwork(nn.Module):
    """See the module docstring."""

    def __init__(self, config: OccupancyConfig = OccupancyConfig()) -> None:
        super().__init__()
        self.config = config
        h, c = config.hidden, config.channels
        self.fc_pos = nn.Linear(3, 2 * h)
        self.blocks = nn.ModuleList(ResnetBlockFC(2 * h, h) for _ in range(config.encoder_blocks))
        self.fc_c = nn.Linear(h, c)
        self.unet = UNet(c, config.unet_depth)  # shared by the three planes, as in ConvONet
        self.fc_p = nn.Linear(3, h)
        self.fc_z = nn.ModuleList(nn.Linear(c, h) for _ in range(config.decoder_blocks))
        self.dec = nn.ModuleList(ResnetBlockFC(h) for _ in range(config.decoder_blocks))
        self.fc_out = nn.Linear(h, 1)

    def normalise(self, xyz: torch.Tensor, centre: torch.Tensor) -> torch.Tensor:
        """Viewing-frame metres (B, N, 3) -> the network's [-1, 1] cube around centre (B, 3)."""
        return (xyz - centre[:, None, :]) / (0.5 * self.config.extent)

    def encode(self, points: torch.Tensor) -> torch.Tensor:
        """Normalised points (B, N, 3) -> channels-last plane table (B * 3 * R * R, C) for decode."""
        B = points.shape[0]
        R = self.config.resolution
        rows = B * 3 * R * R
        cells = plane_cells(points, R)
        net = self.blocks[0](self.fc_pos(points))
        for block in self.blocks[1:]:
            grid = scatter_max(net, cells, rows)
            pooled = grid[cells].sum(dim=2)  # (B, N, C): the point's cell maximum in each plane, summed
            net = block(torch.cat([net, pooled], dim=2))
        grid = scatter_max(self.fc_c(net), cells, rows)  # (B*3*R*R, C)
        C = grid.shape[1]
        planes = grid.reshape(B * 3, R, R, C).permute(0, 3, 1, 2)  # shared U-Net over all planes at once
        planes = self.unet(planes.contiguous(memory_format=torch.channels_last))
        return planes.permute(0, 2, 3, 1).reshape(rows, C).contiguous()

    def decode(self, planes: torch.Tensor, queries: torch.Tensor) -> torch.Tensor:
        """Plane table from encode, normalised queries (B, Q, 3) -> occupancy logits (B, Q)."""
        c = bilinear_lookup(planes, queries, self.config.resolution)
        net = self.fc_p(queries)
        for fc_z, block in zip(self.fc_z, self.dec, strict=True):
            net = block(net + fc_z(c))
        return self.fc_out(F.relu(net))[..., 0]

    def forward(self, points: torch.Tensor, queries: torch.Tensor) -> torch.Tensor:
        return self.decode(self.encode(points), queries)
