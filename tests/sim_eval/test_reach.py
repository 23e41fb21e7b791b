"""The grasp chain's reachability (gacgn_sim_eval.reach): both symmetries, the stage that fails, the reason."""

import numpy as np

from gacgn_sim_eval.reach import STAGES, ReachConfig, flipped, plan_chain


def test_flipped_is_the_same_grasp_turned_about_its_approach():
    rng = np.random.default_rng(0)
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=1).as_matrix()
    T[:3, 3] = rng.normal(size=3)
    F = flipped(T)
    np.testing.assert_allclose(F[:3, 2], T[:3, 2])  # same approach
    np.testing.assert_allclose(F[:3, 0], -T[:3, 0])  # closing axis reversed: the fingers swap
    np.testing.assert_allclose(F[:3, 3], T[:3, 3])
    np.testing.assert_allclose(flipped(F), T)


def _top_down(x: float, y: float, z: float, yaw: float) -> np.ndarray:
    T = np.eye(4)
    c, s = np.cos(yaw), np.sin(yaw)
    T[:3, :3] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = (x, y, z)
    return T


def test_chain_takes_the_twin_when_only_it_is_reachable(kin):
    """A top-down grasp whose wrist would pass its limit at the goal's yaw is executed as its 180 deg twin."""
    T_grasp = _top_down(0.0, 0.0, 0.25, 0.0)
    travel = {}
    for yaw in np.linspace(-np.pi, np.pi, 13):
        T_target = np.eye(4)
        T_target[:3, :3] = [[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]]
        chain, stage = plan_chain(kin, T_grasp, T_target, np.random.default_rng(0))
        assert chain is not None, f"yaw {np.degrees(yaw):.0f} deg unreachable at {stage}"
        travel[round(float(np.degrees(yaw)))] = (chain.flipped, chain.travel)
        for q in (chain.q_pre, *chain.approach, *chain.lift, chain.q_goal_pre, *chain.place):
            assert kin.within_limits(q)
        goal = T_target @ (flipped(T_grasp) if chain.flipped else T_grasp)
        np.testing.assert_allclose(kin.fk(chain.place[-1])[:3, 3], goal[:3, 3] - 0.005 * goal[:3, 2], atol=0.003)  # 5 mm short
    assert any(f for f, _ in travel.values()) and not all(f for f, _ in travel.values()), travel


def test_chain_reports_the_stage_it_fails_at(kin):
    below = _top_down(0.0, 0.0, 0.25, 0.0)
    below[:3, :3] = below[:3, :3] @ np.diag([1.0, -1.0, -1.0])  # approach from below, through the table
    below[:3, 3] = (1.5, 0.0, 0.2)  # and out of reach
    chain, stage = plan_chain(kin, below, np.eye(4), np.random.default_rng(0), ReachConfig(postures=2))
    assert chain is None and stage == "pre_grasp_ik"
    T_grasp = _top_down(0.1, 0.0, 0.2, 0.0)
    T_far = np.eye(4)
    T_far[0, 3] = 1.5  # the goal beyond reach
    chain, stage = plan_chain(kin, T_grasp, T_far, np.random.default_rng(0), ReachConfig(postures=2))
    assert chain is None and stage == "goal_ik" and stage in STAGES
    blocked, stage = plan_chain(kin, T_grasp, np.eye(4), np.random.default_rng(0), ReachConfig(postures=2), free=lambda q: False)
    assert blocked is None and stage == "pre_grasp_blocked"


def test_why_unreachable_names_the_geometry():
    from gacgn_sim_eval.reach import why_unreachable

    base = np.array([-0.45, 0.0, 0.0])
    up = _top_down(0.0, 0.0, 0.2, 0.0)
    up[:3, :3] = up[:3, :3] @ np.diag([1.0, -1.0, -1.0])
    assert why_unreachable(up, base) == "from_below"
    back = np.eye(4)
    back[:3, :3] = np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])  # approach -x: towards the base
    back[:3, 3] = (0.25, 0.0, 0.1)
    assert back[:3, 2] @ np.array([-1.0, 0, 0]) > 0.99 and why_unreachable(back, base) == "towards_base"
    far = _top_down(0.6, 0.3, 0.1, 0.0)
    assert why_unreachable(far, base) == "beyond_reach"
    assert why_unreachable(_top_down(0.0, 0.0, 0.2, 0.0), base) == "other"
