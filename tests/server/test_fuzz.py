"""Property-based fuzzing (hypothesis) of request decoding, validation and the planner: any request either decodes
and plans, or fails with a documented status and reason; nothing crashes, nothing hangs.

`make test` runs the short profile (2,000 decoded requests of each kind, 150 planned); `make fuzz` the long one
(GACGN_FUZZ=long: 20,000 and 1,000). Errors must carry a reason listed in the README's error table.
"""

from __future__ import annotations

import os
import pathlib
import re

import numpy as np
from gacgn_client import codec
from gacgn_client.errors import FieldError
from gacgn_client.pb import grasp_planner_pb2 as pb
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from gacgn.core.deadline import Deadline
from gacgn.core.grippers import PRESETS
from gacgn.planning.backends import default_registry
from gacgn_server import convert
from gacgn_server.config import ServerConfig
from gacgn_server.errors import status_for

LONG = os.environ.get("GACGN_FUZZ") == "long"
DECODE_EXAMPLES = 20_000 if LONG else 2_000
PLAN_EXAMPLES = 1_000 if LONG else 150
CONFIG = ServerConfig(max_points=2_000, max_poses=200, max_grasps=50, max_grippers=3, max_targets=3)
README = (pathlib.Path(__file__).resolve().parents[2] / "README.md").read_text()
DOCUMENTED = set(re.findall(r"`([A-Z][A-Z_]+)`", README[README.index("### Errors"):README.index("## Python client")]))
FUZZ = settings(deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large], database=None, derandomize=True)

finite = st.floats(-1.0, 1.0, allow_nan=False, width=32)


def chance(draw, p: float) -> bool:
    """True with probability about p (hypothesis leans towards 0, the True end, when it explores)."""
    return draw(st.integers(0, 999)) < int(1000 * p)


def usually(draw, common, *rare, p: float = 0.85):
    """`common` with probability about p, otherwise one of `rare`."""
    return common if chance(draw, p) else draw(st.sampled_from(rare))
odd_float = st.one_of(finite, st.sampled_from([np.nan, np.inf, -np.inf, 0.0, 1e30, -1e-30, 2.0, 3.0]))


@st.composite
def bad_tensors(draw) -> pb.Tensor:
    """Malformed tensors: bytes that do not fit, odd dtypes, odd or overflowing shapes."""
    shape = draw(st.lists(st.integers(-3, 2**62), min_size=0, max_size=4))
    dtype = draw(st.sampled_from([0, pb.DATA_TYPE_INT32, 9, pb.DATA_TYPE_FLOAT32, pb.DATA_TYPE_BOOL]))
    return pb.Tensor(dtype=dtype, shape=shape, data=draw(st.binary(max_size=200)))


@st.composite
def points_tensors(draw, n: int) -> pb.Tensor:
    """An (n, 3) cloud of a table and a box (float32 or float64, a NaN now and then), or a malformed tensor."""
    if not chance(draw, 0.9):
        return draw(bad_tensors())
    seed = draw(st.integers(0, 2**16))
    rng = np.random.default_rng(seed)
    table = rng.uniform([-0.2, -0.2, 0.0], [0.2, 0.2, 0.0], (n, 3))
    box = rng.uniform([-0.03, -0.02, 0.0], [0.03, 0.02, 0.05], (n, 3))
    points = np.where((np.arange(n) % 3 == 0)[:, None], box, table)
    if not chance(draw, 0.95) and n:
        points[draw(st.integers(0, n - 1)), draw(st.integers(0, 2))] = draw(st.sampled_from([np.nan, np.inf, 1e6]))
    return codec.encode_tensor(points.astype(draw(st.sampled_from([np.float32, np.float64]))))


