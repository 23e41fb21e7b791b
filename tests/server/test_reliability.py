"""Calls that stop when their deadline passes or their client leaves, a cap on calls in flight, a port that is taken."""

from __future__ import annotations

import dataclasses
import logging
import socket
import threading
import time

import grpc
import numpy as np
import pytest
from gacgn_client import GraspPlannerClient, GraspPlannerError

from gacgn.core.deadline import CANCELLED, DEADLINE_EXCEEDED, NO_DEADLINE, Deadline, Stopped
from gacgn.core.grippers import PRESETS
from gacgn.planning.backends import default_registry
from gacgn.planning.planner import PlanOptions, Scene, plan_grasps
from gacgn_server.app import create_server
from tests.server.test_errors import box_cloud


class SlowBackend:
    """The geometric backend after a pause: a call that is still running when its deadline passes."""

    name = "slow"
    description = "geometric after a pause"

    def __init__(self, pause_s: float) -> None:
        self.pause_s = pause_s
        self.inner = default_registry().backend("geometric")
        self.started = threading.Event()

    def generate(self, scene, gripper, rng):
        self.started.set()
        time.sleep(self.pause_s)
        return self.inner.generate(scene, gripper, rng)


@pytest.fixture()
def slow_server(server_config):
    registry = default_registry()
    backend = SlowBackend(0.6)
    registry.backends["slow"] = backend
    running = create_server(dataclasses.replace(server_config, port=0, max_concurrent_calls=2, max_call_s=0.3), registry=registry)
    yield running, backend
    running.stop(0).wait()


def test_deadline_fires_and_names_the_stage():
    assert NO_DEADLINE.remaining() is None
    NO_DEADLINE.check("anything")
    with pytest.raises(Stopped) as e:
        Deadline.within(-1.0).check("collision")
    assert (e.value.reason, e.value.stage) == (DEADLINE_EXCEEDED, "collision")
    with pytest.raises(Stopped) as e:
        Deadline.within(10.0, cancelled=lambda: True).check("candidates")
    assert e.value.reason == CANCELLED
    assert Deadline.within(5.0).remaining() > 4.0


def test_planner_stops_inside_the_collision_walk(table_scene):
    """A deadline that fires after the candidates stops the walk at its next batch: no more checks run."""
    scene = Scene.create(table_scene.points_world, table_scene.mask(0), table_scene.T_world_camera[:3, 3])
    registry = default_registry()
    checks = []
    calls = iter(range(1000))
    cancel_after = 3  # candidates, filter, then the first collision batch

    def cancelled() -> bool:
        checks.append(1)
        return next(calls) >= cancel_after

    with pytest.raises(Stopped) as e:
        plan_grasps(scene, np.eye(4), PRESETS["panda"], registry.backend("geometric"), registry.checker(""),
                    PlanOptions(max_grasps=500), deadline=Deadline(None, cancelled))
    assert e.value.stage == "collision" and len(checks) == cancel_after + 1


def test_server_budget_stops_the_call_and_logs_it(slow_server, caplog):
    running, _ = slow_server
    points, mask = box_cloud()
    with caplog.at_level(logging.INFO, logger="gacgn.server"), GraspPlannerClient(f"127.0.0.1:{running.port}", retries=0) as client:
        with pytest.raises(GraspPlannerError) as e:
            client.propose_grasps(points, mask, gripper="panda", backend="slow", timeout=30)
        assert e.value.code == grpc.StatusCode.DEADLINE_EXCEEDED and e.value.reason == DEADLINE_EXCEEDED
        assert "before stage" in e.value.details
        assert len(client.propose_grasps(points, mask, gripper="panda", backend="geometric", max_grasps=2)) >= 0
    assert any("code=DEADLINE_EXCEEDED" in r.getMessage() for r in caplog.records)


