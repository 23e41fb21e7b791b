"""bench/bench_remote.py, what `make image` times against the container: make bench's pick-and-place request against a
running server, with where the server says its networks run; an unknown backend is refused by name."""

import json
import sys

import pytest

from gacgn.nets.weights import WEIGHTS_DIR


def test_a_running_server_is_timed_with_its_runtime_named(running_server, tmp_path):
    sys.path.insert(0, str(WEIGHTS_DIR.parents[1] / "bench"))
    import bench_remote

    out = tmp_path / "remote.json"
    address = f"127.0.0.1:{running_server.port}"
    assert bench_remote.main(["--address", address, "--label", "test server", "--repeats", "2", "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["label"] == "test server" and result["repeats"] == 2 and result["grasps_returned"] > 0
    assert 0 < result["grpc"]["p50_ms"] <= result["grpc"]["p95_ms"]
    assert "encoder:" in result["backend_description"] and "occupancy" in result["collision_checkers"]
    assert "candidates" in result["server_stage_ms_last"]
    with pytest.raises(SystemExit):
        bench_remote.main(["--address", address, "--backend", "no_such_backend", "--out", str(out)])
