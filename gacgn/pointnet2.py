"""PointNet++ building blocks for the CPU: farthest-point sampling with fpsample, ball queries with a
KD-tree, set abstraction and feature propagation in plain PyTorch (no CUDA-only ops).

Sampling and grouping produce integer indices only, so they run outside autograd on numpy/scipy:
fpsample's bucket FPS takes ~9 ms for 20,000 -> 2,048 points and scipy's cKDTree ~45 ms for the
first ball query here, far faster than the usual pure-torch versions (distance matrix + sort).
Shapes: xyz (B, N, 3) metres; features (B, C, N).
"""

from __future__ import annotations

import fpsample
import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import nn


def farthest_point_indices(xyz: np.ndarray, count: int, seed: int = 0) -> np.ndarray:
    """(count,) int64 indices of a farthest-point subset of (N, 3) xyz (with repeats when N < count)."""
    n = len(xyz)
    if n <= count:
        return np.concatenate([np.arange(n), np.random.default_rng(seed).integers(0, n, count - n)]).astype(np.int64)
    start = int(np.random.default_rng(seed).integers(n))
    h = 7 if n > 8000 else 5
    return fpsample.bucket_fps_kdline_sampling(np.ascontiguousarray(xyz, dtype=np.float32), count, h=h, start_idx=start).astype(np.int64)


def ball_query(xyz: np.ndarray, centres: np.ndarray, radius: float, k: int, fill: np.ndarray | None = None) -> np.ndarray:
    """(M, k) indices into xyz (N, 3) of up to k neighbours within radius of each centre (M, 3).

    Missing neighbours repeat `fill` (M,) when given, else the centre's nearest point (PointNet++).
    """
    tree = cKDTree(xyz)
    dist, idx = tree.query(centres, k=k, distance_upper_bound=radius, workers=-1)
    idx = np.asarray(idx).reshape(len(centres), k)
    missing = ~np.isfinite(np.asarray(dist).reshape(len(centres), k))
    if fill is None:
        fill = np.where(missing[:, 0], tree.query(centres, k=1)[1], idx[:, 0])
    return np.where(missing, np.asarray(fill)[:, None], idx).astype(np.int64)


def gather(values: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """values (B, C, N), index (B, M, K) -> (B, C, M, K)."""
    B, C, _ = values.shape
    _, M, K = index.shape
    flat = index.reshape(B, 1, M * K).expand(B, C, M * K)
    return values.gather(2, flat).reshape(B, C, M, K)


def mlp(channels: list[int], dim: int = 2) -> nn.Sequential:
    """1x1 convolutions with BatchNorm and ReLU, over (B, C, M, K) (dim=2) or (B, C, N) (dim=1)."""
    conv, norm = (nn.Conv2d, nn.BatchNorm2d) if dim == 2 else (nn.Conv1d, nn.BatchNorm1d)
    layers: list[nn.Module] = []
    for a, b in zip(channels[:-1], channels[1:], strict=True):
        layers += [conv(a, b, 1, bias=False), norm(b), nn.ReLU(inplace=True)]
    return nn.Sequential(*layers)


class SetAbstraction(nn.Module):
    """Group k neighbours within `radius` of each centroid, run a shared MLP on (relative xyz, features), max-pool."""

    def __init__(self, radius: float, k: int, in_channels: int, channels: list[int]) -> None:
        super().__init__()
        self.radius, self.k = radius, k
        self.mlp = mlp([in_channels + 3, *channels])

    def forward(
        self, xyz: torch.Tensor, features: torch.Tensor | None, centre_index: torch.Tensor, group_index: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """xyz (B, N, 3), features (B, C, N) or None, centre_index (B, M), group_index (B, M, K) -> (B, M, 3), (B, C', M)."""
        centres = xyz.gather(1, centre_index[..., None].expand(-1, -1, 3))
        grouped = gather(xyz.transpose(1, 2), group_index) - centres.transpose(1, 2)[..., None]
        grouped = grouped / self.radius
        if features is not None:
            grouped = torch.cat([grouped, gather(features, group_index)], dim=1)
        return centres, self.mlp(grouped).max(dim=3).values


class GlobalAbstraction(nn.Module):
    """The last set abstraction: one group of every point."""

    def __init__(self, in_channels: int, channels: list[int]) -> None:
        super().__init__()
        self.mlp = mlp([in_channels + 3, *channels], dim=1)

    def forward(self, xyz: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
        """(B, M, 3), (B, C, M) -> (B, C', 1)."""
        centred = xyz - xyz.mean(dim=1, keepdim=True)
        return self.mlp(torch.cat([centred.transpose(1, 2), features], dim=1)).max(dim=2, keepdim=True).values


class FeaturePropagation(nn.Module):
    """Inverse-distance interpolation of coarse features onto finer points, concatenated with the fine ones."""

    def __init__(self, in_channels: int, channels: list[int]) -> None:
        super().__init__()
        self.mlp = mlp([in_channels, *channels], dim=1)

    def forward(
        self, fine_xyz: torch.Tensor, coarse_xyz: torch.Tensor, fine: torch.Tensor | None, coarse: torch.Tensor
    ) -> torch.Tensor:
        """fine_xyz (B, N, 3), coarse_xyz (B, M, 3), fine (B, C1, N) or None, coarse (B, C2, M) -> (B, C', N)."""
        if coarse.shape[2] == 1:
            up = coarse.expand(-1, -1, fine_xyz.shape[1])
        else:
            dist = torch.cdist(fine_xyz, coarse_xyz)  # (B, N, M)
            d3, i3 = dist.topk(3, dim=2, largest=False)
            weight = 1.0 / (d3 + 1e-8)
            weight = weight / weight.sum(dim=2, keepdim=True)
            up = (gather(coarse, i3) * weight[:, None]).sum(dim=3)
        x = up if fine is None else torch.cat([up, fine], dim=1)
        return self.mlp(x)
