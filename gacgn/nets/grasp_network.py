"""The GACGN network: PointNet++ on the scene cloud and a tiered multihead with cylinder pooling.

Camera frame, metres. Input: a cloud of `num_points` points (B, N, 3). Predictions at `num_contacts`
farthest-point samples c_i of it (B, M):
  stage one, per point: grasp confidence (a logit) and the baseline b (unit closing axis, from the
    contact towards the opposite contact);
  stage two, per grasp: the points around the axis c_i + t b_i, t in cylinder_positions (up to
    cylinder_length, densest at small t), within cylinder_radius, are grouped in the grasp's own frame (t along b, the two radial offsets),
    passed with their features through a shared MLP and max-pooled; so are the raw input points
    within surface_radius of the same axis positions (their grasp-frame geometry only), which show
    how far the visible surface extends along b; with the point's feature this predicts the width w
    (a distribution over the width bins `width_edges`, or one value in configs without them), the
    approach as multi-label classification over K bins around b, and the finger depth d for each bin.
Approach bins: gacgn.data.labels.approach_directions(b, K, helper=APPROACH_HELPER), i.e. starting at
normalize(b x y_camera).

Index computations (sampling, grouping) run in numpy/scipy (gacgn.nets.pointnet2) and are passed in as
`Grouping`; the forward pass is plain torch and runs on the CPU or a GPU.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from gacgn.core.neighbours import NeighbourIndex, kdtree
from gacgn.core.transforms import approach_directions
from gacgn.nets.pointnet2 import (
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
    surface_radius: float = 0.04
    """> 0: stage two also pools the raw input points within this distance (m) of the cylinder's axis
    positions (their geometry in the grasp frame), which shows how far the visible surface extends
    along b: the axis itself runs through the object, where a single view has no points, so the
    prediction points near it are mostly the contact itself (93-97 % of the cylinder's slots in the
    first bundled model). 0: off, as in configs saved before this field existed."""
    surface_neighbours: int = 4
    surface_channels: int = 32
    width_edges: tuple[float, ...] = (0.0, 0.01, 0.02, 0.03, 0.04, 0.05, 0.06, 0.07, 0.08, 0.09, 0.1, 0.115, 0.13, 0.15, 0.175, 0.2, 0.25)
    """Edges (m) of the width bins: the width is classified (as Contact-GraspNet does), so a grasp can
    say it needs 5 or 12 cm rather than the 8 cm between them, and a gripper can ask how likely a
    grasp fits its range (width_fraction). Empty: one regressed width, as in configs saved before
    this field existed. The last edge is max_width."""
    max_width: float = 0.25
    max_depth: float = 0.2

    def as_dict(self) -> dict:
        return asdict(self)

    @staticmethod
    def from_dict(d: dict) -> NetworkConfig:
        fields = {k: tuple(tuple(x) if isinstance(x, list) else x for x in v) if isinstance(v, list) else v for k, v in d.items()}
        fields.setdefault("surface_radius", 0.0)  # saved before surface pooling existed
        fields.setdefault("width_edges", ())  # saved before width bins existed
        return NetworkConfig(**fields)


@dataclass
class Grouping:
    """Indices for one batch: centre (B, M_l) and group (B, M_l, K_l) per set abstraction level."""

    centres: list[torch.Tensor]
    groups: list[torch.Tensor]

    def to(self, device: torch.device) -> Grouping:
        return Grouping([c.to(device) for c in self.centres], [g.to(device) for g in self.groups])


def group_cloud(
    xyz: np.ndarray, config: NetworkConfig, seed: int = 0, contacts: np.ndarray | None = None, tree: NeighbourIndex | None = None
) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Sampling and grouping indices of one cloud (N, 3).

    contacts: optional (num_contacts,) indices to use as the first level's centres (e.g. to put
    more predictions on a target object); by default farthest-point samples. tree: a KD-tree over xyz
    (gacgn.core.neighbours.kdtree) for the first level's ball query, e.g. shared with surface_index.
    """
    centres, groups = [], []
    level_xyz, level_index = xyz, np.arange(len(xyz))
    for level, (count, radius, k) in enumerate(zip(config.centres, config.radii, config.neighbours, strict=True)):
        if level == 0 and contacts is not None:
            local = np.asarray(contacts, dtype=np.int64)
        else:
            local = farthest_point_indices(level_xyz, count, seed + level)
        centre_xyz = level_xyz[local]
        groups.append(ball_query(level_xyz, centre_xyz, radius, k, tree=tree if level == 0 else None))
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
        sc = config.surface_channels if config.surface_radius > 0 else 0
        self.surface = SharedMLP([4, 32, sc]) if sc else None
        K = config.num_approach_bins
        self.stage_two = nn.Sequential(SharedMLP([f + cc + sc, 128, 128]), nn.Linear(128, self.num_width_outputs + 2 * K))

    @property
    def num_width_outputs(self) -> int:
        """1 (a regressed width) or the number of width bins."""
        return max(1, len(self.config.width_edges) - 1)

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

    def cylinder_index(
        self, contacts: torch.Tensor, baselines: torch.Tensor, centres: torch.Tensor | None = None, select: torch.Tensor | None = None
    ) -> torch.Tensor:
        """(B, M', S * k) indices (S = len(cylinder_positions)) of the contacts (B, M, 3) around each grasp
        axis: from centres (B, M', 3) (default the contacts themselves, M' = M) along baselines (B, M', 3).
        Missing neighbours: the centre's own contact (select (B, M'), its index; default 0..M-1)."""
        cfg = self.config
        t = np.asarray(cfg.cylinder_positions)
        centres = contacts if centres is None else centres
        out = []
        for i, (c, o, b) in enumerate(zip(contacts.detach().cpu().numpy(), centres.detach().cpu().numpy(), baselines.detach().cpu().numpy(), strict=True)):
            axis = o[:, None, :] + t[None, :, None] * b[:, None, :]  # (M', S, 3)
            own_index = np.arange(len(o)) if select is None else select[i].detach().cpu().numpy()
            idx = ball_query(c, axis.reshape(-1, 3), cfg.cylinder_radius, cfg.cylinder_neighbours, fill=np.repeat(own_index, len(t)))
            out.append(idx.reshape(len(o), -1))
        return torch.from_numpy(np.stack(out)).to(contacts.device)

    def surface_index(
        self, xyz: torch.Tensor, contacts: torch.Tensor, axis: torch.Tensor, trees: list[NeighbourIndex] | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, M, S * k) indices into the input points xyz (B, N, 3) of the k nearest within surface_radius
        of each axis position c + t b, and (B, M, S * k) bool: the slot is empty. trees: B KD-trees over
        the input points to reuse (gacgn.core.neighbours.kdtree), else they are built."""
        cfg = self.config
        t = np.asarray(cfg.cylinder_positions)
        k = cfg.surface_neighbours
        idx_out, miss_out = [], []
        points = xyz.detach().cpu().numpy()
        trees = trees if trees is not None else [kdtree(x) for x in points]
        for tree, c, b in zip(trees, contacts.detach().cpu().numpy(), axis.detach().cpu().numpy(), strict=True):
            centres = (c[:, None, :] + t[None, :, None] * b[:, None, :]).reshape(-1, 3)
            dist, idx = tree.query(centres, k=k, distance_upper_bound=cfg.surface_radius)
            missing = ~np.isfinite(dist)
            idx_out.append(np.where(missing, 0, idx).reshape(len(c), -1))
            miss_out.append(missing.reshape(len(c), -1))
        device = contacts.device
        return torch.from_numpy(np.stack(idx_out)).to(device), torch.from_numpy(np.stack(miss_out)).to(device)

    def surface_features(
        self, xyz: torch.Tensor, contacts: torch.Tensor, axis: torch.Tensor, trees: list[NeighbourIndex] | None = None
    ) -> torch.Tensor:
        """(B, M, surface_channels): max-pooled grasp-frame geometry of the points near each grasp axis
        (trees: as surface_index)."""
        return self.surface_pool(xyz, contacts, axis, *self.surface_index(xyz, contacts, axis, trees))

    def surface_pool(self, xyz: torch.Tensor, contacts: torch.Tensor, axis: torch.Tensor, index: torch.Tensor,
                     missing: torch.Tensor) -> torch.Tensor:
        """surface_features from surface_index's (index, missing) (B, M, S * k): the torch part, no index queries."""
        cfg = self.config
        rel = gather(xyz, index) - contacts[:, :, None, :]  # (B, M, S*k, 3)
        view = torch.zeros_like(axis)
        view[..., 2] = 1.0  # the viewing axis: u, v = a frame about b that keeps its roll with the view
        u = torch.cross(axis, view, dim=2)
        u = torch.where(u.norm(dim=2, keepdim=True) > 1e-3, u, torch.cross(axis, torch.roll(view, 1, dims=2), dim=2))
        u = F.normalize(u, dim=2)
        v = torch.cross(axis, u, dim=2)
        coords = torch.stack(
            [
                (rel * axis[:, :, None, :]).sum(dim=3) / cfg.cylinder_length,
                (rel * u[:, :, None, :]).sum(dim=3) / cfg.surface_radius,
                (rel * v[:, :, None, :]).sum(dim=3) / cfg.surface_radius,
            ],
            dim=3,
        )
        present = (~missing)[..., None].to(coords.dtype)
        geometry = torch.cat([coords * present, 1.0 - present], dim=3)
        return self.surface(geometry).amax(dim=2)

    def forward(
        self, xyz: torch.Tensor, grouping: Grouping, teacher: tuple[torch.Tensor, torch.Tensor] | None = None
    ) -> dict[str, torch.Tensor]:
        """xyz (B, N, 3). teacher: (baselines (B, M, 3), mask (B, M)) to pool the cylinders around those
        baselines where mask is set instead of the predicted ones (training, with the labels). Returns contacts (B, M, 3), confidence_logit (B, M),
        baseline (B, M, 3), width (B, M) m, approach_logit (B, M, K), depth (B, M, K) m."""
        contacts, feat = self.encode(xyz, grouping)
        one = self.stage_one(feat)  # (B, M, 4)
        baseline = F.normalize(one[..., 1:4], dim=2)
        axis = baseline.detach()
        if teacher is not None:
            axis = torch.where(teacher[1][..., None], teacher[0], axis)
        return {"contacts": contacts, "confidence_logit": one[..., 0], "baseline": baseline, **self.grasp_heads(xyz, contacts, feat, axis)}

    def grasp_heads(
        self,
        xyz: torch.Tensor,
        contacts: torch.Tensor,
        feat: torch.Tensor,
        axis: torch.Tensor,
        select: torch.Tensor | None = None,
        trees: list[NeighbourIndex] | None = None,
        stage_two: Callable[..., torch.Tensor] | None = None,
    ) -> dict[str, torch.Tensor]:
        """Stage two: input points xyz (B, N, 3), all contacts (B, M, 3) with their features (B, M, F);
        select (B, M') the contacts to predict for (default all) and axis (B, M', 3) their grasp axes
        -> width (B, M') m (with width bins: the median of their distribution), width_logit (B, M', W)
        (with W width bins only), approach_logit (B, M', K), depth (B, M', K) m. Cylinders gather among all contacts.
        trees: B KD-trees over xyz to reuse for the surface pooling (surface_index). stage_two: what runs
        stage_two_from_indices (default this module; gacgn.nets.runtime.CompiledHeads, a compiled one)."""
        cfg = self.config
        if select is not None:
            own = gather(contacts, select[..., None])[:, :, 0]
            own_feat = gather(feat, select[..., None])[:, :, 0]
        else:
            own, own_feat = contacts, feat
        index = self.cylinder_index(contacts, axis, own, select)  # (B, M', S*k)
        surface = self.surface_index(xyz, own, axis, trees) if self.surface is not None else ()
        two = (stage_two or self.stage_two_from_indices)(xyz, contacts, feat, own, own_feat, axis, index, *surface)
        K, W = cfg.num_approach_bins, self.num_width_outputs
        out = {"approach_logit": two[..., W : W + K], "depth": torch.sigmoid(two[..., W + K :]) * cfg.max_depth}
        if cfg.width_edges:
            out["width_logit"] = two[..., :W]
            prob = torch.softmax(two[..., :W].detach(), dim=-1).cpu().numpy()
            out["width"] = torch.from_numpy(width_quantile(prob, cfg.width_edges, 0.5).astype(np.float32)).to(two.device)
        else:
            out["width"] = torch.sigmoid(two[..., 0]) * cfg.max_width
        return out

    def stage_two_from_indices(self, xyz: torch.Tensor, contacts: torch.Tensor, feat: torch.Tensor, own: torch.Tensor,
                               own_feat: torch.Tensor, axis: torch.Tensor, cylinder: torch.Tensor,
                               surface: torch.Tensor | None = None, surface_missing: torch.Tensor | None = None) -> torch.Tensor:
        """Stage two's torch part, its index queries done: xyz (B, N, 3), contacts (B, M, 3) and feat (B, M, F) of every
        contact; own (B, M', 3), own_feat (B, M', F) and axis (B, M', 3) of the selected ones; cylinder (B, M', S * k)
        from cylinder_index, and (with surface pooling) surface_index's (index, missing) (B, M', S * k') -> the head's
        outputs (B, M', W + 2 K) before grasp_heads splits them."""
        cfg = self.config
        rel = gather(contacts, cylinder) - own[:, :, None, :]  # (B, M', S*k, 3)
        along = (rel * axis[:, :, None, :]).sum(dim=3, keepdim=True)
        radial = (rel - along * axis[:, :, None, :]).norm(dim=3, keepdim=True)
        geometry = torch.cat([along / cfg.cylinder_length, radial / cfg.cylinder_radius, (along < 0).float()], dim=3)
        pooled = self.cylinder.forward_gathered(geometry, feat, cylinder).amax(dim=2)  # (B, M', cc)
        parts = [own_feat, pooled]
        if self.surface is not None:
            parts.append(self.surface_pool(xyz, own, axis, surface, surface_missing))
        return self.stage_two(torch.cat(parts, dim=2))


