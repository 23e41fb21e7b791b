"""Gripper-agnostic antipodal grasp labels on an object mesh.

Definitions (object frame, metres; the grasp frame is the planner's, see gacgn.planning.planner):
  - A label is a contact pair (p1, p2) on the surface. The baseline b = (p2 - p1) / |p2 - p1| is
    the closing axis from the contact p1 towards the opposite contact p2; the width w = |p2 - p1|
    is the minimum opening the grasp needs.
  - Antipodal: b lies within the friction cone (half angle atan(mu)) of the inward normal at p1,
    and within the cone of the outward normal at p2. p2 is found by casting a ray from p1 along b
    (Embree through trimesh): one of the points where it leaves the material (a mug gives both
    wall pinches and whole-diameter pairs).
  - Approaches: K bins around b, a_k = cos(2 pi k / K) u + sin(2 pi k / K) v with (u, v) =
    gacgn.core.transforms.orthonormal_basis(b). The gripper comes from -a_k and moves along +a_k.
  - Finger depth d_k: in the local frame (x = b, y = a_k x b, z = a_k, origin p1), how far the
    object rises above the contact level (z < 0) between the fingers, x in (0, w), |y| <=
    finger_width / 2: the fingers must reach that far past the outer surface. Probed with rays cast
    along +a_k from outside the object.
  - Unreachable (NaN): a finger of minimal thickness just outside either contact (x = -gap - t/2
    or x = w + gap + t/2, y = 0) meets the object on its way in along +a_k, from approach_length
    above the outer level (z = -(d_k + approach_length)) down to the contact level.
  - The grasp built from a label: T_tcp = [b, a x b, a] at p1 + (w / 2) b.
  - Finger pads: a contact is kept only where a pad of radius pad_radius (gripper-agnostic: a 1 cm
    disc by default), pressed along the closing axis, rests on surface that is flat to pad_flatness
    over at least min_pad_support of its area; the inner ring at edge_margin must be fully supported, so no contact sits on or near an edge or a
    corner. quality in [0, 1] = support(p1) x support(p2) x alignment(p1) x alignment(p2), with
    support the supported share of the pad and alignment 1 - (angle / cone half-angle)^2 of the
    closing axis to the contact's normal.

The reversed pair (p2 -> p1) is the same grasp seen from the other contact: baseline -b, same w;
bin k of b is bin (K/2 - k) mod K of -b, because orthonormal_basis(-b) = (-u, v).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import trimesh

from gacgn.core.transforms import approach_directions, orthonormal_basis


@dataclass(frozen=True)
class LabelConfig:
    """Label generation settings. Lengths in metres."""

    num_pairs: int = 20_000
    """Valid contact pairs per object (the paper used 100,000)."""
    friction_coefficient: float = 0.35
    """mu of the friction cone (a rubber-padded finger on plastic or cardboard)."""
    num_approach_bins: int = 12
    """K approach bins around the baseline (even)."""
    min_width: float = 0.002
    """Pairs closer than this are dropped."""
    max_width: float = 0.25
    """Pairs wider than this are dropped."""
    finger_width: float = 0.01
    """Width (along y) of the region between the fingers probed for the finger depth."""
    finger_thickness: float = 0.004
    """Thickness of the minimal finger probed for reachability."""
    finger_gap: float = 0.002
    """Gap between a contact and the minimal finger probed for reachability."""
    approach_length: float = 0.05
    """The fingers come in from this far above the object's outer level (a pre-grasp distance)."""
    max_attempts: int = 12
    """Sampling rounds of 2 x num_pairs candidates before giving up."""
    pad_radius: float = 0.005
    """Radius of the finger pad probed at each contact (0: no pad check, every antipodal pair kept, quality 1)."""
    pad_flatness: float = 0.0015
    """How far (m) the surface under a pad point may lie from the contact's plane and still support the pad."""
    edge_margin: float = 0.003
    """Radius of the pad's inner ring, which must be fully supported: no edge this close to a contact."""
    min_pad_support: float = 0.75
    """Least supported share of the pad's points at each contact."""

    def as_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class GraspLabels:
    """Contact pairs of one object, object frame.

    p1, p2: (P, 3) float32 contacts, m. depths: (P, K) float32 finger depth per approach bin of
    b = (p2 - p1) / |p2 - p1|, m, NaN where unreachable. quality: (P,) float32 in [0, 1], how well the
    finger pads are supported and aligned (ones for labels made without the pad check). physics: (P,) float32
    in [0, 1], the pair's estimated hold probability from the shake test (gacgn.data.physics), or None where
    the labels were not checked in physics.
    """

    p1: np.ndarray
    p2: np.ndarray
    depths: np.ndarray
    quality: np.ndarray | None = None
    physics: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.quality is None:
            object.__setattr__(self, "quality", np.ones(len(self.p1), np.float32))

    def __len__(self) -> int:
        return len(self.p1)

    @property
    def num_bins(self) -> int:
        return self.depths.shape[1]

    def directed(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Both directions of every pair: contacts (2P, 3), baselines (2P, 3), widths (2P,), depths (2P, K);
        directed_quality() gives their (2P,) qualities in the same order."""
        diff = (self.p2 - self.p1).astype(np.float64)
        w = np.linalg.norm(diff, axis=1)
        b = diff / w[:, None]
        K = self.num_bins
        reverse = (K // 2 - np.arange(K)) % K
        contacts = np.concatenate([self.p1, self.p2]).astype(np.float64)
        baselines = np.concatenate([b, -b])
        widths = np.concatenate([w, w])
        depths = np.concatenate([self.depths, self.depths[:, reverse]])
        return contacts, baselines, widths, depths

    def score(self) -> np.ndarray:
        """(P,) the quality the grasp network learns: the hold probability where the labels were checked in physics,
        else the pad quality."""
        return self.quality if self.physics is None else self.physics

    def directed_quality(self) -> np.ndarray:
        """(2P,) score() of each directed pair of directed()."""
        return np.concatenate([self.score(), self.score()]).astype(np.float32)

    def save(self, path) -> None:
        """Write compressed (float32 contacts, float16 depths, qualities and hold probabilities)."""
        extra = {} if self.physics is None else {"physics": self.physics.astype(np.float16)}
        np.savez_compressed(path, p1=self.p1.astype(np.float32), p2=self.p2.astype(np.float32), depths=self.depths.astype(np.float16),
                            quality=self.quality.astype(np.float16), **extra)

    @staticmethod
    def load(path) -> GraspLabels:
        """Read a save(); files written before qualities existed load with quality 1, before the physics check
        with physics None."""
        with np.load(path) as z:
            quality = z["quality"].astype(np.float32) if "quality" in z.files else None
            physics = z["physics"].astype(np.float32) if "physics" in z.files else None
            return GraspLabels(z["p1"], z["p2"], z["depths"].astype(np.float32), quality, physics)


def first_hit_distance(mesh: trimesh.Trimesh, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """Distance along each ray (M,) to the first surface hit, inf where none (directions unit)."""
    dist = np.full(len(origins), np.inf)
    if len(origins) == 0:
        return dist
    _, index_ray, locations = mesh.ray.intersects_id(origins, directions, multiple_hits=False, return_locations=True)
    dist[index_ray] = np.einsum("ij,ij->i", locations - origins[index_ray], directions[index_ray])
    return dist


def rebin_approaches(values: np.ndarray, approaches: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Move per-bin values (n, K) whose bins point along approaches (n, K, 3) to the nearest bins of
    target (n, K, 3) (both evenly spaced around the same baselines). Unfilled bins are NaN."""
    n, K = values.shape
    nearest = np.einsum("nkj,nmj->nkm", approaches, target).argmax(axis=2)
    out = np.full((n, K), np.nan, dtype=np.float32)
    out[np.repeat(np.arange(n), K), nearest.ravel()] = values.ravel()
    return out


def cast_along_approaches(mesh: trimesh.Trimesh, origins: np.ndarray, approaches: np.ndarray) -> np.ndarray:
    """First-hit distances (n, K, R) of rays from origins (n, K, R, 3) along approaches (n, K, 3)."""
    n, K, R, _ = origins.shape
    directions = np.ascontiguousarray(np.broadcast_to(approaches[:, :, None, :], origins.shape).reshape(-1, 3))
    return first_hit_distance(mesh, origins.reshape(-1, 3), directions).reshape(n, K, R)


PAD_RINGS = ((0.0, 1), (0.6, 6), (1.0, 8))
"""The pad's probe points: (radius as a fraction of pad_radius, count) per ring; the edge_margin ring is added."""


def pad_support(mesh: trimesh.Trimesh, contacts: np.ndarray, inward: np.ndarray, config: LabelConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """How a pad pressed along `inward` (M, 3, unit) onto each contact (M, 3) rests on the mesh.

    Probe points on a disc of radius pad_radius in the plane normal to `inward` (PAD_RINGS, plus a ring
    at edge_margin) each cast a ray along `inward` from 5 mm outside the contact's plane; a point
    supports the pad where the surface it meets (from its front) lies within pad_flatness of that plane.
    Returns the supported share (M,), whether the edge_margin ring is fully
    supported (M,) bool, and the alignment (M,) in [0, 1] of `inward` with the surface normal at the contact,
    1 - (angle / the friction cone's half-angle)^2."""
    cos_cone = 1.0 / np.sqrt(1.0 + config.friction_coefficient**2)
    u, v = orthonormal_basis(inward)
    rings = [*PAD_RINGS, (config.edge_margin / config.pad_radius, 12)]
    offsets, is_inner = [], []
    for k, (fraction, count) in enumerate(rings):
        theta = 2.0 * np.pi * (np.arange(count) + 0.5 * k) / count
        for t in theta:
            offsets.append((fraction * config.pad_radius * np.cos(t), fraction * config.pad_radius * np.sin(t)))
            is_inner.append(k == len(rings) - 1)
    offsets, is_inner = np.asarray(offsets), np.asarray(is_inner)
    S, M, lift = len(offsets), len(contacts), 0.005
    points = (contacts[:, None, :] + offsets[None, :, :1] * u[:, None, :] + offsets[None, :, 1:] * v[:, None, :]
              - lift * inward[:, None, :]).reshape(-1, 3)
    directions = np.ascontiguousarray(np.repeat(inward, S, axis=0))
    height = np.full(M * S, np.inf)
    facing = np.zeros(M * S)
    if len(points):
        index_tri, index_ray, locations = mesh.ray.intersects_id(points, directions, multiple_hits=False, return_locations=True)
        height[index_ray] = np.einsum("ij,ij->i", locations - points[index_ray], directions[index_ray]) - lift
        facing[index_ray] = -np.einsum("ij,ij->i", mesh.face_normals[index_tri], directions[index_ray])
    supported = ((np.abs(height) <= config.pad_flatness) & (facing > 0.0)).reshape(M, S)
    angle = np.arccos(np.clip(facing.reshape(M, S)[:, 0], -1.0, 1.0))
    alignment = np.clip(1.0 - (angle / np.arccos(cos_cone)) ** 2, 0.0, 1.0)
    return supported[:, ~is_inner].mean(axis=1), supported[:, is_inner].all(axis=1), alignment


def pair_quality(mesh: trimesh.Trimesh, p1: np.ndarray, p2: np.ndarray, config: LabelConfig) -> tuple[np.ndarray, np.ndarray]:
    """For pairs (P, 3) each: which pass the pad check at both contacts (P,) bool, and their quality (P,) in [0, 1]."""
    if config.pad_radius <= 0.0:
        return np.ones(len(p1), bool), np.ones(len(p1))
    b = p2 - p1
    b /= np.maximum(np.linalg.norm(b, axis=1, keepdims=True), 1e-12)
    share1, inner1, align1 = pad_support(mesh, p1, b, config)
    share2, inner2, align2 = pad_support(mesh, p2, -b, config)
    keep = inner1 & inner2 & (share1 >= config.min_pad_support) & (share2 >= config.min_pad_support)
    return keep, share1 * share2 * align1 * align2


def sample_pairs(mesh: trimesh.Trimesh, config: LabelConfig, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Antipodal pairs (p1, p2), each (P, 3), P <= config.num_pairs; with a pad radius, only pairs whose pads both
    rest on flat, facing surface away from edges (pair_quality)."""
    cos_cone = 1.0 / np.sqrt(1.0 + config.friction_coefficient**2)
    found1, found2, total = [], [], 0
    for _ in range(config.max_attempts):
        n = 2 * config.num_pairs
        p1, faces = trimesh.sample.sample_surface(mesh, n, seed=int(rng.integers(2**31)))
        inward = -mesh.face_normals[faces]
        # Uniform directions inside the friction cone around the inward normal.
        cos_a = rng.uniform(cos_cone, 1.0, n)
        sin_a = np.sqrt(1.0 - cos_a**2)
        phi = rng.uniform(0.0, 2.0 * np.pi, n)
        u, v = orthonormal_basis(inward)
        b = cos_a[:, None] * inward + sin_a[:, None] * (np.cos(phi)[:, None] * u + np.sin(phi)[:, None] * v)
        start = p1 + 1e-5 * b
        # Every exit of the ray from the material is a candidate p2: the wall of a mug and its
        # whole diameter are both antipodal pairs. One valid exit is kept per ray, at random.
        index_tri, index_ray, locations = mesh.ray.intersects_id(start, b, multiple_hits=True, return_locations=True)
        p1h, bh = p1[index_ray], b[index_ray]
        w = np.linalg.norm(locations - p1h, axis=1)
        outward2 = mesh.face_normals[index_tri]
        ok = (np.einsum("ij,ij->i", bh, outward2) >= cos_cone) & (w >= config.min_width) & (w <= config.max_width)
        key = rng.random(len(index_ray))
        key[~ok] = -1.0
        order = np.lexsort((key, index_ray))
        last_of_ray = np.r_[index_ray[order][1:] != index_ray[order][:-1], True]
        pick = order[last_of_ray]
        pick = pick[ok[pick]]
        p1h, locations = p1h[pick], locations[pick]
        ok, _ = pair_quality(mesh, p1h, locations, config)
        found1.append(p1h[ok])
        found2.append(locations[ok])
        total += int(ok.sum())
        if total >= config.num_pairs:
            break
    p1 = np.concatenate(found1)[: config.num_pairs]
    p2 = np.concatenate(found2)[: config.num_pairs]
    return p1, p2


def finger_depths(mesh: trimesh.Trimesh, p1: np.ndarray, p2: np.ndarray, config: LabelConfig, chunk: int = 4000) -> np.ndarray:
    """(P, K) finger depth per approach bin of each pair, NaN where a minimal finger cannot get in."""
    K = config.num_approach_bins
    diff = p2 - p1
    w = np.linalg.norm(diff, axis=1)
    b = diff / w[:, None]
    far = float(np.linalg.norm(mesh.extents)) + 0.01  # ray origins this far back along -a are outside
    hw = 0.5 * config.finger_width
    slab = [(fx, fy) for fx in (0.1, 0.5, 0.9) for fy in (-hw, 0.0, hw)]
    finger_x = config.finger_gap + 0.5 * config.finger_thickness
    out = np.empty((len(p1), K), dtype=np.float32)
    for s in range(0, len(p1), chunk):
        sl = slice(s, s + chunk)
        a = approach_directions(b[sl], K)  # (n, K, 3)
        bb = np.broadcast_to(b[sl, None, :], a.shape)
        y = np.cross(a, bb)
        ww = w[sl, None, None]
        # 1. How far the object rises above the contact level between the fingers.
        base = p1[sl, None, :] - far * a
        dist = cast_along_approaches(mesh, np.stack([base + (fx * ww) * bb + fy * y for fx, fy in slab], axis=2), a)
        depth = np.where(dist < far, far - dist, 0.0).max(axis=2)
        # 2. Each minimal finger travels from approach_length above that level down to the contact level.
        travel = depth + config.approach_length
        start = p1[sl, None, :] - travel[..., None] * a
        dist = cast_along_approaches(mesh, np.stack([start - finger_x * bb, start + (ww + finger_x) * bb], axis=2), a)
        blocked = (dist < travel[..., None]).any(axis=2)
        out[sl] = np.where(blocked, np.nan, depth)
    return out


def generate_labels(mesh: trimesh.Trimesh, config: LabelConfig = LabelConfig(), seed: int = 0) -> GraspLabels:
    """Antipodal, pad-checked labels of a watertight mesh (object frame, m), each with its quality."""
    rng = np.random.default_rng(seed)
    p1, p2 = sample_pairs(mesh, config, rng)
    _, quality = pair_quality(mesh, p1, p2, config)
    return GraspLabels(p1.astype(np.float32), p2.astype(np.float32), finger_depths(mesh, p1, p2, config), quality.astype(np.float32))
