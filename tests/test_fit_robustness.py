"""Robustness of the time-domain fit: the verdict and the answer must not hinge on round-off.

The issue's recordings: a stepped sweep of a 6012.5 Hz, Q = 2e4 resonator through a
4th-order 10 Hz LPF at 1 kHz rows (the whitener's gain reaches 1.4e8 at the row Nyquist
frequency) and a 4480 Hz, Q = 1.2e4 chirp through a 3rd-order 15 Hz LPF with a 16-bit ADC
(gain 7.4e5). Before the fix, the first ended in `FitNotConverged` at the truth, and both
flipped their verdict under ±1e-6 LSB of jitter (`fitting.solver`: the trust region's
accept/reject was decided by the loss's round-off). Here, at reduced durations of the same
character:

- both converge with errors within 4 σ (a);
- ±1e-6 LSB of uniform jitter, 10 draws: always the same verdict and answers within
  0.01 σ (b);
- a grid over Q 1e3…1e5, LPF order 2…6, cutoff/row rate 0.005…0.1, fs 100…500 kHz,
  chirp and stepped, delay 0…30 µs converges with errors within 4 σ, and at its hardest
  corner (order 6, 0.005) the standard deviations cover the errors over seeds (c);
- the floored whitener (`fitting.whitening`) against its dense oracle, and what the floor
  buys.

Two whiteners appear, built explicitly by the tests: the exact likelihood, and the one
with `fitting.whitening.FIT_FLOOR`, needed where the exact whitener amplifies float64
round-off above the noise (the grid's order-6, 0.005 corner: σ̂ ~ 4e3 σ). The default
`TimeDomainFitter` picks by the exact whitener's RMS gain
(`fitting.sweep.fit.fit_whitener`: floored above 1e5). With a floor the expected
whitened sum of squares is σ² N_eff, not σ² N: `fit_sweep` estimates σ against
`RowNoiseWhitener.degrees_of_freedom`, so `honest_factor` is 1 (checked).

Tolerances: |error| ≤ 4 σ has probability 6e-5 per parameter for an honest Gaussian error
(as in `tests/test_fit.py`).
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
from solver_cases import assert_matches_reference, summary

import fitting
from fitting.whitening import FIT_FLOOR, row_noise_covariance, whiten_rows
from gyrojax import Chirp, DriveMode, Stepped, SweepConfig, SweepModel, synthesize_sweep

NAMES = ("f_hz", "Q", "loop_delay_s", "gain", "phase_delay_deg")
MAX_Z = 4.0
N_PARAMS = 4


def floored(fitter: fitting.TimeDomainFitter, floor: float = FIT_FLOOR):
    """The same fitter with the whitener of `floor` (model and chain shared)."""
    whitener = fitting.RowNoiseWhitener.from_config(fitter.config, floor)
    return eqx.tree_at(lambda f: f.whitener, fitter, whitener)


def honest_factor(result, whitener) -> float:
    """σ̂ against the whitener's degrees of freedom over the σ̂ `result` reports."""
    w = np.asarray(whiten_rows(whitener, jnp.asarray(result.residual_rows)))
    sigma = np.sqrt(np.sum(w**2) / whitener.degrees_of_freedom(2, N_PARAMS))
    return float(sigma / result.noise_lsb)


def z_scores(result, truth, whitener) -> np.ndarray:
    k = honest_factor(result, whitener)
    return np.array([(result.value(n) - truth[n]) / (k * result.std(n)) for n in NAMES])


def jittered(rec, rng, amplitude=1e-6):
    """The recording with every value moved by uniform ±`amplitude` LSB."""
    return dataclasses.replace(
        rec,
        d_i=rec.d_i + rng.uniform(-amplitude, amplitude, rec.d_i.shape),
        d_q=rec.d_q + rng.uniform(-amplitude, amplitude, rec.d_q.shape),
    )


