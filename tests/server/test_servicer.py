"""The in-process server end to end through the Python client: grasps, collision checks, info, health, reflection."""

from __future__ import annotations

import grpc
import numpy as np
import pytest
from gacgn_client import GraspPlannerClient, GraspPlannerError
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc

from gacgn.core.grippers import PRESETS
from gacgn.core.transforms import check_rigid_batch
from gacgn.planning.backends import default_registry
from gacgn_server.app import SERVICE_NAME, create_server, mark_ready
from tests.conftest import camera_frame_request


def test_propose_grasps_camera_frame(client, table_scene):
    grasps = client.propose_grasps(**camera_frame_request(table_scene), gripper="panda", seed=1, backend="geometric")
    assert 0 < len(grasps) <= 20
    check_rigid_batch(grasps.grasp_poses, "grasp_poses")
    check_rigid_batch(grasps.base_poses, "base_poses")
    # Contacts come back in the world frame (camera_pose given), on the target object.
    target = table_scene.points_world[table_scene.mask(0)]
    dist = np.linalg.norm(grasps.contacts[:, None] - target[None], axis=2).min(axis=1)
    assert dist.max() < 1e-4
    assert grasps.start_checked and grasps.goal_checked and grasps.collision_checker == default_registry().default_checker
    assert grasps.backend == "geometric" and grasps.request_id
    assert set(grasps.timings_ms) >= {"decode", "candidates", "filter", "collision", "encode"}
    assert grasps.rejected["candidates"] >= len(grasps)
    assert np.all(grasps.widths <= PRESETS["panda"].max_width)


def test_world_frame_equals_camera_frame(client, table_scene):
    kwargs = camera_frame_request(table_scene)
    a = client.propose_grasps(**kwargs, gripper="panda", seed=2, backend="geometric")
    b = client.propose_grasps(
        table_scene.points_world, table_scene.mask(0), gripper="panda", seed=2, backend="geometric",
        camera_pose=table_scene.T_world_camera, points_in_world=True,
    )
    # Float32 round-off between the frames can flip near-ties, so compare the grasp sets, not their order.
    assert len(a) == len(b) > 0
    gap = np.linalg.norm(a.grasp_poses[:, None, :3, 3] - b.grasp_poses[None, :, :3, 3], axis=2).min(axis=1)
    assert np.mean(gap < 0.01) >= 0.8


def test_goal_poses_follow_target_transform(client, table_scene):
    T_target = np.eye(4)
    T_target[:3, :3] = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    T_target[:3, 3] = (0.0, -0.25, 0.0)
    grasps = client.propose_grasps(**camera_frame_request(table_scene), T_target=T_target, gripper="panda_large")
    assert len(grasps) > 0
    np.testing.assert_allclose(grasps.goal_grasp_poses, T_target @ grasps.grasp_poses, atol=1e-9)
    np.testing.assert_allclose(grasps.goal_base_poses, T_target @ grasps.base_poses, atol=1e-9)
    # base = tcp @ Trans(0, 0, -(palm_height + s)): same axes, behind the TCP along -z.
    g = PRESETS["panda_large"]
    offset = np.einsum("kij,kj->ki", np.linalg.inv(grasps.base_poses), np.c_[grasps.contacts, np.ones(len(grasps))])
    assert np.all(offset[:, 2] >= g.palm_height - 1e-9)


def test_custom_gripper_spec(client, table_scene):
    spec = {**PRESETS["panda"].as_dict(), "name": "wide_panda", "max_width": 0.15}
    grasps = client.propose_grasps(**camera_frame_request(table_scene), gripper=spec, max_grasps=40, backend="geometric")
    assert np.any(grasps.widths > 0.1), "the 12 cm side fits a 15 cm gripper"


def test_collision_checks_none(client, table_scene):
    grasps = client.propose_grasps(**camera_frame_request(table_scene), gripper="panda", collision_checks="none")
    assert not grasps.start_checked and not grasps.goal_checked and grasps.collision_checker == ""


def test_score_threshold(client, table_scene):
    grasps = client.propose_grasps(**camera_frame_request(table_scene), gripper="panda", score_threshold=0.6)
    assert np.all(grasps.scores >= 0.6)


def test_check_collision_agrees_with_geometry(client, table_scene):
    g = PRESETS["panda"]
    top = table_scene.points_world[table_scene.mask(0)][:, 2].max()
    free = np.eye(4)
    free[:3, :3] = np.diag([1.0, -1.0, -1.0])  # approach straight down
    free[:3, 3] = (0.0, 0.0, top + 0.3 + g.palm_height + g.finger_depth)
    hit = free.copy()
    hit[2, 3] = top + g.palm_height + 0.5 * g.finger_depth  # fingers inside the box
    result = client.check_collision(
        table_scene.points_world, np.stack([free, hit]), "panda",
        camera_pose=table_scene.T_world_camera, points_in_world=True,
    )
    assert result.in_collision.tolist() == [False, True]
    assert result.scores[1] > result.scores[0]
    ignored = client.check_collision(
        table_scene.points_world, hit[None], "panda", ignore_mask=table_scene.mask(0),
        camera_pose=table_scene.T_world_camera, points_in_world=True, opening_width=0.08,
    )
    assert ignored.in_collision.tolist() == [False]


