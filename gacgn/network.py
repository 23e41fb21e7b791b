"""The GACGN network: PointNet++ on the scene cloud and a tiered multihead with cylinder pooling.

Camera frame, metres. Input: a cloud of `num_points` points (B, N, 3). Predictions at `num_contacts`
farthest-point samples c_i of it (B, M):
  stage one, per point: grasp confidence (a logit) and the baseline b (unit closing axis, from the
    contact towards the opposite contact);
  stage two, per grasp: the points around the axis c_i + t b_i, t in cylinder_positions (up to
    cylinder_length, densest at small t), within cylinder_radius, are grouped in the grasp's own frame (t along b, the two radial offsets),
    passed with their features through a shared MLP and max-pooled; with the point's feature this
    predicts the width w, the approach as multi-label classification over K bins around b, and the
    finger depth d for each bin.
Approach bins: gacgn.labels.approach_directions(b, K, helper=APPROACH_HELPER), i.e. starting at
normalize(b x y_camera).

Index computations (sampling, grouping) run in numpy/scipy (gacgn.pointnet2) and are passed in as
`Grouping`; the forward pass is plain torch and runs on the CPU or a GPU.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from gacgn.labels import approach_directions
from gacgn.pointnet2 import (
    FeaturePropagation,
    GlobalAbstraction,
    SetAbstraction,
    SharedMLP,
    ball_query,
    farthest_point_indices,
    gather,
)

APPROACH_HELPER = np.array([0.0, 1.0, 0.0])
"""Camera y (image down): baselines are rarely parallel to it, so the bin basis is rarely switched."""


@dataclass(frozen=True)
class NetworkConfig:
    """Sizes of the network. Lengths in metres."""

    num_points: int = 20_000
    num_contacts: int = 2048
    centres: tuple[int, int, int] = (2048, 512, 128)
    radii: tuple[float, float, float] = (0.02, 0.04, 0.08)
    neighbours: tuple[int, int, int] = (32, 32, 32)
    sa_channels: tuple[tuple[int, ...], ...] = ((32, 32, 64), (64, 64, 128), (128, 128, 256))
    global_channels: tuple[int, ...] = (256, 512)
    fp_channels: tuple[tuple[int, ...], ...] = ((256, 256), (256, 128), (128, 128))
    num_approach_bins: int = 12
    cylinder_radius: float = 0.012
    cylinder_length: float = 0.25
    cylinder_positions: tuple[float, ...] = (0.0, 0.005, 0.01, 0.015, 0.02, 0.03, 0.04, 0.05, 0.06, 0.07, 0.085, 0.1, 0.125, 0.15, 0.2, 0.25)
    """Where along the baseline (m) the cylinder gathers points: densest where most widths lie."""
    cylinder_neighbours: int = 4
    cylinder_channels: int = 64
    max_width: float = 0.25
    max_depth: float = 0.2

    def as_dict(self) -> dict:
        return asdict(self)

    @staticmethod
    def from_dict(d: dict) -> NetworkConfig:
        fields = {k: tuple(tuple(x) if isinstance(x, list) else x for x in v) if isinstance(v, list) else v for k, v in d.items()}
        return NetworkConfig(**fields)


@dataclass
class Grouping:
    """Indices for one batch: centre (B, M_l) and group (B, M_l, K_l) per set abstraction level."""

    centres: list[torch.Tensor]
    groups: list[torch.Tensor]

    def to(self, device: torch.device) -> Grouping:
        return Grouping([c.to(device) for c in self.centres], [g.to(device) for g in self.groups])


def group_cloud(xyz: np.ndarray, config: NetworkConfig, seed: int = 0, contacts: np.ndarray | None = None) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Sampling and grouping indices of one cloud (N, 3).

    contacts: optional (num_contacts,) indices to use as the first level's centres (e.g. to put
    more predictions on a target object); by default farthest-point samples.
    """
    centres, groups = [], []
    level_xyz, level_index = xyz, np.arange(len(xyz))
    for level, (count, radius, k) in enumerate(zip(config.centres, config.radii, config.neighbours, strict=True)):
        if level == 0 and contacts is not None:
            local = np.asarray(contacts, dtype=np.int64)
        else:
            local = farthest_point_indices(level_xyz, count, seed + level)
        centre_xyz = level_xyz[local]
        groups.append(ball_query(level_xyz, centre_xyz, radius, k))
        centres.append(local)
        level_xyz, level_index = centre_xyz, level_index[local]
    return centres, groups


def collate_groupings(per_sample: list[tuple[list[np.ndarray], list[np.ndarray]]]) -> Grouping:
    levels = len(per_sample[0][0])
    return Grouping(
        [torch.from_numpy(np.stack([s[0][lv] for s in per_sample])) for lv in range(levels)],
        [torch.from_numpy(np.stack([s[1][lv] for s in per_sample])) for lv in range(levels)],
    )


