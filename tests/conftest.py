"""Strict test setup: float64 on, deterministic keys, shared problems in `helpers.py`."""

import jax
import numpy as np
import pytest

import gyrojax  # noqa: F401  (turns on x64)


def pytest_configure(config):
    assert jax.config.jax_enable_x64, "gyrojax must enable float64 on import"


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
