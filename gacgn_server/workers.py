"""Planner worker processes: each holds its own registry (its models) and runs one planner call at a time.

Why processes: a planner call mixes torch ops with numpy, scipy and Python stages, and the Python parts hold the
interpreter lock, so in one process four concurrent clients got no more requests per second than one on two cores
(`python bench/bench_service.py`). N workers run N calls at once, each in its own interpreter; the server's process
only decodes, dispatches and encodes.

Why not concurrent.futures.ProcessPoolExecutor: a client's cancellation must reach the worker running its call (so
the work stops), each worker must load and warm up its models before the server reports SERVING, the torch threads
of a call depend on how many run beside it, and a worker that dies (killed for memory) must fail only its own call
and be replaced, where the executor breaks for good (BrokenProcessPool).

Protocol on each worker's pipe: the worker sends ("ready", RegistryInfo) or ("failed", message) once; then for each
(work, call, expires_at, budget_s, threads) it receives it answers ("ok", outcome) or ("error", exception); None
asks it to exit. Its cancellation flag (a shared byte, one per worker) is set while the call's client is gone.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import pickle
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from multiprocessing.connection import Connection

import torch

from gacgn.core.deadline import Deadline
from gacgn.core.neighbours import set_query_threads
from gacgn_server.calls import Call, Outcome, RegistryInfo, registry_for, warm_up
from gacgn_server.config import ServerConfig
from gacgn_server.errors import WorkerLost

log = logging.getLogger("gacgn.server")
POLL_S = 0.02
"""Seconds between looks at a waiting call's client (cancellation) while its worker runs it."""


class WorkerStartFailed(RuntimeError):
    """A worker process could not load its models (the message says why)."""


def available_cores() -> int:
    """The CPU cores this process may run on (its affinity mask), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def call_threads(total: int, in_flight: int) -> int:
    """Torch intra-op threads for a call that starts while `in_flight` calls (itself included) run: the `total`
    threads shared between them, at least 1 each."""
    return max(1, total // max(1, in_flight))


def _worker_main(conn: Connection, config: ServerConfig, flags, index: int) -> None:  # pragma: no cover - runs in a child
    """A worker process: load the registry named by config, warm it up, then answer calls until told to stop or the
    server's end of the pipe closes. Ctrl-C reaches the whole process group: the server drains its calls and then
    closes the workers, so a worker ignores SIGINT."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    logging.basicConfig(level=config.log_level.upper(), format=f"%(asctime)s %(levelname)s %(name)s [worker {index}] %(message)s")

    try:
        set_query_threads(config.knn_threads)
        registry = registry_for(config)
        if config.warmup:
            warm_up(registry)
    except Exception as e:  # noqa: BLE001 - any failure to load is reported to the server, which refuses to start
        conn.send(("failed", f"{type(e).__name__}: {e}"))
        return
    conn.send(("ready", RegistryInfo.of(registry)))
    threads = 0

    def cancelled() -> bool:
        return flags[index] != 0

    while True:
        try:
            message = conn.recv()
        except (EOFError, OSError):
            return  # the server went away
        if message is None:
            return
        work, call, expires_at, budget_s, wanted = message
        if wanted != threads:
            torch.set_num_threads(wanted)
            threads = wanted
        try:
            reply = ("ok", work(registry, call, Deadline(expires_at, cancelled, budget_s)))
        except Exception as e:  # noqa: BLE001 - every error goes back to the call that raised it
            reply = ("error", e)
        try:
            conn.send(reply)
        except Exception as e:  # noqa: BLE001 - an outcome or error that does not pickle: say so instead
            conn.send(("error", RuntimeError(f"the worker's answer could not be sent: {type(e).__name__}: {e}")))


@dataclass
class _Worker:
    index: int
    process: mp.process.BaseProcess
    conn: Connection


