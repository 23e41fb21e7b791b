"""The learned occupancy checker (gacgn.planning.occupancy) with the bundled weights."""

import numpy as np

from gacgn.core.grippers import PRESETS
from gacgn.data import synthetic
from gacgn.nets.weights import WEIGHTS_DIR
from gacgn.planning.backends import default_registry


def test_occupancy_checker_sees_occluded_collisions(tmp_path):
    """A small run of the ground-truth evaluation: the learned checker catches more of the collisions with
    geometry the camera never saw than the point-cloud checker, and keeps most free poses."""
    import json
    import sys

    sys.path.insert(0, str(WEIGHTS_DIR.parents[1] / "bench"))
    import eval_collision

    assert eval_collision.main(["--scenes", "4", "--poses", "120", "--seed", "0", "--out", str(tmp_path)]) == 0
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert metrics["occluded_collisions"] >= 30
    occ, pc = metrics["checkers"]["occupancy"], metrics["checkers"]["pointcloud"]
    assert occ["occluded_recall"] > pc["occluded_recall"] + 0.2
    assert occ["visible_recall"] >= pc["visible_recall"] - 0.01  # observed points count too
    assert occ["overall"]["free_rejected"] < 0.3 and occ["overall"]["accuracy"] > pc["overall"]["accuracy"]


def test_occupancy_check_decides_as_decoding_every_query_point():
    """The checker's shortcuts (observed points first, the query points in stages, fingertips first, free-space cull)
    give exactly the decisions of decoding all of a pose's query points and adding the observed-point test."""
    import sys

    from gacgn.planning.occupancy import gripper_query_points

    sys.path.insert(0, str(WEIGHTS_DIR.parents[1] / "bench"))
    from bench_collision import grasp_like_poses

    sc = synthetic.table_scene(seed=1, resolution=(120, 90))
    checker = default_registry().checkers["occupancy"]
    gripper = PRESETS["panda"]
    model = checker.encode(sc.points_world, sc.T_world_camera[:3, 3])
    poses = grasp_like_poses(sc.points_world[sc.labels > 0], gripper, 60, np.random.default_rng(1))
    poses[:10, 2, 3] += 0.3  # some poses well above the table: free
    openings = np.random.default_rng(2).uniform(gripper.min_width, gripper.max_width, 60)  # every pose its own opening
    result = model.check(poses, gripper, openings)

    expected = np.zeros(len(poses), dtype=bool)
    for k, (T, opening) in enumerate(zip(poses, openings, strict=True)):
        q = gripper_query_points(gripper, float(opening), checker.spacing)
        occupancy = model.occupancy(q @ T[:3, :3].T + T[:3, 3]).max()
        expected[k] = occupancy >= checker.threshold
    expected |= model.observed.check(poses, gripper, openings).in_collision
    assert 0 < expected.sum() < len(poses), "the poses mix free and colliding ones"
    np.testing.assert_array_equal(result.in_collision, expected)
    assert np.all(result.score[expected] >= checker.threshold) and np.all(result.score[~expected] < checker.threshold)


def test_tip_first_orders_the_fingertips_first():
    from gacgn.planning.occupancy import gripper_query_template, tip_first

    q, side = gripper_query_template(PRESETS["panda"], 0.015)
    order = tip_first(q)
    assert sorted(order.tolist()) == list(range(len(q)))
    assert np.all(np.diff(q[order, 2]) <= 0)  # farthest along the approach (+z) first
    assert q[order[0], 2] == q[:, 2].max() and set(side[order[:8]]) == {-1.0, 1.0}  # both fingertips lead
    ties = order[q[order, 2] == q[order[0], 2]]
    assert np.all(np.diff(ties) > 0)  # ties keep the template's order


def test_a_start_scene_without_the_target_decodes_the_rest_and_tests_every_observed_point():
    """OccupancyScene.with_observed: the network's verdict is the encoding's (the scene without the target), the
    observed-point test is over every point given, the target's included; the encoding is shared, not redone."""
    import sys

    from gacgn.planning.collision import PointCloudScene

    sys.path.insert(0, str(WEIGHTS_DIR.parents[1] / "bench"))
    from bench_collision import grasp_like_poses

    sc = synthetic.table_scene(seed=1, resolution=(120, 90))
    checker = default_registry().checkers["occupancy"]
    gripper = PRESETS["panda"]
    target = sc.labels == 1
    rest = checker.encode(sc.points_world[~target], sc.T_world_camera[:3, 3])
    start = rest.with_observed(sc.points_world)
    assert start.planes is rest.planes and rest.observed is not start.observed
    poses = grasp_like_poses(sc.points_world[target], gripper, 60, np.random.default_rng(3))
    openings = np.full(len(poses), 0.5 * gripper.max_width)
    seen = PointCloudScene(sc.points_world, 1, 1).check(poses, gripper, openings).in_collision
    seen_rest = rest.observed.check(poses, gripper, openings).in_collision
    assert (seen & ~seen_rest).any(), "some poses hit only the target's observed points"
    result, rest_result = start.check(poses, gripper, openings), rest.check(poses, gripper, openings)
    np.testing.assert_array_equal(result.in_collision, seen | rest_result.in_collision)
    np.testing.assert_array_equal(result.score[~seen], rest_result.score[~seen])
