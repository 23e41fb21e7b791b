"""Points inside oriented boxes (gacgn.core.box_points): exact counts against transforming every point."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from gacgn.core.box_points import VoxelBuckets, count_in_boxes

BOXES = np.array([[[-0.1, -0.03, 0.0], [0.1, 0.03, 0.06]], [[-0.05, -0.01, 0.06], [-0.04, 0.01, 0.11]],
                  [[0.04, -0.01, 0.06], [0.05, 0.01, 0.11]]])
"""(3, 2, 3) m: a palm and two fingers, a Panda-sized hand."""


def brute_count(points: np.ndarray, T: np.ndarray, boxes: np.ndarray, shifts: np.ndarray) -> np.ndarray:
    """(K,) points strictly inside each box, every point moved into every pose's frame (no index)."""
    out = []
    for T_k, shift_k in zip(T, shifts, strict=True):
        local = (points - T_k[:3, 3]) @ T_k[:3, :3]
        n = 0
        for (lo, hi), s in zip(boxes, shift_k, strict=True):
            moved = local.copy()
            moved[:, 0] -= s
            n += int(np.all((moved > lo) & (moved < hi), axis=1).sum())
        out.append(n)
    return np.array(out)


def random_poses(rng: np.random.Generator, K: int, spread: float) -> np.ndarray:
    T = np.repeat(np.eye(4)[None], K, axis=0)
    T[:, :3, :3] = Rotation.random(K, random_state=int(rng.integers(1 << 31))).as_matrix()
    T[:, :3, 3] = rng.uniform(-spread, spread, (K, 3))
    return T


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(1, 3000), voxel=st.sampled_from([0.003, 0.015, 0.05]),
       stop_at=st.integers(0, 4))
def test_counts_match_transforming_every_point(seed, n, voxel, stop_at):
    """Random clouds, poses, finger shifts and voxel sizes: the count (capped at stop_at when it is set) is the number of
    points strictly inside the boxes."""
    rng = np.random.default_rng(seed)
    points = rng.uniform(-0.12, 0.12, (n, 3)) * rng.uniform(0.1, 1.0, 3)
    T = random_poses(rng, 30, 0.1)
    shifts = rng.uniform(-0.03, 0.0, (30, 1)) * np.array([0.0, -1.0, 1.0])
    expected = brute_count(points, T, BOXES, shifts)
    counts = count_in_boxes(VoxelBuckets.create(points, voxel), T, BOXES, shifts, stop_at)
    assert np.array_equal(counts, np.minimum(expected, stop_at) if stop_at else expected)


def test_points_on_voxel_planes_and_box_faces():
    """A lattice whose points lie exactly on the grid's voxel planes (its spacing the voxel) counts each point inside
    once, and none on a box's face (the boxes are open), with poses on the lattice's axes (exact quarter turns) moved by
    whole steps."""
    step = 0.005
    grid = np.arange(-40, 41) * step
    points = np.stack(np.meshgrid(grid, grid, grid[::4]), axis=-1).reshape(-1, 3)
    rng = np.random.default_rng(0)
    T = np.repeat(np.eye(4)[None], 200, axis=0)
    T[:, :3, :3] = np.round(Rotation.from_euler("z", rng.integers(0, 4, (200, 1)) * 90, degrees=True).as_matrix())
    T[:, :3, 3] = rng.integers(-20, 20, (200, 3)) * step
    shifts = np.zeros((200, 3))
    boxes = np.array([[[-0.02, -0.01, 0.0], [0.02, 0.01, 0.04]]])  # its faces on lattice planes
    expected = brute_count(points, T, boxes, shifts[:, :1])
    buckets = VoxelBuckets.create(points, step)
    assert buckets.voxel == step and (expected > 0).sum() > 50
    assert np.array_equal(count_in_boxes(buckets, T, boxes, shifts[:, :1]), expected)


def test_a_cloud_spanning_kilometres_keeps_its_grid_bounded():
    """Far outliers enlarge the voxels instead of the grid: at most MAX_VOXELS offsets, and the counts stay exact."""
    rng = np.random.default_rng(1)
    points = np.r_[rng.uniform(-0.1, 0.1, (2000, 3)), [[5000.0, -3000.0, 800.0], [-4000.0, 2000.0, -900.0]]]
    buckets = VoxelBuckets.create(points, max_voxels=1 << 16)
    assert len(buckets.starts) - 1 <= 1 << 16 and buckets.voxel > 100
    T = random_poses(rng, 20, 0.05)
    shifts = np.zeros((20, 3))
    assert np.array_equal(count_in_boxes(buckets, T, BOXES, shifts), brute_count(points, T, BOXES, shifts))


@pytest.mark.parametrize("points", [np.zeros((0, 3)), np.array([[0.0, 0.0, 0.03]])])
def test_empty_and_single_point_clouds(points):
    """No points: nothing inside; one point inside the palm: one, for every pose that holds it."""
    T = np.repeat(np.eye(4)[None], 3, axis=0)
    T[2, :3, 3] = [1.0, 0.0, 0.0]  # this pose's palm is far from the point
    counts = count_in_boxes(VoxelBuckets.create(points), T, BOXES, np.zeros((3, 3)))
    assert counts.tolist() == ([0, 0, 0] if len(points) == 0 else [1, 1, 0])
    assert count_in_boxes(VoxelBuckets.create(points), np.zeros((0, 4, 4)), BOXES, np.zeros((0, 3))).shape == (0,)
