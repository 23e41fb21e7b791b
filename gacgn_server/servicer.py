"""GraspPlannerService: decode -> call the gacgn planner -> encode, with one log line and one status mapping per call."""

from __future__ import annotations

import hmac
import logging
import re
import threading
import time
import uuid
from collections.abc import Callable
from typing import TypeVar

import grpc
from gacgn_client.pb import grasp_planner_pb2 as pb
from gacgn_client.pb import grasp_planner_pb2_grpc as pb_grpc

import gacgn
from gacgn.core.deadline import Deadline
from gacgn.core.errors import InvalidInput
from gacgn.core.gripper_mesh import MAX_FACES, MAX_VERTICES
from gacgn.core.grippers import PRESETS
from gacgn.planning.occupancy import MAX_QUERY_POINTS_PER_CALL, MAX_QUERY_POINTS_PER_POSE
from gacgn_server import calls, convert
from gacgn_server.config import ServerConfig
from gacgn_server.errors import NotReady, PermissionDenied, Unauthenticated, build_status, status_for

log = logging.getLogger("gacgn.server")
Response = TypeVar("Response")

REQUEST_ID_METADATA = "x-request-id"
"""Metadata key of a caller's own request id: used in the log line, the response and the error details."""
_REQUEST_ID = re.compile(r"[A-Za-z0-9._:/-]{1,64}")


def caller_request_id(context: grpc.ServicerContext) -> str:
    """The caller's `x-request-id` metadata ("" when not sent); raises InvalidInput naming it when it is not
    1-64 characters of letters, digits and . _ : / -."""
    for key, value in context.invocation_metadata() or ():
        if key == REQUEST_ID_METADATA:
            if not isinstance(value, str) or not _REQUEST_ID.fullmatch(value):
                shown = repr(value) if len(str(value)) <= 80 else f"{str(value)[:80]!r}... ({len(value)} characters)"
                raise InvalidInput(REQUEST_ID_METADATA, f"{shown} is not 1-64 characters of letters, digits and . _ : / -",
                                   "BAD_REQUEST_ID")
            return value
    return ""


def read_tokens(path: str) -> frozenset[str]:
    """The bearer tokens of a token file: one per line, blank lines and # comments skipped; at least one."""
    tokens = frozenset(line.strip() for line in open(path, encoding="utf-8") if line.strip() and not line.startswith("#"))
    if not tokens:
        raise ValueError(f"auth token file {path} holds no token")
    return tokens


def authorize(context: grpc.ServicerContext, tokens: frozenset[str]) -> None:
    """Raise Unauthenticated without `authorization: Bearer <token>` metadata, PermissionDenied when the token is
    not one of `tokens` (compared in constant time)."""
    given = next((v for k, v in context.invocation_metadata() or () if k == "authorization"), None)
    if not given or not isinstance(given, str) or not given.startswith("Bearer "):
        raise Unauthenticated("this server needs `authorization: Bearer <token>` metadata")
    token = given[len("Bearer "):].encode()
    if not any(hmac.compare_digest(token, t.encode()) for t in tokens):
        raise PermissionDenied("the bearer token is not one this server accepts")


