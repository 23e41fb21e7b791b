"""GraspPlannerClient: numpy in, dataclasses of numpy arrays out.

Frames and units follow proto/gacgn/v1/grasp_planner.proto: metres; poses are
(4, 4) homogeneous matrices T_world_x; with no camera_pose the world frame is
the camera frame.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import grpc
import numpy as np

from gacgn_client import codec
from gacgn_client.errors import GraspPlannerError
from gacgn_client.pb import grasp_planner_pb2 as pb
from gacgn_client.pb import grasp_planner_pb2_grpc as pb_grpc

_COLLISION_CHECKS = {
    "start_and_goal": pb.COLLISION_CHECKS_START_AND_GOAL,
    "start": pb.COLLISION_CHECKS_START,
    "goal": pb.COLLISION_CHECKS_GOAL,
    "none": pb.COLLISION_CHECKS_NONE,
}


@dataclass(frozen=True)
class GraspSet:
    """K grasps, best first, world frame.

    grasp_poses, base_poses, goal_grasp_poses, goal_base_poses: (K, 4, 4) T_world_tcp / T_world_base
    at the start and after T_target. contacts: (K, 3) m. widths, finger_depths, opening_widths: (K,) m.
    scores: (K,). width_verified: (K,) bool, False where widths is only a lower bound (far side unseen;
    the fingers then approach fully open). start_collision_scores, goal_collision_scores: (K,) (0 where not checked).
    With a robot: flipped (K,) bool (the candidate turned 180 deg about its approach, the variant the arm reaches);
    grasp_joint_positions, goal_joint_positions (K, J) rad in joint_names order. Without one: all False, (K, 0), ().
    """

    grasp_poses: np.ndarray
    base_poses: np.ndarray
    goal_grasp_poses: np.ndarray
    goal_base_poses: np.ndarray
    contacts: np.ndarray
    widths: np.ndarray
    finger_depths: np.ndarray
    opening_widths: np.ndarray
    scores: np.ndarray
    width_verified: np.ndarray
    start_collision_scores: np.ndarray
    goal_collision_scores: np.ndarray
    start_checked: bool
    goal_checked: bool
    backend: str
    collision_checker: str
    request_id: str
    timings_ms: dict[str, float] = field(default_factory=dict)
    rejected: dict[str, int] = field(default_factory=dict)
    flipped: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    grasp_joint_positions: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    goal_joint_positions: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    joint_names: tuple[str, ...] = ()
    cropped_points: int = 0
    """Points the server left out as outside its workspace radius (masks cropped with them)."""

    def __len__(self) -> int:
        return len(self.scores)


@dataclass(frozen=True)
class GripperPlan:
    """One gripper's answer for one target: its grasps (timings_ms: this gripper's own stages), and a summary:
    grasps_found, best_score (0 when none), feasible (at least one grasp checked free at the start and the goal,
    and reachable with a robot)."""

    gripper: pb.GripperSpec
    grasps: GraspSet
    grasps_found: int
    best_score: float
    feasible: bool

    @property
    def gripper_name(self) -> str:
        return self.gripper.name


@dataclass(frozen=True)
class TargetPlans:
    """One target's answer: a GripperPlan per requested gripper (request order) and the best gripper's index
    into them (-1 when none has a grasp) and name; error_reason / error_field / error_message say why a
    target has no plans (e.g. EMPTY_MASK: its mask selects no point)."""

    plans: list[GripperPlan]
    best_gripper: int
    best_gripper_name: str
    error_reason: str = ""
    error_field: str = ""
    error_message: str = ""

    @property
    def best(self) -> GripperPlan | None:
        """The best gripper's plan, None when no gripper has a grasp."""
        return self.plans[self.best_gripper] if self.best_gripper >= 0 else None


@dataclass(frozen=True)
class ManyPlans:
    """A call's answer for several targets and grippers: targets[t].plans[g]; timings_ms: the stages they
    shared (decode, candidates: one network pass, encode_wait, encode)."""

    targets: list[TargetPlans]
    backend: str
    collision_checker: str
    request_id: str
    timings_ms: dict[str, float] = field(default_factory=dict)
    cropped_points: int = 0


@dataclass(frozen=True)
class BestGripper:
    """best_gripper's answer: the index into the grippers asked (-1 when none has a grasp), its name, and
    its grasps (empty when none), with every gripper's plan."""

    index: int
    name: str
    grasps: GraspSet | None
    plans: list[GripperPlan]


