"""One grasp through the trial protocol (gacgn_sim_eval.trial)."""

import numpy as np
import pybullet as p

from gacgn.core.grippers import PRESETS
from gacgn.data import objects


def test_label_grasp_executes_in_simulation(world, tmp_path):
    """A label grasp of the free-standing box, checked by ground truth and executed with the arm."""
    from gacgn_sim_eval import methods
    from gacgn_sim_eval.trial import TrialWorld

    sim, _ = world
    specs = {s.object_id: s for s in objects.library()}
    model = objects.build_with_mass(specs["proc_box_035"])
    g = PRESETS["panda_large"]
    tw = TrialWorld(sim, [model], g, np.random.default_rng(3))
    assert tw.resting_alone() == [0]
    body = tw.objects[0]
    pos, quat = p.getBasePositionAndOrientation(body, physicsClientId=sim.client)
    from gacgn.core.transforms import pose_from_pq

    T_obj = pose_from_pq(pos, quat)
    labels = methods.object_labels(model, tmp_path, num_pairs=2000)
    T_base, openings, widths, depths, _ = methods.label_candidates(labels, T_obj, g)
    assert len(T_base) > 0 and (widths <= g.max_width).all() and (depths <= g.finger_depth).all()
    # Prefer top-down grasps (approach = -z): the arm reaches them from above.
    order = np.argsort(T_base[:, 2, 2])
    T_target = np.eye(4)
    T_target[:2, 3] = (-0.05, 0.12)
    outcomes = []
    for i in order[:8]:
        outcome = tw.execute(0, T_base[i], openings[i], T_target)
        outcomes.append(outcome)
        if outcome.success:
            break
    assert any(o.success for o in outcomes), [(o.failure, o.stage, o.position_error, o.angle_error_deg) for o in outcomes]
    # The scene is restored after every execution.
    np.testing.assert_allclose(p.getBasePositionAndOrientation(body, physicsClientId=sim.client)[0], pos, atol=1e-6)
