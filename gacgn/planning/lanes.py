"""Lanes: one call's independent pieces of work on the calling thread and threads of a pool the process shares.

plan_many walks each (target, gripper) pair of a request on its own (filter, rank, the reach and collision
walk); the pairs only read what the call encoded, so they can run side by side. Most of a walk's time releases
the GIL (the compiled observed-point test and free-space cull, gacgn.core.box_points and DepthBuffer; the compiled
occupancy decoder, run through gacgn.nets.runtime.ReleasedPackage; numpy's large array operations), so on a
machine with free cores a request for three grippers costs less than three walks one after the other; the Python
and small numpy operations around them still hold it (`bench/bench_many.py` prints both lanes' times and the
walks' summed time). No library does this small thing (concurrent.futures maps over a pool, but a
call must also make progress when every pool thread is busy with other calls, and stop its lanes when one
item fails), hence this module.
"""

from __future__ import annotations

import functools
import threading
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import TypeVar

T = TypeVar("T")
R = TypeVar("R")

MAX_LANES = 4
"""Most lanes one call runs on: the calling thread and up to MAX_LANES - 1 threads of the shared pool."""


@functools.lru_cache(maxsize=1)
def _pool() -> ThreadPoolExecutor:
    """The helper threads every call of this process shares (MAX_LANES - 1 of them)."""
    return ThreadPoolExecutor(max_workers=MAX_LANES - 1, thread_name_prefix="gacgn-lane")


def run_lanes(work: Callable[[T], R], items: Sequence[T], lanes: int) -> list[R]:
    """[work(item) for item in items], run on min(lanes, MAX_LANES, len(items)) lanes: the calling thread and
    helpers from the shared pool, each taking the next item no lane has taken. Results come in the items'
    order whatever lane ran them, so the answer does not depend on the lanes.

    The calling thread always works, so a call finishes even when every helper thread is busy elsewhere: helpers
    that have not started when the items run out are cancelled, not waited for. When an item raises, no lane
    takes another item; once the running ones have stopped, the exception of the earliest failed item is raised.
    """
    results: list = [None] * len(items)
    errors: dict[int, BaseException] = {}
    taken = iter(range(len(items)))
    lock = threading.Lock()
    failed = threading.Event()

    def lane() -> None:
        while not failed.is_set():
            with lock:
                i = next(taken, None)
            if i is None:
                return
            try:
                results[i] = work(items[i])
            except BaseException as e:  # noqa: BLE001 - raised below, in the calling thread
                errors[i] = e
                failed.set()
                return

    count = max(1, min(lanes, MAX_LANES, len(items)))
    helpers = [_pool().submit(lane) for _ in range(count - 1)]
    lane()
    for helper in helpers:
        if not helper.cancel():
            helper.result()  # a lane never raises: it records its item's error
    if errors:
        raise errors[min(errors)]
    return results
