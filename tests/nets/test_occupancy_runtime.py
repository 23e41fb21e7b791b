"""The occupancy decoder's runtimes (gacgn.nets.occupancy_runtime): the projected and the compiled decoder give the
eager decoder's occupancies on the bundled weights, a compiled package is cached and reused, and a failed compile
is an error when asked for and a logged fall back to eager under auto."""

from __future__ import annotations

import logging

import numpy as np
import pytest
import torch

from gacgn.nets.occupancy_runtime import CompiledDecoder, EagerDecoder, ProjectedDecoder, make_decoder, project_planes
from gacgn.nets.weights import bundled_weights, load_occupancy_network, sha256_of
from gacgn.planning.backends import OCCUPANCY_WEIGHTS


@pytest.fixture(scope="module")
def bundled():
    path = bundled_weights(OCCUPANCY_WEIGHTS)
    model, _ = load_occupancy_network(path)
    rng = np.random.default_rng(0)
    with torch.inference_mode():
        planes = model.encode(torch.from_numpy(rng.uniform(-0.8, 0.8, (1, 4000, 3)).astype(np.float32)))
    queries = rng.uniform(-1.1, 1.1, (5000, 3)).astype(np.float32)  # some outside the cube: the border clamp
    return model, sha256_of(path), planes, queries


@pytest.fixture(scope="module")
def compiled(bundled, tmp_path_factory):
    model, sha, _, _ = bundled
    return CompiledDecoder(model, sha, tmp_path_factory.mktemp("aoti"))


def test_the_projected_decoder_is_the_eager_decoder(bundled):
    model, _, planes, queries = bundled
    eager = EagerDecoder(model)
    expected = eager.occupancy(eager.prepare(planes), queries)
    with torch.inference_mode():
        projected = ProjectedDecoder(model).eval()(project_planes(model, planes), torch.from_numpy(queries)).numpy()
    np.testing.assert_allclose(projected, expected, atol=1e-5)


def test_the_compiled_decoder_is_the_eager_decoder_for_any_number_of_queries(bundled, compiled):
    model, _, planes, queries = bundled
    eager = EagerDecoder(model)
    prepared = compiled.prepare(planes)
    for n in (0, 1, 2, 37, len(queries)):
        expected = eager.occupancy(eager.prepare(planes), queries[:n])
        got = compiled.occupancy(prepared, queries[:n])
        assert got.shape == (n,) and got.dtype == np.float32
        np.testing.assert_allclose(got, expected, atol=1e-5)


def test_a_compiled_package_is_reused_and_a_failed_compile_is_reported(bundled, compiled, monkeypatch, caplog):
    model, sha, planes, queries = bundled
    def refuse(*args, **kwargs):
        raise RuntimeError("no C++ compiler")

    monkeypatch.setattr(torch._inductor, "aoti_compile_and_package", refuse)
    again = make_decoder(model, "compiled", sha, compiled.path.parent)  # the cached package: nothing to compile
    assert again.name == "compiled" and again.path == compiled.path
    np.testing.assert_allclose(again.occupancy(again.prepare(planes), queries[:50]),
                               compiled.occupancy(compiled.prepare(planes), queries[:50]))
    other = "0" * 64  # weights never compiled here
    with pytest.raises(RuntimeError, match="could not compile the decoder.*no C.. compiler"):
        make_decoder(model, "compiled", other, compiled.path.parent)
    with caplog.at_level(logging.WARNING, logger="gacgn.nets.occupancy_runtime"):
        fallback = make_decoder(model, "auto", other, compiled.path.parent)
    assert fallback.name == "eager" and "no C++ compiler" in caplog.text
    assert not list(compiled.path.parent.glob(".*.tmp.pt2"))  # the failed compile left nothing behind
    with pytest.raises(ValueError, match="'fast'"):
        make_decoder(model, "fast", sha)