def test_client_deadline_stops_the_server_side_work(server_config, caplog):
    """The client gives up after 0.2 s; the server notices at its next check instead of finishing the plan."""
    registry = default_registry()
    registry.backends["slow"] = SlowBackend(0.5)
    running = create_server(dataclasses.replace(server_config, port=0), registry=registry)
    try:
        points, mask = box_cloud()
        with caplog.at_level(logging.INFO, logger="gacgn.server"), GraspPlannerClient(f"127.0.0.1:{running.port}", retries=0) as client:
            with pytest.raises(GraspPlannerError) as e:
                client.propose_grasps(points, mask, gripper="panda", backend="slow", timeout=0.2)
            assert e.value.code == grpc.StatusCode.DEADLINE_EXCEEDED
            end = time.monotonic() + 5
            while time.monotonic() < end and not any("ProposeGrasps" in r.getMessage() and "code=" in r.getMessage()
                                                      for r in caplog.records):
                time.sleep(0.05)
        lines = [r.getMessage() for r in caplog.records if "ProposeGrasps" in r.getMessage() and "code=" in r.getMessage()]
        assert lines and ("code=DEADLINE_EXCEEDED" in lines[-1] or "code=CANCELLED" in lines[-1]), lines
    finally:
        running.stop(0).wait()


def test_calls_beyond_the_cap_are_refused_at_once(slow_server):
    running, backend = slow_server
    points, mask = box_cloud()
    target = f"127.0.0.1:{running.port}"
    errors = []

    def slow_call() -> None:
        with GraspPlannerClient(target, retries=0) as c:
            try:
                c.propose_grasps(points, mask, gripper="panda", backend="slow", timeout=30)
            except GraspPlannerError as e:
                errors.append(e.code)

    threads = [threading.Thread(target=slow_call) for _ in range(2)]
    for t in threads:
        t.start()
    assert backend.started.wait(10)
    time.sleep(0.1)
    with GraspPlannerClient(target, retries=0) as client:
        t0 = time.perf_counter()
        with pytest.raises(GraspPlannerError) as e:
            client.propose_grasps(points, mask, gripper="panda", backend="geometric", timeout=30)
        assert e.value.code == grpc.StatusCode.RESOURCE_EXHAUSTED and time.perf_counter() - t0 < 0.5
    for t in threads:
        t.join()
    with GraspPlannerClient(target, retries=0) as client:
        assert len(client.propose_grasps(points, mask, gripper="panda", backend="geometric", max_grasps=2)) >= 0


def test_a_taken_port_fails_loudly(server_config, running_server):
    with pytest.raises(RuntimeError, match="bind"):
        create_server(dataclasses.replace(server_config, port=running_server.port), ready=False)
    with socket.socket() as s:  # and a port held by another program
        s.bind(("127.0.0.1", 0))
        s.listen()
        with pytest.raises(RuntimeError, match="bind"):
            create_server(dataclasses.replace(server_config, port=s.getsockname()[1]), ready=False)


@pytest.mark.parametrize("backend", ["gacgn", "geometric"])
def test_a_cloud_of_the_target_alone_is_planned(client, table_scene, backend):
    """The mask selects every point and the object moves: the goal scene is empty and has nothing to hit. Checked at
    the goal alone, every candidate is free there (the start check of a lone box without its table is the occupancy
    network's guess at what the camera did not see, and may reject them all); with both checks it is answered too."""
    target = table_scene.points_world[table_scene.mask(0)]
    T_target = np.eye(4)
    T_target[0, 3] = 0.2
    common = dict(gripper="panda", backend=backend, camera_pose=table_scene.T_world_camera, points_in_world=True, max_grasps=4)
    goal = client.propose_grasps(target, np.ones(len(target), bool), T_target, collision_checks="goal", **common)
    assert len(goal) == 4 and goal.goal_checked and not goal.start_checked
    assert np.all(goal.goal_collision_scores == 0.0) and goal.rejected["goal_collision"] == 0, "nothing to hit at the goal"
    both = client.propose_grasps(target, np.ones(len(target), bool), T_target, **common)
    assert both.rejected["candidates"] > 0, "answered, not INTERNAL"
    assert len(both) + sum(n for stage, n in both.rejected.items() if stage != "candidates") == both.rejected["candidates"]
    assert np.all(both.goal_collision_scores == 0.0) and both.rejected["goal_collision"] == 0