@dataclass(frozen=True)
class CollisionCheck:
    """in_collision: (K,) bool; scores: (K,) float32 in [0, 1]."""

    in_collision: np.ndarray
    scores: np.ndarray
    collision_checker: str
    request_id: str
    timings_ms: dict[str, float] = field(default_factory=dict)
    cropped_points: int = 0
    """Points the server left out as outside its workspace radius."""


def gripper_message(gripper: str | dict | pb.GripperSpec | pb.Gripper) -> pb.Gripper:
    """A pb.Gripper from a preset name, a dict of GripperSpec fields (metres) or a GripperSpec message.

    A dict may carry "body_mesh": a closed mesh in the gripper's base frame, as a (vertices (V, 3),
    triangles (F, 3)) pair or any object with `vertices` and `faces` (e.g. a trimesh.Trimesh)."""
    if isinstance(gripper, pb.Gripper):
        return gripper
    if isinstance(gripper, str):
        return pb.Gripper(preset=gripper)
    if isinstance(gripper, pb.GripperSpec):
        return pb.Gripper(spec=gripper)
    if isinstance(gripper, dict):
        fields = dict(gripper)
        body = fields.pop("body_mesh", None)
        unknown = set(fields) - set(codec.GRIPPER_FIELDS) - {"name"}
        if unknown:
            known = [*codec.GRIPPER_FIELDS, "name", "body_mesh"]
            raise ValueError(f"unknown gripper fields {sorted(unknown)}; known: {known}")
        spec = pb.GripperSpec(**fields)
        if body is not None:
            vertices, triangles = (body.vertices, body.faces) if hasattr(body, "faces") else body
            spec.body_mesh.CopyFrom(codec.encode_mesh(vertices, triangles))
        return pb.Gripper(spec=spec)
    raise TypeError(f"gripper must be a preset name, a dict or a GripperSpec, got {type(gripper).__name__}")


ROBOT_KEYS = ("preset", "urdf", "base_link", "tip_link", "T_world_robot", "T_flange_gripper", "home", "pre_grasp", "lift")
"""Keys of a robot dict (robot_message)."""


def robot_message(robot: str | dict | pb.Robot) -> pb.Robot:
    """A pb.Robot from a preset name ("panda") or a dict with either "preset" or "urdf" (the URDF's text) plus
    "base_link" and "tip_link", and optionally "T_world_robot" (4, 4: the arm's base link in the world),
    "T_flange_gripper" (4, 4: the gripper base frame in the tip link), "home" (J,) rad, "pre_grasp" and "lift" (m)."""
    if isinstance(robot, pb.Robot):
        return robot
    if isinstance(robot, str):
        return pb.Robot(preset=robot)
    if not isinstance(robot, dict):
        raise TypeError(f"robot must be a preset name, a dict or a Robot message, got {type(robot).__name__}")
    unknown = set(robot) - set(ROBOT_KEYS)
    if unknown:
        raise ValueError(f"unknown robot keys {sorted(unknown)}; known: {list(ROBOT_KEYS)}")
    if ("preset" in robot) == ("urdf" in robot):
        raise ValueError("a robot dict needs exactly one of 'preset' and 'urdf'")
    message = pb.Robot()
    if "preset" in robot:
        message.preset = robot["preset"]
    else:
        message.urdf.CopyFrom(pb.UrdfArm(urdf=robot["urdf"], base_link=robot.get("base_link", ""), tip_link=robot.get("tip_link", "")))
    if robot.get("T_world_robot") is not None:
        message.base_pose.CopyFrom(codec.encode_transform(robot["T_world_robot"]))
    if robot.get("T_flange_gripper") is not None:
        message.flange_to_gripper.CopyFrom(codec.encode_transform(robot["T_flange_gripper"]))
    if robot.get("home") is not None:
        message.home_positions.extend(np.asarray(robot["home"], dtype=np.float64).reshape(-1).tolist())
    if robot.get("pre_grasp") is not None:
        message.pre_grasp_distance = float(robot["pre_grasp"])
    if robot.get("lift") is not None:
        message.lift_distance = float(robot["lift"])
    return message


def _points_tensor(points: np.ndarray, name: str) -> pb.Tensor:
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"{name} must be (N, 3), got {points.shape}")
    if points.dtype not in (np.float32, np.float64):
        points = points.astype(np.float32)
    return codec.encode_tensor(points)


