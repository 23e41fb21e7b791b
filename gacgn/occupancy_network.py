"""A convolutional occupancy network (Peng et al., ECCV 2020) for single-view scene clouds.

Frame: the viewing frame of gacgn.learned.viewing_frame (origin at the camera, z towards the
cloud's centroid, any roll); the network sees coordinates relative to the centroid, divided by
half the `extent` of the cube it covers, so that the cube maps to [-1, 1]^3.

Encoder (`pointnet_local_pool`): per-point ResNet-FC blocks; after each block the features are
max-pooled into the cells of three axis-aligned feature planes (xy, xz, yz) and gathered back to
the points. The final features are scatter-max'ed onto the planes, each refined by one shared U-Net.
Decoder: each query point samples the three planes bilinearly; the sum goes through ResNet-FC
blocks to an occupancy logit. Shapes: points (B, N, 3), queries (B, Q, 3), planes (B, 3, C, R, R).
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
    encoder_blocks: int = 5
    decoder_blocks: int = 5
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


def _cells(xyz: torch.Tensor, resolution: int) -> list[torch.Tensor]:
    """(B, N) flat cell index of normalised points in each plane."""
    ij = ((xyz.clamp(-1.0, 1.0 - 1e-6) + 1.0) * 0.5 * resolution).long()
    return [ij[..., a] * resolution + ij[..., b] for a, b in PLANES]


def _scatter_max(features: torch.Tensor, cell: torch.Tensor, cells: int) -> torch.Tensor:
    """features (B, N, C), cell (B, N) -> (B, C, cells), empty cells 0."""
    B, N, C = features.shape
    out = features.new_zeros(B, cells, C)
    out = out.scatter_reduce(1, cell[..., None].expand(-1, -1, C), features, reduce="amax", include_self=False)
    return out.transpose(1, 2)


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
        """Normalised points (B, N, 3) -> planes (B, 3, C, R, R)."""
        R = self.config.resolution
        cells = _cells(points, R)
        net = self.blocks[0](self.fc_pos(points))
        for block in self.blocks[1:]:
            pooled = 0
            for cell in cells:
                grid = _scatter_max(net, cell, R * R)  # (B, C, R*R)
                pooled = pooled + grid.gather(2, cell[:, None, :].expand(-1, grid.shape[1], -1)).transpose(1, 2)
            net = block(torch.cat([net, pooled], dim=2))
        feat = self.fc_c(net)
        planes = []
        for cell in cells:
            grid = _scatter_max(feat, cell, R * R).reshape(feat.shape[0], -1, R, R)
            planes.append(self.unet(grid))
        return torch.stack(planes, dim=1)

    def decode(self, planes: torch.Tensor, queries: torch.Tensor) -> torch.Tensor:
        """Planes (B, 3, C, R, R), normalised queries (B, Q, 3) -> occupancy logits (B, Q)."""
        c = 0
        for k, (a, b) in enumerate(PLANES):
            # grid_sample's x indexes the last (column) axis: the plane's second coordinate.
            grid = torch.stack([queries[..., b], queries[..., a]], dim=-1)[:, :, None, :]
            c = c + F.grid_sample(planes[:, k], grid, mode="bilinear", padding_mode="border", align_corners=False)[..., 0]
        c = c.transpose(1, 2)  # (B, Q, C)
        net = self.fc_p(queries)
        for fc_z, block in zip(self.fc_z, self.dec, strict=True):
            net = block(net + fc_z(c))
        return self.fc_out(F.relu(net))[..., 0]

    def forward(self, points: torch.Tensor, queries: torch.Tensor) -> torch.Tensor:
        return self.decode(self.encode(points), queries)
