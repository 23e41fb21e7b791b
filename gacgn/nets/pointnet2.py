"""PointNet++ building blocks for the CPU: farthest-point sampling with fpsample, ball queries with a
KD-tree, set abstraction and feature propagation in plain PyTorch (no CUDA-only ops).

Sampling and grouping produce integer indices only, so they run outside autograd on numpy:
fpsample's bucket FPS takes ~9 ms for 20,000 -> 2,048 points and the ball queries are k-nearest queries
within the radius (gacgn.core.neighbours), far faster than the usual pure-torch versions (distance matrix
+ sort).
Shapes: xyz (B, N, 3) metres; features (B, N, C) (channels last).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F
from torch.nn.utils.fusion import fuse_linear_bn_eval

from gacgn.core.neighbours import NeighbourIndex, kdtree
from gacgn.core.pointcloud import farthest_point_indices as fps_subset


def farthest_point_indices(xyz: np.ndarray, count: int, seed: int = 0) -> np.ndarray:
    """(count,) int64 indices of a farthest-point subset of (N, 3) xyz, padded with random repeats when N < count
    (the network needs a fixed count; gacgn.core.pointcloud.farthest_point_indices does the sampling)."""
    n = len(xyz)
    if n <= count:
        return np.concatenate([np.arange(n), np.random.default_rng(seed).integers(0, n, count - n)]).astype(np.int64)
    return fps_subset(xyz, count, seed)


def ball_query(
    xyz: np.ndarray, centres: np.ndarray, radius: float, k: int, fill: np.ndarray | None = None, tree: NeighbourIndex | None = None
) -> np.ndarray:
    """(M, k) indices into xyz (N, 3) of up to k neighbours within radius of each centre (M, 3).

    Missing neighbours repeat `fill` (M,) when given, else the centre's nearest point (PointNet++).
    tree: a KD-tree over xyz to reuse (gacgn.core.neighbours.kdtree), else one is built.
    """
    tree = kdtree(xyz) if tree is None else tree
    dist, idx = tree.query(centres, k=k, distance_upper_bound=radius)
    idx = np.asarray(idx).reshape(len(centres), k)
    missing = ~np.isfinite(np.asarray(dist).reshape(len(centres), k))
    if fill is None:
        fill = idx[:, 0].copy()
        empty = np.flatnonzero(missing[:, 0])  # no neighbour within radius at all: the nearest point
        if len(empty):
            fill[empty] = tree.query(centres[empty], k=1)[1]
    return np.where(missing, np.asarray(fill)[:, None], idx).astype(np.int64)


def gather(values: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """values (B, N, C), index (B, M, K) -> (B, M, K, C)."""
    batch = torch.arange(values.shape[0], device=values.device)[:, None, None]
    return values[batch, index]


class SharedMLP(nn.Module):
    """Linear + BatchNorm + ReLU layers applied to the last dimension of (..., C) tensors.

    Channels-last matrix products: on a CPU these run about twice as fast as the usual 1x1
    convolutions over (B, C, M, K).
    """

    def __init__(self, channels: list[int]) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        for a, b in zip(channels[:-1], channels[1:], strict=True):
            layers += [nn.Linear(a, b, bias=False), nn.BatchNorm1d(b), nn.ReLU(inplace=True)]
        self.layers = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        shape = x.shape
        return self.layers(x.reshape(-1, shape[-1])).reshape(*shape[:-1], -1)

    def forward_gathered(self, geometry: torch.Tensor, features: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
        """The MLP of cat([geometry, gather(features, index)], -1) for geometry (B, M, K, G), features
        (B, N, C) and index (B, M, K) -> (B, M, K, C'), with the first Linear's feature part applied once
        per point before the gather rather than once per grouped copy: the same values (a linear map
        commutes with the gather) in N instead of M * K rows, where groups repeat each point many times."""
        first = self.layers[0]
        G = geometry.shape[-1]
        x = gather(F.linear(features, first.weight[:, G:]), index) + F.linear(geometry, first.weight[:, :G], first.bias)
        shape = x.shape
        return self.layers[1:](x.reshape(-1, shape[-1])).reshape(*shape[:-1], -1)

    def fuse_batchnorm(self) -> None:
        """For inference (eval mode) only: fold each BatchNorm into the Linear before it
        (torch.nn.utils.fusion.fuse_linear_bn_eval), the same outputs up to rounding, one pass less per layer."""
        if self.training:
            raise RuntimeError("fuse_batchnorm folds the running statistics: call it in eval mode")
        layers = list(self.layers)
        fused: list[nn.Module] = []
        i = 0
        while i < len(layers):
            if isinstance(layers[i], nn.Linear) and i + 1 < len(layers) and isinstance(layers[i + 1], nn.BatchNorm1d):
                fused.append(fuse_linear_bn_eval(layers[i], layers[i + 1]))
                i += 2
            else:
                fused.append(layers[i])
                i += 1
        self.layers = nn.Sequential(*fused)


class SetAbstraction(nn.Module):
    """Group k neighbours within `radius` of each centroid, run a shared MLP on (relative xyz, features), max-pool."""

    def __init__(self, radius: float, k: int, in_channels: int, channels: list[int]) -> None:
        super().__init__()
        self.radius, self.k = radius, k
        self.mlp = SharedMLP([in_channels + 3, *channels])

    def forward(
        self, xyz: torch.Tensor, features: torch.Tensor | None, centre_index: torch.Tensor, group_index: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """xyz (B, N, 3), features (B, N, C) or None, centre_index (B, M), group_index (B, M, K) -> (B, M, 3), (B, M, C')."""
        batch = torch.arange(xyz.shape[0], device=xyz.device)[:, None]
        centres = xyz[batch, centre_index]
        grouped = (gather(xyz, group_index) - centres[:, :, None, :]) / self.radius
        if features is None:
            return centres, self.mlp(grouped).amax(dim=2)
        return centres, self.mlp.forward_gathered(grouped, features, group_index).amax(dim=2)


class GlobalAbstraction(nn.Module):
    """The last set abstraction: one group of every point."""

    def __init__(self, in_channels: int, channels: list[int]) -> None:
        super().__init__()
        self.mlp = SharedMLP([in_channels + 3, *channels])

    def forward(self, xyz: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
        """(B, M, 3), (B, M, C) -> (B, 1, C')."""
        centred = xyz - xyz.mean(dim=1, keepdim=True)
        return self.mlp(torch.cat([centred, features], dim=2)).amax(dim=1, keepdim=True)


class FeaturePropagation(nn.Module):
    """Inverse-distance interpolation of coarse features onto finer points, concatenated with the fine ones."""

    def __init__(self, in_channels: int, channels: list[int]) -> None:
        super().__init__()
        self.mlp = SharedMLP([in_channels, *channels])

    def forward(
        self, fine_xyz: torch.Tensor, coarse_xyz: torch.Tensor, fine: torch.Tensor | None, coarse: torch.Tensor
    ) -> torch.Tensor:
        """fine_xyz (B, N, 3), coarse_xyz (B, M, 3), fine (B, N, C1) or None, coarse (B, M, C2) -> (B, N, C')."""
        if coarse.shape[1] == 1:
            up = coarse.expand(-1, fine_xyz.shape[1], -1)
        else:
            dist = torch.cdist(fine_xyz, coarse_xyz)  # (B, N, M)
            d3, i3 = dist.topk(3, dim=2, largest=False)
            weight = 1.0 / (d3 + 1e-8)
            weight = weight / weight.sum(dim=2, keepdim=True)
            up = (gather(coarse, i3) * weight[..., None]).sum(dim=2)
        x = up if fine is None else torch.cat([up, fine], dim=2)
        return self.mlp(x)
