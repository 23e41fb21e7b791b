"""`gacgn-server` as a separate process: health goes SERVING, a client in another process gets grasps,
every call is logged with its latency, and SIGTERM drains an in-flight call before exiting."""

from __future__ import annotations

import os
import pathlib
import re
import signal
import subprocess
import sys
import threading
import time

import pytest
from gacgn_client import GraspPlannerClient

from gacgn.data import synthetic
from gacgn_server.launch import free_port, wait_serving

SERVER = pathlib.Path(sys.executable).with_name("gacgn-server")


def started_calls(log_path: pathlib.Path) -> int:
    """ProposeGrasps calls the server has logged as started (DEBUG)."""
    return sum(1 for line in log_path.read_text().splitlines() if "ProposeGrasps request_id=" in line and " started " in line)


@pytest.mark.slow
def test_server_process_serves_logs_and_drains(tmp_path):
    port = free_port()
    log_path = tmp_path / "server.log"
    env = {**os.environ, "GACGN_GRACE_S": "90", "GACGN_WORKERS": "2"}  # generous: CI machines are loaded
    with open(log_path, "w") as log:
        proc = subprocess.Popen([str(SERVER), "--host", "127.0.0.1", "--port", str(port), "--log-level", "DEBUG"], stdout=log, stderr=log, env=env)
    try:
        wait_serving(f"127.0.0.1:{port}", 600)  # an empty compile cache (six packages) on a loaded machine
        scene = synthetic.table_scene(seed=1, resolution=(400, 300))  # ~84k points: a call of about a second
        # A client in yet another process, as a robot stack would call it.
        script = (
            "import numpy as np, sys; from gacgn.data import synthetic; from gacgn_client import GraspPlannerClient\n"
            "s = synthetic.table_scene(seed=1, resolution=(200, 150))\n"
            f"c = GraspPlannerClient('127.0.0.1:{port}')\n"
            "g = c.propose_grasps(s.points_camera, s.mask(0), gripper='robotiq_2f_140', camera_pose=s.T_world_camera)\n"
            "print(len(g)); sys.exit(0 if len(g) else 1)\n"
        )
        out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
        assert out.returncode == 0, out.stderr

        # An in-flight call (a large request) must finish although SIGTERM arrives meanwhile.
        result: dict = {}

        def slow_call() -> None:
            with GraspPlannerClient(f"127.0.0.1:{port}", retries=0) as c:
                result["grasps"] = c.propose_grasps(
                    scene.points_camera, scene.mask(2), gripper="panda_large", camera_pose=scene.T_world_camera,
                    max_grasps=200,
                )

        thread = threading.Thread(target=slow_call)
        thread.start()
        # SIGTERM once the server has started the call (its DEBUG line), however loaded the machine is.
        deadline = time.monotonic() + 120
        while started_calls(log_path) < 2:
            assert time.monotonic() < deadline, "the slow call never reached the server"
            time.sleep(0.05)
        proc.send_signal(signal.SIGTERM)
        thread.join(120)
        assert "grasps" in result, "the in-flight call completed"
        assert proc.wait(60) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
    text = log_path.read_text()
    assert "SERVING" in text and "draining" in text
    lines = [line for line in text.splitlines() if "ProposeGrasps request_id=" in line and " started " not in line]
    assert len(lines) >= 2 and all(re.search(r"code=OK latency_ms=\d+\.\d", line) for line in lines)
    assert text.index("draining") < text.index(lines[-1]), "the drained call finished after SIGTERM"
