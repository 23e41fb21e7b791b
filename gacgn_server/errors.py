"""Mapping of failures to gRPC statuses with google.rpc error details.

Every error carries a google.rpc.Status in grpc-status-details-bin (BadRequest
field violations for bad input, ErrorInfo with a reason and the request id) and
the same facts as plain trailing metadata (gacgn-error-reason, gacgn-error-field,
gacgn-request-id), which the Python client reads without googleapis protos.
"""

from __future__ import annotations

from dataclasses import dataclass

import grpc
from gacgn_client.errors import FIELD_KEY, REASON_KEY, REQUEST_ID_KEY, FieldError
from google.protobuf import any_pb2
from google.rpc import code_pb2, error_details_pb2, status_pb2

from gacgn.core.deadline import DEADLINE_EXCEEDED, Stopped
from gacgn.core.errors import CostExceeded

DOMAIN = "gacgn.v1"


class LimitExceeded(FieldError):
    """A request beyond a server limit (RESOURCE_EXHAUSTED)."""

    default_reason = "LIMIT_EXCEEDED"


class NotReady(Exception):
    """The server is still loading or warming up (UNAVAILABLE)."""


class WorkerLost(Exception):
    """The worker process running a call died before answering (UNAVAILABLE: the call may be retried; the server
    starts another worker)."""


class Unauthenticated(Exception):
    """A planner call without a bearer token where the server requires one (UNAUTHENTICATED)."""


class PermissionDenied(Exception):
    """A planner call whose bearer token is not one of the server's (PERMISSION_DENIED)."""


STATUS_CODES: tuple[tuple[type[Exception], grpc.StatusCode], ...] = (
    (LimitExceeded, grpc.StatusCode.RESOURCE_EXHAUSTED),
    (CostExceeded, grpc.StatusCode.RESOURCE_EXHAUSTED),  # before FieldError: it is an InvalidInput too
    (FieldError, grpc.StatusCode.INVALID_ARGUMENT),  # the codec's CodecError and the library's InvalidInput
    (NotReady, grpc.StatusCode.UNAVAILABLE),
    (WorkerLost, grpc.StatusCode.UNAVAILABLE),
    (Unauthenticated, grpc.StatusCode.UNAUTHENTICATED),
    (PermissionDenied, grpc.StatusCode.PERMISSION_DENIED),
)
"""Error class -> status code, the first match wins (subclasses first); gacgn.core.deadline.Stopped maps to
DEADLINE_EXCEEDED or CANCELLED by its reason; anything else is INTERNAL."""


def status_for(error: Exception, request_id: str) -> grpc.Status | None:
    """The status a failed call answers with, or None for an error not in STATUS_CODES (a bug: INTERNAL)."""
    if isinstance(error, Stopped):
        code = grpc.StatusCode.DEADLINE_EXCEEDED if error.reason == DEADLINE_EXCEEDED else grpc.StatusCode.CANCELLED
        return build_status(code, str(error), error.reason, request_id)
    for cls, code in STATUS_CODES:
        if isinstance(error, cls):
            if isinstance(error, FieldError):
                return build_status(code, str(error), error.reason, request_id, error.field)
            reason = {NotReady: "NOT_READY", WorkerLost: "WORKER_LOST", Unauthenticated: "UNAUTHENTICATED",
                      PermissionDenied: "PERMISSION_DENIED"}[cls]
            return build_status(code, str(error), reason, request_id)
    return None


@dataclass(frozen=True)
class _Status(grpc.Status):
    code: grpc.StatusCode
    details: str
    trailing_metadata: tuple[tuple[str, str | bytes], ...]


_CODES = {
    grpc.StatusCode.INVALID_ARGUMENT: code_pb2.INVALID_ARGUMENT,
    grpc.StatusCode.RESOURCE_EXHAUSTED: code_pb2.RESOURCE_EXHAUSTED,
    grpc.StatusCode.UNAVAILABLE: code_pb2.UNAVAILABLE,
    grpc.StatusCode.INTERNAL: code_pb2.INTERNAL,
    grpc.StatusCode.DEADLINE_EXCEEDED: code_pb2.DEADLINE_EXCEEDED,
    grpc.StatusCode.CANCELLED: code_pb2.CANCELLED,
    grpc.StatusCode.UNAUTHENTICATED: code_pb2.UNAUTHENTICATED,
    grpc.StatusCode.PERMISSION_DENIED: code_pb2.PERMISSION_DENIED,
}


def build_status(code: grpc.StatusCode, message: str, reason: str, request_id: str, field: str = "") -> grpc.Status:
    """A grpc.Status with BadRequest (when `field` is set) and ErrorInfo details plus plain metadata."""
    details = []
    if field:
        bad = error_details_pb2.BadRequest(
            field_violations=[error_details_pb2.BadRequest.FieldViolation(field=field, description=message)]
        )
        packed = any_pb2.Any()
        packed.Pack(bad)
        details.append(packed)
    info = error_details_pb2.ErrorInfo(reason=reason, domain=DOMAIN, metadata={"request_id": request_id})
    packed = any_pb2.Any()
    packed.Pack(info)
    details.append(packed)
    rich = status_pb2.Status(code=_CODES[code], message=message, details=details)
    metadata: list[tuple[str, str | bytes]] = [
        ("grpc-status-details-bin", rich.SerializeToString()),
        (REASON_KEY, reason),
        (REQUEST_ID_KEY, request_id),
    ]
    if field:
        metadata.append((FIELD_KEY, field))
    return _Status(code=code, details=message, trailing_metadata=tuple(metadata))
