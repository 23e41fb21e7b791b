"""A call's time budget and cancellation, checked by the planner between its stages and inside its walks.

A Deadline holds an absolute expiry on time.monotonic() (None: no limit) and an optional `cancelled()` callable
(e.g. "the gRPC client went away"). `check(stage)` raises Stopped when either fired, naming the stage it
stopped before, so a call stops doing work its caller no longer waits for. The library never reads a clock for
anything else; a caller that passes no Deadline gets NO_DEADLINE, which never fires.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

DEADLINE_EXCEEDED = "DEADLINE_EXCEEDED"
CANCELLED = "CANCELLED"


class Stopped(Exception):
    """The call ran out of time (reason DEADLINE_EXCEEDED) or its caller cancelled it (CANCELLED) before `stage`."""

    def __init__(self, reason: str, stage: str, detail: str = "") -> None:
        self.reason, self.stage, self.detail = reason, stage, detail
        what = "deadline passed" if reason == DEADLINE_EXCEEDED else "cancelled by the caller"
        super().__init__(f"{what} before stage {stage!r}{': ' + detail if detail else ''}")

    def __reduce__(self):
        # Picklable, so that it crosses process boundaries (the server's worker processes).
        return (Stopped, (self.reason, self.stage, self.detail))


@dataclass(frozen=True)
class Deadline:
    """expires_at: time.monotonic() seconds after which the call stops (None: never); cancelled: () -> bool."""

    expires_at: float | None = None
    cancelled: Callable[[], bool] | None = None
    budget_s: float | None = None
    """The seconds the call was given (for the message), when known."""

    @staticmethod
    def within(seconds: float | None, cancelled: Callable[[], bool] | None = None) -> Deadline:
        """A deadline `seconds` from now (None: no time limit)."""
        return Deadline(None if seconds is None else time.monotonic() + seconds, cancelled, seconds)

    def remaining(self) -> float | None:
        """Seconds left (may be negative), None without a time limit."""
        return None if self.expires_at is None else self.expires_at - time.monotonic()

    def check(self, stage: str) -> None:
        """Raise Stopped if the caller cancelled or the time is up, naming `stage` (the work not started)."""
        if self.cancelled is not None and self.cancelled():
            raise Stopped(CANCELLED, stage)
        if self.expires_at is not None and time.monotonic() >= self.expires_at:
            budget = f"budget {self.budget_s:.3f} s" if self.budget_s is not None else ""
            raise Stopped(DEADLINE_EXCEEDED, stage, budget)


NO_DEADLINE = Deadline()