def test_check_collision_with_every_point_ignored(client):
    points, _ = box_cloud()
    check = client.check_collision(points, np.repeat(np.eye(4)[None], 3, axis=0), "panda", ignore_mask=np.ones(len(points), bool))
    assert not check.in_collision.any() and np.all(check.scores == 0.0)


def test_a_mask_shape_whose_size_overflows_is_a_clear_error(running_server):
    from gacgn_client.pb import grasp_planner_pb2 as pb

    from tests.server.test_errors import INVALID, assert_error, call_error, propose_request

    request = propose_request(target_mask=pb.Tensor(dtype=pb.DATA_TYPE_BOOL, shape=[2**62, 2**62], data=b"\x01"))
    err = call_error(running_server, "ProposeGrasps", request)
    assert_error(err, INVALID, "target_mask", "BYTE_LENGTH_MISMATCH")
    assert str(2**124) in err.details(), "the bytes the shape needs, not an overflowed count"


def test_a_huge_gripper_is_refused_before_any_work(running_server, client):
    """A 2 m palm would need 2.46 M occupancy query points per pose: RESOURCE_EXHAUSTED naming the gripper and the bound."""
    from gacgn_client.pb import grasp_planner_pb2 as pb

    from tests.server.test_errors import assert_error, call_error, propose_request

    spec = pb.GripperSpec(**{**PRESETS["panda"].as_dict(), "name": "huge", "palm_width": 2.0, "palm_depth": 2.0, "palm_height": 2.0})
    err = call_error(running_server, "ProposeGrasps", propose_request(gripper=pb.Gripper(spec=spec)))
    assert_error(err, grpc.StatusCode.RESOURCE_EXHAUSTED, "gripper", "TOO_MANY_QUERY_POINTS")
    assert "20000" in err.details()
    limits = client.server_info().limits
    assert limits.max_query_points_per_pose == 20_000 and limits.max_query_points_per_call > 0 and limits.max_mesh_vertices > 0


def test_a_thin_finger_costs_what_a_normal_one_does(client, table_scene):
    """A 1 um finger once meant millions of point-cloud cells per box; the voxel buckets visit only the voxels of its
    bounding box, so a thin finger is answered as quickly as a normal one."""
    thin = {**PRESETS["panda"].as_dict(), "name": "thin", "finger_thickness": 1e-6}
    poses = np.repeat(np.eye(4)[None], 50, axis=0)
    poses[:, :3, 3] = table_scene.points_world[table_scene.mask(0)][:50]
    t0 = time.perf_counter()
    check = client.check_collision(table_scene.points_world, poses, thin, collision_checker="pointcloud", points_in_world=True,
                                   camera_pose=table_scene.T_world_camera)
    assert len(check.in_collision) == 50 and time.perf_counter() - t0 < 30


def test_too_many_query_points_in_one_check(eval_server):
    """4,000 poses of a 60 cm gripper (12,500 query points each) under the default limits: 5e7 points, over the bound."""
    from gacgn_client import codec
    from gacgn_client.pb import grasp_planner_pb2 as pb

    from tests.server.test_errors import assert_error, call_error, check_request

    request = check_request(np.repeat(np.eye(4)[None], 3, axis=0))
    spec = pb.GripperSpec(**{**PRESETS["panda"].as_dict(), "name": "big", "palm_width": 0.6, "palm_depth": 0.3, "palm_height": 0.2})
    request.gripper.CopyFrom(pb.Gripper(spec=spec))
    request.poses.CopyFrom(codec.encode_tensor(np.repeat(np.eye(4)[None], 4000, axis=0)))
    err = call_error(eval_server, "CheckCollision", request)
    assert_error(err, grpc.StatusCode.RESOURCE_EXHAUSTED, "poses", "TOO_MANY_QUERY_POINTS")


