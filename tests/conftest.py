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
    # A persistent compilation cache for the run, in a temporary folder (the user's own is
    # left alone; a folder given by the caller is used). Each xdist worker has its own
    # subfolder, shared with the CLI calls and notebook kernels it starts (they inherit its
    # environment and run one at a time): JAX writes a cache entry in place, without a
    # lock unless eviction is on, and a worker that read another's entry while it was
    # being written crashed inside the executable's deserialisation (a segmentation
    # fault, twice, in the closed-loop coverage test).
    if not os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        path = tempfile.mkdtemp(prefix="gyrojax-tests-jit-")
        os.environ["JAX_COMPILATION_CACHE_DIR"] = path
        _CREATED_CACHE.append(path)
    worker = os.environ.get("PYTEST_XDIST_WORKER")
    if worker:
        own = os.path.join(os.environ["JAX_COMPILATION_CACHE_DIR"], worker)
        os.makedirs(own, exist_ok=True)
        os.environ["JAX_COMPILATION_CACHE_DIR"] = own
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
