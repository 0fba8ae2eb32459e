"""The fit's chain (`fitting.sweep.model.TimeDomainModel`) against the simulator's (`SweepModel`).

The fit evaluates the drive mode's discretisation in closed form and the demodulator as
matrix products (`fitting.sweep.model`, module docstring); the simulator takes both from a
balanced Padé `expm` and an `einsum`. Oracles: `gyrojax.plant.discretize_drive_mode`
(plant and its forward-mode derivatives) and `SweepModel` with the drive code advanced by
one sample (the chain, its Jacobian, the NaN outside the delay line).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fitting.sweep.model import TimeDomainModel, discretize_drive
from gyrojax.params import DriveMode
from gyrojax.plant import discretize_drive_mode
from gyrojax.stimulus import Chirp, Stepped
from gyrojax.sweep import SweepConfig, SweepModel


def _flat(plant):
    return np.concatenate([np.ravel(np.asarray(x)) for x in plant])


@pytest.mark.slow
@pytest.mark.parametrize("fs", [1e5, 2e5, 5e5])
def test_closed_form_plant_matches_expm(fs):
    worst = 0.0
    for f in (100.0, 3436.88, 6012.5, 25000.0):
        for q in (1.0, 10.0, 1e3, 8129.82, 1e5, 1e7):
            for tau in (0.0, 1.99374e-6, 2.5e-6, 7.3e-6, 30e-6):
                device = DriveMode(f, q, tau, 1.0)
                ref, d_ref = discretize_drive_mode(device, fs)
                got, d = discretize_drive(device, fs)
                assert int(d) == int(d_ref)
                # Per matrix, relative to its largest entry (Γ1 = 0 at α = 0: to Γ0's).
                floor = np.max(np.abs(np.asarray(ref.gamma0)))
                for a, b in zip(ref, got, strict=True):
                    a, b = np.asarray(a), np.asarray(b)
                    err = np.max(np.abs(a - b)) / max(np.max(np.abs(a)), floor)
                    worst = max(worst, float(err))
    assert worst < 1e-14


@pytest.mark.slow
def test_closed_form_plant_derivatives_and_damping_regimes():
    x = jnp.array([3436.88, 8129.82, 1.99374e-6])

    def flat(disc):
        return lambda z: jnp.concatenate(
            [jnp.ravel(a) for a in disc(DriveMode(z[0], z[1], z[2], 1.0), 2e5)[0]]
        )

    ref = np.asarray(jax.jacfwd(flat(discretize_drive_mode))(x))  # rows: Ad (4), Γ0, Γ1
    got = np.asarray(jax.jacfwd(flat(discretize_drive))(x))
    assert np.all(np.isfinite(got))
    scale = np.max(np.abs(ref), axis=0)
    # f and Q: the expm's derivatives; the delay moves Γ0, Γ1 only (A_d = e^{A Ts}):
    # exactly 0 here up to round-off, where the Padé expm's derivative carries ~4e-8.
    assert np.all(np.abs(ref[:, :2] - got[:, :2]) <= 1e-12 * scale[:2])
    assert np.all(np.abs(ref[4:, 2] - got[4:, 2]) <= 1e-12 * scale[2])
    assert np.all(
        np.abs(got[:4, 2])
        <= 1e-14 * np.max(np.abs(_flat(discretize_drive(DriveMode(x[0], x[1], x[2], 1.0), 2e5)[0])))
    )
    # Critically damped and overdamped: finite, and the expm's answer.
    for q in (0.5, 0.3):
        device = DriveMode(3436.88, q, 2e-6, 1.0)
        a = _flat(discretize_drive_mode(device, 2e5)[0])
        b = _flat(discretize_drive(device, 2e5)[0])
        assert np.all(np.isfinite(b))
        assert np.max(np.abs(a - b)) <= 1e-13 * np.max(np.abs(a))


def _advanced_sweep_model(config):
    """The old `TimeDomainModel`: `SweepModel` with the drive code advanced, at τ + Ts."""
    sweep = SweepModel(config)
    n = config.n_rows * config.decimation
    last = jnp.asarray(config.drive_code(np.array([n])))
    sweep = eqx.tree_at(
        lambda m: m.drive_code, sweep, jnp.concatenate([sweep.drive_code[1:], last])
    )
    ts = config.sample_period_s

    def model(device):
        tau = jnp.clip(device.loop_delay_s, -ts, None) + ts
        d_i, d_q = sweep(DriveMode(device.f_hz, device.Q, tau, device.gain))
        return jnp.stack([d_i, d_q], axis=-1)

    return model


CASES = [
    (
        SweepConfig(Chirp(3434.88, 3438.88, 1.0), adc_bits=20),
        DriveMode(3436.88, 8129.82, 1.99374e-6, 1e10),
        2e-10,
    ),
    pytest.param(
        SweepConfig(
            Stepped(6011.0, 6014.0, 0.25, 0.05),
            sample_rate_hz=250e3,
            lpf_order=4,
            lpf_cutoff_hz=10.0,
            decimation=250,
        ),
        DriveMode(6012.5, 2e4, 7.3e-6, 1e10),
        2e-9,
        marks=pytest.mark.slow,
    ),
    pytest.param(
        SweepConfig(
            Chirp(4476.8, 4480.8, 0.5),
            sample_rate_hz=100e3,
            lpf_order=3,
            lpf_cutoff_hz=15.0,
            decimation=100,
        ),
        DriveMode(4480.0, 1e3, -3e-6, 1e9),
        2e-10,
        marks=pytest.mark.slow,
    ),
]


@pytest.mark.parametrize("config, device, tol", CASES)
def test_chain_and_jacobian_match_sweep_model(config, device, tol):
    """Agreement to the chain's own round-off (a narrow LPF's DF2T registers amplify a
    register rounding by up to ~5e6, so two correct orders of summation differ by
    ~1e-10 of max|D| at order 2 and ~1e-9 at order 4; `SweepModel` and the per-sample
    reference differ as much)."""
    model = TimeDomainModel(config)
    old = _advanced_sweep_model(config)
    a = np.asarray(jax.jit(old)(device))
    b = np.asarray(eqx.filter_jit(lambda m, d: m(d))(model, device))
    scale = np.max(np.abs(a))
    assert np.max(np.abs(a - b)) <= tol * scale
    x = jnp.array([device.f_hz, device.Q, device.loop_delay_s])

    def at(fn):
        return lambda z: fn(DriveMode(z[0], z[1], z[2], device.gain))

    ja = np.asarray(jax.jit(jax.jacfwd(at(old)))(x))
    jb = np.asarray(eqx.filter_jit(lambda m, z: jax.jacfwd(at(m))(z))(model, x))
    col = np.max(np.abs(ja), axis=(0, 1))
    assert np.all(np.max(np.abs(ja - jb), axis=(0, 1)) <= 10 * tol * col)
    # Built from a shared SweepModel: the same model.
    shared = TimeDomainModel(config, SweepModel(config))
    c = np.asarray(eqx.filter_jit(lambda m, d: m(d))(shared, device))
    np.testing.assert_array_equal(b, c)


def test_demodulate_is_linear_over_trailing_columns():
    config, device, _ = CASES[2].values
    model = TimeDomainModel(config)
    x = model.unit_displacement(device)[0]
    cols = jnp.stack([x, 2.0 * x, -x], axis=-1)
    one = np.asarray(model.demodulate(x))
    many = np.asarray(model.demodulate(cols))
    assert many.shape == (config.n_rows, 2, 3)
    scale = np.max(np.abs(one))
    for k, w in enumerate((1.0, 2.0, -1.0)):
        # Other product shapes sum in another order: the LPF's round-off (~1e-10).
        assert np.max(np.abs(many[..., k] - w * one)) <= 1e-9 * scale


def test_outside_the_delay_line_is_nan():
    config, device, _ = CASES[2].values
    model = TimeDomainModel(config)
    ts = config.sample_period_s
    for tau in (-1.5 * ts, model.max_loop_delay_s + ts):
        out = model(DriveMode(device.f_hz, device.Q, tau, device.gain))
        assert np.all(np.isnan(np.asarray(out)))


def test_envelope_lowpass_matches_the_block_filter():
    """The envelope's row-rate LPF (impulse response by FFT) is the chain's row recursion."""
    from fitting.sweep.envelope import EnvelopeModel
    from gyrojax.dsp import block_filter

    config = CASES[2].values[0]
    env = EnvelopeModel(config)
    rng = np.random.default_rng(3)
    d = rng.standard_normal(config.n_rows) + 1j * rng.standard_normal(config.n_rows)
    bf = block_filter(config.lowpass.sos(), config.decimation)
    B, D = bf.M.sum(axis=0), bf.k.sum()
    q = np.zeros(bf.A_L.shape[0], complex)
    ref = np.empty_like(d)
    for n, u in enumerate(d):
        ref[n] = bf.c_last @ q + D * u
        q = bf.A_L @ q + B * u
    got = env.lowpass(d)
    # Both accumulate the LPF's round-off along the rows (~3e-11 here).
    assert np.max(np.abs(got - ref)) <= 1e-9 * np.max(np.abs(ref))


@pytest.mark.slow
def test_envelope_of_a_narrow_sixth_order_lpf_does_not_overflow():
    """6th-order 5 Hz LPF at 500 kHz, decimation 500 (1 kHz rows), Q = 1e3 at 5 kHz: the
    SOS form of the row-rate LPF (poles from an eigen-decomposition of A^D) had a pole of
    modulus 1.0066 and the basis overflowed; the impulse response is exact."""
    import warnings

    from fitting.sweep.envelope import fit_envelope
    from fitting.sweep.steady_state import estimate_start
    from gyrojax.synthetic import synthesize_sweep

    config = SweepConfig(
        Chirp(4990.0, 5010.0, 1.0),
        sample_rate_hz=500e3,
        lpf_order=6,
        lpf_cutoff_hz=5.0,
        decimation=500,
        adc_bits=20,
    )
    truth = DriveMode(5000.0, 1e3, 3e-6, 1e10)
    rec = synthesize_sweep(truth, config, 3.0, seed=1)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no overflow, no invalid value
        fit = fit_envelope(rec, estimate_start(rec))
    # A start for Levenberg–Marquardt (before: relative residual 0.999, no start at all).
    assert fit.relative_residual < 2e-3
    bandwidth = 5000.0 / 1e3
    assert abs(float(fit.device.f_hz) - 5000.0) < 1e-2 * bandwidth
    assert abs(float(fit.device.Q) / 1e3 - 1.0) < 1e-2
