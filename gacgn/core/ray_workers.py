"""A pool of workers as Ray actors, for the long jobs on a cluster (`gacgn-data generate --ray ADDRESS`,
`gacgn-sim-eval run --ray ADDRESS`).

Each actor runs the job's worker initialiser once (what a multiprocessing.Pool's initializer sets up: the dataset's
folder, configuration, object models and simulator; the benchmark's client and scenes) and then the tasks it is
handed; RayWorkers.imap_unordered gives their results as they finish, as multiprocessing.Pool.imap_unordered
does, so a job's progress bars, outputs and resumption are the local pool's. The actors write into the job's
output folder, which must therefore be the same path on every node (a shared file system).

address: "local" starts a Ray instance on this machine with `workers` CPUs (and stops it afterwards); "auto"
joins the cluster this machine belongs to; anything else is a cluster's address (ray://HOST:10001 or HOST:6379).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from typing import Any


class _DatasetActor:
    """One worker: the dataset module's worker state, then tasks."""

    def __init__(self, initializer: Callable[..., None], initargs: tuple) -> None:
        initializer(*initargs)

    def run(self, fn: Callable[[Any], Any], item: Any) -> Any:
        return fn(item)


class RayWorkers:
    """`workers` Ray actors each initialised with initializer(*initargs) (as multiprocessing.Pool's initializer)."""

    def __init__(self, address: str, workers: int, initializer: Callable[..., None], initargs: tuple) -> None:
        import ray
        from ray.util import ActorPool

        self._ray = ray
        self._started = False
        if not ray.is_initialized():
            if address == "local":
                ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False, configure_logging=False,
                         object_store_memory=100 * 2**20)
            else:
                ray.init(address=address, log_to_driver=False, configure_logging=False)
            self._started = True
        actor = ray.remote(num_cpus=1)(_DatasetActor)
        self._actors = [actor.remote(initializer, initargs) for _ in range(workers)]
        self._pool = ActorPool(self._actors)

    def imap_unordered(self, fn: Callable[[Any], Any], items: Iterable[Any]) -> Iterator[Any]:
        """fn(item) for each item on the actors, each result as soon as it is done (any order)."""
        return self._pool.map_unordered(lambda a, item: a.run.remote(fn, item), list(items))

    def close(self) -> None:
        """End the actors, and the Ray instance where this started it."""
        for a in self._actors:
            self._ray.kill(a)
        if self._started:
            self._ray.shutdown()

    def __enter__(self) -> RayWorkers:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

