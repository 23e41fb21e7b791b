"""The planner's worker processes: the same answers as in the server's own process, errors, deadlines and
cancellation across the process boundary, a worker that dies, and the per-call torch threads."""

from __future__ import annotations

import dataclasses
import os
import pickle
import threading
import time

import grpc
import numpy as np
import pytest
from gacgn_client import GraspPlannerClient, GraspPlannerError

from gacgn.core.deadline import CANCELLED, DEADLINE_EXCEEDED, Deadline, Stopped
from gacgn.core.errors import CostExceeded, InvalidInput
from gacgn_server.app import create_server, make_runner
from gacgn_server.config import parse_args
from gacgn_server.errors import WorkerLost
from gacgn_server.workers import WorkerPool, WorkerStartFailed, call_threads
from tests.conftest import camera_frame_request

GRIPPERS = ["panda", "panda_large", "robotiq_2f_140"]


@pytest.fixture(scope="module")
def pool_config(server_config):
    return dataclasses.replace(server_config, processes=2)


@pytest.fixture(scope="module")
def pool_server(pool_config):
    running = create_server(pool_config)
    yield running
    running.stop(0).wait()


@pytest.fixture(scope="module")
def pool(pool_config):
    workers = WorkerPool(pool_config, 2)
    yield workers
    workers.close()


def _spin(registry, call, deadline: Deadline) -> str:
    """Work that only waits for its deadline or its cancellation (call: seconds to spin at most)."""
    end = time.monotonic() + call
    while time.monotonic() < end:
        deadline.check("spin")
        time.sleep(0.005)
    return "spun"


def _die(registry, call, deadline: Deadline) -> None:
    os._exit(3)


def _threads(registry, call, deadline: Deadline) -> int:
    import torch

    time.sleep(call)
    return torch.get_num_threads()


def _pid(registry, call, deadline: Deadline) -> int:
    time.sleep(call)
    return os.getpid()


def test_errors_and_stops_survive_pickling():
    for error in (InvalidInput("points", "must be finite", "NON_FINITE"), CostExceeded("poses", "too many", "TOO_MANY_QUERY_POINTS")):
        back = pickle.loads(pickle.dumps(error))
        assert type(back) is type(error) and (back.field, back.reason, str(back)) == (error.field, error.reason, str(error))
    stop = pickle.loads(pickle.dumps(Stopped(DEADLINE_EXCEEDED, "collision", "budget 0.100 s")))
    assert (stop.reason, stop.stage, str(stop)) == (DEADLINE_EXCEEDED, "collision", "deadline passed before stage 'collision': budget 0.100 s")


def test_threads_are_shared_by_the_calls_running_at_once():
    assert [call_threads(2, n) for n in (1, 2, 3)] == [2, 1, 1]
    assert [call_threads(16, n) for n in (1, 2, 3, 4)] == [16, 8, 5, 4]


def test_processes_and_threads_flags():
    assert parse_args([]).processes == 2
    config = parse_args(["--processes", "1", "--threads", "3"])
    assert (config.processes, config.threads) == (1, 3)
    assert (parse_args([]).device, parse_args(["--device", "cpu"]).device) == ("auto", "cpu")
    assert (parse_args([]).target_contacts, parse_args(["--target-contacts", "256"]).target_contacts) == (0, 256)
    for bad in (["--processes", "0"], ["--threads", "-1"], ["--workers", "0"], ["--device", "gpu"], ["--target-contacts", "-1"],
                ["--knn-threads", "0"]):
        with pytest.raises(SystemExit):
            parse_args(bad)


def test_the_knn_threads_flag_sets_the_queries_threads(capsys):
    """--knn-threads (GACGN_KNN_THREADS): one by default; the server's own process takes it when it runs the calls."""
    from gacgn.core import neighbours
    from gacgn.planning.backends import default_registry

    assert parse_args([]).knn_threads == 1
    with pytest.raises(SystemExit):
        parse_args(["--knn-threads", "0"])
    assert "--knn-threads 0: must be at least 1" in capsys.readouterr().err
    before = neighbours.query_threads()
    try:
        make_runner(parse_args(["--processes", "1", "--knn-threads", "2"]), registry=default_registry("geometric"))
        assert neighbours.query_threads() == 2
    finally:
        neighbours.set_query_threads(before)


def test_a_given_registry_needs_the_servers_own_process(pool_config):
    with pytest.raises(ValueError, match="processes=1"):
        make_runner(pool_config, registry=object())


