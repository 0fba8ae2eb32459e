"""Down-chirps: simulated exactly (the block chain against the per-sample reference) and
fitted like up-chirps (issue 19).

Small chain (f = 1 kHz, Q = 500, 20 kHz controller, 1 kHz rows), as tests/test_plan.py.
Tolerances: |error| ≤ 4σ (probability 6e-5 per parameter for an honest Gaussian error).
"""

import numpy as np
import pytest

import fitting
from gyrojax.errors import ConfigError
from gyrojax.params import DriveMode
from gyrojax.stimulus import Chirp
from gyrojax.sweep import SweepConfig, SweepModel, simulate_sweep_reference
from gyrojax.synthetic import synthesize_sweep

DEVICE = DriveMode(1000.0, 500.0, 20e-6, 1e7)
BASE = dict(sample_rate_hz=20e3, decimation=20, lpf_order=2, lpf_cutoff_hz=50.0, adc_bits=None)
DOWN = SweepConfig(Chirp(1010.0, 990.0, 1.5), **BASE)
UP = SweepConfig(Chirp(990.0, 1010.0, 1.5), **BASE)
NOISE = 2.0


@pytest.mark.slow
def test_a_down_chirp_runs_down_and_the_block_chain_is_exact():
    f = DOWN.freq_hz
    assert f[0] > f[-1] and np.all(np.diff(f) < 0)
    assert DOWN.stimulus.band_hz == (990.0, 1010.0)
    d_i, d_q = SweepModel(DOWN)(DEVICE)
    r_i, r_q = simulate_sweep_reference(DEVICE, DOWN)
    scale = float(np.max(np.hypot(r_i, r_q)))
    # The two evaluations differ by float64 round-off through 30 000 steps only (as
    # tests/test_sweep.py's up-chirp comparison).
    assert np.max(np.abs(np.asarray(d_i) - r_i)) < 1e-9 * scale
    assert np.max(np.abs(np.asarray(d_q) - r_q)) < 1e-9 * scale


@pytest.mark.slow
def test_a_down_chirp_is_fitted_within_its_std():
    rec = synthesize_sweep(DEVICE, DOWN, noise_lsb=NOISE, seed=11)
    result = fitting.fit_sweep(rec)
    assert result.converged
    for name in ("f_hz", "Q", "loop_delay_s", "gain"):
        z = (result.value(name) - rec.truth[name]) / result.std(name)
        assert abs(z) <= 4.0, (name, z)
    # The same device swept up: the two fits agree within their joint std.
    up = fitting.fit_sweep(synthesize_sweep(DEVICE, UP, noise_lsb=NOISE, seed=12))
    for name in ("f_hz", "Q", "phase_delay_deg"):
        joint = np.hypot(result.std(name), up.std(name))
        assert abs(result.value(name) - up.value(name)) <= 4.0 * joint, name


def test_only_a_chirp_runs_down():
    from gyrojax.stimulus import Stepped

    with pytest.raises(ConfigError, match="start_hz"):
        Stepped(1010.0, 990.0, 1.0, 0.1)
    with pytest.raises(ConfigError, match="start_hz"):
        Chirp(-1.0, 990.0, 1.0)
