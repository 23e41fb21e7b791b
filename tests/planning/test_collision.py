"""The observed-point collision checker (gacgn.planning.collision): exact counts and early stopping."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gacgn.core.grippers import PRESETS
from gacgn.core.transforms import invert
from gacgn.planning.collision import PointCloudCollisionChecker


def points_inside_gripper(points: np.ndarray, T_world_base: np.ndarray, gripper, opening: float) -> int:
    """Count points inside the gripper boxes, transforming every point (no spatial index)."""
    local = points @ invert(T_world_base)[:3, :3].T + invert(T_world_base)[:3, 3]
    inside = np.zeros(len(points), bool)
    for lo, hi in gripper.boxes(opening):
        inside |= np.all((local > lo) & (local < hi), axis=1)
    return int(inside.sum())


@pytest.mark.parametrize("gripper", ["panda", "panda_large", "robotiq_2f_140", "panda_with_camera"])
def test_point_cloud_checker_counts_exactly_the_points_inside(gripper):
    """The per-cell ball queries count each point inside the boxes or the body mesh once, as transforming
    every point into every pose's frame does."""
    import dataclasses

    import trimesh

    from gacgn.core.gripper_mesh import BodyMesh

    rng = np.random.default_rng(1)
    if gripper == "panda_with_camera":  # a wrist camera overlapping the palm: shared points count once
        cam = trimesh.creation.box((0.05, 0.08, 0.04), trimesh.transformations.translation_matrix((0.09, 0.0, 0.03)))
        g = dataclasses.replace(PRESETS["panda"], body_mesh=BodyMesh.create(cam.vertices, cam.faces))
    else:
        g = PRESETS[gripper]
    points = rng.uniform(-0.15, 0.15, (30_000, 3))
    poses = np.repeat(np.eye(4)[None], 40, axis=0)
    poses[:, :3, :3] = Rotation.random(40, random_state=2).as_matrix()
    poses[:, :3, 3] = rng.uniform(-0.05, 0.05, (40, 3)) - poses[:, :3, 2] * 0.06
    openings = np.concatenate([[g.min_width, g.max_width], rng.uniform(g.min_width, g.max_width, 38)])
    counts = PointCloudCollisionChecker().encode(points, np.zeros(3)).count_inside(poses, g, openings)
    expected = []
    for T, opening in zip(poses, openings, strict=True):
        n = points_inside_gripper(points, T, g, opening)
        if g.body_mesh is not None:
            local = points @ invert(T)[:3, :3].T + invert(T)[:3, 3]
            in_box = np.zeros(len(points), bool)
            for lo, hi in g.boxes(opening):
                in_box |= np.all((local > lo) & (local < hi), axis=1)
            n += int((g.body_mesh.contains(local) & ~in_box).sum())
        expected.append(n)
    assert counts.tolist() == expected and min(expected) > 0


@pytest.mark.parametrize("cloud", ["sparse", "plane", "lattice"])
@pytest.mark.parametrize("gripper", ["panda", "robotiq_2f_140"])
def test_early_stopping_count_decides_collisions_as_the_full_count(gripper, cloud):
    """count_inside(stop_at=k) agrees with the full count up to k (stop_at=1: the existence test of each
    box), on clouds with free and colliding poses alike: sparse points in a cube (mostly decided by the
    nearest neighbours), a dense patch of a plane (many poses left to the octants and the point lists), and
    a 1 mm lattice seen by poses on the lattice's axes and shifted by whole millimetres, so that points lie
    exactly on box faces (outside: the boxes are open) and on the planes between cells and octants."""
    rng = np.random.default_rng(3)
    g = PRESETS[gripper]
    poses = np.repeat(np.eye(4)[None], 400, axis=0)
    poses[:, :3, :3] = Rotation.random(400, random_state=4).as_matrix()
    poses[:, :3, 3] = rng.uniform(-0.1, 0.1, (400, 3))
    if cloud == "sparse":
        points = rng.uniform(-0.15, 0.15, (40, 3))
    elif cloud == "plane":
        points = np.c_[rng.uniform(-0.15, 0.15, (3000, 2)), np.zeros(3000)]
    else:
        grid = np.arange(-30, 31) * 1e-3
        points = np.stack(np.meshgrid(grid, grid, np.array([0.0, 0.066, 0.129])), axis=-1).reshape(-1, 3)
        points = points[rng.random(len(points)) < 0.3]
        poses[:, :3, :3] = Rotation.from_euler("z", rng.integers(0, 4, (400, 1)) * 90, degrees=True).as_matrix()
        poses[:, :3, 3] = rng.integers(-120, 120, (400, 3)) * 1e-3
    openings = rng.uniform(g.min_width, g.max_width, 400)
    scene = PointCloudCollisionChecker().encode(points, np.zeros(3))
    full = scene.count_inside(poses, g, openings)
    assert (full == 0).sum() > 20 and (full >= 3).sum() > 20, np.bincount(full)
    for stop in (1, 3):
        early = scene.count_inside(poses, g, openings, stop_at=stop)
        assert np.array_equal(np.minimum(early, stop), np.minimum(full, stop))


@pytest.mark.parametrize("gripper", ["panda", "panda_large", "robotiq_2f_140"])
def test_a_lone_point_just_inside_each_face_counts_once(gripper):
    """A point just inside each face of each box collides, counted once; the same point on the face does not (the
    boxes are open), whatever voxel of the scene's grid it falls in."""
    g = PRESETS[gripper]
    pose = np.eye(4)[None]
    for lo, hi in g.boxes(g.max_width):
        centre = 0.5 * (lo + hi)
        for axis in range(3):
            for face, inward in ((lo[axis], 1e-7), (hi[axis], -1e-7)):
                for offset, expected in ((inward, 1), (0.0, 0)):
                    point = centre.copy()
                    point[axis] = face + offset
                    cloud = np.array([point, [1.0, 1.0, 1.0], [-1.0, -1.0, -1.0]])  # the grid spans beyond the gripper
                    scene = PointCloudCollisionChecker().encode(cloud, np.zeros(3))
                    assert scene.count_inside(pose, g, g.max_width).tolist() == [expected], point
                    assert scene.count_inside(pose, g, g.max_width, stop_at=1).tolist() == [expected], point