class GACGN(nn.Module):
    """Gripper-Aware GraspNet. See the module docstring for the inputs and outputs."""

    def __init__(self, config: NetworkConfig = NetworkConfig()) -> None:
        super().__init__()
        self.config = config
        ch = [0, *(c[-1] for c in config.sa_channels)]
        self.sa = nn.ModuleList(
            SetAbstraction(r, k, ch[i], list(c))
            for i, (r, k, c) in enumerate(zip(config.radii, config.neighbours, config.sa_channels, strict=True))
        )
        self.global_sa = GlobalAbstraction(ch[-1], list(config.global_channels))
        g = config.global_channels[-1]
        fp = config.fp_channels
        self.fp = nn.ModuleList(
            [
                FeaturePropagation(g + ch[3], list(fp[0])),
                FeaturePropagation(fp[0][-1] + ch[2], list(fp[1])),
                FeaturePropagation(fp[1][-1] + ch[1], list(fp[2])),
            ]
        )
        f = fp[2][-1]
        self.stage_one = nn.Sequential(SharedMLP([f, 128]), nn.Dropout(0.3), nn.Linear(128, 4))
        cc = config.cylinder_channels
        self.cylinder = SharedMLP([f + 3, cc, cc])
        K = config.num_approach_bins
        self.stage_two = nn.Sequential(SharedMLP([f + cc, 128, 128]), nn.Linear(128, 1 + 2 * K))

    def encode(self, xyz: torch.Tensor, grouping: Grouping) -> tuple[torch.Tensor, torch.Tensor]:
        """Contact positions (B, M, 3) and their features (B, M, F)."""
        levels_xyz, levels_feat = [xyz], [None]
        cur_xyz, cur_feat = xyz, None
        for sa, centre, group in zip(self.sa, grouping.centres, grouping.groups, strict=True):
            cur_xyz, cur_feat = sa(cur_xyz, cur_feat, centre, group)
            levels_xyz.append(cur_xyz)
            levels_feat.append(cur_feat)
        x = self.global_sa(cur_xyz, cur_feat)
        x = self.fp[0](levels_xyz[3], levels_xyz[3][:, :1], levels_feat[3], x)
        x = self.fp[1](levels_xyz[2], levels_xyz[3], levels_feat[2], x)
        x = self.fp[2](levels_xyz[1], levels_xyz[2], levels_feat[1], x)
        return levels_xyz[1], x

    def cylinder_index(self, contacts: torch.Tensor, baselines: torch.Tensor) -> torch.Tensor:
        """(B, M, S * k) indices (S = len(cylinder_positions)) of the contacts around each grasp axis (missing ones: the contact itself)."""
        cfg = self.config
        t = np.asarray(cfg.cylinder_positions)
        out = []
        for c, b in zip(contacts.detach().cpu().numpy(), baselines.detach().cpu().numpy(), strict=True):
            axis = c[:, None, :] + t[None, :, None] * b[:, None, :]  # (M, S, 3)
            own = np.repeat(np.arange(len(c)), len(t))
            idx = ball_query(c, axis.reshape(-1, 3), cfg.cylinder_radius, cfg.cylinder_neighbours, fill=own)
            out.append(idx.reshape(len(c), -1))
        return torch.from_numpy(np.stack(out)).to(contacts.device)

    def forward(
        self, xyz: torch.Tensor, grouping: Grouping, teacher: tuple[torch.Tensor, torch.Tensor] | None = None
    ) -> dict[str, torch.Tensor]:
        """xyz (B, N, 3). teacher: (baselines (B, M, 3), mask (B, M)) to pool the cylinders around those
        baselines where mask is set instead of the predicted ones (training, with the labels). Returns contacts (B, M, 3), confidence_logit (B, M),
        baseline (B, M, 3), width (B, M) m, approach_logit (B, M, K), depth (B, M, K) m."""
        cfg = self.config
        contacts, feat = self.encode(xyz, grouping)
        one = self.stage_one(feat)  # (B, M, 4)
        confidence = one[..., 0]
        baseline = F.normalize(one[..., 1:4], dim=2)
        axis = baseline.detach()
        if teacher is not None:
            axis = torch.where(teacher[1][..., None], teacher[0], axis)
        index = self.cylinder_index(contacts, axis)  # (B, M, S*k)
        rel = gather(contacts, index) - contacts[:, :, None, :]  # (B, M, S*k, 3)
        along = (rel * axis[:, :, None, :]).sum(dim=3, keepdim=True)
        radial = (rel - along * axis[:, :, None, :]).norm(dim=3, keepdim=True)
        geometry = torch.cat([along / cfg.cylinder_length, radial / cfg.cylinder_radius, (along < 0).float()], dim=3)
        pooled = self.cylinder(torch.cat([geometry, gather(feat, index)], dim=3)).max(dim=2).values  # (B, M, cc)
        two = self.stage_two(torch.cat([feat, pooled], dim=2))
        K = cfg.num_approach_bins
        return {
            "contacts": contacts,
            "confidence_logit": confidence,
            "baseline": baseline,
            "width": torch.sigmoid(two[..., 0]) * cfg.max_width,
            "approach_logit": two[..., 1 : 1 + K],
            "depth": torch.sigmoid(two[..., 1 + K :]) * cfg.max_depth,
        }


def camera_approaches(baselines: np.ndarray, num_bins: int) -> np.ndarray:
    """(P, K, 3) the network's approach bins around camera-frame baselines (P, 3)."""
    return approach_directions(baselines, num_bins, helper=APPROACH_HELPER)


def parameter_count(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