def test_a_mesh_with_too_many_vertices(running_server):
    import trimesh
    from gacgn_client import codec
    from gacgn_client.pb import grasp_planner_pb2 as pb

    from gacgn.core.gripper_mesh import MAX_VERTICES
    from tests.server.test_errors import assert_error, call_error, propose_request

    box = trimesh.creation.box((0.05, 0.05, 0.05))
    vertices = np.concatenate([box.vertices, np.zeros((MAX_VERTICES, 3))])  # unreferenced padding
    spec = pb.GripperSpec(**{**PRESETS["panda"].as_dict(), "name": "padded"}, body_mesh=codec.encode_mesh(vertices, box.faces))
    err = call_error(running_server, "ProposeGrasps", propose_request(gripper=pb.Gripper(spec=spec)))
    assert_error(err, grpc.StatusCode.RESOURCE_EXHAUSTED, "gripper.spec.body_mesh.vertices", "TOO_MANY_VERTICES")


def test_client_rides_out_a_killed_and_restarted_server(table_scene):
    """SIGKILL mid-call: that call fails UNAVAILABLE; the next, retried with backoff while the server restarts on the
    same port, succeeds."""
    import signal

    from gacgn_server.launch import free_port, serve_until_ready

    port = free_port()
    proc, target = serve_until_ready("--no-warmup", port=port)
    restarted = []
    try:
        kwargs = dict(points=table_scene.points_world, mask=table_scene.mask(0), camera_pose=table_scene.T_world_camera,
                      points_in_world=True, gripper="panda")
        with GraspPlannerClient(target, retries=0, timeout=60) as client:
            errors = []
            call = threading.Thread(target=lambda: errors.append(_call_code(client, kwargs)))
            call.start()
            time.sleep(0.05)
            proc.send_signal(signal.SIGKILL)
            proc.wait()
            call.join()
            assert errors == ["UNAVAILABLE"], errors  # a gacgn call takes 200 ms and more; the kill lands 50 ms in
        restart = threading.Thread(target=lambda: restarted.append(serve_until_ready("--no-warmup", port=port)[0]))
        restart.start()
        with GraspPlannerClient(target, retries=10, backoff_s=0.25, timeout=60) as client:
            assert len(client.propose_grasps(**kwargs, max_grasps=2)) >= 0
        restart.join()
    finally:
        for p in [proc, *restarted]:
            if p.poll() is None:
                p.terminate()
                p.wait(30)


def _call_code(client, kwargs) -> str:
    try:
        client.propose_grasps(**kwargs)
        return "OK"
    except GraspPlannerError as e:
        return e.code.name


def test_a_far_outlier_is_cropped_and_counted(client, table_scene):
    """One point 1,000 km away used to leave the learned backend with no grasps and no word why."""
    kwargs = dict(camera_pose=table_scene.T_world_camera, points_in_world=True, gripper="panda", max_grasps=5)
    points = np.concatenate([table_scene.points_world, [[1e6, 0.0, 0.0]]]).astype(np.float32)
    mask = np.concatenate([table_scene.mask(0), [True]])
    far = client.propose_grasps(points, mask, **kwargs)
    near = client.propose_grasps(table_scene.points_world, table_scene.mask(0), **kwargs)
    assert far.cropped_points == 1 and near.cropped_points == 0
    assert len(far) == len(near) > 0
    check = client.check_collision(points, far.base_poses, "panda", camera_pose=table_scene.T_world_camera, points_in_world=True)
    assert check.cropped_points == 1 and not check.in_collision.any()
    assert client.server_info().limits.workspace_radius == 10.0


def test_a_camera_that_cannot_have_seen_the_cloud(running_server, table_scene):
    from gacgn_client import codec
    from gacgn_client.pb import grasp_planner_pb2 as pb

    from tests.server.test_errors import INVALID, assert_error, call_error, propose_request

    flipped = table_scene.T_world_camera.copy()
    flipped[:3, :3] = flipped[:3, :3] @ np.diag([1.0, -1.0, -1.0])  # the camera turned to look away from the table
    request = propose_request(points=codec.encode_tensor(table_scene.points_world.astype(np.float32)),
                              target_mask=codec.encode_tensor(table_scene.mask(0)), camera_pose=codec.encode_transform(flipped))
    request.points_frame = pb.POINTS_FRAME_WORLD
    assert_error(call_error(running_server, "ProposeGrasps", request), INVALID, "camera_pose", "CAMERA_BEHIND")