class Case:
    """A simulated recording with its model and two fitters (exact, floored)."""

    def __init__(self, device, config, noise_lsb, seed=0):
        self.device, self.config = device, config
        self.model = SweepModel(config)
        self.rec = synthesize_sweep(device, config, noise_lsb, seed=seed, model=self.model)
        # Both whiteners explicitly: the default fitter picks one by the whitener's gain
        # (`fitting.sweep.fit.fit_whitener`), and these recordings are above its limit.
        self.exact = floored(fitting.TimeDomainFitter(config, self.model), 0.0)
        self.floor = floored(self.exact)
        self._fits = {}

    def fitter(self, kind):
        return self.exact if kind == "exact" else self.floor

    def fit(self, kind):
        if kind not in self._fits:
            self._fits[kind] = fitting.fit_sweep(self.rec, fitter=self.fitter(kind))
        return self._fits[kind]


# The issue's first recording, 9 levels of 1 s instead of 13 of 2 s (2.25 M steps): same
# resonator (ring-down 1.06 s), LPF, rows, noise and delay.
STEPPED = (
    DriveMode(6012.5, 2e4, 7.3e-6, 1e10),
    SweepConfig(
        Stepped(6011.5, 6013.5, 0.25, 1.0),
        sample_rate_hz=250e3,
        decimation=250,
        lpf_order=4,
        lpf_cutoff_hz=10.0,
        adc_bits=20,
    ),
    10.0,
)
# The issue's second, 9 s at 0.2 Hz/s instead of 30 s at 0.13 Hz/s (1.8 M steps), the
# resonance crossed 4 s (4.7 ring-down times) before the end; gain 1e9 keeps the 16-bit
# ADC out of clipping.
CHIRP = (
    DriveMode(4480.0, 1.2e4, 3.1e-6, 1e9),
    SweepConfig(
        Chirp(4479.0, 4480.8, 9.0),
        sample_rate_hz=200e3,
        decimation=200,
        lpf_order=3,
        lpf_cutoff_hz=15.0,
        demod_phase_deg=-4.0,
        adc_bits=16,
    ),
    3.0,
)


@pytest.fixture(scope="module")
def stepped():
    return Case(*STEPPED)


@pytest.fixture(scope="module")
def chirp():
    return Case(*CHIRP)


# --- (a) the issue's recordings converge -----------------------------------------


SOLVER_REFERENCE = {
    ("stepped", "exact"): "stepped_6012_exact",
    ("stepped", "floor"): "stepped_6012_floor",
    ("chirp", "exact"): "chirp_4480_exact",
    ("chirp", "floor"): "chirp_4480_floor",
}
"""The `solver_cases` recorded before the move onto optimistix that are these fits."""


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["exact", "floor"])
@pytest.mark.parametrize("name", ["stepped", "chirp"])
def test_issue_recordings_converge(name, kind, request):
    """Converged in a few evaluations (the envelope start is ~230 σ away; Gauss–Newton
    from within 10 σ lands at the round-off floor), errors within 4 σ, and the answer
    recorded before the solver moved onto optimistix (`tests/solver_cases.py`)."""
    case = request.getfixturevalue(name)
    result = case.fit(kind)  # fit_sweep raises FitNotConverged otherwise
    assert result.converged and result.iterations <= 8
    assert result.final_step_sigma < 0.1
    z = z_scores(result, case.rec.truth, case.fitter(kind).whitener)
    assert np.all(np.abs(z) <= MAX_Z), z
    assert_matches_reference(SOLVER_REFERENCE[name, kind], summary(result))


@pytest.mark.slow
def test_floor_changes_nothing_but_sigma_bookkeeping(stepped):
    """Exact and floored likelihoods agree to ~1e-5 of σ on the stepped recording (the
    stopband carries no information), while the exact σ̂ carries the amplified
    round-off: 0.16 σ per row in quadrature (1.3 %, 5 sampling σ of σ̂ at N_eff)."""
    exact, floor = stepped.fit("exact"), stepped.fit("floor")
    for n in NAMES:
        # Both answers are within ~1e-3 σ of their own optimum (solver floor), and the
        # optima differ by the stopband's share of the information (~1e-5).
        assert abs(exact.value(n) - floor.value(n)) <= 0.02 * exact.std(n), n
        k = honest_factor(floor, stepped.floor.whitener)
        assert k * floor.std(n) == pytest.approx(exact.std(n), rel=0.03), n
    sigma_true = np.sqrt(STEPPED[2] ** 2 + 1.0 / 12.0)
    sigma_floor = honest_factor(floor, stepped.floor.whitener) * floor.noise_lsb
    n_eff = stepped.floor.whitener.degrees_of_freedom(2, N_PARAMS)
    assert abs(sigma_floor / sigma_true - 1.0) <= 4.0 / np.sqrt(2.0 * n_eff)


