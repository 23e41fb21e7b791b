"""The planner pipeline (gacgn.planning.planner) on synthetic scenes: filters, seeds, duplicates, batches, the goal check."""

import numpy as np
import pytest

from gacgn.core.errors import InvalidInput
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


# ---------------------------------------------------------------- the pipeline's stages, one by one

from gacgn.core.grippers import CONTACT_FRACTIONS  # noqa: E402
from gacgn.planning.collision import CollisionResult  # noqa: E402
from gacgn.planning.planner import (  # noqa: E402
    GraspCandidates,
    SceneModels,
    filter_candidates,
    first_free_insertion,
    pose_grasps,
    rank,
    select_free,
)


def _candidates(n: int, widths=None, depths=None, scores=None, on_target=None, spacing: float = 0.05) -> tuple[GraspCandidates, Scene]:
    """n top-down candidates along x, spacing m apart, on a scene of n points (the contacts)."""
    contacts = np.column_stack([np.arange(n) * spacing, np.zeros(n), np.full(n, 0.05)])
    cands = GraspCandidates(
        contact_indices=np.arange(n), contacts=contacts, baselines=np.tile([1.0, 0.0, 0.0], (n, 1)),
        approaches=np.tile([0.0, 0.0, -1.0], (n, 1)),
        widths=np.full(n, 0.03) if widths is None else np.asarray(widths, float),
        depths=np.full(n, 0.02) if depths is None else np.asarray(depths, float),
        scores=np.linspace(0.9, 0.5, n) if scores is None else np.asarray(scores, float),
        width_verified=np.ones(n, bool),
    )
    mask = np.ones(n, bool) if on_target is None else np.asarray(on_target, bool)
    return cands, Scene.create(contacts.astype(np.float32), mask, np.array([0.0, 0.0, 1.0]))


class _Fake:
    """A SceneCollisionModel whose poses collide where `hits(T_world_base (K, 4, 4))` says so."""

    def __init__(self, hits) -> None:
        self.hits, self.calls = hits, 0

    def check(self, T_world_base, gripper, opening):
        self.calls += 1
        hit = np.asarray(self.hits(T_world_base), bool)
        return CollisionResult(hit, hit.astype(np.float32))

    def points_in_collision(self, points_world):
        return False, 0.0


def test_filter_counts_each_filter_in_order():
    g = PRESETS["panda"]
    cands, scene = _candidates(5, widths=[0.03, 0.2, 0.03, 0.03, 0.03], depths=[0.02, 0.02, 0.5, 0.02, 0.02],
                               scores=[0.9, 0.9, 0.9, 0.01, 0.9], on_target=[1, 1, 1, 1, 0])
    kept, dropped = filter_candidates(cands, scene, g, PlanOptions(score_threshold=0.1))
    assert dropped == {"not_on_target": 1, "width": 1, "depth": 1, "score": 1}
    assert kept.contact_indices.tolist() == [0]


def test_rank_is_best_first_and_stable():
    cands, _ = _candidates(4, scores=[0.2, 0.8, 0.2, 0.8])
    assert rank(cands).contact_indices.tolist() == [1, 3, 0, 2]


def test_pose_grasps_openings_and_goal():
    g = PRESETS["panda"]
    cands, _ = _candidates(3, widths=[0.02, 0.03, 0.075])
    cands = GraspCandidates(**{**cands.__dict__, "width_verified": np.array([True, False, True]),
                               "openings": np.array([np.nan, np.nan, 0.2])})
    T_target = np.eye(4)
    T_target[0, 3] = 0.1
    posed = pose_grasps(cands, g, T_target, PlanOptions(opening_margin=0.005))
    np.testing.assert_allclose(posed.openings, [0.03, g.max_width, g.max_width])  # w + 2 margin; unverified: open; suggestion clipped
    wide = pose_grasps(cands, g, T_target, PlanOptions(opening_margin=0.02))
    np.testing.assert_allclose(wide.openings, [0.06, g.max_width, g.max_width])
    np.testing.assert_allclose(pose_grasps(cands, g, T_target, PlanOptions(opening_margin=None)).openings, g.max_width)  # fully open
    np.testing.assert_allclose(pose_grasps(cands, g, T_target, PlanOptions()).openings, [0.03, g.max_width, g.max_width])  # 5 mm
    cands = GraspCandidates(**{**cands.__dict__, "openings": np.array([0.01, 0.035, 0.2]), "width_verified": np.ones(3, bool)})
    posed = pose_grasps(cands, g, T_target, PlanOptions(opening_margin=0.005))
    np.testing.assert_allclose(posed.openings, [0.03, 0.045, g.max_width])  # the suggestion to clear, at least w, + 2 margin
    np.testing.assert_allclose(posed.T_world_base_goal, T_target @ posed.T_world_base)
    np.testing.assert_allclose(posed.T_world_tcp[:, :3, 3], cands.contacts + 0.5 * cands.widths[:, None] * cands.baselines)


