"""Every bad input gets its documented status, a message naming the field, BadRequest and ErrorInfo details."""

from __future__ import annotations

import dataclasses

import grpc
import numpy as np
import pytest
from gacgn_client import GraspPlannerClient, GraspPlannerError, codec
from gacgn_client.pb import grasp_planner_pb2 as pb
from gacgn_client.pb import grasp_planner_pb2_grpc as pb_grpc
from google.rpc import error_details_pb2
from grpc_status import rpc_status

from gacgn.core.grippers import PRESETS
from gacgn.planning.backends import default_registry
from gacgn_server.app import create_server


def box_cloud(n: int = 400) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    table = rng.uniform([-0.2, -0.2, 0.0], [0.2, 0.2, 0.0], (n, 3))
    box = rng.uniform([-0.02, -0.02, 0.0], [0.02, 0.02, 0.04], (n // 4, 3))
    points = np.concatenate([table, box]).astype(np.float32)
    return points, np.arange(len(points)) >= n


def propose_request(**overrides) -> pb.ProposeGraspsRequest:
    points, mask = box_cloud()
    request = pb.ProposeGraspsRequest(
        points=codec.encode_tensor(points),
        target_mask=codec.encode_tensor(mask),
        gripper=pb.Gripper(preset="panda"),
        options=pb.ProposeOptions(max_grasps=2),
    )
    for name, value in overrides.items():
        field = request.DESCRIPTOR.fields_by_name[name]
        if field.message_type is not None:
            request.ClearField(name)
            if value is not None:
                getattr(request, name).CopyFrom(value)
        else:
            setattr(request, name, value)
    return request


def call_error(running_server, method: str, request) -> grpc.RpcError:
    with grpc.insecure_channel(f"127.0.0.1:{running_server.port}") as channel:
        stub = pb_grpc.GraspPlannerServiceStub(channel)
        with pytest.raises(grpc.RpcError) as e:
            getattr(stub, method)(request, timeout=30)
    return e.value


def assert_error(error: grpc.RpcError, code: grpc.StatusCode, field: str, reason: str) -> None:
    assert error.code() == code, error.details()
    assert field.split(".")[0] in error.details()
    status = rpc_status.from_call(error)
    assert status is not None, "grpc-status-details-bin present"
    violations, infos = [], []
    for detail in status.details:
        if detail.Is(error_details_pb2.BadRequest.DESCRIPTOR):
            bad = error_details_pb2.BadRequest()
            detail.Unpack(bad)
            violations += [v.field for v in bad.field_violations]
        elif detail.Is(error_details_pb2.ErrorInfo.DESCRIPTOR):
            info = error_details_pb2.ErrorInfo()
            detail.Unpack(info)
            infos.append(info)
    assert violations == [field]
    assert infos and infos[0].reason == reason and infos[0].domain == "gacgn.v1" and infos[0].metadata["request_id"]
    wrapped = GraspPlannerError.from_rpc_error(error)
    assert (wrapped.code, wrapped.field, wrapped.reason) == (code, field, reason) and wrapped.request_id


INVALID = grpc.StatusCode.INVALID_ARGUMENT


def with_point(value: float) -> pb.Tensor:
    points, _ = box_cloud()
    points[7, 1] = value
    return codec.encode_tensor(points)


def test_nan_points(running_server):
    err = call_error(running_server, "ProposeGrasps", propose_request(points=with_point(np.nan)))
    assert_error(err, INVALID, "points", "NON_FINITE")


def test_inf_points(running_server):
    err = call_error(running_server, "ProposeGrasps", propose_request(points=with_point(np.inf)))
    assert_error(err, INVALID, "points", "NON_FINITE")


def test_byte_length_not_matching_shape(running_server):
    tensor = codec.encode_tensor(box_cloud()[0])
    tensor.data = tensor.data[:-5]
    err = call_error(running_server, "ProposeGrasps", propose_request(points=tensor))
    assert_error(err, INVALID, "points", "BYTE_LENGTH_MISMATCH")


def test_wrong_point_shape(running_server):
    err = call_error(running_server, "ProposeGrasps", propose_request(points=codec.encode_tensor(np.zeros((5, 2), np.float32))))
    assert_error(err, INVALID, "points", "BAD_SHAPE")


def test_empty_cloud(running_server):
    request = propose_request(
        points=codec.encode_tensor(np.zeros((0, 3), np.float32)), target_mask=codec.encode_tensor(np.zeros(0, bool))
    )
    assert_error(call_error(running_server, "ProposeGrasps", request), INVALID, "points", "EMPTY_CLOUD")


def test_mask_length_mismatch(running_server):
    request = propose_request(target_mask=codec.encode_tensor(np.ones(3, bool)))
    assert_error(call_error(running_server, "ProposeGrasps", request), INVALID, "target_mask", "MASK_LENGTH_MISMATCH")


def test_empty_mask(running_server):
    request = propose_request(target_mask=codec.encode_tensor(np.zeros(500, bool)))
    assert_error(call_error(running_server, "ProposeGrasps", request), INVALID, "target_mask", "EMPTY_MASK")


def _target(mutate) -> pb.Transform:
    T = np.eye(4)
    mutate(T)
    return codec.encode_transform(T)


def test_target_transform_not_orthonormal(running_server):
    request = propose_request(target_transform=_target(lambda T: T.__setitem__((0, 1), 0.3)))
    assert_error(call_error(running_server, "ProposeGrasps", request), INVALID, "target_transform", "NOT_RIGID")


def test_target_transform_reflection(running_server):
    request = propose_request(target_transform=_target(lambda T: T.__setitem__((2, 2), -1.0)))
    err = call_error(running_server, "ProposeGrasps", request)
    assert_error(err, INVALID, "target_transform", "NOT_RIGID")
    assert "determinant" in err.details()


def test_target_transform_bottom_row(running_server):
    request = propose_request(target_transform=_target(lambda T: T.__setitem__((3, 2), 0.1)))
    err = call_error(running_server, "ProposeGrasps", request)
    assert_error(err, INVALID, "target_transform", "NOT_RIGID")
    assert "bottom row" in err.details()


def test_target_transform_wrong_length(running_server):
    request = propose_request(target_transform=pb.Transform(matrix=[1.0, 0.0, 0.0]))
    assert_error(call_error(running_server, "ProposeGrasps", request), INVALID, "target_transform", "BAD_SHAPE")


def _spec(**changes) -> pb.Gripper:
    values = dataclasses.replace(PRESETS["panda"], **changes).as_dict()
    return pb.Gripper(spec=pb.GripperSpec(**values))


def test_gripper_min_above_max(running_server):
    request = propose_request(gripper=_spec(min_width=0.09))
    err = call_error(running_server, "ProposeGrasps", request)
    assert_error(err, INVALID, "gripper.spec.min_width", "MIN_WIDTH_ABOVE_MAX")


def test_gripper_non_positive_size(running_server):
    request = propose_request(gripper=_spec(finger_depth=-0.01))
    assert_error(call_error(running_server, "ProposeGrasps", request), INVALID, "gripper.spec.finger_depth", "NON_POSITIVE_SIZE")


def test_bad_body_meshes(running_server):
    import trimesh

    box = trimesh.creation.box(extents=(0.04, 0.06, 0.03))
    open_box = _spec()
    open_box.spec.body_mesh.CopyFrom(pb.Mesh(vertices=box.vertices.ravel().tolist(), triangles=box.faces[:-2].ravel().tolist()))
    ragged = _spec()
    ragged.spec.body_mesh.CopyFrom(pb.Mesh(vertices=[0.0] * 10, triangles=[0, 1, 2]))
    for gripper, field, reason in (
        (open_box, "gripper.spec.body_mesh", "NOT_WATERTIGHT"),
        (ragged, "gripper.spec.body_mesh.vertices", "BAD_SHAPE"),
    ):
        assert_error(call_error(running_server, "ProposeGrasps", propose_request(gripper=gripper)), INVALID, field, reason)


def test_unknown_preset(running_server):
    request = propose_request(gripper=pb.Gripper(preset="barrett_hand"))
    err = call_error(running_server, "ProposeGrasps", request)
    assert_error(err, INVALID, "gripper.preset", "UNKNOWN_PRESET")
    assert "barrett_hand" in err.details()


def test_missing_gripper(running_server):
    request = propose_request(gripper=None)
    assert_error(call_error(running_server, "ProposeGrasps", request), INVALID, "gripper", "MISSING_FIELD")


def test_unknown_backend(running_server):
    request = propose_request(backend="magic")
    assert_error(call_error(running_server, "ProposeGrasps", request), INVALID, "backend", "UNKNOWN_BACKEND")


def test_world_frame_needs_camera_pose(running_server):
    request = propose_request(points_frame=pb.POINTS_FRAME_WORLD)
    assert_error(call_error(running_server, "ProposeGrasps", request), INVALID, "camera_pose", "MISSING_FIELD")


def test_too_many_points(running_server, server_config):
    n = server_config.max_points + 1
    request = propose_request(
        points=codec.encode_tensor(np.zeros((n, 3), np.float32)), target_mask=codec.encode_tensor(np.ones(n, bool))
    )
    err = call_error(running_server, "ProposeGrasps", request)
    assert_error(err, grpc.StatusCode.RESOURCE_EXHAUSTED, "points", "TOO_MANY_POINTS")


def test_too_many_grasps(running_server, server_config):
    request = propose_request(options=pb.ProposeOptions(max_grasps=server_config.max_grasps + 1))
    err = call_error(running_server, "ProposeGrasps", request)
    assert_error(err, grpc.StatusCode.RESOURCE_EXHAUSTED, "options.max_grasps", "TOO_MANY_GRASPS")


def check_request(poses: np.ndarray) -> pb.CheckCollisionRequest:
    return pb.CheckCollisionRequest(
        points=codec.encode_tensor(box_cloud()[0]), gripper=pb.Gripper(preset="panda"), poses=codec.encode_tensor(poses)
    )


def test_too_many_poses(running_server, server_config):
    poses = np.repeat(np.eye(4)[None], server_config.max_poses + 1, axis=0)
    err = call_error(running_server, "CheckCollision", check_request(poses))
    assert_error(err, grpc.StatusCode.RESOURCE_EXHAUSTED, "poses", "TOO_MANY_POSES")


def test_non_rigid_pose_names_its_index(running_server):
    poses = np.repeat(np.eye(4)[None], 3, axis=0)
    poses[1, 0, 0] = 2.0
    assert_error(call_error(running_server, "CheckCollision", check_request(poses)), INVALID, "poses[1]", "NOT_RIGID")


def test_opening_out_of_range(running_server):
    request = check_request(np.eye(4)[None])
    request.opening_width = 0.5
    assert_error(call_error(running_server, "CheckCollision", request), INVALID, "opening_width", "OPENING_OUT_OF_RANGE")


def test_per_pose_openings_errors(running_server):
    """opening_widths: one per pose, each within the gripper's range (the error names the pose), and not beside the
    other two ways of giving the opening."""
    poses = np.repeat(np.eye(4)[None], 3, axis=0)
    request = check_request(poses)
    request.opening_widths.CopyFrom(codec.encode_tensor(np.array([0.02, 0.5, 0.03])))
    err = call_error(running_server, "CheckCollision", request)
    assert_error(err, INVALID, "opening_widths", "OPENING_OUT_OF_RANGE")
    assert "[1] 0.5 m" in err.details()
    request.opening_widths.CopyFrom(codec.encode_tensor(np.array([0.02, 0.03])))
    assert_error(call_error(running_server, "CheckCollision", request), INVALID, "opening_widths", "BAD_SHAPE")
    request.opening_widths.CopyFrom(codec.encode_tensor(np.array([0.02, 0.03, 0.04])))
    request.max_opening = True
    assert_error(call_error(running_server, "CheckCollision", request), INVALID, "opening_widths", "CONFLICTING_FIELDS")
    both = check_request(poses)
    both.max_opening, both.opening_width = True, 0.05
    assert_error(call_error(running_server, "CheckCollision", both), INVALID, "max_opening", "CONFLICTING_FIELDS")


@pytest.mark.parametrize("options", [
    pb.ProposeOptions(approach_distance=0.8), pb.ProposeOptions(approach_distance=-0.1),
    pb.ProposeOptions(approach_distance=float("nan")), pb.ProposeOptions(approach_distance=0.1, approach_steps=17),
    pb.ProposeOptions(opening_margin=-0.01), pb.ProposeOptions(opening_margin=0.2), pb.ProposeOptions(opening_margin=float("nan")),
])
def test_approach_and_opening_options_out_of_range(running_server, options):
    field = ("options.opening_margin" if options.HasField("opening_margin") else
             "options.approach_steps" if options.approach_steps else "options.approach_distance")
    err = call_error(running_server, "ProposeGrasps", propose_request(options=options))
    assert err.code() == INVALID and field in err.details(), err.details()


def test_empty_propose_request(running_server):
    err = call_error(running_server, "ProposeGrasps", pb.ProposeGraspsRequest())
    assert_error(err, INVALID, "points", "MISSING_FIELD")


def test_empty_check_request(running_server):
    err = call_error(running_server, "CheckCollision", pb.CheckCollisionRequest())
    assert_error(err, INVALID, "points", "MISSING_FIELD")


class ExplodingBackend:
    name = "exploding"
    description = "raises inside the planner"

    def generate(self, scene, gripper, rng):
        raise RuntimeError("boom")


def test_planner_exception_is_internal_with_request_id(server_config):
    registry = default_registry()
    registry.backends["exploding"] = ExplodingBackend()
    registry.default_backend = "exploding"
    running = create_server(dataclasses.replace(server_config, port=0), registry=registry)
    try:
        with GraspPlannerClient(f"127.0.0.1:{running.port}", retries=0) as client:
            points, mask = box_cloud()
            with pytest.raises(GraspPlannerError) as e:
                client.propose_grasps(points, mask, gripper="panda")
            assert e.value.code == grpc.StatusCode.INTERNAL
            assert e.value.request_id and e.value.request_id in e.value.details
            assert "boom" not in e.value.details, "internals stay in the server log"
            # The server survives and keeps answering.
            assert len(client.propose_grasps(points, mask, gripper="panda", backend="geometric")) >= 0
    finally:
        running.stop(0).wait()


def test_bad_input_loses_nothing(running_server):
    """A failed request does not disturb the next good one."""
    call_error(running_server, "ProposeGrasps", propose_request(points=with_point(np.nan)))
    with GraspPlannerClient(f"127.0.0.1:{running_server.port}") as client:
        points, mask = box_cloud()
        assert client.server_info().version
        client.propose_grasps(points, mask, gripper="panda", max_grasps=2)


def test_client_error_pickles():
    import pickle

    e = GraspPlannerError(grpc.StatusCode.INVALID_ARGUMENT, "points: bad", reason="NON_FINITE", field="points", request_id="r1")
    back = pickle.loads(pickle.dumps(e))
    assert (back.code, back.details, back.reason, back.field, back.request_id) == (e.code, e.details, "NON_FINITE", "points", "r1")


def test_one_table_maps_every_field_error_to_its_status():
    """CodecError, InvalidInput and LimitExceeded share FieldError; STATUS_CODES gives each its code."""
    import grpc as _grpc
    from gacgn_client.codec import CodecError
    from gacgn_client.errors import FieldError

    from gacgn.core.errors import InvalidInput
    from gacgn_server.errors import LimitExceeded, NotReady, status_for

    cases = {
        CodecError("points", "bad dtype"): (_grpc.StatusCode.INVALID_ARGUMENT, "MALFORMED_TENSOR"),
        InvalidInput("target_mask", "wrong length", "BAD_SHAPE"): (_grpc.StatusCode.INVALID_ARGUMENT, "BAD_SHAPE"),
        LimitExceeded("points", "too many"): (_grpc.StatusCode.RESOURCE_EXHAUSTED, "LIMIT_EXCEEDED"),
        NotReady("loading"): (_grpc.StatusCode.UNAVAILABLE, "NOT_READY"),
    }
    for error, (code, reason) in cases.items():
        status = status_for(error, "rid")
        assert status.code == code, error
        metadata = dict(status.trailing_metadata)
        assert metadata["gacgn-error-reason"] == reason
        if isinstance(error, FieldError):
            assert metadata["gacgn-error-field"] == error.field and isinstance(error, FieldError)
    assert isinstance(InvalidInput("a", "b"), ValueError) and isinstance(CodecError("a", "b"), ValueError)
    assert status_for(KeyError("bug"), "rid") is None  # a bug: the servicer answers INTERNAL


def _robot(**fields) -> pb.Robot:
    robot = pb.Robot(**{k: v for k, v in fields.items() if k != "urdf"})
    if "urdf" in fields:
        robot.urdf.CopyFrom(fields["urdf"])
    return robot


@pytest.mark.parametrize(
    ("robot", "field", "reason"),
    [
        (_robot(), "robot", "MISSING_FIELD"),
        (_robot(preset="ur5"), "robot.preset", "UNKNOWN_PRESET"),
        (_robot(urdf=pb.UrdfArm(urdf="<robot", base_link="a", tip_link="b")), "robot.urdf.urdf", "BAD_URDF"),
        (_robot(urdf=pb.UrdfArm(urdf='<robot name="r"><link name="a"/></robot>', base_link="a", tip_link="b")),
         "robot.urdf.tip_link", "UNKNOWN_LINK"),
        (_robot(urdf=pb.UrdfArm(urdf="<robot/>" + " " * 1_000_001, base_link="a", tip_link="b")), "robot.urdf.urdf", "TOO_LARGE"),
        (_robot(preset="panda", base_pose=_target(lambda T: T.__setitem__((0, 1), 0.3))), "robot.base_pose", "NOT_RIGID"),
        (_robot(preset="panda", flange_to_gripper=_target(lambda T: T.__setitem__((2, 2), -1.0))), "robot.flange_to_gripper",
         "NOT_RIGID"),
        (_robot(preset="panda", home_positions=[0.0] * 6), "robot.home_positions", "BAD_SHAPE"),
        (_robot(preset="panda", home_positions=[0.0] * 7), "robot.home_positions", "OUT_OF_RANGE"),
        (_robot(preset="panda", pre_grasp_distance=-0.01), "robot.pre_grasp_distance", "OUT_OF_RANGE"),
        (_robot(preset="panda", lift_distance=float("nan")), "robot.lift_distance", "OUT_OF_RANGE"),
    ],
)
def test_bad_robot(running_server, robot, field, reason):
    err = call_error(running_server, "ProposeGrasps", propose_request(robot=robot))
    assert_error(err, INVALID, field, reason)


def test_too_many_joints(running_server):
    from tests.planning.test_arm import chain_urdf

    robot = _robot(urdf=pb.UrdfArm(urdf=chain_urdf(13), base_link="l0", tip_link="l13"))
    assert_error(call_error(running_server, "ProposeGrasps", propose_request(robot=robot)), INVALID, "robot.urdf.urdf", "TOO_MANY_JOINTS")