@pytest.mark.slow
def test_drive_frequency_drift_still_converges(stepped):
    """A model mismatch: the applied drive drifts from the nominal levels by 0 to +1e-6 Hz
    across the sweep (each step 1.25e-7 Hz long). The verdict must not change; the fitted
    f follows the drift's weighted mean (the response depends on drive − resonance), so
    only convergence and f within [-1e-6, 0] Hz of the truth are checked."""
    device, config, noise = STEPPED
    st = config.stimulus
    drift = dataclasses.replace(
        config, stimulus=dataclasses.replace(st, step_hz=st.step_hz + 1.25e-7)
    )
    assert drift.n_rows == config.n_rows
    rec = synthesize_sweep(device, drift, noise, seed=0)
    rec = dataclasses.replace(rec, config=config, freq_hz=config.freq_hz)
    for fitter in (stepped.exact, stepped.floor):
        result = fitting.fit_sweep(rec, fitter=fitter)
        assert result.converged and result.final_step_sigma < 0.1
        err = result.value("f_hz") - device.f_hz
        assert -1e-6 - 4 * result.std("f_hz") <= err <= 4 * result.std("f_hz"), err


# --- (b) the verdict and the answer ignore jitter far below the noise ---------------

N_DRAWS = 10


@pytest.mark.slow
@pytest.mark.parametrize(
    "name, kind, tol_sigma",
    [
        # The exact likelihood's own optimum moves under this jitter by the projection of
        # the whitened jitter onto the Jacobian: ~1e-4 σ on the chirp, up to 8e-3 σ on
        # the stepped sweep (gain 1.4e8); the solver adds ≲ 1e-3 σ. With the floor: 3e-4 σ.
        ("chirp", "exact", 0.01),
        ("stepped", "floor", 0.01),
        ("stepped", "exact", 0.02),
    ],
)
def test_jitter_far_below_the_noise(name, kind, tol_sigma, request):
    case = request.getfixturevalue(name)
    fitter = case.fitter(kind)
    base = case.fit(kind)
    k = honest_factor(base, fitter.whitener)
    rng = np.random.default_rng(20261215)
    sigmas = []
    for _ in range(N_DRAWS):
        result = fitting.fit_sweep(jittered(case.rec, rng), fitter=fitter, check=False)
        assert result.converged and result.final_step_sigma < 0.1
        for n in NAMES:
            assert abs(result.value(n) - base.value(n)) <= tol_sigma * k * base.std(n), n
        sigmas.append(honest_factor(result, fitter.whitener) * result.noise_lsb)
    if kind == "floor":
        # The jitter's whitened share is ~(5.8e-7 LSB / (FIT_FLOOR σ))² of the floor-band
        # innovations: σ̂ moves by ~1e-4 (the exact whitener: 10.2 -> 25.5 LSB).
        assert np.ptp(sigmas) <= 1e-3 * k * base.noise_lsb


# --- (c) a grid over the stated ranges --------------------------------------------


def _gain(f_hz, q, d_peak=3e4):
    """Gain for a resonance peak of |D| ~ `d_peak` LSB (a 20-bit ADC far from clipping)."""
    return 2.0 * d_peak * (2.0 * np.pi * f_hz) ** 2 / q


def _point(f, q, tau, stimulus, fs, dec, order, cutoff_ratio):
    config = SweepConfig(
        stimulus,
        sample_rate_hz=fs,
        decimation=dec,
        lpf_order=order,
        lpf_cutoff_hz=cutoff_ratio * fs / dec,
        adc_bits=20,
    )
    return DriveMode(f, q, tau, _gain(f, q)), config


