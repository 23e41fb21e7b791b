"""bench/soak.py, the 60 s version of `make soak`: 8 clients on the default backend, no call may fail."""

import json
import sys

from gacgn.nets.weights import WEIGHTS_DIR


def test_soak_minute_without_errors(tmp_path):
    sys.path.insert(0, str(WEIGHTS_DIR.parents[1] / "bench"))
    import soak

    out = tmp_path / "soak.json"
    assert soak.main(["--clients", "8", "--seconds", "60", "--warmup", "10", "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["calls"] >= 8 and result["errors"] == 0, result["codes"]
    assert result["codes"] == {"OK": result["calls"]}
    assert result["rss_mb"]["peak"] > 0 and len(result["rss_samples"]) >= 50
    assert set(result["latency_ms"]) == {"p50", "p95", "p99"}
