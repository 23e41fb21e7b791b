"""Several grippers and targets per ProposeGrasps over gRPC: the same grasps as one call per question, the best
gripper, per-target errors and moves, the request errors and limits."""

from __future__ import annotations

import grpc
import numpy as np
import pytest
from gacgn_client import codec
from gacgn_client.pb import grasp_planner_pb2 as pb

from tests.conftest import camera_frame_request
from tests.server.test_errors import INVALID, assert_error, call_error, propose_request

GRIPPERS = ["panda", "panda_large", "robotiq_2f_140"]


def moved(dx: float, dy: float) -> np.ndarray:
    T = np.eye(4)
    T[:2, 3] = dx, dy
    return T


@pytest.mark.parametrize("backend", ["gacgn", "geometric"])
def test_several_grippers_same_as_one_call_each(client, table_scene, backend):
    kwargs = camera_frame_request(table_scene)
    points, mask = kwargs.pop("points"), kwargs.pop("mask")
    many = client.propose_many(points, [mask], GRIPPERS, moved(0.0, -0.25), seed=4, max_grasps=6, backend=backend, **kwargs)
    answer = many.targets[0]
    assert [p.gripper_name for p in answer.plans] == GRIPPERS and not answer.error_reason
    assert {"decode", "candidates", "encode_wait", "encode"} <= set(many.timings_ms) and many.request_id
    for name, plan in zip(GRIPPERS, answer.plans, strict=True):
        one = client.propose_grasps(points, mask, moved(0.0, -0.25), gripper=name, seed=4, max_grasps=6, backend=backend, **kwargs)
        np.testing.assert_allclose(plan.grasps.base_poses, one.base_poses, atol=1e-12)
        np.testing.assert_array_equal(plan.grasps.scores, one.scores)
        assert plan.grasps.rejected == one.rejected
        assert plan.grasps_found == len(one) and plan.feasible == (len(one) > 0)
        assert set(plan.grasps.timings_ms) == {"filter", "collision"}
    found = [p for p in answer.plans if p.grasps_found]
    assert found, "some gripper grasps the box"
    best = max(found, key=lambda p: p.best_score)
    assert answer.best.best_score == best.best_score and answer.best_gripper_name == answer.plans[answer.best_gripper].gripper_name


def test_best_gripper(client, table_scene):
    kwargs = camera_frame_request(table_scene)
    choice = client.best_gripper(kwargs.pop("points"), kwargs.pop("mask"), GRIPPERS, moved(0.0, -0.25), max_grasps=4, **kwargs)
    assert choice.name in GRIPPERS and GRIPPERS[choice.index] == choice.name
    assert len(choice.grasps) == choice.plans[choice.index].grasps_found > 0
    assert choice.plans[choice.index].best_score == max(p.best_score for p in choice.plans if p.feasible)


def test_several_targets_with_their_own_moves(client, table_scene):
    kwargs = camera_frame_request(table_scene)
    points, _ = kwargs.pop("points"), kwargs.pop("mask")
    masks = [table_scene.mask(0), np.zeros(len(points), bool), table_scene.mask(1)]
    many = client.propose_many(points, masks, ["panda", "robotiq_2f_140"], T_targets=[moved(0.0, -0.25), None, None],
                               backend="geometric", max_grasps=4, seed=2, **kwargs)
    first, empty, third = many.targets
    assert (empty.error_reason, empty.error_field, empty.plans, empty.best_gripper) == ("EMPTY_MASK", "targets[1].mask", [], -1)
    assert first.plans and third.plans and not first.error_reason
    one = client.propose_grasps(points, masks[2], None, gripper="robotiq_2f_140", backend="geometric", max_grasps=4, seed=2, **kwargs)
    np.testing.assert_allclose(third.plans[1].grasps.base_poses, one.base_poses, atol=1e-12)
    plan = first.plans[0].grasps
    assert len(plan) > 0
    np.testing.assert_allclose(plan.goal_base_poses, moved(0.0, -0.25) @ plan.base_poses, atol=1e-9)
    np.testing.assert_allclose(third.plans[0].grasps.goal_base_poses, third.plans[0].grasps.base_poses, atol=1e-9)


