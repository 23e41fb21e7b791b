"""The arm's kinematics (gacgn_sim_eval.kinematics, on pinocchio): FK against PyBullet, IK within limits, straight moves."""

import numpy as np
import pybullet as p

from gacgn.core.grippers import PRESETS
from gacgn_sim_eval.robot import HOME, Robot


def _angle_deg(A: np.ndarray, B: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(A[:3, :3].T @ B[:3, :3]) - 1) / 2, -1, 1))))


def test_forward_kinematics_matches_pybullet():
    client = p.connect(p.DIRECT)
    try:
        for name in sorted(PRESETS):
            robot = Robot(client, PRESETS[name])
            rng = np.random.default_rng(1)
            for _ in range(5):
                q = rng.uniform(robot.lower, robot.upper)
                robot.set_arm(q)
                np.testing.assert_allclose(robot.kinematics.fk(q), robot.base_pose(), atol=1e-5)
            assert robot.kinematics.dof == 7
            np.testing.assert_allclose(robot.kinematics.lower, robot.lower)
    finally:
        p.disconnect(client)


def test_ik_solves_reachable_poses_within_limits(kin):
    rng = np.random.default_rng(0)
    solved = 0
    for i in range(40):
        q_true = rng.uniform(kin.lower, kin.upper)
        T = kin.fk(q_true)
        q = kin.ik(T, rng=np.random.default_rng(i))
        if q is None:
            continue
        solved += 1
        assert kin.within_limits(q)
        reached = kin.fk(q)
        assert np.linalg.norm(reached[:3, 3] - T[:3, 3]) < kin.config.position_tolerance
        assert _angle_deg(reached, T) < kin.config.angle_tolerance_deg
    assert solved >= 36, f"only {solved} of 40 reachable poses solved"


def test_ik_prefers_the_seed_and_refuses_unreachable_poses(kin):
    T = kin.fk(HOME)
    np.testing.assert_allclose(kin.ik(T), HOME, atol=1e-9)  # home is its own first start
    far = T.copy()
    far[:3, 3] = (2.0, 0.0, 0.5)  # 2.4 m from the base: beyond the Panda's ~0.86 m reach
    assert kin.ik(far, rng=np.random.default_rng(0), restarts=3) is None


def test_ik_restarts_differ_between_generators(kin):
    starts_a = list(kin.starts(None, np.random.default_rng(1)))
    starts_b = list(kin.starts(None, np.random.default_rng(2)))
    np.testing.assert_allclose(starts_a[0], starts_b[0])  # both begin at home
    assert not np.allclose(starts_a[1], starts_b[1])


def test_straight_line_is_straight_and_continuous(kin):
    T0 = kin.fk(HOME)
    T1 = T0.copy()
    T1[2, 3] -= 0.1
    path = kin.straight_line(HOME, T1)
    assert path is not None and len(path) >= 10
    steps = np.abs(np.diff(np.asarray(path), axis=0)).max()
    assert steps < 0.25
    for q in path:
        tip = kin.fk(q)
        assert abs(tip[0, 3] - T0[0, 3]) < 0.003 and abs(tip[1, 3] - T0[1, 3]) < 0.003  # stays on the vertical line
    np.testing.assert_allclose(kin.fk(path[-1])[:3, 3], T1[:3, 3], atol=0.003)


def test_trac_ik_option_solves_within_the_limits(kin):
    """IKConfig(solver="trac_ik"): TRAC-IK's answers pass the same tolerance and limit checks."""
    import dataclasses

    from gacgn_sim_eval.kinematics import ArmKinematics, IKConfig
    from gacgn_sim_eval.robot import ROBOT_BASE, robot_urdf

    trac = ArmKinematics(robot_urdf(PRESETS["panda"]), "gripper_base", ["finger_left_joint", "finger_right_joint"], ROBOT_BASE, HOME,
                         dataclasses.replace(IKConfig(), solver="trac_ik"))
    rng = np.random.default_rng(4)
    for _ in range(10):
        T = kin.fk(rng.uniform(kin.lower, kin.upper))
        q = trac.ik(T, rng=rng)
        assert q is not None and trac.within_limits(q)
        assert np.linalg.norm(kin.fk(q)[:3, 3] - T[:3, 3]) < trac.config.position_tolerance


def test_reaches_is_a_plain_bool(kin):
    """ArmKinematics.reaches answers bool (bench_ik sums and writes its answers as JSON)."""
    import json

    T = kin.fk(HOME)
    assert type(kin.reaches(HOME, T)) is bool and kin.reaches(HOME, T)
    far = T.copy()
    far[0, 3] += 0.01
    assert kin.reaches(HOME, far) is False
    json.dumps({"solved": sum([kin.reaches(HOME, T), kin.reaches(HOME, far)])})