def test_first_free_insertion_retries_deeper_and_names_the_check():
    g = PRESETS["panda"]
    cands, _ = _candidates(3)
    posed = pose_grasps(cands, g, np.eye(4), PlanOptions())
    shallow_z = posed.T_world_base[0, 2, 3]
    x = posed.T_world_base[:, 0, 3]
    # Start: candidate 0 collides only at the default (shallower) insertion, candidate 1 at every insertion;
    # goal: candidate 2 collides everywhere.
    start = _Fake(lambda T: (np.isclose(T[:, 0, 3], x[0]) & np.isclose(T[:, 2, 3], shallow_z)) | np.isclose(T[:, 0, 3], x[1]))
    goal = _Fake(lambda T: np.isclose(T[:, 0, 3], x[2]))
    out = first_free_insertion(posed.T_world_tcp, posed.T_world_base, posed.T_world_base_goal, cands.depths, posed.openings,
                               np.eye(4), g, SceneModels(start, goal))
    assert out.free.tolist() == [True, False, False]
    assert (out.start_collisions, out.goal_collisions) == (1, 1)
    deeper = base_poses_at(posed.T_world_tcp[:1], g, cands.depths[:1], CONTACT_FRACTIONS[1])
    np.testing.assert_allclose(out.T_world_base[0], deeper[0])  # candidate 0 keeps the second insertion
    assert out.T_world_base[0, 2, 3] > shallow_z  # contacts nearer the fingertips: the palm backs off
    np.testing.assert_allclose(posed.T_world_base[0, 2, 3], shallow_z)  # the inputs are not changed


def base_poses_at(T_world_tcp, gripper, depths, fraction):
    from gacgn.core.grippers import base_poses

    return base_poses(T_world_tcp, gripper, depths, fraction)


def test_select_free_suppresses_duplicates_and_stops_at_max_grasps():
    g = PRESETS["panda"]
    cands, _ = _candidates(6, spacing=0.004)  # 4 mm apart: neighbours are duplicates at nms_distance 1 cm
    posed = pose_grasps(cands, g, np.eye(4), PlanOptions())
    free = _Fake(lambda T: np.zeros(len(T), bool))
    sel = select_free(cands, posed, np.eye(4), g, SceneModels(free, None), PlanOptions(max_grasps=2, collision_batch=2))
    assert sel.kept.tolist() == [0, 3]  # 0.000 and 0.012 m: every other neighbour within 1 cm of a kept one
    assert (sel.rejected["duplicate"], sel.rejected["truncated"]) == (2, 2)  # 1 and 2 near 0; 4 and 5 past max_grasps
    assert sum(sel.rejected.values()) + len(sel.kept) == len(cands)
    blocked = _Fake(lambda T: np.ones(len(T), bool))
    none = select_free(cands, posed, np.eye(4), g, SceneModels(blocked, None), PlanOptions(max_grasps=2, nms_distance=0.001))
    assert len(none.kept) == 0 and none.rejected["start_collision"] == 6


def test_an_unreachable_grasp_does_not_hide_its_reachable_neighbour(monkeypatch):
    """Duplicates are suppressed among the grasps the arm reaches: the best candidate is out of reach, so its 4 mm
    neighbour (a duplicate of it) is kept."""
    import gacgn.planning.planner as planner
    from gacgn.planning.reach import Reach
    from gacgn.planning.robots import make_robot

    def reach_all_but_the_first(T_world_base, T_target, robot):
        M = len(T_world_base)
        ok = T_world_base[:, 0, 3] > 0.016  # candidate 0's base is at x = 0.015 (contact at 0, half the 3 cm width)
        q = np.where(ok[:, None], 0.1, np.nan) * np.ones((M, robot.arm.dof))
        return Reach(ok, ok, np.zeros(M, bool), T_world_base, q, q, np.where(ok, 1.0, np.inf))

    monkeypatch.setattr(planner, "check_reach", reach_all_but_the_first)
    g = PRESETS["panda"]
    cands, _ = _candidates(6, spacing=0.004)
    posed = pose_grasps(cands, g, np.eye(4), PlanOptions())
    free = _Fake(lambda T: np.zeros(len(T), bool))
    sel = select_free(cands, posed, np.eye(4), g, SceneModels(free, None), PlanOptions(max_grasps=2, collision_batch=8),
                      make_robot("panda"))
    assert sel.kept.tolist() == [1, 4]  # 0 unreachable; 1 kept, 2 and 3 its duplicates; then 4
    assert (sel.rejected["unreachable_start"], sel.rejected["duplicate"], sel.rejected["truncated"]) == (1, 2, 1)


