"""Starting `gacgn-server` as a separate process and waiting until it reports SERVING, for tools and tests.

serve_until_ready() runs the `gacgn-server` beside the running Python on a free loopback port (or
the one given) and returns once the standard grpc.health.v1 service says SERVING; it kills the
process and raises TimeoutError when that does not happen in time.
"""

from __future__ import annotations

import pathlib
import socket
import subprocess
import sys
import time
from typing import IO

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port free on `host` now (the OS picks it)."""
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def wait_serving(target: str, timeout: float = 600.0) -> None:
    """Block until the server at `target` (HOST:PORT) reports SERVING; TimeoutError after `timeout` seconds."""
    end = time.monotonic() + timeout
    with grpc.insecure_channel(target) as channel:
        stub = health_pb2_grpc.HealthStub(channel)
        while time.monotonic() < end:
            try:
                if stub.Check(health_pb2.HealthCheckRequest(), timeout=1).status == health_pb2.HealthCheckResponse.SERVING:
                    return
            except grpc.RpcError:
                pass
            time.sleep(0.2)
    raise TimeoutError(f"gacgn-server at {target} did not report SERVING within {timeout:.0f} s")


def serve_until_ready(*args: str, port: int = 0, log_level: str = "WARNING", timeout: float = 600.0,
                      stdout: IO | None = None, env: dict | None = None) -> tuple[subprocess.Popen, str]:
    """(process, "127.0.0.1:PORT") of a `gacgn-server` started with extra `args` on loopback, once SERVING.

    port 0 picks a free one. The caller stops the process (terminate(), then wait())."""
    port = port or free_port()
    exe = pathlib.Path(sys.executable).with_name("gacgn-server")
    cmd = [str(exe), "--host", "127.0.0.1", "--port", str(port), "--log-level", log_level, *args]
    proc = subprocess.Popen(cmd, stdout=stdout, stderr=stdout, env=env)
    target = f"127.0.0.1:{port}"
    try:
        wait_serving(target, timeout)
    except TimeoutError:
        proc.kill()
        proc.wait()
        raise
    return proc, target
