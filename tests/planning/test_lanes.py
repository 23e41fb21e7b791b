"""Lanes (gacgn.planning.lanes): a call's independent items on the calling thread and a shared pool."""

import threading
import time

import numpy as np
import pytest

from gacgn.planning import lanes
from gacgn.planning.lanes import MAX_LANES, run_lanes


def test_results_keep_the_items_order_whatever_the_lanes():
    delays = np.random.default_rng(0).uniform(0, 0.01, 12)

    def work(i: int) -> int:
        time.sleep(delays[i])
        return i * i

    for n in (1, 2, MAX_LANES, 100):
        assert run_lanes(work, list(range(12)), n) == [i * i for i in range(12)]
    assert run_lanes(work, [], 3) == []


def test_two_lanes_run_at_once_and_one_lane_stays_on_the_calling_thread():
    """With 2 lanes two items are in work together (a barrier only two threads at once can pass); with 1 lane every
    item runs on the calling thread."""
    barrier = threading.Barrier(2, timeout=10)

    def meet(i: int) -> int:
        barrier.wait()
        return threading.get_ident()

    idents = run_lanes(meet, [0, 1], 2)
    assert len(set(idents)) == 2 and threading.get_ident() in idents
    assert set(run_lanes(lambda i: threading.get_ident(), list(range(5)), 1)) == {threading.get_ident()}


def test_the_earliest_failure_is_raised_and_stops_the_lanes():
    taken = []

    def work(i: int) -> int:
        taken.append(i)
        if i in (2, 3):
            raise ValueError(f"item {i}")
        return i

    with pytest.raises(ValueError, match="item 2"):
        run_lanes(work, list(range(50)), 1)
    assert taken == [0, 1, 2], "no item is taken after a failure"
    taken.clear()
    with pytest.raises(ValueError, match="item [23]"):
        run_lanes(work, list(range(50)), 2)
    assert len(taken) < 50


def test_a_call_finishes_when_every_pool_thread_is_busy():
    """Every helper of the shared pool blocked by other work: the calling thread runs all the items itself, and the
    helpers queued for it are cancelled, not waited for."""
    release = threading.Event()
    blockers = [lanes._pool().submit(release.wait, 30) for _ in range(MAX_LANES - 1)]
    try:
        t0 = time.perf_counter()
        idents = run_lanes(lambda i: threading.get_ident(), list(range(8)), MAX_LANES)
        assert time.perf_counter() - t0 < 5
        assert set(idents) == {threading.get_ident()}
    finally:
        release.set()
        for b in blockers:
            b.result()