# Each corner value appears at least twice: Q 1e3/1e5, order 2/6, cutoff/row rate
# 0.005/0.1, fs 100/500 kHz, chirp/stepped, delay 0/30 µs (inside the reported branch
# [-Ts/2, 1/f - Ts/2)). Durations cover the resonance and its ring-down at 0.4–3.9 M steps.
GRID = {
    "Q1e3-o2-r0.1-100k-chirp-d0": _point(
        2000.3, 1e3, 0.0, Chirp(1990.0, 2010.0, 4.0), 100e3, 100, 2, 0.1
    ),
    "Q1e5-o6-r0.005-100k-chirp-d30": _point(
        25000.05, 1e5, 30e-6, Chirp(24999.0, 25001.0, 8.0), 100e3, 100, 6, 0.005
    ),
    "Q1e5-o2-r0.1-500k-stepped-d0": _point(
        30000.02, 1e5, 0.0, Stepped(29999.5, 30000.5, 0.1, 0.6), 500e3, 1000, 2, 0.1
    ),
    "Q1e3-o6-r0.1-500k-chirp-d30": _point(
        8000.4, 1e3, 30e-6, Chirp(7980.0, 8020.0, 3.0), 500e3, 250, 6, 0.1
    ),
    "Q3e4-o2-r0.005-100k-stepped-d0": _point(
        20000.1, 3e4, 0.0, Stepped(19999.0, 20001.0, 0.2, 0.5), 100e3, 50, 2, 0.005
    ),
    "Q1e5-o3-r0.005-500k-chirp-d10": _point(
        25000.03, 1e5, 10e-6, Chirp(24999.8, 25000.8, 6.0), 500e3, 500, 3, 0.005
    ),
    "Q1e3-o4-r0.005-500k-stepped-d30": _point(
        5000.2, 1e3, 30e-6, Stepped(4990.0, 5010.0, 2.0, 0.6), 500e3, 500, 4, 0.005
    ),
    "Q1e4-o6-r0.1-100k-stepped-d15": _point(
        10000.1, 1e4, 15e-6, Stepped(9997.0, 10003.0, 0.5, 0.5), 100e3, 100, 6, 0.1
    ),
}


@pytest.mark.slow
@pytest.mark.parametrize("name", list(GRID))
def test_grid_converges_with_honest_errors(name):
    device, config = GRID[name]
    model = SweepModel(config)
    rec = synthesize_sweep(device, config, 3.0, seed=7, model=model)
    fitter = floored(fitting.TimeDomainFitter(config, model))
    result = fitting.fit_sweep(rec, fitter=fitter)
    assert result.converged and result.final_step_sigma < 0.1
    z = z_scores(result, rec.truth, fitter.whitener)
    assert np.all(np.abs(z) <= MAX_Z), z


CORNER_SEEDS = 10


@pytest.mark.slow
def test_coverage_at_the_hardest_corner():
    """Order 6 at cutoff/row rate 0.005, Q = 1e5: errors over 10 seeds are N(0, std²).

    The mean of 10 z² is χ²₁₀/10 for honest std: 0.1 % and 99.9 % quantiles 0.15 and
    2.96. Without the N_eff bookkeeping the std would be sqrt(N_eff/N) = 0.2 of the
    honest one there (mean z² ~ 25); the exact whitener does not converge at all.
    """
    device, config = GRID["Q1e5-o6-r0.005-100k-chirp-d30"]
    model = SweepModel(config)
    fitter = floored(fitting.TimeDomainFitter(config, model))
    z = []
    for seed in range(CORNER_SEEDS):
        rec = synthesize_sweep(device, config, 3.0, seed=100 + seed, model=model)
        result = fitting.fit_sweep(rec, fitter=fitter)
        z.append(z_scores(result, rec.truth, fitter.whitener))
    mean_z2 = np.mean(np.square(z), axis=0)
    assert np.all((mean_z2 >= 0.15) & (mean_z2 <= 2.96)), mean_z2


# --- the whitener's floor and square-root gains ----------------------------------