def test_plan_with_the_panda_returns_its_joint_positions(table_scene):
    from gacgn.planning.arm import Tolerance
    from gacgn.planning.robots import make_robot

    base = np.eye(4)
    base[:3, 3] = (-0.45, 0.0, 0.0)
    robot = make_robot("panda", T_world_robot=base)
    scene = Scene.create(table_scene.points_world, table_scene.mask(0), table_scene.T_world_camera[:3, 3])
    T_target = np.eye(4)
    T_target[:3, 3] = (-0.15, -0.15, 0.0)
    args = (scene, T_target, PRESETS["panda"], GeometricGraspGenerator(), PointCloudCollisionChecker(), PlanOptions(max_grasps=10))
    result = plan_grasps(*args, robot=robot)
    g = result.grasps
    assert len(g) > 0 and g.q_grasp.shape == (len(g), 7) and result.joint_names == robot.arm.joint_names
    to_flange = lambda T: np.linalg.inv(base) @ T @ np.linalg.inv(robot.T_flange_gripper)  # noqa: E731
    assert Tolerance().met(robot.arm.fk(g.q_grasp), to_flange(g.T_world_base)).all()
    assert Tolerance().met(robot.arm.fk(g.q_goal), to_flange(g.T_world_base_goal)).all()
    np.testing.assert_allclose(g.T_world_base_goal, T_target @ g.T_world_base, atol=1e-12)
    # a flipped grasp's TCP frame turns with its base frame: the TCP stays where it was, x and y reversed
    np.testing.assert_allclose(g.T_world_tcp[:, :3, 2], g.T_world_base[:, :3, 2], atol=1e-12)
    assert "reach" in result.timings_ms and result.rejected["unreachable_start"] + result.rejected["unreachable_goal"] >= 0
    without = plan_grasps(*args)
    assert len(without.grasps.flipped) == len(without.grasps) and not without.grasps.flipped.any()
    assert without.grasps.q_grasp.shape == (len(without.grasps), 0) and "reach" not in without.timings_ms
    far = base.copy()
    far[0, 3] = -3.0
    none = plan_grasps(*args, robot=make_robot("panda", T_world_robot=far))
    assert len(none.grasps) == 0 and none.rejected["unreachable_start"] > 0 and none.rejected["start_collision"] == 0


def test_approach_check_rejects_grasps_whose_approach_is_blocked():
    """options.approach_distance: a grasp free where it closes but whose approach passes through an obstacle (here,
    anything higher than 2 cm above the grasp's base pose in candidate 1's column, e.g. a shelf) is rejected as
    approach_collision at the start and, moved by T_target, at the goal; without the option both are kept."""
    from gacgn.planning.planner import approach_poses

    g = PRESETS["panda"]
    cands, _ = _candidates(3)
    posed = pose_grasps(cands, g, np.eye(4), PlanOptions())
    base_z, x = posed.T_world_base[0, 2, 3], posed.T_world_base[:, 0, 3]
    shelf = lambda T: np.isclose(T[:, 0, 3], x[1]) & (T[:, 2, 3] > base_z + 0.02)  # noqa: E731
    T_target = np.eye(4)
    T_target[1, 3] = 0.3
    goal_shelf = lambda T: np.isclose(T[:, 0, 3], x[2]) & (T[:, 2, 3] > base_z + 0.02) & np.isclose(T[:, 1, 3], 0.3)  # noqa: E731
    args = (posed.T_world_tcp, posed.T_world_base, T_target @ posed.T_world_base, cands.depths, posed.openings, T_target, g)
    plain = first_free_insertion(*args, SceneModels(_Fake(shelf), _Fake(goal_shelf)))
    assert plain.free.tolist() == [True, True, True]
    options = PlanOptions(approach_distance=0.1, approach_steps=4)
    start, goal = _Fake(shelf), _Fake(goal_shelf)
    checked = first_free_insertion(*args, SceneModels(start, goal), options=options)
    assert checked.free.tolist() == [True, False, False]
    assert (checked.approach_collisions, checked.start_collisions, checked.goal_collisions) == (2, 0, 0)
    path = approach_poses(posed.T_world_base[:1], 0.1, 4)
    assert path.shape == (1, 4, 4, 4)
    np.testing.assert_allclose(path[0, :, 2, 3] - base_z, [0.025, 0.05, 0.075, 0.1])  # backed off along -approach (+z)
    with pytest.raises(InvalidInput, match="approach_distance"):
        plan_grasps(Scene.create(np.zeros((3, 3), np.float32), np.ones(3, bool), np.ones(3)), np.eye(4), g,
                    GeometricGraspGenerator(), None, PlanOptions(approach_distance=2.0))


