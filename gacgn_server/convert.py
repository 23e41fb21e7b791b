"""Decoding of gacgn.v1 requests into library objects and encoding of results, with the server's limits.

Field names in errors are the proto's dotted paths.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from gacgn_client import codec
from gacgn_client.pb import grasp_planner_pb2 as pb

from gacgn.core.errors import InvalidInput
from gacgn.core.gripper_mesh import BodyMesh
from gacgn.core.grippers import GripperSpec, preset
from gacgn.core.transforms import check_rigid, check_rigid_batch, transform_points
from gacgn.planning.choice import best_gripper, summarize
from gacgn.planning.collision import CollisionResult
from gacgn.planning.planner import ManyPlans, PlanOptions, PlanResult, PlanTarget
from gacgn.planning.reach import Robot
from gacgn.planning.robots import ROBOT_PRESETS, make_robot, preset_arm
from gacgn_server.config import ServerConfig
from gacgn_server.errors import LimitExceeded

_POINT_DTYPES = (pb.DATA_TYPE_FLOAT32, pb.DATA_TYPE_FLOAT64)
_MASK_DTYPES = (pb.DATA_TYPE_BOOL, pb.DATA_TYPE_UINT8)
DEFAULT_MAX_GRASPS = 20


@dataclass(frozen=True)
class ProposeCall:
    """A decoded ProposeGrasps request: the scene's points (N, 3) and camera position (3,), world frame; one
    PlanTarget per target (its mask may select nothing: that target is answered with its error) and one
    GripperSpec per gripper, in request order; single: the request used target_mask and gripper (the response
    then repeats its one plan in the top-level fields)."""

    points_world: np.ndarray
    camera_position_world: np.ndarray
    targets: list[PlanTarget]
    grippers: list[GripperSpec]
    options: PlanOptions
    backend: str
    collision_checker: str
    robot: Robot | None = None
    single: bool = True
    cropped: int = 0
    """Points left out as outside the workspace (decode_cloud)."""


@dataclass(frozen=True)
class CollisionCall:
    """A decoded CheckCollision request: world-frame points (M, 3) without the ignored ones, poses (K, 4, 4)."""

    points_world: np.ndarray
    camera_position_world: np.ndarray
    gripper: GripperSpec
    T_world_base: np.ndarray
    opening: np.ndarray
    """(K,) finger opening per pose, m."""
    collision_checker: str
    cropped: int = 0
    """Points left out as outside the workspace (decode_cloud)."""


def _require(message, name: str) -> None:
    if not message.HasField(name):
        raise InvalidInput(name, "is required", "MISSING_FIELD")


def decode_gripper(gripper: pb.Gripper, field: str = "gripper") -> GripperSpec:
    """Resolve a preset name or validate an explicit GripperSpec; errors name `field` (e.g. "grippers[1]")."""
    kind = gripper.WhichOneof("gripper")
    if kind is None:
        raise InvalidInput(field, f"set either {field}.preset or {field}.spec", "MISSING_FIELD")
    if kind == "preset":
        return preset(gripper.preset, f"{field}.preset")
    spec = gripper.spec
    values = {name: float(getattr(spec, name)) for name in codec.GRIPPER_FIELDS}
    body = None
    if spec.HasField("body_mesh"):
        body = BodyMesh.create(*codec.decode_mesh(spec.body_mesh, f"{field}.spec.body_mesh"), f"{field}.spec.body_mesh")
    return GripperSpec(name=spec.name or "custom", **values, body_mesh=body).validate(f"{field}.spec")


def decode_robot(robot: pb.Robot) -> Robot:
    """The arm of a request: a preset or an inline URDF, its base pose, the gripper mount, home and distances."""
    kind = robot.WhichOneof("arm")
    if kind is None:
        raise InvalidInput("robot", "set either robot.preset or robot.urdf", "MISSING_FIELD")
    transform = lambda name: check_rigid(codec.decode_transform(getattr(robot, name), f"robot.{name}"), f"robot.{name}") if robot.HasField(name) else None  # noqa: E731
    return make_robot(
        preset=robot.preset if kind == "preset" else None,
        urdf=robot.urdf.urdf if kind == "urdf" else None,
        base_link=robot.urdf.base_link,
        tip_link=robot.urdf.tip_link,
        T_world_robot=transform("base_pose"),
        T_flange_gripper=transform("flange_to_gripper"),
        home=np.asarray(robot.home_positions, dtype=np.float64) if len(robot.home_positions) else None,
        pre_grasp=robot.pre_grasp_distance if robot.HasField("pre_grasp_distance") else 0.10,
        lift=robot.lift_distance if robot.HasField("lift_distance") else 0.10,
    )


def encode_robot_presets() -> list[pb.RobotPreset]:
    """GetServerInfo's robot presets."""
    out = []
    for p in ROBOT_PRESETS.values():
        arm = preset_arm(p.name)
        out.append(pb.RobotPreset(
            name=p.name, description=p.description, joint_names=list(arm.joint_names), lower_limits=arm.lower.tolist(),
            upper_limits=arm.upper.tolist(), home_positions=arm.home.tolist(),
            flange_to_gripper=codec.encode_transform(p.T_flange_gripper),
        ))
    return out