@st.composite
def mask_tensors(draw, n: int) -> pb.Tensor:
    """A mask over n points (the box's, or random, or none set; now and then the wrong length), or a malformed one."""
    if not chance(draw, 0.9):
        return draw(bad_tensors())
    length = usually(draw, n, n + 1, max(0, n - 1), p=0.9)
    kind = usually(draw, "box", "random", "none", "all", p=0.7)
    index = np.arange(length)
    mask = {"box": index % 3 == 0, "random": np.random.default_rng(length).random(length) < 0.3, "none": np.zeros(length, bool),
            "all": np.ones(length, bool)}[kind]
    return codec.encode_tensor(mask.astype(draw(st.sampled_from([bool, np.uint8]))))


@st.composite
def pose_tensors(draw, k: int) -> pb.Tensor:
    """k gripper poses above the table (rigid, or now and then not), or a malformed tensor."""
    if not chance(draw, 0.9):
        return draw(bad_tensors())
    poses = np.repeat(np.eye(4)[None], k, axis=0)
    for i in range(k):
        poses[i, :3, :3] = rotation(draw)
        poses[i, :3, 3] = draw(st.lists(st.floats(-0.3, 0.3), min_size=3, max_size=3))
    if k and not chance(draw, 0.9):
        poses[0, 0, 0] = draw(st.sampled_from([2.0, np.nan]))
    return codec.encode_tensor(poses)


def rotation(draw) -> np.ndarray:
    q = np.asarray(draw(st.lists(st.floats(-1, 1, allow_nan=False), min_size=4, max_size=4))) + np.array([1e-3, 0, 0, 0])
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


@st.composite
def transforms(draw) -> pb.Transform:
    if chance(draw, 0.85):
        T = np.eye(4)
        T[:3, :3] = rotation(draw)
        T[:3, 3] = draw(st.lists(st.floats(-0.5, 0.5), min_size=3, max_size=3))
        return codec.encode_transform(T)
    return pb.Transform(matrix=draw(st.lists(odd_float, min_size=0, max_size=17)))


@st.composite
def grippers(draw) -> pb.Gripper:
    if chance(draw, 0.5):
        return pb.Gripper(preset=usually(draw, draw(st.sampled_from(list(PRESETS))), "", "no_such_gripper", p=0.9))
    base = PRESETS["panda"].as_dict()
    spec = pb.GripperSpec(name="fuzz")
    for name in base:
        if name != "name":
            setattr(spec, name, float(base[name] * usually(draw, 1.0, 0.5, 2.0, 0.0, -1.0, 1e-6, 40.0, p=0.97)))
    if not chance(draw, 0.9):
        spec.body_mesh.CopyFrom(pb.Mesh(vertices=draw(st.lists(odd_float, max_size=30)),
                                        triangles=draw(st.lists(st.integers(0, 12), max_size=24))))
    return pb.Gripper(spec=spec)


@st.composite
def propose_requests(draw) -> pb.ProposeGraspsRequest:
    n = draw(st.integers(1, 150))
    request = pb.ProposeGraspsRequest(points=draw(points_tensors(n)), points_frame=usually(draw, 0, 1, 2, 7, p=0.7),
                                      backend=usually(draw, "geometric", "", "nope", p=0.7))
    if chance(draw, 0.8):
        request.target_mask.CopyFrom(draw(mask_tensors(n)))
    else:
        if not chance(draw, 0.8):
            request.target_mask.CopyFrom(draw(mask_tensors(n)))
        for _ in range(draw(st.integers(0, 4))):
            target = request.targets.add(mask=draw(mask_tensors(n)))
            if chance(draw, 0.5):
                target.target_transform.CopyFrom(draw(transforms()))
    for name, p in (("camera_pose", 0.8), ("target_transform", 0.5)):
        if chance(draw, p):
            getattr(request, name).CopyFrom(draw(transforms()))
    if chance(draw, 0.8):
        request.gripper.CopyFrom(draw(grippers()))
    else:
        if not chance(draw, 0.8):
            request.gripper.CopyFrom(draw(grippers()))
        request.grippers.extend(draw(st.lists(grippers(), max_size=4)))
    o = request.options
    o.max_grasps = usually(draw, draw(st.sampled_from([0, 1, 5, 20, 50])), 51, 1000, p=0.9)
    o.score_threshold = usually(draw, 0.0, 0.3, 1.0, 1.5, -0.1, float("nan"), p=0.8)
    o.collision_checks = usually(draw, 0, 1, 2, 3, 4, 9, p=0.6)
    o.collision_checker = usually(draw, "", "pointcloud", "nope", p=0.7)
    o.approach_distance = usually(draw, 0.0, 0.05, 0.6, -0.1, float("nan"), p=0.8)
    o.approach_steps = usually(draw, 0, 1, 4, 16, 17, p=0.8)
    if not chance(draw, 0.8):
        o.opening_margin = draw(st.sampled_from([0.0, 0.005, 0.1, 0.2, -0.01, float("nan"), float("inf")]))
    if chance(draw, 0.5):
        o.seed = draw(st.integers(0, 2**64 - 1))
    if not chance(draw, 0.9):
        request.robot.CopyFrom(pb.Robot(preset=usually(draw, "panda", "nope", "", p=0.6)))
    return request