def _mask_tensor(mask: np.ndarray, n: int, name: str) -> pb.Tensor:
    mask = np.asarray(mask)
    if mask.shape != (n,):
        raise ValueError(f"{name} must be ({n},) to match points, got {mask.shape}")
    return codec.encode_tensor(mask.astype(bool))


class GraspPlannerClient:
    """Client of GraspPlannerService. Use as a context manager or call close().

    target: "host:port". timeout: default deadline per call, seconds. retries: extra attempts
    on UNAVAILABLE only, with exponential backoff starting at backoff_s. TLS: tls_ca (PEM bytes or a path: the CA
    that signed the server's certificate; None with tls=True: the system's roots), and for mutual TLS tls_cert and
    tls_key (the client's certificate chain and key). token: a bearer token sent as `authorization` metadata on
    every call (for a server started with --auth-token-file). round_robin: spread calls over every address the
    target resolves to, one call to each in turn (a target such as "dns:///gacgn.default.svc:50051", a headless
    Kubernetes Service, or "ipv4:10.0.0.1:50051,10.0.0.2:50051"); a replica that drains or goes away drops out.
    """

    def __init__(
        self,
        target: str,
        timeout: float = 30.0,
        retries: int = 3,
        backoff_s: float = 0.2,
        max_message_mb: int = 64,
        *,
        tls: bool = False,
        tls_ca: bytes | str | None = None,
        tls_cert: bytes | str | None = None,
        tls_key: bytes | str | None = None,
        token: str | None = None,
        round_robin: bool = False,
    ) -> None:
        self.target = target
        self.timeout = timeout
        self.retries = retries
        self.backoff_s = backoff_s
        self._auth = (("authorization", f"Bearer {token}"),) if token else ()
        size = max_message_mb * 1024 * 1024
        options = [("grpc.max_receive_message_length", size), ("grpc.max_send_message_length", size)]
        if round_robin:
            options.append(("grpc.lb_policy_name", "round_robin"))
        self._channel = open_channel(target, tls=tls, tls_ca=tls_ca, tls_cert=tls_cert, tls_key=tls_key, options=options)
        self._stub = pb_grpc.GraspPlannerServiceStub(self._channel)

    def __enter__(self) -> GraspPlannerClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._channel.close()

    def _invoke(self, method, request, timeout: float | None, request_id: str = ""):
        deadline = self.timeout if timeout is None else timeout
        metadata = ((("x-request-id", request_id),) if request_id else ()) + self._auth or None
        for attempt in range(self.retries + 1):
            try:
                return method(request, timeout=deadline, metadata=metadata)
            except grpc.RpcError as e:
                if e.code() != grpc.StatusCode.UNAVAILABLE or attempt == self.retries:
                    raise GraspPlannerError.from_rpc_error(e) from None
                time.sleep(self.backoff_s * 2**attempt)
        raise AssertionError("unreachable")  # pragma: no cover

    def wait_until_ready(self, timeout: float = 60.0) -> None:
        """Block until GetServerInfo answers (the server is loaded and warmed up)."""
        end = time.monotonic() + timeout
        while True:
            try:
                self._stub.GetServerInfo(pb.GetServerInfoRequest(), timeout=max(0.1, min(5.0, end - time.monotonic())),
                                         metadata=self._auth or None)
                return
            except grpc.RpcError as e:
                if e.code() not in (grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.DEADLINE_EXCEEDED):
                    raise GraspPlannerError.from_rpc_error(e) from None
                if time.monotonic() >= end:
                    raise GraspPlannerError.from_rpc_error(e) from None
                time.sleep(0.1)

    def propose_grasps(
        self,
        points: np.ndarray,
        mask: np.ndarray,
        T_target: np.ndarray | None = None,
        gripper: str | dict | pb.GripperSpec = "panda",
        *,
        camera_pose: np.ndarray | None = None,
        points_in_world: bool = False,
        max_grasps: int = 20,
        score_threshold: float = 0.0,
        collision_checks: str = "start_and_goal",
        collision_checker: str = "",
        backend: str = "",
        seed: int | None = None,
        robot: str | dict | pb.Robot | None = None,
        timeout: float | None = None,
        request_id: str = "",
        approach_distance: float = 0.0,
        approach_steps: int = 0,
        opening_margin: float | None = None,
        target_in_start: bool | None = None,
    ) -> GraspSet:
        """Grasps on the masked target for `gripper`.

        points: (N, 3) metres, camera frame (or world frame with points_in_world, which needs camera_pose).
        mask: (N,) bool, the target's points. T_target: (4, 4) world-frame motion of the object (None = pick only).
        camera_pose: (4, 4) T_world_camera. collision_checks: "start_and_goal", "start", "goal" or "none".
        robot: the arm holding the gripper (robot_message: "panda" or a dict); only grasps it can execute at the
        start and at the goal come back, each with its joint positions. request_id: your own id for this call
        (1-64 of letters, digits and . _ : / -), sent as `x-request-id` metadata: the server logs it and
        answers with it; "" lets the server make one. approach_distance: m, also check each grasp along its last
        approach_distance of approach (and of the place at the goal), at approach_steps poses (0: 4); 0: off.
        opening_margin: m per finger beyond each grasp's width that the fingers open on the approach (at most the
        gripper's max_width); None: the server's default (0.005). target_in_start: whether the start check's learned
        occupancy includes the target (False: the scene without it, the target's observed points still tested; None:
        the server's default, True).
        """
        request = self._propose_request(points, points_in_world, camera_pose, T_target, robot, backend, max_grasps, score_threshold,
                                        collision_checks, collision_checker, seed, approach_distance, approach_steps, opening_margin,
                                        target_in_start)
        request.target_mask.CopyFrom(_mask_tensor(mask, len(points), "mask"))
        request.gripper.CopyFrom(gripper_message(gripper))
        response = self._invoke(self._stub.ProposeGrasps, request, timeout, request_id)
        return _grasp_set(response)

    @staticmethod
    def _propose_request(points, points_in_world, camera_pose, T_target, robot, backend, max_grasps, score_threshold, collision_checks,
                         collision_checker, seed, approach_distance, approach_steps, opening_margin,
                         target_in_start=None) -> pb.ProposeGraspsRequest:
        """A ProposeGraspsRequest without its targets and grippers (propose_grasps' arguments)."""
        if collision_checks not in _COLLISION_CHECKS:
            raise ValueError(f"collision_checks must be one of {sorted(_COLLISION_CHECKS)}, got {collision_checks!r}")
        request = pb.ProposeGraspsRequest(
            points=_points_tensor(points, "points"),
            points_frame=pb.POINTS_FRAME_WORLD if points_in_world else pb.POINTS_FRAME_CAMERA,
            options=pb.ProposeOptions(
                max_grasps=max_grasps,
                score_threshold=score_threshold,
                collision_checks=_COLLISION_CHECKS[collision_checks],
                collision_checker=collision_checker,
                seed=seed,
                approach_distance=approach_distance,
                approach_steps=approach_steps,
                opening_margin=opening_margin,
                target_in_start=target_in_start,
            ),
            backend=backend,
        )
        if camera_pose is not None:
            request.camera_pose.CopyFrom(codec.encode_transform(camera_pose))
        if T_target is not None:
            request.target_transform.CopyFrom(codec.encode_transform(T_target))
        if robot is not None:
            request.robot.CopyFrom(robot_message(robot))
        return request

    def propose_many(
        self,
        points: np.ndarray,
        masks: list[np.ndarray] | np.ndarray,
        grippers: list[str | dict | pb.GripperSpec],
        T_target: np.ndarray | None = None,
        *,
        T_targets: list[np.ndarray | None] | None = None,
        camera_pose: np.ndarray | None = None,
        points_in_world: bool = False,
        max_grasps: int = 20,
        score_threshold: float = 0.0,
        collision_checks: str = "start_and_goal",
        collision_checker: str = "",
        backend: str = "",
        seed: int | None = None,
        robot: str | dict | pb.Robot | None = None,
        timeout: float | None = None,
        request_id: str = "",
        approach_distance: float = 0.0,
        approach_steps: int = 0,
        opening_margin: float | None = None,
        target_in_start: bool | None = None,
    ) -> ManyPlans:
        """Grasps for several targets and several grippers in one call (one network pass, one scene encoding).

        masks: a list of (N,) bool target masks, or one (N,) mask. grippers: preset names, dicts or GripperSpecs.
        T_target: (4, 4) the move shared by every target (None: pick only); T_targets: one (4, 4) or None per mask,
        None taking T_target. The other arguments are propose_grasps'. A mask that selects no point answers its
        target with error_reason EMPTY_MASK and the others are still answered."""
        masks = [masks] if isinstance(masks, np.ndarray) and masks.ndim == 1 else list(masks)
        if T_targets is not None and len(T_targets) != len(masks):
            raise ValueError(f"T_targets has {len(T_targets)} entries for {len(masks)} masks")
        request = self._propose_request(points, points_in_world, camera_pose, T_target, robot, backend, max_grasps, score_threshold,
                                        collision_checks, collision_checker, seed, approach_distance, approach_steps, opening_margin,
                                        target_in_start)
        for i, mask in enumerate(masks):
            target = request.targets.add(mask=_mask_tensor(mask, len(points), f"masks[{i}]"))
            if T_targets is not None and T_targets[i] is not None:
                target.target_transform.CopyFrom(codec.encode_transform(T_targets[i]))
        request.grippers.extend(gripper_message(g) for g in grippers)
        response = self._invoke(self._stub.ProposeGrasps, request, timeout, request_id)
        return _many_plans(response)

    def best_gripper(
        self,
        points: np.ndarray,
        mask: np.ndarray,
        grippers: list[str | dict | pb.GripperSpec],
        T_target: np.ndarray | None = None,
        **kwargs,
    ) -> BestGripper:
        """Which of `grippers` fits this target and move best (the server's choice: the feasible plan with the best
        top score; see TargetPlans.best_gripper in the proto), with its grasps; one call, one network pass.
        kwargs: propose_many's."""
        answer = self.propose_many(points, [mask], grippers, T_target, **kwargs).targets[0]
        best = answer.best
        return BestGripper(answer.best_gripper, answer.best_gripper_name, best.grasps if best is not None else None, answer.plans)

    def check_collision(
        self,
        points: np.ndarray,
        poses: np.ndarray,
        gripper: str | dict | pb.GripperSpec = "panda",
        *,
        ignore_mask: np.ndarray | None = None,
        camera_pose: np.ndarray | None = None,
        points_in_world: bool = False,
        opening_width: float = 0.0,
        collision_checker: str = "",
        timeout: float | None = None,
        openings: float | np.ndarray | None = None,
        request_id: str = "",
    ) -> CollisionCheck:
        """Collision flags for gripper base poses (K, 4, 4) T_world_base against the cloud (N, 3).

        ignore_mask: (N,) bool points to leave out (e.g. a held object). openings: the finger opening in
        metres, one for every pose or (K,) one per pose (0 is a closed gripper); None: the gripper's
        max_width. opening_width: the older single opening (m, 0 = max), used only when openings is None.
        request_id: as for propose_grasps.
        """
        poses = np.asarray(poses, dtype=np.float64)
        if poses.ndim != 3 or poses.shape[1:] != (4, 4):
            raise ValueError(f"poses must be (K, 4, 4), got {poses.shape}")
        request = pb.CheckCollisionRequest(
            points=_points_tensor(points, "points"),
            points_frame=pb.POINTS_FRAME_WORLD if points_in_world else pb.POINTS_FRAME_CAMERA,
            gripper=gripper_message(gripper),
            poses=codec.encode_tensor(poses),
            collision_checker=collision_checker,
        )
        if openings is not None:
            if opening_width:
                raise ValueError("give openings or opening_width, not both")
            values = np.asarray(openings, dtype=np.float64)
            values = np.full(len(poses), float(values)) if values.ndim == 0 else values
            if values.shape != (len(poses),):
                raise ValueError(f"openings must be a number or ({len(poses)},), one per pose, got shape {values.shape}")
            request.opening_widths.CopyFrom(codec.encode_tensor(values))
        elif opening_width:
            request.opening_width = opening_width
        else:
            request.max_opening = True
        if ignore_mask is not None:
            request.ignore_mask.CopyFrom(_mask_tensor(ignore_mask, len(points), "ignore_mask"))
        if camera_pose is not None:
            request.camera_pose.CopyFrom(codec.encode_transform(camera_pose))
        response = self._invoke(self._stub.CheckCollision, request, timeout, request_id)
        return CollisionCheck(
            in_collision=np.array(response.in_collision, dtype=bool),
            scores=np.array(response.scores, dtype=np.float32),
            collision_checker=response.collision_checker,
            request_id=response.request_id,
            timings_ms={t.stage: t.milliseconds for t in response.timings},
            cropped_points=response.cropped_points,
        )

    def server_info(self, timeout: float | None = None) -> pb.GetServerInfoResponse:
        """Backends, checkers, models, gripper and robot presets and limits of the server."""
        return self._invoke(self._stub.GetServerInfo, pb.GetServerInfoRequest(), timeout)


