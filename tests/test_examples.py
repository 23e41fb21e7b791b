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
    reach = next(line for line in lines if line.startswith("panda on a Panda arm: "))
    assert int(reach.split()[5]) > 0 and "joints at grasp [" in out.stdout
    best = next(line for line in lines if line.startswith("best gripper: "))
    assert best.split()[2].rstrip(",") in ("panda", "panda_large", "robotiq_2f_140") and "  panda_large: " in out.stdout
    readme = (ROOT / "README.md").read_text()
    assert "examples/python_client.py" in readme


def _npm_ci(folder: pathlib.Path) -> None:
    """Install a Node folder's locked dependencies once (node_modules is ignored by git)."""
    if not (folder / "node_modules").is_dir():
        subprocess.run(["npm", "ci", "--no-audit", "--no-fund"], cwd=folder, check=True, capture_output=True, timeout=600)


def _require_node() -> None:
    import shutil

    if shutil.which("node") is None or shutil.which("npm") is None:
        import pytest

        pytest.fail("Node.js 18+ and npm are needed for the Node client example (examples/node)")


def test_node_client_example_runs(running_server):
    _require_node()
    folder = ROOT / "examples" / "node"
    _npm_ci(folder)
    env = {**os.environ, "GACGN_TARGET": f"127.0.0.1:{running_server.port}"}
    out = subprocess.run(["node", "client.js"], cwd=folder, capture_output=True, text=True, env=env, timeout=120)
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert lines[0].startswith("panda: ") and " grasps from " in lines[0] and "robotiq_2f_140: " in out.stdout
    assert int(lines[0].split()[1]) > 0 and "in collision: false" in out.stdout
    assert "in collision: true" not in out.stdout
    reach = next(line for line in lines if line.startswith("panda on a Panda arm: "))
    assert int(reach.split()[5]) > 0 and "joints panda_joint1," in out.stdout
    best = next(line for line in lines if line.startswith("best gripper: "))
    assert best.split()[2] in ("panda", "panda_large", "robotiq_2f_140") and "  robotiq_2f_140: " in out.stdout


def test_proto_is_buf_clean_and_not_breaking():
    """buf lint (STANDARD) and buf breaking (FILE) against the released descriptor set proto/released/gacgn-v1.binpb."""
    _require_node()
    _npm_ci(ROOT)
    buf = ROOT / "node_modules" / ".bin" / "buf"
    lint = subprocess.run([str(buf), "lint", "proto"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert lint.returncode == 0, lint.stdout + lint.stderr
    breaking = subprocess.run(
        [str(buf), "breaking", "proto", "--against", "proto/released/gacgn-v1.binpb"], cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    assert breaking.returncode == 0, breaking.stdout + breaking.stderr


def test_grpcurl_explores_the_api_through_reflection(running_server):
    """The README's grpcurl commands: list, describe and call through server reflection (no proto files)."""
    grpcurl = pathlib.Path(sys.executable).parent / "grpcurl"
    address = f"127.0.0.1:{running_server.port}"

    def run(*args: str) -> str:
        out = subprocess.run([str(grpcurl), "-plaintext", *args], capture_output=True, text=True, timeout=60)
        assert out.returncode == 0, out.stderr
        return out.stdout

    assert "gacgn.v1.GraspPlannerService" in run(address, "list")
    assert "rpc ProposeGrasps" in run(address, "describe", "gacgn.v1.GraspPlannerService")
    info = run("-d", "{}", address, "gacgn.v1.GraspPlannerService/GetServerInfo")
    assert '"backends"' in info and "panda" in info
    assert "SERVING" in run(address, "grpc.health.v1.Health/Check")


def test_grpcurl_calls_with_several_grippers_targets_and_openings(running_server):
    """The README's grpcurl calls of ProposeGrasps (grippers, targets, x-request-id) and CheckCollision (opening_widths)."""
    import json

    grpcurl = pathlib.Path(sys.executable).parent / "grpcurl"
    address = f"127.0.0.1:{running_server.port}"

    def call(kind: str, method: str, *headers: str) -> dict:
        request = subprocess.run([sys.executable, str(ROOT / "examples" / "grpcurl_request.py"), kind], capture_output=True,
                                 text=True, check=True, timeout=60).stdout
        out = subprocess.run([str(grpcurl), "-plaintext", *headers, "-d", "@", address, f"gacgn.v1.GraspPlannerService/{method}"],
                             input=request, capture_output=True, text=True, timeout=120)
        assert out.returncode == 0, out.stderr
        return json.loads(out.stdout)

    reply = call("propose", "ProposeGrasps", "-H", "x-request-id: demo-1")
    assert reply["request_id"] == "demo-1" and len(reply["targets"]) == 2
    box, patch = reply["targets"]
    names = [p["gripper"]["name"] for p in box["plans"]]
    assert names == ["panda", "panda_large", "robotiq_2f_140"] and box["best_gripper_name"] in names
    assert all(p["summary"]["grasps_found"] > 0 for p in box["plans"])
    assert patch.get("best_gripper") == -1, "no gripper takes a patch of table"
    check = call("check", "CheckCollision")
    assert check["in_collision"] == [False, True], "25 cm above the box is free, 12 cm is in it"
    readme = (ROOT / "README.md").read_text()
    assert "examples/grpcurl_request.py propose" in readme and "examples/grpcurl_request.py check" in readme
