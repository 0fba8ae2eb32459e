"""Strict test setup: float64 on, deterministic keys, shared problems in `helpers.py`."""

import os

import jax
import numpy as np
import pytest

import gyrojax  # noqa: F401  (turns on x64)


def pytest_configure(config):
    assert jax.config.jax_enable_x64, "gyrojax must enable float64 on import"
    # JAX's persistent compilation cache is off in the suite (for this process, the xdist
    # workers and every CLI call or notebook kernel they start, through the environment).
    # With it on, workers crashed inside JAX's serialisation of compiled closed-loop
    # programs: a segmentation fault reading an entry and an abort writing one, in three
    # full runs (tests/test_closed_loop_fit.py coverage, tests/test_loop_noise.py); the
    # cause is not found. The CLI's own cache (`gyrojax.cli.enable_compilation_cache`) is
    # unchanged for users.
    os.environ["JAX_ENABLE_COMPILATION_CACHE"] = "false"
    jax.config.update("jax_enable_compilation_cache", False)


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
