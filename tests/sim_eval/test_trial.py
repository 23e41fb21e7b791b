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
    # A successful grasp held the box still in the hand, set it down at its goal, opened and let go of it.
    done = next(o for o in outcomes if o.success)
    assert done.carry_shift < 0.01 and done.carry_turn_deg < 10 and done.place_shift < 0.01 and done.place_turn_deg < 10
    assert done.placed_position_error < 0.05 and done.placed_angle_error_deg < 30
    assert done.held_opening < done.opening
    assert done.released_opening > min(g.max_width, done.held_opening + 2 * tw.config.release_gap) - 2e-3
    assert not done.held_after_retreat
    # The scene is restored after every execution.
    np.testing.assert_allclose(p.getBasePositionAndOrientation(body, physicsClientId=sim.client)[0], pos, atol=1e-6)


def test_bounded_finger_speed_closes_on_an_object_and_squeezes(tmp_path):
    """move_fingers at the Panda hand's 0.05 m/s: the fingers take the travel's time, stop on a box held between
    them, and end pressing it with the force limit's worth (the unbounded squeeze after the speed-limited close)."""
    from gacgn.data.scenes import SceneConfig, Simulator
    from gacgn_sim_eval.robot import FINGER_SPEED, Robot

    sim = Simulator(tmp_path, SceneConfig())  # a world of its own: nothing else near the hand
    g = PRESETS["panda"]
    robot = Robot(sim.client, g)
    robot.set_opening(g.max_width)
    p.createMultiBody(0.0, p.createCollisionShape(p.GEOM_BOX, halfExtents=[0.02, 0.02, 0.02], physicsClientId=sim.client),
                            basePosition=robot.base_pose()[:3, 3] + robot.base_pose()[:3, 2] * (g.palm_height + 0.5 * g.finger_depth),
                            physicsClientId=sim.client)
    try:
        robot.command_fingers(0.0, speed=FINGER_SPEED)
        for _ in range(24):  # 0.1 s: about 5 mm per finger, not the whole 2 cm to the box
            p.stepSimulation(physicsClientId=sim.client)
        assert g.max_width - robot.opening() < 2 * 0.05 * 0.1 + 0.004
        robot.move_fingers(0.0)
        assert abs(robot.opening() - 0.04) < 0.004, robot.opening()  # stopped on the 4 cm box
        forces = [p.getJointState(robot.body, j, physicsClientId=sim.client)[3] for j in robot.fingers]
        assert min(abs(f) for f in forces) > 0.5 * 70.0, forces
    finally:
        sim.close()


def test_the_release_opens_by_the_gap_at_the_hands_speed_or_wide(tmp_path):
    """TrialWorld._release: gentle opens 2 cm per finger beyond where the fingers are (the default), wide opens them
    fully (the runs before it)."""
    import dataclasses

    from gacgn.data.scenes import SceneConfig, Simulator
    from gacgn_sim_eval.trial import RELEASES, TrialConfig, TrialWorld

    sim = Simulator(tmp_path, SceneConfig())
    g = PRESETS["panda_large"]
    specs = {s.object_id: s for s in objects.library()}
    model = objects.build_with_mass(specs["proc_box_035"])
    try:
        for name, want in (("gentle", lambda held: held + 2 * 0.02), ("wide", lambda held: g.max_width)):
            tw = TrialWorld(sim, [model], g, np.random.default_rng(3), dataclasses.replace(TrialConfig(), **RELEASES[name]))
            tw.robot.set_opening(0.03)
            held = tw.robot.opening()
            tw._release()
            assert abs(tw.robot.opening() - want(held)) < 0.003, (name, held, tw.robot.opening())
            for body in (*tw.objects, tw.robot.body):
                p.removeBody(body, physicsClientId=sim.client)
        assert RELEASES["gentle"] == {"release_speed": TrialConfig().release_speed, "release_gap": TrialConfig().release_gap}
    finally:
        sim.close()
