"""The geometric backend on synthetic scenes of boxes and cylinders on a table."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gacgn.core.grippers import PRESETS
from gacgn.core.transforms import invert
from gacgn.data import synthetic
from gacgn.planning.collision import PointCloudCollisionChecker
from gacgn.planning.geometric import GeometricGraspGenerator
from gacgn.planning.planner import PlanOptions, Scene, plan_grasps


def plan(sc: synthetic.SyntheticScene, obj: int, gripper: str, **options):
    scene = Scene.create(sc.points_world, sc.mask(obj), sc.T_world_camera[:3, 3])
    result = plan_grasps(
        scene, np.eye(4), PRESETS[gripper], GeometricGraspGenerator(), PointCloudCollisionChecker(), PlanOptions(**options)
    )
    return scene, result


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


@pytest.mark.parametrize("cloud", ["sparse", "plane"])
@pytest.mark.parametrize("gripper", ["panda", "robotiq_2f_140"])
def test_early_stopping_count_decides_collisions_as_the_full_count(gripper, cloud):
    """count_inside(stop_at=k) agrees with the full count up to k (stop_at=1: the existence test of each
    box), on clouds with free and colliding poses alike: sparse points in a cube (mostly decided by the
    nearest neighbours) and a dense patch of a plane (many poses left to the split and the point lists)."""
    rng = np.random.default_rng(3)
    g = PRESETS[gripper]
    if cloud == "sparse":
        points = rng.uniform(-0.15, 0.15, (40, 3))
    else:
        points = np.c_[rng.uniform(-0.15, 0.15, (3000, 2)), np.zeros(3000)]
    poses = np.repeat(np.eye(4)[None], 400, axis=0)
    poses[:, :3, :3] = Rotation.random(400, random_state=4).as_matrix()
    poses[:, :3, 3] = rng.uniform(-0.1, 0.1, (400, 3))
    openings = rng.uniform(g.min_width, g.max_width, 400)
    scene = PointCloudCollisionChecker().encode(points, np.zeros(3))
    full = scene.count_inside(poses, g, openings)
    assert (full == 0).sum() > 20 and (full >= 3).sum() > 20, np.bincount(full)
    for stop in (1, 3):
        early = scene.count_inside(poses, g, openings, stop_at=stop)
        assert np.array_equal(np.minimum(early, stop), np.minimum(full, stop))


@pytest.mark.parametrize("gripper", ["panda", "panda_large", "robotiq_2f_140"])
def test_grasps_are_on_target_in_range_and_free(table_scene, gripper):
    scene, result = plan(table_scene, 0, gripper)
    g = PRESETS[gripper]
    grasps = result.grasps
    assert len(grasps) > 0
    target = scene.points_world[scene.target_mask]
    dist = np.linalg.norm(grasps.contacts[:, None, :] - target[None], axis=2).min(axis=1)
    assert dist.max() < 1e-6, "every contact is a target point"
    assert np.all(grasps.widths >= g.min_width) and np.all(grasps.widths <= g.max_width)
    assert np.all(grasps.depths <= g.finger_depth)
    for T, opening in zip(grasps.T_world_base, grasps.openings, strict=True):
        assert points_inside_gripper(scene.points_world.astype(np.float64), T, g, opening) == 0
    # The TCP lies between the contacts: contact = tcp - (w / 2) x.
    recovered = grasps.T_world_tcp[:, :3, 3] - 0.5 * grasps.widths[:, None] * grasps.T_world_tcp[:, :3, 0]
    np.testing.assert_allclose(recovered, grasps.contacts, atol=1e-9)
    assert np.all(np.diff(grasps.scores) <= 1e-9), "sorted best first"


def _across_long_side(sc, result) -> np.ndarray:
    box_x = sc.meshes[0].principal_inertia_vectors[0]  # smallest inertia axis = the 12 cm side
    return np.abs(result.grasps.T_world_tcp[:, :3, 0] @ box_x) > 0.95


def _true_chord(mesh, T_world_tcp: np.ndarray) -> np.ndarray:
    """Length of the object along each grasp's closing line through its TCP (from the true mesh)."""
    b = T_world_tcp[:, :3, 0]
    origins = T_world_tcp[:, :3, 3] - 0.3 * b
    locations, index_ray, _ = mesh.ray.intersects_location(origins, b, multiple_hits=True)
    chord = np.zeros(len(b))
    for i in range(len(b)):
        t = (locations[index_ray == i] - origins[i]) @ b[i]
        chord[i] = t.max() - t.min() if len(t) else 0.0
    return chord


def test_12cm_box_fits_large_grippers_but_not_across_for_panda(table_scene):
    _, panda = plan(table_scene, 0, "panda", max_grasps=50)
    assert len(panda.grasps) > 0
    # No Panda grasp spans more of the box than the Panda opens (a closing line along the 12 cm side).
    assert _true_chord(table_scene.meshes[0], panda.grasps.T_world_tcp).max() <= PRESETS["panda"].max_width
    assert panda.rejected["width"] > 0
    for gripper in ("panda_large", "robotiq_2f_140"):
        _, result = plan(table_scene, 0, gripper, max_grasps=50)
        across = _across_long_side(table_scene, result)
        assert across.any(), gripper
        np.testing.assert_allclose(np.median(result.grasps.widths[across]), 0.12, atol=0.005)
        assert _true_chord(table_scene.meshes[0], result.grasps.T_world_tcp[across]).max() > 0.11


