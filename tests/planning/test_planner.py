"""The planner pipeline (gacgn.planning.planner) on synthetic scenes: filters, seeds, duplicates, batches, the goal check."""

import numpy as np
import pytest

from gacgn.core.grippers import PRESETS
from gacgn.core.transforms import invert
from gacgn.data import synthetic
from gacgn.planning.collision import PointCloudCollisionChecker
from gacgn.planning.geometric import GeometricGraspGenerator
from gacgn.planning.planner import PlanOptions, Scene, plan_grasps
from tests.planning.helpers import plan


def points_inside_gripper(points: np.ndarray, T_world_base: np.ndarray, gripper, opening: float) -> int:
    """Count points inside the gripper boxes, transforming every point (no spatial index)."""
    local = points @ invert(T_world_base)[:3, :3].T + invert(T_world_base)[:3, 3]
    inside = np.zeros(len(points), bool)
    for lo, hi in gripper.boxes(opening):
        inside |= np.all((local > lo) & (local < hi), axis=1)
    return int(inside.sum())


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