def width_quantile(prob: np.ndarray, edges: tuple[float, ...], q: float, low: float = 0.0, high: float = np.inf) -> np.ndarray:
    """(...) the q-quantile (m) of width distributions prob (..., W) over bins with edges (W + 1,), uniform
    within each bin, restricted to [low, high] m (the distribution given that the width lies there;
    NaN where it has no mass there)."""
    e = np.asarray(edges, dtype=np.float64)
    lo, hi = np.clip(e[:-1], low, high), np.clip(e[1:], low, high)
    mass = prob * ((hi - lo) / np.diff(e))
    total = mass.sum(axis=-1, keepdims=True)
    cdf = np.cumsum(mass, axis=-1) / np.where(total > 0, total, 1.0)
    k = np.minimum((cdf < q).sum(axis=-1, keepdims=True), prob.shape[-1] - 1)
    share = np.take_along_axis(mass, k, -1) / np.where(total > 0, total, 1.0)
    below = np.take_along_axis(cdf, k, -1) - share
    inside = np.clip((q - below) / np.maximum(share, 1e-12), 0.0, 1.0)
    out = (lo[k] + inside * (hi[k] - lo[k]))[..., 0]
    return np.where(total[..., 0] > 0, out, np.nan)


def width_fraction(prob: np.ndarray, edges: tuple[float, ...], low: float, high: float) -> np.ndarray:
    """(...) the probability (uniform within each bin) that the width lies in [low, high] m, from width
    distributions prob (..., W) over bins with edges (W + 1,)."""
    e = np.asarray(edges, dtype=np.float64)
    overlap = np.clip(np.minimum(e[1:], high) - np.maximum(e[:-1], low), 0.0, None) / np.diff(e)
    return prob @ overlap