class WorkerPool:
    """`processes` worker processes running planner calls (gacgn_server.calls.Runner).

    The workers start side by side; each loads and warms up its models before the pool is returned. run() waits for
    an idle worker, hands it the call and waits for its answer, raising what the work raised; a worker that dies
    fails its call with WorkerLost and is replaced in the background. threads: torch intra-op threads shared by the calls running at once (0: the cores).
    """

    def __init__(self, config: ServerConfig, processes: int, threads: int = 0) -> None:
        if processes < 1:
            raise ValueError(f"processes must be >= 1, got {processes}")
        self.config = config
        self.threads = threads or available_cores()
        self._context = mp.get_context("spawn")  # fork would copy gRPC's and torch's threads' state
        self._flags = self._context.RawArray("b", processes)
        self._workers: dict[int, _Worker] = {}
        self._idle: list[_Worker] = []
        self._busy = 0
        self._starting = 0
        self._lock = threading.Condition()
        self._closed = False
        self.info: RegistryInfo | None = None
        launched: list[mp.process.BaseProcess] = []
        try:
            # All at once: where a compiled network is not cached yet, one worker compiles it and the others wait
            # for it (gacgn.nets.runtime.compiled_package holds the cache folder's lock while it compiles).
            started = [self._launch(index) for index in range(processes)]
            launched = [process for process, _, _ in started]
            for index, (process, conn, t0) in enumerate(started):
                worker, info = self._await(index, process, conn, t0)
                self.info = self.info or info
                self._workers[index] = worker
                self._idle.append(worker)
        except BaseException:
            self.close()
            for process in launched:  # those still loading
                if process.is_alive():
                    process.terminate()
            raise

    def _launch(self, index: int) -> tuple[mp.process.BaseProcess, Connection, float]:
        """Start worker `index`: its process, the server's end of its pipe and the start time."""
        ours, theirs = self._context.Pipe()
        process = self._context.Process(target=_worker_main, args=(theirs, self.config, self._flags, index),
                                        name=f"gacgn-worker-{index}", daemon=False)
        t0 = time.perf_counter()
        process.start()
        theirs.close()
        return process, ours, t0

    def _await(self, index: int, process: mp.process.BaseProcess, ours: Connection, t0: float) -> tuple[_Worker, RegistryInfo]:
        """Wait until a launched worker has loaded its models; WorkerStartFailed if it cannot."""
        try:
            kind, payload = ours.recv()
        except (EOFError, OSError):
            process.join(5)
            raise WorkerStartFailed(f"worker {index} exited while loading its models (exit code {process.exitcode})") from None
        if kind != "ready":
            process.join(5)
            raise WorkerStartFailed(f"worker {index} could not load its models: {payload}")
        log.info("worker %d (pid %d) ready in %.1f s", index, process.pid, time.perf_counter() - t0)
        return _Worker(index, process, ours), payload

    def _start(self, index: int) -> tuple[_Worker, RegistryInfo]:
        """Start worker `index` and wait until it has loaded its models; WorkerStartFailed if it cannot."""
        return self._await(index, *self._launch(index))

    def _take(self, deadline: Deadline) -> tuple[_Worker, int]:
        """An idle worker and the threads its call gets; waits while all are busy (the deadline and the client's
        cancellation still apply: gacgn.core.deadline.Stopped)."""
        with self._lock:
            while not self._idle:
                if self._closed:
                    raise WorkerLost("the server is shutting down")
                if not self._busy and not self._starting:
                    raise WorkerLost("no planner process is running (each failed to start again: see the server's log)")
                deadline.check("queued")
                remaining = deadline.remaining()
                self._lock.wait(POLL_S * 5 if remaining is None else max(0.0, min(POLL_S * 5, remaining)))
            deadline.check("queued")
            self._busy += 1
            return self._idle.pop(), call_threads(self.threads, self._busy)

    def _give_back(self, worker: _Worker) -> None:
        with self._lock:
            self._busy -= 1
            if not self._closed:
                self._idle.append(worker)
            self._lock.notify()

    def _replace(self, worker: _Worker) -> None:
        """Start a worker in the place of a dead one (in the background; the pool runs one short meanwhile)."""
        with self._lock:
            self._busy -= 1
            self._starting += 1
        worker.conn.close()
        worker.process.join(1)

        def restart() -> None:
            fresh = None
            try:
                if not self._closed:
                    fresh, _ = self._start(worker.index)
            except WorkerStartFailed as e:
                log.error("could not replace worker %d: %s", worker.index, e)
            with self._lock:
                self._starting -= 1
                if fresh is not None and not self._closed:
                    self._workers[worker.index] = fresh
                    self._idle.append(fresh)
                    fresh = None
                self._lock.notify_all()
            if fresh is not None:  # the pool closed while it started
                fresh.conn.send(None)
                fresh.process.join(5)

        threading.Thread(target=restart, name=f"gacgn-restart-{worker.index}", daemon=True).start()

    def run(self, work: Callable, call: Call, deadline: Deadline) -> Outcome:
        """work(registry, call, deadline) in an idle worker; raises what it raised, WorkerLost if the worker died."""
        worker, threads = self._take(deadline)
        self._flags[worker.index] = 0
        try:
            worker.conn.send((work, call, deadline.expires_at, deadline.budget_s, threads))
            while not worker.conn.poll(POLL_S):
                if not self._flags[worker.index] and deadline.cancelled is not None and deadline.cancelled():
                    self._flags[worker.index] = 1  # the worker raises Stopped(CANCELLED) at its next check
            message = worker.conn.recv_bytes()
        except (EOFError, OSError):
            worker.process.join(2)  # its pipe closed as it exited: wait for its exit code
            code = worker.process.exitcode
            log.error("worker %d (pid %s) died during a call (exit code %s); starting another", worker.index, worker.process.pid, code)
            self._replace(worker)
            raise WorkerLost(f"the worker process running this call died (exit code {code}); the call may be retried") from None
        self._give_back(worker)
        kind, payload = pickle.loads(message)
        if kind == "error":
            raise payload
        return payload

    def warm_up(self) -> None:
        """Nothing: each worker warmed up before it reported ready."""

    def close(self, timeout_s: float = 10.0) -> None:
        """Ask every worker to exit (a busy one after its call) and wait up to timeout_s for them, then end the rest."""
        with self._lock:
            self._closed = True
            workers, self._idle = list(self._workers.values()), []
            self._lock.notify_all()
        for worker in workers:
            try:
                worker.conn.send(None)
            except OSError:
                pass
        end = time.monotonic() + timeout_s
        for worker in workers:
            worker.process.join(max(0.0, end - time.monotonic()))
            if worker.process.is_alive():
                worker.process.terminate()
            worker.conn.close()