def test_same_grasps_as_the_servers_own_process(pool_server, client, table_scene):
    kwargs = camera_frame_request(table_scene)
    points, mask = kwargs.pop("points"), kwargs.pop("mask")
    T = np.eye(4)
    T[1, 3] = -0.25
    with GraspPlannerClient(f"127.0.0.1:{pool_server.port}", timeout=120.0, retries=0) as pooled:
        for backend in ("gacgn", "geometric"):
            ours = pooled.propose_many(points, [mask, table_scene.mask(1)], GRIPPERS, T, seed=3, max_grasps=5, backend=backend, **kwargs)
            theirs = client.propose_many(points, [mask, table_scene.mask(1)], GRIPPERS, T, seed=3, max_grasps=5, backend=backend, **kwargs)
            for a, b in zip(ours.targets, theirs.targets, strict=True):
                for pa, pb_ in zip(a.plans, b.plans, strict=True):
                    np.testing.assert_array_equal(pa.grasps.base_poses, pb_.grasps.base_poses)
                    np.testing.assert_array_equal(pa.grasps.scores, pb_.grasps.scores)
                    assert pa.grasps.rejected == pb_.grasps.rejected
            assert sum(len(p.grasps) for t in ours.targets for p in t.plans) > 0
        poses = np.repeat(np.eye(4)[None], 3, axis=0)
        poses[:, :3, 3] = [[0.0, 0.0, 0.3], [0.0, 0.0, 0.05], [0.2, 0.1, 0.2]]
        ours = pooled.check_collision(points, poses, gripper="panda", camera_pose=kwargs["camera_pose"])
        theirs = client.check_collision(points, poses, gripper="panda", camera_pose=kwargs["camera_pose"])
        np.testing.assert_array_equal(ours.in_collision, theirs.in_collision)
        np.testing.assert_array_equal(ours.scores, theirs.scores)
        info = pooled.server_info()
        assert {b.name for b in info.backends} >= {"gacgn", "geometric"} and info.models


def test_errors_cross_with_their_field(pool_server, table_scene):
    kwargs = camera_frame_request(table_scene)
    with GraspPlannerClient(f"127.0.0.1:{pool_server.port}", timeout=60.0, retries=0) as pooled:
        with pytest.raises(GraspPlannerError) as raised:
            pooled.propose_grasps(**kwargs, gripper="panda", backend="no_such_backend")
        assert (raised.value.code, raised.value.field) == (grpc.StatusCode.INVALID_ARGUMENT, "backend")
        with pytest.raises(GraspPlannerError) as raised:
            pooled.propose_grasps(**kwargs, gripper="panda", timeout=0.05)
        assert raised.value.code == grpc.StatusCode.DEADLINE_EXCEEDED
        assert len(pooled.propose_grasps(**kwargs, gripper="panda", max_grasps=2, backend="geometric")) > 0  # the pool still serves


def test_cancellation_reaches_the_worker(pool):
    cancel = threading.Event()
    threading.Timer(0.3, cancel.set).start()
    t0 = time.monotonic()
    with pytest.raises(Stopped) as raised:
        pool.run(_spin, 30.0, Deadline(None, cancel.is_set))
    assert raised.value.reason == CANCELLED and raised.value.stage == "spin"
    assert time.monotonic() - t0 < 5.0
    with pytest.raises(Stopped) as raised:
        pool.run(_spin, 30.0, Deadline.within(0.2))
    assert raised.value.reason == DEADLINE_EXCEEDED
    assert pool.run(_spin, 0.01, Deadline()) == "spun"


def test_calls_run_in_different_workers_with_shared_threads(pool):
    with_one = pool.run(_threads, 0.0, Deadline())
    assert with_one == pool.threads
    out = {}
    runs = [threading.Thread(target=lambda k=k: out.__setitem__(k, pool.run(_pid, 0.5, Deadline()))) for k in range(2)]
    for t in runs:
        t.start()
    for t in runs:
        t.join()
    assert len(set(out.values())) == 2 and os.getpid() not in out.values()
    both = [threading.Thread(target=lambda k=k: out.__setitem__(k, pool.run(_threads, 0.5, Deadline()))) for k in range(2)]
    for t in both:
        t.start()
    for t in both:
        t.join()
    assert sorted(out.values()) == sorted([call_threads(pool.threads, 1), call_threads(pool.threads, 2)])


def test_a_dead_worker_fails_its_call_and_is_replaced(pool):
    with pytest.raises(WorkerLost, match="exit code 3"):
        pool.run(_die, None, Deadline())
    assert pool.run(_spin, 0.01, Deadline()) == "spun"  # the other worker serves meanwhile
    end = time.monotonic() + 120
    while len(pool._idle) < 2 and time.monotonic() < end:
        time.sleep(0.2)
    assert len(pool._idle) == 2, "the dead worker was replaced"
    pids = set()
    runs = [threading.Thread(target=lambda: pids.add(pool.run(_pid, 0.5, Deadline()))) for _ in range(2)]
    for t in runs:
        t.start()
    for t in runs:
        t.join()
    assert len(pids) == 2


def test_a_worker_that_cannot_load_its_models_stops_the_start(pool_config, tmp_path):
    with pytest.raises(WorkerStartFailed, match="worker 0 could not load its models: MissingModel"):
        WorkerPool(dataclasses.replace(pool_config, weights=str(tmp_path)), 2)


def test_no_worker_left_fails_calls_at_once(pool_config, tmp_path):
    lone = WorkerPool(pool_config, 1)
    try:
        lone.config = dataclasses.replace(pool_config, weights=str(tmp_path))  # its replacement cannot load
        with pytest.raises(WorkerLost):
            lone.run(_die, None, Deadline())
        end = time.monotonic() + 60
        while lone._starting and time.monotonic() < end:
            time.sleep(0.1)
        t0 = time.monotonic()
        with pytest.raises(WorkerLost, match="no planner process is running"):
            lone.run(_spin, 0.01, Deadline())
        assert time.monotonic() - t0 < 1.0
    finally:
        lone.close()