def test_cylinder_width_is_its_diameter():
    sc = synthetic.render([synthetic.cylinder(0.03, 0.1, (0.0, 0.0))], np.array([0.35, -0.25, 0.35]), resolution=(200, 150))
    _, result = plan(sc, 0, "panda")
    assert len(result.grasps) > 0
    g = result.grasps
    assert g.width_verified.any()
    np.testing.assert_allclose(g.widths[g.width_verified], 0.06, atol=0.006)
    assert np.all(g.widths <= 0.066), "a width measured on the visible side never overestimates"
    np.testing.assert_array_equal(g.openings[~g.width_verified], PRESETS["panda"].max_width)


def test_same_seed_same_grasps(table_scene):
    _, a = plan(table_scene, 0, "panda", seed=3)
    _, b = plan(table_scene, 0, "panda", seed=3)
    np.testing.assert_array_equal(a.grasps.T_world_tcp, b.grasps.T_world_tcp)


def test_a_target_left_in_place_is_checked_once(table_scene):
    """T_target = identity: the goal is the start without the target, so the start check decides it (the
    goal scene is never encoded) and the grasps are those of a start-only check."""
    encoded = []

    class CountingChecker(PointCloudCollisionChecker):
        def encode(self, points_world, camera_position_world):
            encoded.append(len(points_world))
            return super().encode(points_world, camera_position_world)

    scene = Scene.create(table_scene.points_world, table_scene.mask(0), table_scene.T_world_camera[:3, 3])
    both = plan_grasps(scene, np.eye(4), PRESETS["panda"], GeometricGraspGenerator(), CountingChecker(), PlanOptions())
    assert encoded == [len(scene.points_world)] and both.start_checked and both.goal_checked
    _, start_only = plan(table_scene, 0, "panda", check_goal=False)
    np.testing.assert_array_equal(both.grasps.T_world_base, start_only.grasps.T_world_base)
    np.testing.assert_array_equal(both.grasps.goal_score, both.grasps.start_score)
    moved = np.eye(4)
    moved[0, 3] = 0.05
    plan_grasps(scene, moved, PRESETS["panda"], GeometricGraspGenerator(), CountingChecker(), PlanOptions())
    assert len(encoded) == 3, "a move encodes the goal scene"


def test_returned_grasps_are_not_duplicates(table_scene):
    """No two grasps closer than nms_distance whose approaches differ by less than nms_angle; a wider
    distance suppresses more."""
    counts = []
    for distance in (0.01, 0.04):
        _, result = plan(table_scene, 0, "panda", max_grasps=1000, nms_distance=distance)
        t = result.grasps.T_world_tcp[:, :3, 3]
        a = result.grasps.T_world_tcp[:, :3, 2]
        near = np.linalg.norm(t[:, None] - t[None], axis=2) < distance
        similar = a @ a.T > np.cos(PlanOptions().nms_angle)
        np.fill_diagonal(near, False)
        assert not np.any(near & similar) and result.rejected["duplicate"] > 0
        counts.append(len(result.grasps))
    assert counts[1] < counts[0]


@pytest.mark.parametrize("max_grasps", [5, 1000])
def test_collision_batch_sizes_return_the_same_grasps(table_scene, max_grasps):
    """The walk's batches (doubling from collision_batch) change its cost, not its answer."""
    _, ref = plan(table_scene, 0, "panda", max_grasps=max_grasps, collision_batch=1)
    for batch in (7, 64, 100_000):
        _, other = plan(table_scene, 0, "panda", max_grasps=max_grasps, collision_batch=batch)
        np.testing.assert_array_equal(ref.grasps.T_world_base, other.grasps.T_world_base)
    assert len(ref.grasps) == 5 if max_grasps == 5 else len(ref.grasps) > 5  # stopped early / walked every candidate


def test_goal_check_rejects_grasps_that_hit_an_obstacle_at_the_goal():
    """Moving the box onto a thin wall: at the goal every gripper holding it cuts through the wall."""
    meshes = [synthetic.box((0.05, 0.05, 0.05), (0.0, 0.0)), synthetic.box((0.3, 0.01, 0.3), (0.0, 0.25))]
    sc = synthetic.render(meshes, np.array([0.4, -0.35, 0.45]), resolution=(200, 150))
    scene = Scene.create(sc.points_world, sc.mask(0), sc.T_world_camera[:3, 3])
    args = (PRESETS["panda"], GeometricGraspGenerator(), PointCloudCollisionChecker())
    assert len(plan_grasps(scene, np.eye(4), *args).grasps) > 0
    T_target = np.eye(4)
    T_target[:3, 3] = (0.0, 0.25, 0.0)
    result = plan_grasps(scene, T_target, *args)
    assert len(result.grasps) == 0 and result.rejected["goal_collision"] > 0
