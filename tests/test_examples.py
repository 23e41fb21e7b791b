"""The README's Python example runs as written against a live server."""

import os
import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_python_client_example_runs(running_server):
    env = {**os.environ, "GACGN_TARGET": f"127.0.0.1:{running_server.port}"}
    out = subprocess.run(
        [sys.executable, str(ROOT / "examples" / "python_client.py")], capture_output=True, text=True, env=env, timeout=120
    )
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert lines[0].startswith("panda: ") and "robotiq_2f_140: " in out.stdout
    assert "in collision: True" not in out.stdout, "returned grasps pass the same collision check"
    readme = (ROOT / "README.md").read_text()
    assert "examples/python_client.py" in readme
