"""Nearest-neighbour queries over point sets (N, D), any one frame and unit (metres for the clouds here).

`kdtree(points)` gives a NeighbourIndex with scipy's cKDTree interface for the two queries the project asks:
`query` (the k nearest within a distance bound) runs on pykdtree, `query_ball_point` (every point within a
radius) on a cKDTree built on first use. pykdtree is exact like cKDTree and answers the k-nearest queries of a
request 1.7-2x faster on two cores: its queries run on an OpenMP thread pool that stays alive between calls,
where cKDTree's `workers` start threads per call (`python bench/bench_neighbours.py` measures both on the
request's own queries). Points at equal distances may come back in another order than cKDTree's.

The queries run in float64 whatever the points' dtype, as cKDTree's do. Missing neighbours (fewer than k within
the bound) follow cKDTree: distance inf, index N.

Threads: each k-nearest query runs on `query_threads()` OpenMP threads (set_query_threads, or the GACGN_KNN_THREADS
environment variable; default 1), a pool per calling thread that lives as long as it does. One thread by default:
the planner's queries are small (a few hundred to a few thousand points), and threads that wait on each other cost
far more than they save whenever anything else runs on the cores, as it does in a request (the network, the scene
encodings on their worker thread, a call's lanes, the other planner process). `python bench/bench_neighbours.py`
measures both side by side. A pool does not survive a fork (the forking thread's next query in the child would wait
for threads the child does not have), so in a forked child that thread queries on one thread.
"""

from __future__ import annotations

import functools
import os
import threading

import numpy as np
import pykdtree
from pykdtree.kdtree import KDTree
from scipy.spatial import cKDTree
from threadpoolctl import ThreadpoolController

_LIBRARY_DIR = os.path.realpath(os.path.dirname(pykdtree.__file__))
"""pykdtree's package folder: its wheel bundles its own OpenMP runtime beside it (pykdtree.libs), not torch's."""

THREADS_ENV = "GACGN_KNN_THREADS"
_threads = max(1, int(os.environ.get(THREADS_ENV, "1") or 1))
_pinned = threading.local()
"""Per calling thread: the count its OpenMP pool was last set to (`threads`), and `forked` in a forked child's
forking thread, which must stay on one."""


def set_query_threads(threads: int) -> None:
    """OpenMP threads for every later k-nearest query (each calling thread's pool is set on its next query)."""
    global _threads
    if threads < 1:
        raise ValueError(f"threads must be at least 1, got {threads}")
    _threads = int(threads)


def query_threads() -> int:
    """OpenMP threads per k-nearest query (set_query_threads, else GACGN_KNN_THREADS, else 1)."""
    return _threads


@functools.cache
def _own_runtime():
    """threadpoolctl's handle on pykdtree's own OpenMP runtime (none of torch's)."""
    controller = ThreadpoolController()
    return controller.select(filepath=[lib["filepath"] for lib in controller.info()
                                       if os.path.realpath(lib["filepath"]).startswith(_LIBRARY_DIR)])


def _pin_this_thread() -> None:
    """Set the calling thread's OpenMP pool to query_threads() if it is not already (omp_set_num_threads acts on the
    calling thread only)."""
    wanted = 1 if getattr(_pinned, "forked", False) else _threads
    if getattr(_pinned, "threads", None) != wanted:
        _own_runtime().limit(limits=wanted)
        _pinned.threads = wanted


class NeighbourIndex:
    """An index over points (N, D) for k-nearest (pykdtree) and within-radius (cKDTree) queries, cKDTree's interface."""

    def __init__(self, points: np.ndarray) -> None:
        self.data = np.ascontiguousarray(points, dtype=np.float64)
        if self.data.ndim != 2:
            raise ValueError(f"points must be (N, D), got {self.data.shape}")
        self.n = len(self.data)
        self._knn = KDTree(self.data) if self.n else None

    @functools.cached_property
    def _balls(self) -> cKDTree:
        # Sliding-midpoint rule and uncompacted nodes: about half the build time of scipy's default here.
        return cKDTree(self.data, balanced_tree=False, compact_nodes=False)

    def query(self, x: np.ndarray, k: int = 1, distance_upper_bound: float = np.inf) -> tuple[np.ndarray, np.ndarray]:
        """The k nearest points within distance_upper_bound of each query x (..., D): distances (..., k) float64 and
        indices (..., k) int64 (k = 1: (...,) each, as cKDTree), inf and N where fewer are within the bound."""
        x = np.asarray(x, dtype=np.float64)
        if x.shape[-1] != self.data.shape[1]:
            raise ValueError(f"queries must be (..., {self.data.shape[1]}), got {x.shape}")
        lead = x.shape[:-1]
        flat = np.ascontiguousarray(x.reshape(-1, self.data.shape[1]))
        if self._knn is None or len(flat) == 0:
            dist, index = np.full((len(flat), k), np.inf), np.full((len(flat), k), self.n, dtype=np.int64)
        else:
            bound = float(distance_upper_bound)
            _pin_this_thread()
            dist, index = self._knn.query(flat, k=k, distance_upper_bound=bound if np.isfinite(bound) else None)
            dist, index = np.asarray(dist, np.float64).reshape(len(flat), k), np.asarray(index, np.int64).reshape(len(flat), k)
        shape = lead if k == 1 else (*lead, k)
        return dist.reshape(shape), index.reshape(shape)

    def query_ball_point(self, x: np.ndarray, r: float | np.ndarray, return_sorted: bool | None = None) -> np.ndarray:
        """Indices of the points within r of each query x (M, D), as cKDTree.query_ball_point (an object array of lists)."""
        return self._balls.query_ball_point(x, r, return_sorted=return_sorted)


def kdtree(points: np.ndarray) -> NeighbourIndex:
    """A NeighbourIndex over (N, D) points (exact k-nearest and within-radius queries)."""
    return NeighbourIndex(points)


def _one_thread_after_fork() -> None:
    """In a forked child: pykdtree's OpenMP runtime (its wheel bundles its own, not torch's) on one thread for the
    thread that forked, whose thread pool was left behind in the parent; threads started later get their own."""
    _own_runtime.cache_clear()  # the parent's handle names its libraries; the child asks again
    _own_runtime().limit(limits=1)
    _pinned.threads, _pinned.forked = 1, True


os.register_at_fork(after_in_child=_one_thread_after_fork)
