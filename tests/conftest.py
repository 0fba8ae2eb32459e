"""Strict test setup: float64 on, deterministic keys, shared problems in `helpers.py`."""

import os
import shutil
import tempfile

import jax
import numpy as np
import pytest

import gyrojax  # noqa: F401  (turns on x64)
from gyrojax.cli import enable_compilation_cache

_CREATED_CACHE = []


def pytest_configure(config):
    assert jax.config.jax_enable_x64, "gyrojax must enable float64 on import"
    # One persistent compilation cache for the whole run: the xdist workers (they inherit
    # the controller's environment), the CLI calls (`enable_compilation_cache` reads the
    # variable) and the notebooks' kernels load what another process already compiled,
    # and the user's own cache folder is left alone. A folder given by the caller is used.
    if not os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        path = tempfile.mkdtemp(prefix="gyrojax-tests-jit-")
        os.environ["JAX_COMPILATION_CACHE_DIR"] = path
        _CREATED_CACHE.append(path)
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
    enable_compilation_cache()


def pytest_unconfigure(config):
    for path in _CREATED_CACHE:  # the process that made it (the controller) removes it
        shutil.rmtree(path, ignore_errors=True)


@pytest.fixture
def getkey():
    """Fresh, reproducible PRNG keys: `getkey()` returns the next one."""
    key = [jax.random.PRNGKey(20261213)]

    def nxt():
        key[0], sub = jax.random.split(key[0])
        return sub

    return nxt


@pytest.fixture
def rng():
    return np.random.default_rng(12345)