def test_planned_grasps_with_the_approach_check_have_free_approaches(table_scene):
    """End to end on a table scene: every grasp returned with the approach check is free along its approach under
    the same checker, and the check's rejections are counted."""
    from gacgn.planning.planner import approach_poses

    checker = PointCloudCollisionChecker()
    scene = Scene.create(table_scene.points_world, table_scene.mask(0), table_scene.T_world_camera[:3, 3])
    T_target = np.eye(4)
    T_target[2, 3] = 0.1  # lifted 10 cm: the goal's approach runs above the table, past the other objects
    options = PlanOptions(max_grasps=10, approach_distance=0.12, approach_steps=6)
    result = plan_grasps(scene, T_target, PRESETS["panda"], GeometricGraspGenerator(), checker, options)
    assert len(result.grasps) > 0 and result.rejected["approach_collision"] > 0
    g, openings = PRESETS["panda"], np.repeat(result.grasps.openings, 6)
    start = checker.encode(scene.points_world, scene.camera_position_world)
    path = approach_poses(result.grasps.T_world_base, 0.12, 6).reshape(-1, 4, 4)
    assert not start.check(path, g, openings).in_collision.any()
    goal = checker.encode(scene.points_world[~scene.target_mask], scene.camera_position_world)
    path = approach_poses(result.grasps.T_world_base_goal, 0.12, 6).reshape(-1, 4, 4)
    assert not goal.check(path, g, openings).in_collision.any()


def test_the_start_check_leaves_the_target_out_of_the_learned_occupancy(table_scene):
    """PlanOptions.target_in_start False, the occupancy checker: one encoding per target (the scene
    without it) serves the start and the goal check, and the start check still rejects a grasp whose gripper holds
    an observed point of the target; True encodes the whole scene for the start as well. The point-cloud checker
    encodes the whole scene for the start either way."""
    import dataclasses

    from gacgn.planning.backends import default_registry
    from gacgn.planning.occupancy import OccupancyCollisionChecker

    base = default_registry().checkers["occupancy"]
    encoded = []

    @dataclasses.dataclass
    class Counting(OccupancyCollisionChecker):
        def encode(self, points_world, camera_position_world):
            encoded.append(len(points_world))
            return super().encode(points_world, camera_position_world)

    checker = Counting(base.weights)
    scene = Scene.create(table_scene.points_world, table_scene.mask(0), table_scene.T_world_camera[:3, 3])
    moved = np.eye(4)
    moved[0, 3] = 0.05
    rest = int((~scene.target_mask).sum())
    without = plan_grasps(scene, moved, PRESETS["panda"], GeometricGraspGenerator(), checker, PlanOptions(max_grasps=5, target_in_start=False))
    assert PlanOptions().target_in_start is True and encoded == [rest]
    assert len(without.grasps.T_world_base) > 0
    for T, opening in zip(without.grasps.T_world_base, without.grasps.openings, strict=True):
        assert points_inside_gripper(scene.points_world.astype(np.float64), T, PRESETS["panda"], opening) == 0
    encoded.clear()
    plan_grasps(scene, moved, PRESETS["panda"], GeometricGraspGenerator(), checker, PlanOptions(max_grasps=5))
    assert sorted(encoded) == sorted([len(scene.points_world), rest])
    encoded.clear()
    plan_grasps(scene, np.eye(4), PRESETS["panda"], GeometricGraspGenerator(), checker, PlanOptions(max_grasps=5, target_in_start=False))
    assert encoded == [rest], "a target left in place: the scene without it, once"
