"""The `geometric` backend: antipodal grasps sampled on the observed cloud (GPD-style, no learning).

For each reference contact c on the target (farthest-point sampled), with outward
normal n from a local PCA oriented towards the camera:
  - the baseline (closing axis) is b = -n, into the object;
  - `num_approaches` approach directions a are spread around b (orthogonal to it);
  - in the local frame (x = b, y = a x b, z = a, origin c) the closing region is
    the target points with |y| <= finger_width / 2, x >= -x_tolerance and
    z <= contact_band: what the closing fingers sweep above the contact level;
  - width w = max x over the region (the opposite contact c + w b, observed or not);
  - finger depth d = max(0, -min z over the region): how far the fingertips must
    pass the outermost point of the region to reach the contact level;
  - the width is verified when the opposite contact was observed or the camera saw
    free space where the far finger lands, c + (w + free_space_offset) b. Otherwise w,
    measured on the visible side alone, is only a lower bound (the back of a can seen
    from the front) and the pipeline approaches such grasps with the fingers fully open;
  - friction-cone test: when the opposite contact is observed (target points within
    `line_radius` of the closing line at x ~ w), one of their outward normals must
    lie within atan(mu) of +b; otherwise the grasp passes with a lower score.
Score = mean of the width's reliability (1 when verified, else 0.5)
and how much the approach comes from the camera's side, clip(-a . v, 0, 1) with v
the unit vector to the camera (the gripper then travels through observed space).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gacgn.core.grippers import GripperSpec
from gacgn.core.pointcloud import FreeSpaceIndex, estimate_normals, farthest_point_indices, from_camera_side
from gacgn.core.transforms import orthonormal_basis
from gacgn.planning.planner import GraspCandidates, Scene


@dataclass(frozen=True)
class GeometricGraspGenerator:
    """Antipodal sampling on the observed target points. Lengths in metres, angles in radians."""

    num_samples: int = 256
    """Reference contacts per request."""
    num_approaches: int = 8
    """Approach directions around each baseline, evenly spaced over 2 pi."""
    friction_coefficient: float = 0.5
    """mu of the friction cone (half angle atan(mu))."""
    normal_neighbours: int = 16
    """Neighbours in the normal PCA."""
    x_tolerance: float = 0.002
    """Closing-region points may lie this far behind the contact along -b."""
    contact_band: float = 0.005
    """Points up to this far past the contact level along a still count as between the fingers."""
    line_radius: float = 0.006
    """An opposite contact is observed when target points lie this close to the closing line."""
    free_space_offset: float = 0.005
    """The width is verified when the camera saw free space this far (m) past the opposite contact,
    where the far finger lands (PlanOptions.width_margin)."""
    max_target_points: int = 4000
    """Larger targets are farthest-point subsampled to this many points for the region tests."""
    chunk: int = 512
    """Candidates evaluated per vectorised chunk (memory ~ chunk x target points)."""
    name: str = "geometric"
    description: str = "antipodal sampling on the observed cloud with measured width and finger depth (GPD-style baseline)"

    def generate(self, scene: Scene, gripper: GripperSpec, rng: np.random.Generator) -> GraspCandidates:
        target_idx = np.flatnonzero(scene.target_mask)
        if len(target_idx) < 3:
            return GraspCandidates.empty()
        seed = int(rng.integers(2**31))
        if len(target_idx) > self.max_target_points:
            target_idx = target_idx[farthest_point_indices(scene.points_world[target_idx], self.max_target_points, seed)]
        target = scene.points_world[target_idx].astype(np.float64)
        normals = estimate_normals(target, scene.camera_position_world, self.normal_neighbours)

        ref = farthest_point_indices(target, self.num_samples, seed)
        c = target[ref]
        b = -normals[ref]
        u, w = orthonormal_basis(b)
        theta = 2.0 * np.pi * np.arange(self.num_approaches) / self.num_approaches
        a = np.cos(theta)[None, :, None] * u[:, None] + np.sin(theta)[None, :, None] * w[:, None]
        K = len(ref) * self.num_approaches
        c_k = np.repeat(c, self.num_approaches, axis=0)
        b_k = np.repeat(b, self.num_approaches, axis=0)
        a_k = a.reshape(K, 3)
        ref_k = np.repeat(ref, self.num_approaches)
        y_k = np.cross(a_k, b_k)

        widths = np.zeros(K)
        depths = np.zeros(K)
        observed = np.zeros(K, dtype=bool)
        valid = np.zeros(K, dtype=bool)
        cos_cone = 1.0 / np.sqrt(1.0 + self.friction_coefficient**2)
        half_w = 0.5 * gripper.finger_width
        for s in range(0, K, self.chunk):
            sl = slice(s, min(s + self.chunk, K))
            rel = target[None, :, :] - c_k[sl, None, :]  # (k, T, 3)
            x = np.einsum("ktj,kj->kt", rel, b_k[sl])
            y = np.einsum("ktj,kj->kt", rel, y_k[sl])
            z = np.einsum("ktj,kj->kt", rel, a_k[sl])
            region = (np.abs(y) <= half_w) & (x >= -self.x_tolerance) & (z <= self.contact_band)
            wx = np.where(region, x, -np.inf).max(axis=1)
            wz = np.where(region, z, np.inf).min(axis=1)
            widths[sl] = np.maximum(wx, 0.0)
            depths[sl] = np.maximum(-wz, 0.0)
            # Opposite contact: observed points on the closing line near x = w.
            on_line = (np.abs(y) <= self.line_radius) & (np.abs(z) <= self.line_radius)
            on_line &= x >= widths[sl, None] - self.line_radius
            on_line &= x > self.line_radius
            observed[sl] = on_line.any(axis=1)
            n_dot_b = np.einsum("tj,kj->kt", normals, b_k[sl])
            friction_ok = (on_line & (n_dot_b >= cos_cone)).any(axis=1)
            valid[sl] = (~observed[sl] | friction_ok) & (widths[sl] > 2.0 * self.x_tolerance)

        camera_side = from_camera_side(c_k, a_k, scene.camera_position_world)
        # A width measured on the visible side only is a lower bound: keep it when the camera saw
        # free space just past the far end of the closing region.
        free_space = FreeSpaceIndex(scene.points_world, scene.camera_position_world)
        verified = observed | free_space.is_free(c_k + (widths + self.free_space_offset)[:, None] * b_k)
        scores = 0.5 * (np.where(verified, 1.0, 0.5) + camera_side)
        keep = np.flatnonzero(valid)
        return GraspCandidates(
            contact_indices=target_idx[ref_k[keep]],
            contacts=c_k[keep],
            baselines=b_k[keep],
            approaches=a_k[keep],
            widths=widths[keep],
            depths=depths[keep],
            scores=scores[keep],
            width_verified=verified[keep],
        )
