"""Ground-truth feasibility (gacgn_sim_eval.ground_truth) at start and goal."""

import numpy as np

from gacgn.core.grippers import PRESETS
from gacgn_sim_eval.ground_truth import GroundTruthChecker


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
