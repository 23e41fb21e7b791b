"""The simulated robot and the ground-truth feasibility checks."""

import numpy as np
import pybullet as p
import pytest
from gacgn_sim_eval.ground_truth import GroundTruthChecker
from gacgn_sim_eval.robot import Robot

from gacgn import objects
from gacgn.grippers import PRESETS
from gacgn.scenes import SceneConfig, Simulator


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    sim = Simulator(tmp_path_factory.mktemp("objects"), SceneConfig(drop_half_size=0.02))
    specs = {s.object_id: s for s in objects.library()}
    models = [objects.build_with_mass(specs["proc_box_000"])]
    settled = sim.settle(models, np.random.default_rng(0))
    yield sim, settled
    sim.close()


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_generated_hand_matches_its_spec(world, name):
    sim, _ = world
    g = PRESETS[name]
    robot = Robot(sim.client, g)
    try:
        assert robot.opening() == pytest.approx(g.max_width, abs=1e-6)
        lo, hi = p.getJointInfo(robot.body, robot.fingers[0], physicsClientId=sim.client)[8:10]
        assert (2 * lo, 2 * hi) == pytest.approx((g.min_width, g.max_width))
        # Finger inner faces at x = -+opening / 2 in the gripper base frame.
        aabb = p.getAABB(robot.body, robot.fingers[1], physicsClientId=sim.client)
        T = robot.base_pose()
        corners = np.array([[x, y, z] for x in (aabb[0][0], aabb[1][0]) for y in (aabb[0][1], aabb[1][1]) for z in (aabb[0][2], aabb[1][2])])
        local = (corners - T[:3, 3]) @ T[:3, :3]
        assert local[:, 2].max() == pytest.approx(g.palm_height + g.finger_depth, abs=0.01)
        # IK reaches a top-down pose above the table.
        target = np.eye(4)
        target[:3, :3] = np.diag([1.0, -1.0, -1.0])
        target[:3, 3] = (0.05, 0.05, 0.35)
        q = robot.inverse_kinematics(target)
        assert q is not None
        robot.set_arm(q)
        np.testing.assert_allclose(robot.base_pose()[:3, 3], target[:3, 3], atol=0.005)
    finally:
        p.removeBody(robot.body, physicsClientId=sim.client)


def test_ground_truth_start_and_goal(world):
    sim, settled = world
    g = PRESETS["panda_large"]
    checker = GroundTruthChecker(sim.client, g)
    box = sim.bodies[0]
    obstacles = [sim.table, box]
    top = float(settled.posed_meshes()[0].bounds[1, 2])
    down = np.eye(4)
    down[:3, :3] = np.diag([1.0, -1.0, -1.0])
    above = down.copy()
    above[:3, 3] = (*settled.poses[0][:2, 3], top + 0.3)
    inside = down.copy()
    inside[:3, 3] = (*settled.poses[0][:2, 3], top + g.palm_height + 0.5 * g.finger_depth)
    free = checker.check(above, g.max_width, obstacles, box, np.eye(4))
    assert free.start and free.goal
    hit = checker.check(inside, 0.0, obstacles, box, np.eye(4))
    assert not hit.start and box in hit.start_contacts
    # Moving the box 0.3 m down into the table makes the goal infeasible.
    T_target = np.eye(4)
    T_target[2, 3] = -0.3
    sunk = checker.check(above, g.max_width, obstacles, box, T_target)
    assert sunk.start and not sunk.goal and sim.table in sunk.goal_contacts
