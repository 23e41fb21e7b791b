"""Several grippers and targets per call (gacgn.planning.planner.plan_many) against the same questions asked one by
one, and the choice of the best gripper (gacgn.planning.choice)."""

import dataclasses

import numpy as np
import pytest

from gacgn.core.errors import InvalidInput
from gacgn.core.grippers import PRESETS
from gacgn.planning.backends import default_registry
from gacgn.planning.choice import PlanSummary, best_gripper, summarize
from gacgn.planning.planner import PlanOptions, PlanTarget, Scene, plan_grasps, plan_many

GRIPPERS = [PRESETS["panda"], PRESETS["panda_large"], PRESETS["robotiq_2f_140"]]


def move(dx: float, dy: float) -> np.ndarray:
    T = np.eye(4)
    T[:2, 3] = dx, dy
    return T


def assert_same_plan(a, b) -> None:
    assert len(a.grasps) == len(b.grasps)
    np.testing.assert_array_equal(a.grasps.T_world_base, b.grasps.T_world_base)
    np.testing.assert_array_equal(a.grasps.scores, b.grasps.scores)
    np.testing.assert_array_equal(a.grasps.goal_score, b.grasps.goal_score)
    assert a.rejected == b.rejected
    assert (a.start_checked, a.goal_checked) == (b.start_checked, b.goal_checked)


@pytest.fixture(scope="module")
def registry():
    return default_registry()


@pytest.mark.parametrize("backend", ["gacgn", "geometric"])
def test_several_grippers_give_each_gripper_its_own_plan(table_scene, registry, backend):
    generator, checker = registry.backend(backend), registry.checker("")
    options = PlanOptions(max_grasps=8, seed=3)
    T = move(0.0, -0.25)
    many = plan_many(table_scene.points_world, table_scene.T_world_camera[:3, 3], [PlanTarget(table_scene.mask(0), T)], GRIPPERS,
                     generator, checker, options)
    assert many.errors == [None] and list(many.timings_ms) == ["candidates", "encode_wait"]
    scene = Scene.create(table_scene.points_world, table_scene.mask(0), table_scene.T_world_camera[:3, 3])
    for gripper, result in zip(GRIPPERS, many.plans[0], strict=True):
        assert_same_plan(result, plan_grasps(scene, T, gripper, generator, checker, options))
    assert sum(len(r.grasps) for r in many.plans[0]) > 0


def test_several_targets_match_one_by_one_where_the_backend_allows(table_scene, registry):
    """The geometric backend samples each target on its own, so each target's plans are those of a call for it alone."""
    generator, checker = registry.backend("geometric"), registry.checker("")
    options = PlanOptions(max_grasps=5, seed=1)
    targets = [PlanTarget(table_scene.mask(0), move(0.0, -0.25)), PlanTarget(table_scene.mask(1), np.eye(4))]
    many = plan_many(table_scene.points_world, table_scene.T_world_camera[:3, 3], targets, GRIPPERS[:2], generator, checker, options)
    for t, target in enumerate(targets):
        scene = Scene.create(table_scene.points_world, target.mask, table_scene.T_world_camera[:3, 3])
        for g, gripper in enumerate(GRIPPERS[:2]):
            assert_same_plan(many.plans[t][g], plan_grasps(scene, target.T_target, gripper, generator, checker, options))
    assert all(len(many.plans[t][0].grasps) > 0 for t in range(2))


def test_learned_backend_answers_every_target_from_one_pass(table_scene, registry, monkeypatch):
    generator, checker = registry.backend("gacgn"), registry.checker("")
    calls = []
    predict = generator.predict
    monkeypatch.setattr(generator, "predict", lambda net_input: calls.append(1) or predict(net_input))
    targets = [PlanTarget(table_scene.mask(0), move(0.0, -0.25)), PlanTarget(table_scene.mask(1), np.eye(4)),
               PlanTarget(table_scene.mask(2), np.eye(4))]
    many = plan_many(table_scene.points_world, table_scene.T_world_camera[:3, 3], targets, GRIPPERS, generator, checker,
                     PlanOptions(max_grasps=5))
    assert len(calls) == 1, "one network pass for three targets and three grippers"
    for t in range(3):
        mask = table_scene.mask(t)
        for result in many.plans[t]:
            contacts = result.grasps.contacts
            dist = np.linalg.norm(contacts[:, None] - table_scene.points_world[mask][None], axis=2).min(axis=1)
            assert np.all(dist < 1e-6), "each target's grasps lie on it"
    assert all(len(many.plans[t][2].grasps) > 0 for t in range(3))


