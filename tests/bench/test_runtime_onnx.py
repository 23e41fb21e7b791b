"""bench/bench_runtime.py's ONNX Runtime paths answer as torch does: the occupancy decoder and the grasp encoder
exported to ONNX agree with eager torch within 1e-5 (occupancy probabilities; contacts and features relative to
their largest magnitude)."""

import sys

import numpy as np
import pytest
import torch

from gacgn.nets.weights import WEIGHTS_DIR, bundled_weights, load_occupancy_network

pytest.importorskip("onnxruntime")
sys.path.insert(0, str(WEIGHTS_DIR.parents[1] / "bench"))
import bench_runtime  # noqa: E402

from gacgn.nets.runtime import EagerDecoder, project_planes  # noqa: E402
from gacgn.planning.backends import OCCUPANCY_WEIGHTS  # noqa: E402


def test_the_onnx_decoder_is_the_eager_decoder():
    model, _ = load_occupancy_network(bundled_weights(OCCUPANCY_WEIGHTS))
    R = model.config.resolution
    rng = np.random.default_rng(0)
    with torch.inference_mode():
        planes = model.encode(model.normalise(torch.from_numpy(rng.uniform(-0.2, 0.2, (1, 3000, 3)).astype(np.float32)),
                                              torch.zeros(1, 3)))
    q = rng.uniform(-1.1, 1.1, (5000, 3)).astype(np.float32)
    expected = EagerDecoder(model).occupancy(planes, q)
    session = bench_runtime.onnx_session(model, threads=2)
    got = session.run(None, {"table": project_planes(model, planes).numpy(), "queries": q})[0]
    assert R and got.shape == expected.shape
    np.testing.assert_allclose(got, expected, atol=1e-5)


def test_the_onnx_grasp_encoder_is_the_eager_encoder():
    out = bench_runtime.encoder_rows(repeats=1, threads=2, folder=None, with_torch_compile=False, aot=False)
    assert out["onnx"]["max_diff"] < 1e-5 and out["eager"]["max_diff"] < 1e-5  # relative to the largest output