def open_channel(target: str, *, tls: bool = False, tls_ca: bytes | str | None = None, tls_cert: bytes | str | None = None,
                 tls_key: bytes | str | None = None, options: list | None = None) -> grpc.Channel:
    """A channel to target: TLS when tls or any PEM is given (tls_ca None: the system's roots; tls_cert and tls_key
    for mutual TLS; PEM bytes or file paths), plaintext otherwise."""
    if tls or tls_ca or tls_cert:
        return grpc.secure_channel(target, grpc.ssl_channel_credentials(_pem(tls_ca), _pem(tls_key), _pem(tls_cert)), options=options)
    return grpc.insecure_channel(target, options=options)


def _pem(value: bytes | str | None) -> bytes | None:
    """PEM bytes from bytes or a file path (None stays None)."""
    if value is None or isinstance(value, bytes):
        return value
    with open(value, "rb") as f:
        return f.read()


def _poses(transforms) -> np.ndarray:
    if not transforms:
        return np.zeros((0, 4, 4))
    return np.stack([codec.decode_transform(t, "grasp") for t in transforms])


def _grasp_set(response: pb.ProposeGraspsResponse, plan: pb.GripperPlan | None = None) -> GraspSet:
    """The GraspSet of the response's top-level grasps, or of one of its plans."""
    gs = response.grasps if plan is None else plan.grasps
    rejected = response.rejected if plan is None else plan.rejected
    timings = response.timings if plan is None else plan.timings
    not_checked = pb.COLLISION_STATUS_NOT_CHECKED
    return GraspSet(
        grasp_poses=_poses([g.grasp_pose for g in gs]),
        base_poses=_poses([g.base_pose for g in gs]),
        goal_grasp_poses=_poses([g.goal_grasp_pose for g in gs]),
        goal_base_poses=_poses([g.goal_base_pose for g in gs]),
        contacts=np.array([codec.decode_vector(g.contact_point) for g in gs]).reshape(-1, 3),
        widths=np.array([g.width for g in gs]),
        finger_depths=np.array([g.finger_depth for g in gs]),
        opening_widths=np.array([g.opening_width for g in gs]),
        scores=np.array([g.score for g in gs], dtype=np.float32),
        width_verified=np.array([g.width_verified for g in gs], dtype=bool),
        start_collision_scores=np.array([g.start_collision.score for g in gs], dtype=np.float32),
        goal_collision_scores=np.array([g.goal_collision.score for g in gs], dtype=np.float32),
        start_checked=bool(gs) and gs[0].start_collision.status != not_checked,
        goal_checked=bool(gs) and gs[0].goal_collision.status != not_checked,
        backend=response.backend,
        collision_checker=response.collision_checker,
        request_id=response.request_id,
        timings_ms={t.stage: t.milliseconds for t in timings},
        rejected={f.name: getattr(rejected, f.name) for f in pb.RejectionCounts.DESCRIPTOR.fields},
        flipped=np.array([g.flipped for g in gs], dtype=bool),
        grasp_joint_positions=np.array([list(g.grasp_joint_positions) for g in gs]).reshape(len(gs), len(response.joint_names)),
        goal_joint_positions=np.array([list(g.goal_joint_positions) for g in gs]).reshape(len(gs), len(response.joint_names)),
        joint_names=tuple(response.joint_names),
        cropped_points=response.cropped_points,
    )


def _many_plans(response: pb.ProposeGraspsResponse) -> ManyPlans:
    targets = [
        TargetPlans(
            plans=[GripperPlan(p.gripper, _grasp_set(response, p), p.summary.grasps_found, p.summary.best_score, p.summary.feasible)
                   for p in t.plans],
            best_gripper=t.best_gripper,
            best_gripper_name=t.best_gripper_name,
            error_reason=t.error_reason,
            error_field=t.error_field,
            error_message=t.error_message,
        )
        for t in response.targets
    ]
    return ManyPlans(targets, response.backend, response.collision_checker, response.request_id,
                     {t.stage: t.milliseconds for t in response.timings}, response.cropped_points)
