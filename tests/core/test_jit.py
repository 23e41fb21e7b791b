"""gacgn.core.jit: a compiled loop gives the Python loop's answer, and where numba cannot cache (a read-only install
without NUMBA_CACHE_DIR) it still compiles instead of failing the import."""

import numba
import numpy as np

from gacgn.core import jit


def total(values):
    out = 0.0
    for v in values:
        out += v
    return out


def test_a_compiled_loop_answers_as_python():
    values = np.random.default_rng(0).random(1000)
    assert jit.compiled(total)(values) == total(values)


def test_without_a_cache_location_it_compiles_uncached(monkeypatch):
    real = numba.njit

    def no_locator(*args, cache=False, **kwargs):
        if cache:
            raise RuntimeError("cannot cache function 'total': no locator available for file 'x.py'")
        return real(*args, **kwargs)

    monkeypatch.setattr(numba, "njit", no_locator)
    values = np.arange(10.0)
    assert jit.compiled(total)(values) == 45.0