def test_single_question_form_fills_both_places(client, table_scene):
    grasps = client.propose_grasps(**camera_frame_request(table_scene), gripper="panda", max_grasps=3, backend="geometric")
    assert len(grasps) > 0 and {"filter", "collision"} <= set(grasps.timings_ms)


def test_shared_move_applies_to_targets_without_their_own(client, table_scene):
    kwargs = camera_frame_request(table_scene)
    points, mask = kwargs.pop("points"), kwargs.pop("mask")
    many = client.propose_many(points, [mask], ["panda"], moved(0.0, -0.25), backend="geometric", max_grasps=2, **kwargs)
    g = many.targets[0].plans[0].grasps
    assert len(g) > 0
    np.testing.assert_allclose(g.goal_base_poses, moved(0.0, -0.25) @ g.base_poses, atol=1e-9)


def test_gripper_and_grippers_conflict(running_server):
    request = propose_request()
    request.grippers.add(preset="panda")
    assert_error(call_error(running_server, "ProposeGrasps", request), INVALID, "grippers", "CONFLICTING_FIELDS")
    request = propose_request(gripper=None)
    assert_error(call_error(running_server, "ProposeGrasps", request), INVALID, "gripper", "MISSING_FIELD")


def test_target_mask_and_targets_conflict(running_server):
    request = propose_request()
    request.targets.add(mask=request.target_mask)
    assert_error(call_error(running_server, "ProposeGrasps", request), INVALID, "targets", "CONFLICTING_FIELDS")


def test_bad_entries_are_named(running_server):
    request = propose_request(gripper=None)
    request.grippers.add(preset="panda")
    request.grippers.add(preset="no_such_gripper")
    err = call_error(running_server, "ProposeGrasps", request)
    assert_error(err, INVALID, "grippers[1].preset", "UNKNOWN_PRESET")
    request = propose_request(target_mask=None)
    request.targets.add(mask=codec.encode_tensor(np.ones(3, bool)))
    assert_error(call_error(running_server, "ProposeGrasps", request), INVALID, "targets[0].mask", "MASK_LENGTH_MISMATCH")
    request = propose_request(target_mask=None)
    points = codec.decode_tensor(request.points, "points")
    request.targets.add(mask=codec.encode_tensor(np.ones(len(points), bool)),
                        target_transform=codec.encode_transform(np.diag([2.0, 1.0, 1.0, 1.0])))
    assert_error(call_error(running_server, "ProposeGrasps", request), INVALID, "targets[0].target_transform", "NOT_RIGID")


def test_limits_on_grippers_and_targets(running_server, server_config, client):
    request = propose_request(gripper=None)
    for _ in range(server_config.max_grippers + 1):
        request.grippers.add(preset="panda")
    err = call_error(running_server, "ProposeGrasps", request)
    assert_error(err, grpc.StatusCode.RESOURCE_EXHAUSTED, "grippers", "TOO_MANY_GRIPPERS")
    request = propose_request(target_mask=None)
    mask = codec.encode_tensor(np.ones(len(codec.decode_tensor(request.points, "points")), bool))
    for _ in range(server_config.max_targets + 1):
        request.targets.add(mask=mask)
    err = call_error(running_server, "ProposeGrasps", request)
    assert_error(err, grpc.StatusCode.RESOURCE_EXHAUSTED, "targets", "TOO_MANY_TARGETS")
    limits = client.server_info().limits
    assert (limits.max_grippers, limits.max_targets) == (server_config.max_grippers, server_config.max_targets)


def test_raw_response_layout(running_server):
    """A request in the new form leaves the single-question fields empty and answers in `targets`."""
    request = propose_request(gripper=None)
    request.grippers.add(preset="panda")
    request.grippers.add(preset="robotiq_2f_140")
    request.backend = "geometric"
    with grpc.insecure_channel(f"127.0.0.1:{running_server.port}") as channel:
        from gacgn_client.pb import grasp_planner_pb2_grpc as pb_grpc

        response = pb_grpc.GraspPlannerServiceStub(channel).ProposeGrasps(request, timeout=60)
    assert not response.grasps and not response.HasField("gripper")
    assert len(response.targets) == 1 and [p.gripper.name for p in response.targets[0].plans] == ["panda", "robotiq_2f_140"]
    assert isinstance(response.targets[0], pb.TargetPlans)