@pytest.mark.slow
def test_floored_whitener_matches_dense_oracle(rng):
    """`from_config(floor=κ)` whitens C + κ²I (dense Cholesky), and its N_eff is
    tr((C + κ²I)⁻¹C). cond(C + κ²I) ~ 2e7 bounds the disagreement of the two float64
    factorisations at ~1e-8 of the result (measured 1e-9)."""
    config = SweepConfig(
        Chirp(6010.0, 6015.0, 0.3),
        sample_rate_hz=250e3,
        decimation=250,
        lpf_order=4,
        lpf_cutoff_hz=10.0,
    )
    n = config.n_rows
    W = fitting.RowNoiseWhitener.from_config(config, FIT_FLOOR)
    cov = row_noise_covariance(config, n, FIT_FLOOR)
    r = rng.normal(size=(n, 2))
    w = np.asarray(W.whiten(jnp.asarray(r)))
    expect = scipy.linalg.solve_triangular(np.linalg.cholesky(cov), r, lower=True)
    assert np.max(np.abs(w - expect)) <= 1e-6 * np.max(np.abs(expect))
    n_eff = np.trace(np.linalg.solve(cov, row_noise_covariance(config, n)))
    assert W.effective_rows == pytest.approx(n_eff, rel=1e-6)
    assert W.degrees_of_freedom(2, 4) == pytest.approx(2 * n_eff - 4, rel=1e-6)
    # Without a floor nothing changes: N_eff = N.
    assert fitting.RowNoiseWhitener.from_config(config).effective_rows == n


def test_square_root_gains_where_the_covariance_form_fails():
    """Order 6 at cutoff/row rate 0.005: cond(C) ~ 4e22, innovation std ~2e-13 of the
    state's. The covariance-form Riccati returned negative variances; the array form keeps
    them positive. Exact, the predictor's closed loop A - Kc still comes out unstable in
    float64 (spectral radius 1.3: the exact likelihood cannot be evaluated there); with
    the floor it is stable and every innovation variance is at least κ²."""
    config = SweepConfig(
        Chirp(9998.0, 10002.0, 0.3),
        sample_rate_hz=100e3,
        decimation=100,
        lpf_order=6,
        lpf_cutoff_hz=5.0,
    )
    for floor in (0.0, FIT_FLOOR):
        W = fitting.RowNoiseWhitener.from_config(config, floor)
        inv_std = np.asarray(W.inv_std)
        assert np.all(np.isfinite(inv_std)) and np.all(inv_std > 0)
    closed = np.asarray(W.A) - np.outer(np.asarray(W.gains)[-1], np.asarray(W.c))
    assert np.max(np.abs(np.linalg.eigvals(closed))) < 1.0
    assert 1.0 / np.max(inv_std) ** 2 >= FIT_FLOOR**2 * (1.0 - 1e-12)


def test_floor_makes_sigma_hat_immune_to_sub_noise_jitter(stepped):
    """Noise only (gain 0) through the stepped recording's chain: the exact whitener's σ̂
    grows from 10 to ~25 LSB under ±1e-6 LSB of jitter (its gain at the row Nyquist
    frequency is 1.4e8); with the floor it moves by < 1e-3 and matches the injected
    σ within 4 sampling σ of N_eff."""
    device, config, noise = STEPPED
    silent = DriveMode(device.f_hz, device.Q, device.loop_delay_s, 0.0)
    rec = synthesize_sweep(silent, config, noise, seed=3, model=stepped.model)
    rng = np.random.default_rng(5)
    jit = jittered(rec, rng)
    rows = [np.stack([r.d_i, r.d_q], axis=-1) for r in (rec, jit)]
    exact = [float(stepped.exact.whitener.estimate_sigma(jnp.asarray(x))) for x in rows]
    floor_w = stepped.floor.whitener
    floor = [float(floor_w.estimate_sigma(jnp.asarray(x))) for x in rows]
    expect = np.sqrt(noise**2 + 1.0 / 12.0)
    assert exact[1] > 1.5 * exact[0]
    assert abs(floor[1] / floor[0] - 1.0) < 1e-3
    assert abs(floor[0] / expect - 1.0) <= 4.0 / np.sqrt(2.0 * floor_w.degrees_of_freedom(2))