def test_per_pose_openings_answer_as_one_call_per_opening(client, table_scene):
    """CheckCollision with (K,) openings gives each pose the result of a call at its own opening; a closed gripper
    (0) is a real opening, and `openings=None` is the maximum as opening_width = 0 was."""
    g = PRESETS["panda"]
    rng = np.random.default_rng(3)
    centre = table_scene.points_world[table_scene.mask(0)].mean(axis=0)
    poses = np.repeat(np.eye(4)[None], 12, axis=0)
    poses[:, :3, :3] = np.diag([1.0, -1.0, -1.0])
    poses[:, :3, 3] = centre + np.c_[rng.uniform(-0.05, 0.05, (12, 2)), rng.uniform(0.02, 0.15, 12)]
    openings = np.r_[0.0, rng.uniform(0.0, g.max_width, 10), g.max_width]
    kwargs = dict(camera_pose=table_scene.T_world_camera, points_in_world=True)
    together = client.check_collision(table_scene.points_world, poses, "panda", openings=openings, **kwargs)
    one_by_one = [client.check_collision(table_scene.points_world, poses[k : k + 1], "panda", openings=openings[k], **kwargs)
                  for k in range(len(poses))]
    assert together.in_collision.tolist() == [c.in_collision[0] for c in one_by_one]
    np.testing.assert_allclose(together.scores, [c.scores[0] for c in one_by_one], atol=1e-6)
    assert len(set(together.in_collision.tolist())) == 2, "the poses cover free and colliding cases"
    widest = client.check_collision(table_scene.points_world, poses, "panda", **kwargs)
    legacy = client.check_collision(table_scene.points_world, poses, "panda", opening_width=g.max_width, **kwargs)
    assert widest.in_collision.tolist() == legacy.in_collision.tolist()
    with pytest.raises(ValueError, match="one per pose"):
        client.check_collision(table_scene.points_world, poses, "panda", openings=openings[:3], **kwargs)


def test_body_mesh_collides_where_the_boxes_do_not(client, table_scene):
    """A wrist camera beside the palm (a closed mesh sent with the gripper): a pose whose fingers and palm
    clear an object but whose camera goes through it collides with both checkers, only with the mesh."""
    from tests.core.test_grippers import wrist_camera

    g = PRESETS["panda"]
    camera = wrist_camera(g)
    pose = np.eye(4)
    pose[:3, 3] = (0.3, 0.3, 0.2)
    rng = np.random.default_rng(0)
    centre = pose[:3, 3] + camera.centroid
    blob = centre + rng.uniform(-0.008, 0.008, (300, 3))  # observed points inside the camera's volume
    points = np.concatenate([table_scene.points_world, blob]).astype(np.float32)
    spec = {**g.as_dict(), "name": "panda_with_camera", "body_mesh": camera}
    for checker in ("pointcloud", "occupancy"):
        kwargs = dict(camera_pose=table_scene.T_world_camera, points_in_world=True, collision_checker=checker)
        plain = client.check_collision(points, pose[None], g.as_dict(), **kwargs)
        with_mesh = client.check_collision(points, pose[None], spec, **kwargs)
        assert plain.in_collision.tolist() == [False], checker
        assert with_mesh.in_collision.tolist() == [True], checker


def test_server_info(client):
    info = client.server_info()
    assert info.version
    names = {b.name for b in info.backends}
    assert "geometric" in names
    assert [b.name for b in info.backends if b.is_default] == ["gacgn" if "gacgn" in names else "geometric"]
    checkers = [c.name for c in info.collision_checkers]
    assert [c.name for c in info.collision_checkers if c.is_default] == ["occupancy" if "occupancy" in checkers else "pointcloud"]
    presets = {p.name: p for p in info.gripper_presets}
    assert set(presets) == set(PRESETS)
    assert presets["robotiq_2f_140"].max_width == pytest.approx(0.14)
    assert info.limits.max_points > 0 and info.limits.max_message_bytes > 0


def test_health_serving(running_server):
    with grpc.insecure_channel(f"127.0.0.1:{running_server.port}") as channel:
        stub = health_pb2_grpc.HealthStub(channel)
        for service in ("", SERVICE_NAME):
            reply = stub.Check(health_pb2.HealthCheckRequest(service=service), timeout=5)
            assert reply.status == health_pb2.HealthCheckResponse.SERVING


