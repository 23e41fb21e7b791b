"""gacgn.core.neighbours: the k-nearest and within-radius queries answer as scipy's cKDTree, run on the threads they are
given, and survive a fork."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from scipy.spatial import cKDTree

from gacgn.core import neighbours
from gacgn.core.neighbours import kdtree


def _cloud(n: int, seed: int = 0) -> np.ndarray:
    """(n, 3) float32 points: a 40 x 40 cm table patch and a box on it, metres (a scene's density and ties)."""
    rng = np.random.default_rng(seed)
    table = np.c_[rng.uniform(-0.2, 0.2, (n // 2, 2)), np.zeros(n // 2)]
    box = rng.uniform(-0.03, 0.03, (n - n // 2, 3)) + [0.0, 0.0, 0.03]
    return np.concatenate([table, box]).astype(np.float32)


@pytest.mark.parametrize("k, bound", [(1, np.inf), (4, 0.01), (8, 0.003), (32, 0.02)])
def test_k_nearest_are_ckdtrees(k: int, bound: float) -> None:
    points = _cloud(5000)
    queries = _cloud(3000, seed=1) + np.float32(0.002)
    dist, index = kdtree(points).query(queries, k=k, distance_upper_bound=bound)
    want_dist, want_index = cKDTree(points.astype(np.float64)).query(queries.astype(np.float64), k=k, distance_upper_bound=bound)
    assert dist.shape == want_dist.shape and index.shape == want_index.shape
    assert dist.dtype == np.float64 and index.dtype == np.int64
    np.testing.assert_allclose(dist, want_dist, rtol=1e-12, atol=1e-15)
    # Points at equal distances may come in another order: the same neighbours, by the distances they have.
    found = np.isfinite(dist)
    assert np.array_equal(found, np.isfinite(want_dist))
    assert np.all(index[~found] == len(points))
    d, i = dist.reshape(len(queries), -1), index.reshape(len(queries), -1)
    rows, slots = np.nonzero(np.isfinite(d))
    own = np.linalg.norm(points[i[rows, slots]].astype(np.float64) - queries[rows].astype(np.float64), axis=1)
    np.testing.assert_allclose(own, d[rows, slots], rtol=1e-12, atol=1e-15)  # each index is at its distance


def test_a_bound_with_nothing_inside_answers_inf_and_n() -> None:
    points = _cloud(100)
    dist, index = kdtree(points).query(np.array([[5.0, 5.0, 5.0]]), k=3, distance_upper_bound=0.1)
    assert np.all(np.isinf(dist)) and np.all(index == 100)
    dist1, index1 = kdtree(points).query(np.array([5.0, 5.0, 5.0]), k=1, distance_upper_bound=0.1)
    assert dist1.shape == () and np.isinf(dist1) and index1 == 100


def test_shapes_follow_the_queries() -> None:
    index = kdtree(_cloud(200))
    assert index.query(np.zeros((7, 3)), k=1)[0].shape == (7,)
    assert index.query(np.zeros((2, 5, 3)), k=4)[1].shape == (2, 5, 4)
    assert index.query(np.zeros((0, 3)), k=4)[0].shape == (0, 4)
    empty = kdtree(np.zeros((0, 3)))
    dist, found = empty.query(np.zeros((3, 3)), k=2)
    assert np.all(np.isinf(dist)) and np.all(found == 0)


def test_bad_shapes_are_named() -> None:
    with pytest.raises(ValueError, match=r"queries must be \(\.\.\., 3\), got \(4, 2\)"):
        kdtree(_cloud(10)).query(np.zeros((4, 2)))
    with pytest.raises(ValueError, match=r"points must be \(N, D\), got \(5,\)"):
        kdtree(np.zeros(5))


def test_ball_listings_are_ckdtrees() -> None:
    points = _cloud(4000)
    centres = _cloud(50, seed=2)
    got = kdtree(points).query_ball_point(centres, 0.01, return_sorted=True)
    want = cKDTree(points.astype(np.float64)).query_ball_point(centres, 0.01, return_sorted=True)
    assert [list(g) for g in got] == [list(w) for w in want]


def test_a_forked_child_queries_after_the_parent_did() -> None:
    """OpenMP's thread pool does not survive a fork: without the at-fork hook the child's first query waits forever
    (this script hung with the plain library)."""
    script = textwrap.dedent(
        """
        import multiprocessing as mp
        import numpy as np
        from gacgn.core.neighbours import kdtree, set_query_threads
        set_query_threads(2)  # a pool of more than one thread, which the child cannot use
        points = np.random.default_rng(0).random((20000, 3))
        queries = np.random.default_rng(1).random((100000, 3))
        kdtree(points).query(queries, k=4)  # the parent's pool is started
        def child(_):
            return float(kdtree(points).query(queries, k=4)[0].sum())
        with mp.get_context("fork").Pool(2) as pool:
            sums = pool.map(child, range(4))
        assert len(set(sums)) == 1, sums
        print("ok")
        """
    )
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0 and done.stdout.strip() == "ok", done.stderr


def _pool_size_after_a_query() -> int:
    """The calling thread's OpenMP threads in pykdtree's runtime after one k-nearest query from it."""
    kdtree(_cloud(500)).query(_cloud(100, seed=3), k=2)
    return neighbours._own_runtime().info()[0]["num_threads"]


def test_queries_run_on_the_threads_they_are_given() -> None:
    """Each calling thread's pool follows set_query_threads on its next query (one thread by default), whatever
    thread set it."""
    import threading

    before = neighbours.query_threads()
    try:
        assert before == int(os.environ.get(neighbours.THREADS_ENV) or 1)
        neighbours.set_query_threads(2)
        assert _pool_size_after_a_query() == 2
        seen: list[int] = []
        worker = threading.Thread(target=lambda: seen.append(_pool_size_after_a_query()))
        worker.start()
        worker.join()
        assert seen == [2]
        neighbours.set_query_threads(1)
        assert _pool_size_after_a_query() == 1
    finally:
        neighbours.set_query_threads(before)
    with pytest.raises(ValueError, match="threads must be at least 1, got 0"):
        neighbours.set_query_threads(0)
