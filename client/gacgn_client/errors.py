"""The errors of the contract: FieldError, the one base of every error that names a request field (the codec's,
the library's input validation and the server's limits), and GraspPlannerError, the client's one exception type,
built from a failed gRPC call."""

from __future__ import annotations

import grpc

# Trailing-metadata keys the server sets next to the standard
# grpc-status-details-bin (google.rpc.Status with BadRequest and ErrorInfo),
# so that this client needs no googleapis protos to read them.
REASON_KEY = "gacgn-error-reason"
FIELD_KEY = "gacgn-error-field"
REQUEST_ID_KEY = "gacgn-request-id"


class FieldError(Exception):
    """A request field at fault. field: its dotted proto path (e.g. "points", "gripper.spec.min_width");
    reason: an UPPER_SNAKE code (e.g. "NON_FINITE"); description: what is wrong, with the offending value.
    The server maps each subclass to one status code (gacgn_server.errors.STATUS_CODES)."""

    default_reason = "INVALID_VALUE"

    def __init__(self, field: str, message: str, reason: str = "") -> None:
        super().__init__(f"{field}: {message}")
        self.field = field
        self.reason = reason or self.default_reason
        self.description = message

    def __reduce__(self):
        # Picklable with its fields (and its class), so that it crosses process boundaries (the server's workers).
        return (type(self), (self.field, self.description, self.reason))


class GraspPlannerError(Exception):
    """A call to the grasp-planning service failed.

    code: the grpc.StatusCode; reason: the server's ErrorInfo reason (e.g. "NON_FINITE");
    field: the request field at fault, dotted (e.g. "points"), or "" when none;
    request_id: the server's id of the request, for its log; details: the server's message.
    """

    def __init__(
        self,
        code: grpc.StatusCode,
        details: str,
        *,
        reason: str = "",
        field: str = "",
        request_id: str = "",
    ) -> None:
        super().__init__(f"{code.name}: {details}")
        self.code = code
        self.details = details
        self.reason = reason
        self.field = field
        self.request_id = request_id

    def __reduce__(self):
        # Picklable, so that it crosses process boundaries (multiprocessing pools) intact.
        return (_rebuild, (self.code.name, self.details, self.reason, self.field, self.request_id))

    @classmethod
    def from_rpc_error(cls, error: grpc.RpcError) -> GraspPlannerError:
        """Wrap a grpc.RpcError raised by a stub call."""
        code = error.code() if hasattr(error, "code") else grpc.StatusCode.UNKNOWN
        details = (error.details() if hasattr(error, "details") else str(error)) or ""
        meta = {}
        if hasattr(error, "trailing_metadata"):
            for key, value in error.trailing_metadata() or ():
                if isinstance(value, str):
                    meta[key] = value
        return cls(
            code,
            details,
            reason=meta.get(REASON_KEY, ""),
            field=meta.get(FIELD_KEY, ""),
            request_id=meta.get(REQUEST_ID_KEY, ""),
        )


def _rebuild(code: str, details: str, reason: str, field: str, request_id: str) -> GraspPlannerError:
    return GraspPlannerError(grpc.StatusCode[code], details, reason=reason, field=field, request_id=request_id)