def test_reflection_lists_services(running_server):
    with grpc.insecure_channel(f"127.0.0.1:{running_server.port}") as channel:
        stub = reflection_pb2_grpc.ServerReflectionStub(channel)
        replies = stub.ServerReflectionInfo(iter([reflection_pb2.ServerReflectionRequest(list_services="")]), timeout=5)
        names = {s.name for reply in replies for s in reply.list_services_response.service}
    assert {SERVICE_NAME, "grpc.health.v1.Health"} <= names


def test_not_ready_is_unavailable_and_client_retries(server_config, table_scene):
    import dataclasses
    import threading

    config = dataclasses.replace(server_config, port=0)
    running = create_server(config, ready=False)
    try:
        target = f"127.0.0.1:{running.port}"
        with grpc.insecure_channel(target) as channel:
            reply = health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(service=""), timeout=5)
            assert reply.status == health_pb2.HealthCheckResponse.NOT_SERVING
        with GraspPlannerClient(target, retries=0) as client, pytest.raises(GraspPlannerError) as e:
            client.server_info()
        assert e.value.code == grpc.StatusCode.UNAVAILABLE and e.value.reason == "NOT_READY"
        # A client with retries rides out the warm-up.
        threading.Timer(0.3, mark_ready, args=(running, config)).start()
        with GraspPlannerClient(target, retries=6, backoff_s=0.1) as client:
            assert client.server_info().version
    finally:
        running.stop(0).wait()


def test_client_validates_before_sending(client):
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        client.propose_grasps(np.zeros((10, 2)), np.ones(10, bool))
    with pytest.raises(ValueError, match="mask"):
        client.propose_grasps(np.zeros((10, 3)), np.ones(9, bool))
    with pytest.raises(ValueError, match="collision_checks"):
        client.propose_grasps(np.zeros((10, 3)), np.ones(10, bool), collision_checks="sometimes")


def test_concurrent_calls(running_server, table_scene):
    from concurrent.futures import ThreadPoolExecutor

    def one(seed: int) -> int:
        with GraspPlannerClient(f"127.0.0.1:{running_server.port}") as c:
            return len(c.propose_grasps(**camera_frame_request(table_scene), gripper="panda", seed=seed, backend="geometric"))

    with ThreadPoolExecutor(4) as pool:
        assert all(n > 0 for n in pool.map(one, range(4)))


def test_healthcheck_command_reports_serving_and_failure(running_server):
    """`gacgn-healthcheck` (the image's HEALTHCHECK): exit 0 on SERVING, 1 when nothing answers."""
    import pathlib
    import subprocess
    import sys

    exe = pathlib.Path(sys.executable).with_name("gacgn-healthcheck")
    ok = subprocess.run([str(exe), "--address", f"127.0.0.1:{running_server.port}"], capture_output=True, text=True, timeout=30)
    assert ok.returncode == 0 and "SERVING" in ok.stdout
    env = {"GACGN_PORT": "1", "PATH": ""}
    down = subprocess.run([str(exe), "--timeout", "1"], capture_output=True, text=True, timeout=30, env=env)
    assert down.returncode == 1 and "localhost:1" in down.stdout and "UNAVAILABLE" in down.stdout


def test_propose_with_the_panda_returns_reachable_grasps_and_joints(client, table_scene):
    from gacgn.planning.arm import Tolerance
    from gacgn.planning.panda_ik import T_FLANGE_HAND, panda_arm

    base = np.eye(4)
    base[:3, 3] = (-0.45, 0.0, 0.0)
    T_target = np.eye(4)
    T_target[:3, 3] = (-0.15, -0.15, 0.0)
    robot = {"preset": "panda", "T_world_robot": base}
    grasps = client.propose_grasps(**camera_frame_request(table_scene), T_target=T_target, backend="geometric", robot=robot,
                                   max_grasps=5)
    assert len(grasps) > 0 and grasps.joint_names == tuple(f"panda_joint{i}" for i in range(1, 8))
    arm = panda_arm()
    to_flange = lambda T: np.linalg.inv(base) @ T @ np.linalg.inv(T_FLANGE_HAND)  # noqa: E731
    assert Tolerance().met(arm.fk(grasps.grasp_joint_positions), to_flange(grasps.base_poses)).all()
    assert Tolerance().met(arm.fk(grasps.goal_joint_positions), to_flange(grasps.goal_base_poses)).all()
    assert "reach" in grasps.timings_ms and {"unreachable_start", "unreachable_goal"} <= set(grasps.rejected)
    plain = client.propose_grasps(**camera_frame_request(table_scene), T_target=T_target, backend="geometric", max_grasps=5)
    assert plain.grasp_joint_positions.shape == (len(plain), 0) and not plain.flipped.any() and plain.joint_names == ()