@st.composite
def check_requests(draw) -> pb.CheckCollisionRequest:
    n = draw(st.integers(1, 150))
    request = pb.CheckCollisionRequest(points=draw(points_tensors(n)), points_frame=usually(draw, 0, 1, 2, p=0.7),
                                       collision_checker=usually(draw, "", "pointcloud", "nope", p=0.7))
    if request.points_frame == 2 or chance(draw, 0.5):
        request.camera_pose.CopyFrom(draw(transforms()))
    k = draw(st.integers(0, 12))
    if chance(draw, 0.9):
        request.poses.CopyFrom(draw(pose_tensors(k)))
    if chance(draw, 0.9):
        request.gripper.CopyFrom(draw(grippers()))
    if chance(draw, 0.3):
        request.ignore_mask.CopyFrom(draw(mask_tensors(n)))
    which = usually(draw, 0, 1, 2, 3, p=0.4)
    if which == 1:
        request.opening_width = draw(odd_float)
    elif which == 2:
        request.max_opening = True
    elif which == 3:
        request.opening_widths.CopyFrom(codec.encode_tensor(np.asarray(draw(st.lists(odd_float, min_size=k, max_size=k + 1)))))
    return request


def assert_documented(error: Exception) -> None:
    """A decoding or planning failure: one the server maps to its status (never INTERNAL), with a README reason."""
    assert isinstance(error, FieldError), f"{type(error).__name__}: {error}"
    assert status_for(error, "fuzz") is not None
    assert error.reason in DOCUMENTED, f"reason {error.reason!r} ({error.field}: {error}) is not in the README's error table"


@settings(FUZZ, max_examples=DECODE_EXAMPLES)
@given(propose_requests())
def test_propose_requests_decode_or_fail_documented(request):
    try:
        convert.decode_propose(request, CONFIG)
    except Exception as e:  # noqa: BLE001 - the property is about every exception
        assert_documented(e)


@settings(FUZZ, max_examples=DECODE_EXAMPLES)
@given(check_requests())
def test_check_requests_decode_or_fail_documented(request):
    try:
        convert.decode_check(request, CONFIG)
    except Exception as e:  # noqa: BLE001
        assert_documented(e)


REGISTRY = default_registry()


@settings(FUZZ, max_examples=PLAN_EXAMPLES)
@given(propose_requests())
def test_decoded_requests_plan_or_fail_documented_within_bounded_time(request):
    try:
        call = convert.decode_propose(request, CONFIG)
    except FieldError:
        return
    from gacgn.planning.planner import plan_many

    try:
        checks = call.options.check_start or call.options.check_goal
        checker = REGISTRY.checker(call.collision_checker, "options.collision_checker") if checks else None
        plan_many(call.points_world, call.camera_position_world, call.targets, call.grippers, REGISTRY.backend(call.backend),
                  checker, call.options, call.robot, Deadline.within(20.0))
    except Exception as e:  # noqa: BLE001 - a Stopped (20 s for a cloud of at most 120 points) fails here too
        assert_documented(e)