class GraspPlannerServicer(pb_grpc.GraspPlannerServiceServicer):
    """The gRPC servicer: decodes, runs the planner's work on `runner` (the server's process or its workers) and
    encodes. `ready` is set once models are loaded and warmed up."""

    def __init__(self, runner: calls.Runner, config: ServerConfig) -> None:
        self.runner = runner
        self.config = config
        self.ready = threading.Event()
        self.tokens = read_tokens(config.auth_token_file) if config.auth_token_file else frozenset()

    def deadline(self, context: grpc.ServicerContext) -> Deadline:
        """The call's Deadline: the client's deadline or the server's budget (max_call_s), whichever is sooner, and
        the client's cancellation."""
        remaining = context.time_remaining()
        budget = self.config.max_call_s or None
        limits = [t for t in (remaining, budget) if t is not None]
        return Deadline.within(min(limits) if limits else None, lambda: not context.is_active())

    def _call(self, method: str, context: grpc.ServicerContext, body: Callable[[str], Response]) -> Response:
        request_id = uuid.uuid4().hex[:16]
        start = time.perf_counter()
        status = None
        note = ""
        try:
            request_id = caller_request_id(context) or request_id
            log.debug("%s request_id=%s started peer=%s", method, request_id, context.peer())
            if self.tokens:
                authorize(context, self.tokens)
            if not self.ready.is_set():
                raise NotReady("the server is loading its models; retry shortly")
            response = body(request_id)
        except Exception as e:  # noqa: BLE001 - errors map by STATUS_CODES; any bug becomes INTERNAL, never UNKNOWN
            status = status_for(e, request_id)
            if status is None:
                log.exception("%s request_id=%s failed", method, request_id)
                message = f"internal error ({type(e).__name__}); request_id={request_id}"
                status = build_status(grpc.StatusCode.INTERNAL, message, "INTERNAL", request_id)
        latency = 1e3 * (time.perf_counter() - start)
        if status is None:
            log.info("%s request_id=%s code=OK latency_ms=%.1f peer=%s", method, request_id, latency, context.peer())
            return response
        note = status.details.replace("\n", " ")
        log.info(
            "%s request_id=%s code=%s latency_ms=%.1f peer=%s error=%r",
            method, request_id, status.code.name, latency, context.peer(), note,
        )
        context.abort_with_status(status)
        raise AssertionError("abort_with_status returned")  # pragma: no cover

    def ProposeGrasps(self, request: pb.ProposeGraspsRequest, context: grpc.ServicerContext) -> pb.ProposeGraspsResponse:
        def body(request_id: str) -> pb.ProposeGraspsResponse:
            t0 = time.perf_counter()
            call = convert.decode_propose(request, self.config)
            decode_ms = 1e3 * (time.perf_counter() - t0)
            done = self.runner.run(calls.propose, call, self.deadline(context))
            t0 = time.perf_counter()
            response = convert.encode_propose(done.many, call, done.backend, done.checker, request_id,
                                              {"decode": decode_ms, **done.many.timings_ms})
            response.timings.add(stage="encode", milliseconds=1e3 * (time.perf_counter() - t0))
            return response

        return self._call("ProposeGrasps", context, body)

    def CheckCollision(self, request: pb.CheckCollisionRequest, context: grpc.ServicerContext) -> pb.CheckCollisionResponse:
        def body(request_id: str) -> pb.CheckCollisionResponse:
            t0 = time.perf_counter()
            deadline = self.deadline(context)
            call = convert.decode_check(request, self.config)
            decode_ms = 1e3 * (time.perf_counter() - t0)
            done = self.runner.run(calls.check, call, deadline)
            return convert.encode_check(done.result, done.checker, request_id, {"decode": decode_ms, **done.timings_ms}, call.cropped)

        return self._call("CheckCollision", context, body)

    def GetServerInfo(self, request: pb.GetServerInfoRequest, context: grpc.ServicerContext) -> pb.GetServerInfoResponse:
        def body(request_id: str) -> pb.GetServerInfoResponse:
            info = self.runner.info
            return pb.GetServerInfoResponse(
                version=gacgn.__version__,
                backends=[pb.Component(name=c.name, description=c.description, is_default=c.is_default) for c in info.backends],
                collision_checkers=[pb.Component(name=c.name, description=c.description, is_default=c.is_default) for c in info.checkers],
                models=[pb.ModelInfo(name=m.name, version=m.version, sha256=m.sha256)
                        for component in (*info.backends, *info.checkers) for m in component.models],
                gripper_presets=[convert.encode_gripper(g) for g in PRESETS.values()],
                robot_presets=convert.encode_robot_presets(),
                limits=pb.Limits(
                    max_points=self.config.max_points,
                    max_poses=self.config.max_poses,
                    max_grasps=self.config.max_grasps,
                    max_message_bytes=self.config.max_message_bytes,
                    max_grippers=self.config.max_grippers,
                    max_targets=self.config.max_targets,
                    max_query_points_per_pose=MAX_QUERY_POINTS_PER_POSE,
                    max_query_points_per_call=MAX_QUERY_POINTS_PER_CALL,
                    max_mesh_vertices=MAX_VERTICES,
                    max_mesh_triangles=MAX_FACES,
                    workspace_radius=self.config.workspace_radius,
                ),
            )

        return self._call("GetServerInfo", context, body)