def test_server_info_lists_robot_presets(client):
    presets = {p.name: p for p in client.server_info().robot_presets}
    assert set(presets) == {"panda"}
    panda = presets["panda"]
    assert len(panda.joint_names) == len(panda.lower_limits) == len(panda.upper_limits) == len(panda.home_positions) == 7
    assert len(panda.flange_to_gripper.matrix) == 16


def test_callers_request_id_is_logged_and_echoed(client, table_scene, caplog):
    """`x-request-id` metadata (the client's request_id=): the server's log line, the response and an error's details
    carry the caller's id; an id that is not a plain token is refused naming the metadata key."""
    import logging

    from gacgn_client import GraspPlannerError

    with caplog.at_level(logging.INFO, logger="gacgn.server"):
        grasps = client.propose_grasps(**camera_frame_request(table_scene), gripper="panda", max_grasps=2, backend="geometric",
                                       request_id="cell-7/pick:42")
    assert grasps.request_id == "cell-7/pick:42"
    assert any("ProposeGrasps request_id=cell-7/pick:42 code=OK" in r.getMessage() for r in caplog.records)
    check = client.check_collision(table_scene.points_world, np.eye(4)[None], "panda", camera_pose=table_scene.T_world_camera,
                                   points_in_world=True, request_id="check.1")
    assert check.request_id == "check.1"
    with pytest.raises(GraspPlannerError) as e:
        client.propose_grasps(**camera_frame_request(table_scene), gripper="no_such_hand", request_id="bad-gripper-1")
    assert e.value.request_id == "bad-gripper-1" and e.value.reason == "UNKNOWN_PRESET"
    for bad in ("has space", "x" * 65, "y" * 5000):
        with pytest.raises(GraspPlannerError) as e:
            client.propose_grasps(**camera_frame_request(table_scene), gripper="panda", request_id=bad)
        assert (e.value.code, e.value.reason, e.value.field) == (grpc.StatusCode.INVALID_ARGUMENT, "BAD_REQUEST_ID", "x-request-id")
        assert len(e.value.details) < 300, "a long id is not echoed whole"
    assert client.propose_grasps(**camera_frame_request(table_scene), gripper="panda", max_grasps=1,
                                 backend="geometric").request_id, "without one the server makes one"


def test_approach_check_through_the_service(client, table_scene):
    """approach_distance over gRPC: the response counts approach_collision rejections, and every grasp it returns is
    free along its approach under CheckCollision of the same checker, each pose at its grasp's opening."""
    from gacgn.planning.planner import approach_poses

    T_lift = np.eye(4)
    T_lift[2, 3] = 0.1
    grasps = client.propose_grasps(**camera_frame_request(table_scene), T_target=T_lift, gripper="panda", max_grasps=8,
                                   backend="geometric", collision_checker="pointcloud", approach_distance=0.12, approach_steps=6)
    assert len(grasps) > 0 and grasps.rejected["approach_collision"] > 0
    path = approach_poses(grasps.base_poses, 0.12, 6).reshape(-1, 4, 4)
    check = client.check_collision(table_scene.points_world, path, "panda", camera_pose=table_scene.T_world_camera,
                                   points_in_world=True, collision_checker="pointcloud",
                                   openings=np.repeat(grasps.opening_widths, 6))
    assert not check.in_collision.any()


def test_target_in_start_reaches_the_planner(client, table_scene):
    """options.target_in_start over gRPC: unset, the occupancy checker's start check decodes the target's learned
    occupancy too (PlanOptions' default); false leaves it out, which rejects fewer candidates at the start on this
    scene (the target's blur reaches the fingers beside it). The decoded request carries the field, unset as True."""
    from gacgn_client import codec
    from gacgn_client.client import gripper_message

    from gacgn_server import convert
    from gacgn_server.config import ServerConfig

    kwargs = dict(**camera_frame_request(table_scene), gripper="panda", max_grasps=50, backend="geometric", collision_checker="occupancy")
    default, without = client.propose_grasps(**kwargs), client.propose_grasps(**kwargs, target_in_start=False)
    assert default.rejected["start_collision"] > without.rejected["start_collision"]
    assert len(without) >= len(default)
    for given, expected in ((None, True), (True, True), (False, False)):
        request = GraspPlannerClient._propose_request(table_scene.points_camera, False, table_scene.T_world_camera, None, None, "", 5,
                                                      0.0, "start_and_goal", "", 0, 0.0, 0, None, given)
        request.target_mask.CopyFrom(codec.encode_tensor(table_scene.mask(0)))
        request.gripper.CopyFrom(gripper_message("panda"))
        assert request.options.HasField("target_in_start") == (given is not None)
        assert convert.decode_propose(request, ServerConfig()).options.target_in_start is expected
