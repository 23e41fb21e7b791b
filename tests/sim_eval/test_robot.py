"""The simulated robot (gacgn_sim_eval.robot): the generated hand matches its spec."""

import numpy as np
import pybullet as p
import pytest

from gacgn.core.grippers import PRESETS
from gacgn_sim_eval.robot import Robot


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
        q = robot.kinematics.ik(target)
        assert q is not None
        robot.set_arm(q)
        np.testing.assert_allclose(robot.base_pose()[:3, 3], target[:3, 3], atol=0.005)
    finally:
        p.removeBody(robot.body, physicsClientId=sim.client)
