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
    friction_coefficient: float = 0.5
    """mu of the friction cone."""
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

    def as_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class GraspLabels:
    """Contact pairs of one object, object frame.

    p1, p2: (P, 3) float32 contacts, m. depths: (P, K) float32 finger depth per approach bin of
    b = (p2 - p1) / |p2 - p1|, m, NaN where unreachable.
    """

    p1: np.ndarray
    p2: np.ndarray
    depths: np.ndarray

    def __len__(self) -> int:
        return len(self.p1)

    @property
    def num_bins(self) -> int:
        return self.depths.shape[1]

    def directed(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Both directions of every pair: contacts (2P, 3), baselines (2P, 3), widths (2P,), depths (2P, K)."""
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

    def save(self, path) -> None:
        """Write compressed (float32 contacts, float16 depths)."""
        np.savez_compressed(path, p1=self.p1.astype(np.float32), p2=self.p2.astype(np.float32), depths=self.depths.astype(np.float16))

    @staticmethod
    def load(path) -> GraspLabels:
        with np.load(path) as z:
            return GraspLabels(z["p1"], z["p2"], z["depths"].astype(np.float32))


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


def sample_pairs(mesh: trimesh.Trimesh, config: LabelConfig, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Antipodal pairs (p1, p2), each (P, 3), P <= config.num_pairs."""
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
        p1h, locations, ok = p1h[pick], locations[pick], np.ones(len(pick), dtype=bool)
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
    """Antipodal labels of a watertight mesh (object frame, m)."""
    rng = np.random.default_rng(seed)
    p1, p2 = sample_pairs(mesh, config, rng)
    return GraspLabels(p1.astype(np.float32), p2.astype(np.float32), finger_depths(mesh, p1, p2, config))