def encode_gripper(gripper: GripperSpec) -> pb.GripperSpec:
    message = pb.GripperSpec(**gripper.as_dict())
    if gripper.body_mesh is not None:
        message.body_mesh.CopyFrom(codec.encode_mesh(gripper.body_mesh.vertices, gripper.body_mesh.faces))
    return message


BEHIND_CAMERA = 0.01
"""Metres: a point this far behind the camera's image plane (z < -0.01 in the camera frame) cannot have been seen."""


def _decode_cloud(request, config: ServerConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World-frame points (M, 3) float32 within the workspace, the camera position (3,), and keep (N,) bool: which of
    the request's N points those are (points farther than config.workspace_radius from the camera are cropped).
    Refuses (CAMERA_BEHIND) a cloud most of whose points lie behind the camera: that camera cannot have seen it."""
    _require(request, "points")
    shape = list(request.points.shape)
    if len(shape) == 2 and shape[0] > config.max_points:
        raise LimitExceeded("points", f"{shape[0]} points exceed the server limit of {config.max_points}", "TOO_MANY_POINTS")
    points = codec.decode_tensor(request.points, "points", shape=(None, 3), dtypes=_POINT_DTYPES, finite=True)
    if len(points) == 0:
        raise InvalidInput("points", "is empty (N = 0)", "EMPTY_CLOUD")
    T_world_camera = None
    if request.HasField("camera_pose"):
        T_world_camera = check_rigid(codec.decode_transform(request.camera_pose, "camera_pose"), "camera_pose")
    frame = request.points_frame
    if frame == pb.POINTS_FRAME_WORLD:
        if T_world_camera is None:
            raise InvalidInput("camera_pose", "is required when points_frame is POINTS_FRAME_WORLD", "MISSING_FIELD")
        points_world = points.astype(np.float32)
        points_camera = transform_points(np.linalg.inv(T_world_camera), points.astype(np.float64))
    elif frame in (pb.POINTS_FRAME_UNSPECIFIED, pb.POINTS_FRAME_CAMERA):
        if T_world_camera is None:
            T_world_camera = np.eye(4)
        points_camera = points.astype(np.float64)
        points_world = transform_points(T_world_camera, points_camera).astype(np.float32)
    else:
        raise InvalidInput("points_frame", f"unknown value {frame}", "INVALID_ENUM")
    keep = np.linalg.norm(points_camera, axis=1) <= config.workspace_radius
    if not keep.any():
        raise InvalidInput("points", f"every point lies farther than the workspace radius ({config.workspace_radius} m) from the camera",
                           "EMPTY_CLOUD")
    behind = float(np.mean(points_camera[keep, 2] < -BEHIND_CAMERA))
    if behind > 0.5:
        field = "camera_pose" if request.HasField("camera_pose") else "points"
        raise InvalidInput(field, f"{100 * behind:.0f} % of the points lie behind the camera (z < 0 in its frame), which cannot "
                                  "have seen them: is camera_pose T_world_camera (not its inverse), and points_frame right?",
                           "CAMERA_BEHIND")
    return points_world[keep], T_world_camera[:3, 3].copy(), keep


def _decode_mask(tensor: pb.Tensor, field: str, num_points: int) -> np.ndarray:
    mask = codec.decode_tensor(tensor, field, dtypes=_MASK_DTYPES)
    if mask.ndim != 1 or len(mask) != num_points:
        raise InvalidInput(
            field, f"shape {mask.shape} does not match the {num_points} points (expected ({num_points},))",
            "MASK_LENGTH_MISMATCH",
        )
    return mask.astype(bool)


_CHECKS = {
    pb.COLLISION_CHECKS_UNSPECIFIED: (True, True),
    pb.COLLISION_CHECKS_START_AND_GOAL: (True, True),
    pb.COLLISION_CHECKS_START: (True, False),
    pb.COLLISION_CHECKS_GOAL: (False, True),
    pb.COLLISION_CHECKS_NONE: (False, False),
}


def _one_of(request, single: str, many: str) -> None:
    """Raise unless exactly one of the request's fields `single` (a message) and `many` (a repeated field) is set."""
    if request.HasField(single) and len(getattr(request, many)):
        raise InvalidInput(many, f"give either {single} or {many}, not both", "CONFLICTING_FIELDS")
    if not request.HasField(single) and not len(getattr(request, many)):
        raise InvalidInput(single, f"is required (or {many})", "MISSING_FIELD")


def _decode_targets(request: pb.ProposeGraspsRequest, keep: np.ndarray, config: ServerConfig) -> list[PlanTarget]:
    """The request's targets: target_mask (which must select a point) with target_transform, or each of targets;
    masks over the request's N points, cropped to those kept (keep (N,) bool)."""
    num_points = len(keep)
    _one_of(request, "target_mask", "targets")
    T_shared = np.eye(4)
    if request.HasField("target_transform"):
        T_shared = check_rigid(codec.decode_transform(request.target_transform, "target_transform"), "target_transform")
    if request.HasField("target_mask"):
        mask = _decode_mask(request.target_mask, "target_mask", num_points)[keep]
        if not mask.any():
            raise InvalidInput("target_mask", "selects no points", "EMPTY_MASK")
        return [PlanTarget(mask, T_shared)]
    if len(request.targets) > config.max_targets:
        raise LimitExceeded("targets", f"{len(request.targets)} targets exceed the server limit of {config.max_targets}", "TOO_MANY_TARGETS")
    targets = []
    for i, t in enumerate(request.targets):
        if not t.HasField("mask"):
            raise InvalidInput(f"targets[{i}].mask", "is required", "MISSING_FIELD")
        mask = _decode_mask(t.mask, f"targets[{i}].mask", num_points)[keep]
        T = T_shared
        if t.HasField("target_transform"):
            field = f"targets[{i}].target_transform"
            T = check_rigid(codec.decode_transform(t.target_transform, field), field)
        targets.append(PlanTarget(mask, T))
    return targets


def _decode_grippers(request: pb.ProposeGraspsRequest, config: ServerConfig) -> list[GripperSpec]:
    _one_of(request, "gripper", "grippers")
    if request.HasField("gripper"):
        return [decode_gripper(request.gripper)]
    if len(request.grippers) > config.max_grippers:
        raise LimitExceeded("grippers", f"{len(request.grippers)} grippers exceed the server limit of {config.max_grippers}",
                            "TOO_MANY_GRIPPERS")
    return [decode_gripper(g, f"grippers[{i}]") for i, g in enumerate(request.grippers)]


def decode_propose(request: pb.ProposeGraspsRequest, config: ServerConfig) -> ProposeCall:
    """Validate and decode a ProposeGraspsRequest. Raises InvalidInput, codec.CodecError or LimitExceeded."""
    points_world, camera_position, keep = _decode_cloud(request, config)
    targets = _decode_targets(request, keep, config)
    grippers = _decode_grippers(request, config)
    opts = request.options
    max_grasps = opts.max_grasps or DEFAULT_MAX_GRASPS
    if max_grasps > config.max_grasps:
        raise LimitExceeded(
            "options.max_grasps", f"{max_grasps} exceeds the server limit of {config.max_grasps}", "TOO_MANY_GRASPS"
        )
    if not np.isfinite(opts.score_threshold) or not 0.0 <= opts.score_threshold <= 1.0:
        raise InvalidInput("options.score_threshold", f"must lie in [0, 1], got {opts.score_threshold}", "INVALID_VALUE")
    if opts.collision_checks not in _CHECKS:
        raise InvalidInput("options.collision_checks", f"unknown value {opts.collision_checks}", "INVALID_ENUM")
    check_start, check_goal = _CHECKS[opts.collision_checks]
    options = PlanOptions(
        max_grasps=max_grasps,
        score_threshold=float(opts.score_threshold),
        check_start=check_start,
        check_goal=check_goal,
        seed=int(opts.seed) if opts.HasField("seed") else 0,
        approach_distance=float(opts.approach_distance),
        approach_steps=int(opts.approach_steps) or PlanOptions().approach_steps,
        opening_margin=float(opts.opening_margin) if opts.HasField("opening_margin") else PlanOptions().opening_margin,
        target_in_start=bool(opts.target_in_start) if opts.HasField("target_in_start") else PlanOptions().target_in_start,
    )
    return ProposeCall(
        points_world=points_world,
        camera_position_world=camera_position,
        targets=targets,
        grippers=grippers,
        options=options,
        backend=request.backend,
        collision_checker=opts.collision_checker,
        robot=decode_robot(request.robot) if request.HasField("robot") else None,
        single=request.HasField("target_mask") and request.HasField("gripper"),
        cropped=int((~keep).sum()),
    )


def decode_check(request: pb.CheckCollisionRequest, config: ServerConfig) -> CollisionCall:
    """Validate and decode a CheckCollisionRequest."""
    points_world, camera_position, keep = _decode_cloud(request, config)
    if request.HasField("ignore_mask"):
        points_world = points_world[~_decode_mask(request.ignore_mask, "ignore_mask", len(keep))[keep]]
    _require(request, "gripper")
    gripper = decode_gripper(request.gripper)
    _require(request, "poses")
    shape = list(request.poses.shape)
    if len(shape) == 3 and shape[0] > config.max_poses:
        raise LimitExceeded("poses", f"{shape[0]} poses exceed the server limit of {config.max_poses}", "TOO_MANY_POSES")
    poses = codec.decode_tensor(request.poses, "poses", shape=(None, 4, 4), dtypes=_POINT_DTYPES, finite=True)
    poses = check_rigid_batch(poses, "poses")
    return CollisionCall(points_world, camera_position, gripper, poses, _decode_openings(request, gripper, len(poses)),
                         request.collision_checker, int((~keep).sum()))


def _decode_openings(request: pb.CheckCollisionRequest, gripper: GripperSpec, count: int) -> np.ndarray:
    """(K,) finger openings (m) of a CheckCollisionRequest: opening_widths, max_opening or opening_width (0: the maximum)."""
    given = [name for name, on in (("opening_widths", request.HasField("opening_widths")), ("max_opening", request.max_opening),
                                   ("opening_width", request.opening_width != 0.0)) if on]
    if len(given) > 1:
        raise InvalidInput(given[0], f"give one of opening_widths, max_opening and opening_width, not {' and '.join(given)}",
                           "CONFLICTING_FIELDS")
    if request.HasField("opening_widths"):
        field = "opening_widths"
        openings = codec.decode_tensor(request.opening_widths, field, shape=(count,), dtypes=_POINT_DTYPES, finite=True).astype(np.float64)
    else:
        field = "opening_width"
        openings = np.full(count, float(request.opening_width) or gripper.max_width)
    outside = np.flatnonzero((openings < gripper.min_width) | (openings > gripper.max_width))
    if len(outside):
        k = int(outside[0])
        where = f"[{k}] " if field == "opening_widths" else ""
        raise InvalidInput(
            field, f"{where}{openings[k]} m is outside the gripper's [{gripper.min_width}, {gripper.max_width}] m", "OPENING_OUT_OF_RANGE"
        )
    return openings


def _collision(checked: bool, score: float) -> pb.CollisionResult:
    if not checked:
        return pb.CollisionResult(status=pb.COLLISION_STATUS_NOT_CHECKED)
    return pb.CollisionResult(status=pb.COLLISION_STATUS_FREE, score=float(score))


def _encode_grasps(result: PlanResult) -> list[pb.Grasp]:
    g = result.grasps
    return [
        pb.Grasp(
            grasp_pose=codec.encode_transform(g.T_world_tcp[i]),
            base_pose=codec.encode_transform(g.T_world_base[i]),
            contact_point=codec.encode_vector(g.contacts[i]),
            width=float(g.widths[i]),
            finger_depth=float(g.depths[i]),
            score=float(g.scores[i]),
            start_collision=_collision(result.start_checked, g.start_score[i]),
            goal_collision=_collision(result.goal_checked, g.goal_score[i]),
            goal_grasp_pose=codec.encode_transform(g.T_world_tcp_goal[i]),
            goal_base_pose=codec.encode_transform(g.T_world_base_goal[i]),
            opening_width=float(g.openings[i]),
            width_verified=bool(g.width_verified[i]),
            flipped=bool(g.flipped[i]),
            grasp_joint_positions=g.q_grasp[i].tolist(),
            goal_joint_positions=g.q_goal[i].tolist(),
        )
        for i in range(len(g))
    ]


def _encode_plan(result: PlanResult, gripper: GripperSpec) -> pb.GripperPlan:
    s = summarize(result)
    found = s.grasps_found > 0
    return pb.GripperPlan(
        gripper=encode_gripper(gripper),
        grasps=_encode_grasps(result),
        rejected=pb.RejectionCounts(**result.rejected),
        timings=[pb.StageTiming(stage=k, milliseconds=v) for k, v in result.timings_ms.items()],
        summary=pb.PlanSummary(
            grasps_found=s.grasps_found,
            best_score=s.best_score,
            best_start_collision=_collision(s.start_checked and found, s.best_start_score),
            best_goal_collision=_collision(s.goal_checked and found, s.best_goal_score),
            feasible=s.feasible,
        ),
    )


def _encode_target(plans: list[PlanResult], error: InvalidInput | None, grippers: list[GripperSpec]) -> pb.TargetPlans:
    if error is not None:
        return pb.TargetPlans(best_gripper=-1, error_reason=error.reason, error_field=error.field, error_message=str(error))
    best = best_gripper([summarize(r) for r in plans])
    return pb.TargetPlans(plans=[_encode_plan(r, g) for r, g in zip(plans, grippers, strict=True)], best_gripper=best,
                          best_gripper_name=grippers[best].name if best >= 0 else "")


def encode_propose(many: ManyPlans, call: ProposeCall, backend: str, checker: str, request_id: str,
                   timings_ms: dict[str, float]) -> pb.ProposeGraspsResponse:
    """Build the ProposeGraspsResponse of a request's plans (returned grasps are collision-free where checked);
    timings_ms: the call's shared stages (the single-question form adds its plan's own)."""
    response = pb.ProposeGraspsResponse(
        targets=[_encode_target(plans, error, call.grippers) for plans, error in zip(many.plans, many.errors, strict=True)],
        backend=backend,
        collision_checker=checker if (call.options.check_start or call.options.check_goal) and checker else "",
        request_id=request_id,
        joint_names=list(call.robot.arm.joint_names) if call.robot is not None else [],
        cropped_points=call.cropped,
    )
    if call.single:
        result = many.plans[0][0]
        response.grasps.extend(_encode_grasps(result))
        response.rejected.CopyFrom(pb.RejectionCounts(**result.rejected))
        response.gripper.CopyFrom(encode_gripper(call.grippers[0]))
        timings_ms = {**timings_ms, **result.timings_ms}
    response.timings.extend(pb.StageTiming(stage=k, milliseconds=v) for k, v in timings_ms.items())
    return response


def encode_check(result: CollisionResult, checker: str, request_id: str, timings: dict[str, float], cropped: int = 0) -> pb.CheckCollisionResponse:
    return pb.CheckCollisionResponse(
        cropped_points=cropped,
        in_collision=result.in_collision.tolist(),
        scores=result.score.tolist(),
        collision_checker=checker,
        request_id=request_id,
        timings=[pb.StageTiming(stage=k, milliseconds=v) for k, v in timings.items()],
    )