def test_a_target_that_selects_nothing_fails_alone(table_scene, registry):
    generator = registry.backend("geometric")
    targets = [PlanTarget(np.zeros(len(table_scene.points_world), bool), np.eye(4)), PlanTarget(table_scene.mask(0), np.eye(4))]
    many = plan_many(table_scene.points_world, table_scene.T_world_camera[:3, 3], targets, GRIPPERS[:1], generator, None,
                     PlanOptions(max_grasps=3, check_start=False, check_goal=False))
    assert isinstance(many.errors[0], InvalidInput) and many.errors[0].field == "targets[0].mask"
    assert many.errors[0].reason == "EMPTY_MASK" and many.plans[0] == []
    assert many.errors[1] is None and len(many.plans[1][0].grasps) == 3


def test_errors_name_the_entry_at_fault(table_scene, registry):
    bad = dataclasses.replace(PRESETS["panda"], max_width=-1.0)
    targets = [PlanTarget(table_scene.mask(0), np.eye(4)), PlanTarget(table_scene.mask(1), np.diag([2.0, 1.0, 1.0, 1.0]))]
    with pytest.raises(InvalidInput) as e:
        plan_many(table_scene.points_world, table_scene.T_world_camera[:3, 3], targets, GRIPPERS, registry.backend("geometric"), None)
    assert e.value.field == "targets[1].target_transform"
    with pytest.raises(InvalidInput) as e:
        plan_many(table_scene.points_world, table_scene.T_world_camera[:3, 3], targets[:1], [GRIPPERS[0], bad],
                  registry.backend("geometric"), None)
    assert e.value.field.startswith("grippers[1]")


def summary(found: int, best: float, checked: bool = True) -> PlanSummary:
    return PlanSummary(found, best, 0.0, 0.0, checked, checked)


def test_best_gripper_prefers_feasible_then_score_then_count_then_order():
    assert best_gripper([summary(0, 0.0), summary(0, 0.0)]) == -1
    assert best_gripper([summary(3, 0.4), summary(1, 0.7), summary(5, 0.7)]) == 2
    assert best_gripper([summary(2, 0.5), summary(2, 0.5)]) == 0
    assert best_gripper([summary(0, 0.0), summary(4, 0.2)]) == 1
    assert best_gripper([summary(4, 0.9, checked=False), summary(1, 0.1)]) == 1, "a checked plan beats an unchecked one"
    assert not summary(2, 0.5, checked=False).feasible and summary(2, 0.5).feasible


def test_summary_of_a_plan(table_scene, registry):
    scene = Scene.create(table_scene.points_world, table_scene.mask(0), table_scene.T_world_camera[:3, 3])
    result = plan_grasps(scene, move(0.0, -0.25), PRESETS["panda"], registry.backend("geometric"), registry.checker(""),
                         PlanOptions(max_grasps=4, seed=0))
    s = summarize(result)
    assert s.grasps_found == len(result.grasps) > 0 and s.feasible
    assert s.best_score == pytest.approx(float(result.grasps.scores.max()))
    assert s.best_goal_score == pytest.approx(float(result.grasps.goal_score[0]))


def test_the_pairs_answer_the_same_on_any_number_of_lanes(table_scene, registry):
    """Two targets x three grippers walked on one lane and on four (gacgn.planning.lanes): the same plans, in the same
    places, the robot's reach included."""
    from gacgn.planning.robots import make_robot

    generator, checker = registry.backend("gacgn"), registry.checker("")
    options = PlanOptions(max_grasps=6, seed=2)
    targets = [PlanTarget(table_scene.mask(0), move(0.0, -0.25)), PlanTarget(table_scene.mask(2), move(0.1, 0.0))]
    T_world_robot = np.eye(4)
    T_world_robot[:3, 3] = (-0.45, 0.0, 0.0)
    robot = make_robot("panda", T_world_robot=T_world_robot)
    args = (table_scene.points_world, table_scene.T_world_camera[:3, 3], targets, GRIPPERS, generator, checker, options, robot)
    one, four = plan_many(*args, lanes=1), plan_many(*args, lanes=4)
    for t in range(len(targets)):
        for a, b in zip(one.plans[t], four.plans[t], strict=True):
            assert_same_plan(a, b)
            np.testing.assert_array_equal(a.grasps.q_grasp, b.grasps.q_grasp)
    assert sum(len(r.grasps) for row in one.plans for r in row) > 0
