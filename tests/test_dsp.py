"""The DSP blocks against scipy: the Butterworth design and the sections' recurrence.

Oracles: `scipy.signal.butter(..., output="sos")` for `butterworth_sos` (equal bit for
bit: the same arithmetic in the same order) and `scipy.signal.sosfilt` for `sos_step`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.signal

import gyrojax  # noqa: F401  (float64)
from gyrojax.dsp import LowPass, butterworth_sos, sos_init, sos_step

# Fractions of the sample rate: random ones, and the ties where scipy's pairing decides
# by order (at fs/4 the poles are on the imaginary axis, an odd order's real pole at the
# origin beside the added one), the band's ends.
_RNG = np.random.default_rng(20261225)
CUTOFFS = [*_RNG.uniform(1e-3, 0.499, 12), 0.25, 0.125, 0.375, 1e-6, 0.4999]


@pytest.mark.parametrize("order", range(1, 13))
def test_butterworth_sos_is_scipys_bit_for_bit(order):
    for fraction in CUTOFFS:
        for fs in (1.0, 200_000.0, 3436.88 * 16):
            ours = butterworth_sos(order, fraction * fs, fs)
            ref = scipy.signal.butter(order, fraction * fs, fs=fs, output="sos")
            assert ours.shape == ref.shape
            assert np.array_equal(ours, ref), (order, fraction, fs)


def test_sos_step_runs_sosfilt():
    """Per sample, the JAX cascade is scipy's DF2T recurrence: the same products and sums,
    so they agree to a few ulp of the output (2000 samples of a sixth-order filter)."""
    sos = LowPass(6, 3_000.0, 200_000.0).sos()
    x = np.random.default_rng(0).standard_normal(2000)

    def step(state, v):
        return sos_step(state, v, sos)

    _, y = jax.lax.scan(step, sos_init(sos), jnp.asarray(x))
    np.testing.assert_allclose(np.asarray(y), scipy.signal.sosfilt(sos, x), rtol=0, atol=1e-14)