FIT_THRESHOLD = 0.3
"""Default probability at which a grasp counts as fitting a gripper's width range (widths_for_range). Chosen with
`python bench/eval_widths.py --data data/default --samples 20 --fit-thresholds 0.15,0.2,0.3,0.4,0.5` on the
held-out test views: the Panda's width filter keeps 94 % precision with 95 % recall at 0.3, against 97 % and 80 % at
0.5 (docs/decisions.md)."""


def widths_for_range(
    width: np.ndarray, prob: np.ndarray | None, edges: tuple[float, ...], low: float, high: float, threshold: float = FIT_THRESHOLD
) -> tuple[np.ndarray, np.ndarray]:
    """A gripper's question to the width head: per grasp, the width (m) to use for a gripper whose
    range is [low, high] m and the probability p_fit (M,) that the needed width lies there.

    width (M,) m: the network's width (its median); prob (M, W): its width distribution (softmax of
    width_logit), or None for a network with one regressed width (then p_fit is 1 inside the range,
    0 outside). Where p_fit >= threshold the width is the distribution's median within the range;
    elsewhere it stays the unrestricted median."""
    w = np.asarray(width, dtype=np.float64).copy()
    if prob is None:
        return w, ((w >= low) & (w <= high)).astype(np.float64)
    fit = width_fraction(prob, edges, low, high)
    fits = fit >= threshold
    if fits.any():
        w[fits] = width_quantile(prob[fits], edges, 0.5, low, high)
    return w, fit


def width_targets(widths: torch.Tensor, edges: tuple[float, ...]) -> torch.Tensor:
    """(P, W) soft labels of widths (P,) m over the width bins: the two bins whose centres bracket the
    width share its mass linearly (its expectation under the bins' centres is the width itself)."""
    e = torch.as_tensor(edges, dtype=widths.dtype, device=widths.device)
    centres = 0.5 * (e[1:] + e[:-1])
    w = widths.clamp(float(centres[0]), float(centres[-1]))
    hi = torch.searchsorted(centres, w.contiguous()).clamp(1, len(centres) - 1)
    lo = hi - 1
    frac = ((w - centres[lo]) / (centres[hi] - centres[lo])).clamp(0.0, 1.0)
    out = torch.zeros(len(w), len(centres), dtype=widths.dtype, device=widths.device)
    out.scatter_(1, lo[:, None], (1.0 - frac)[:, None])
    out.scatter_add_(1, hi[:, None], frac[:, None])
    return out


def camera_approaches(baselines: np.ndarray, num_bins: int) -> np.ndarray:
    """(P, K, 3) the network's approach bins around camera-frame baselines (P, 3)."""
    return approach_directions(baselines, num_bins, helper=APPROACH_HELPER)


def parameter_count(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
