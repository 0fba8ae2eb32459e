"""Identification from sweeps: accuracy against `truth`, honesty of the reported std.

Oracles: the `truth` of synthetic recordings (the bundled chirp and recordings generated
here with other devices and controllers), the spread of errors over seeded noise
realisations (coverage), finite differences of the residual, and the exact chain in the
steady state for the Lorentzian formula.

Accuracy targets (issue #4): f within 0.5 mHz, Q within 0.05 %, phase delay within
0.005°, each also within 4 reported σ. On these recordings the time-domain fit's σ are
~1e-8 Hz, ~1e-7 relative and ~1e-5°, so the absolute targets hold with orders of
magnitude to spare and the 4σ test is the sharp one (a 4σ excursion has probability
6e-5 per parameter for an honest Gaussian error).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from solver_cases import assert_matches_reference, summary

import fitting
from fitting.sweep.fit import TimeDomainFitter, solve_time_domain
from fitting.sweep.model import recording_rows, steady_state_response
from gyrojax.datasets import DEFAULT_SWEEP, bundled_path
from gyrojax.io import read_sweep
from gyrojax.params import DriveMode
from gyrojax.stimulus import Chirp, Stepped
from gyrojax.sweep import SweepConfig, SweepModel
from gyrojax.synthetic import synthesize_sweep

F_TOL_HZ = 0.5e-3
Q_RTOL = 5e-4
PHASE_TOL_DEG = 5e-3
MAX_Z = 4.0


def assert_accurate(result, truth):
    """The issue's accuracy targets, absolute and in reported standard deviations."""
    assert result.converged
    for name, tol in (("f_hz", F_TOL_HZ), ("phase_delay_deg", PHASE_TOL_DEG)):
        err = result.value(name) - truth[name]
        assert abs(err) <= tol, (name, err)
        assert abs(err) <= MAX_Z * result.std(name), (name, err, result.std(name))
    q_err = result.value("Q") - truth["Q"]
    assert abs(q_err) <= Q_RTOL * truth["Q"]
    assert abs(q_err) <= MAX_Z * result.std("Q")
    for name in ("loop_delay_s", "gain"):
        err = result.value(name) - truth[name]
        assert abs(err) <= MAX_Z * result.std(name), (name, err, result.std(name))


@pytest.fixture(scope="module")
def bundled():
    return read_sweep(bundled_path(DEFAULT_SWEEP))


@pytest.fixture(scope="module")
def bundled_fit(bundled):
    return fitting.fit_sweep(bundled)


def test_bundled_chirp_accuracy(bundled, bundled_fit):
    assert_accurate(bundled_fit, bundled.truth)
    # The likelihood's sigma is the ADC noise per sample, rounding included:
    # sqrt(3² + 1/12) = 3.0139 LSB; sampling std of sigma_hat is 1/sqrt(2N), N = 40 000.
    expect = np.sqrt(bundled.truth["noise_lsb"] ** 2 + 1.0 / 12.0)
    n = 2 * len(bundled.d_i)
    assert abs(bundled_fit.noise_lsb / expect - 1.0) <= 4.0 / np.sqrt(2.0 * n)
    # The solver's last Gauss-Newton step was well inside the noise.
    assert bundled_fit.final_step_sigma < 0.1
    # The answer recorded before the solver moved onto optimistix (tests/solver_cases.py).
    assert_matches_reference("chirp_20s", summary(bundled_fit))


def test_steady_state_baseline_is_biased_on_the_chirp(bundled, bundled_fit):
    """The Lorentzian fit of the 20 s chirp misses phi_e by ~9.5 deg (docs/design.md §1: 9.6)."""
    ss = fitting.fit_steady_state(bundled)
    bias = ss.value("phase_delay_deg") - bundled.truth["phase_delay_deg"]
    assert 9.0 <= abs(bias) <= 10.0
    # Its independent-row std does not cover the bias by two orders of magnitude.
    assert abs(bias) > 100.0 * ss.std("phase_delay_deg")
    td_err = abs(bundled_fit.value("phase_delay_deg") - bundled.truth["phase_delay_deg"])
    assert td_err < 1e-4 * abs(bias)


# Recordings with other devices and controllers. Durations are chosen so the sweep
# covers the resonance and its ring-down (a few Q/(pi f)) at modest step counts.
OTHER = {
    "1kHz-Q300-no-delay": (
        DriveMode(1000.0, 300.0, 0.0, 1e10),
        SweepConfig(Chirp(990.0, 1010.0, 4.0), adc_bits=20),
    ),
    "10kHz-Q2e4-phi0-40-lpf4x50-fs100k-18bit": (
        DriveMode(10000.3, 2e4, 15e-6, 3e10),
        SweepConfig(
            Chirp(9998.0, 10003.0, 8.0),
            sample_rate_hz=100_000.0,
            demod_phase_deg=40.0,
            lpf_order=4,
            lpf_cutoff_hz=50.0,
            decimation=100,
            adc_bits=18,
        ),
    ),
    "5kHz-Q3000-stepped": (
        DriveMode(5000.1, 3000.0, 8e-6, 5e10),
        SweepConfig(Stepped(4997.0, 5003.0, 0.5, 0.4), adc_bits=20),
    ),
    "30kHz-Q1e5-delay30us": (
        DriveMode(30000.0, 1e5, 30e-6, 1e11),
        SweepConfig(Chirp(29999.0, 30001.0, 6.0), adc_bits=20),
    ),
}


@pytest.mark.slow
@pytest.mark.parametrize("name", list(OTHER))
def test_other_recordings_accuracy(name):
    device, config = OTHER[name]
    rec = synthesize_sweep(device, config, 3.0, seed=11)
    result = fitting.fit_sweep(rec)
    assert_accurate(result, rec.truth)


@pytest.mark.slow
def test_transient_dominated_sweep():
    """1 kHz, Q = 1e5 (ring-down 32 s) crossed in 5 s: the steady-state start is useless.

    The envelope stage finds the resonance anyway; fs = 20 kHz keeps it at 2 M steps.
    """
    device = DriveMode(1000.02, 1e5, 5e-6, 1e8)
    config = SweepConfig(
        Chirp(999.9, 1000.1, 100.0),
        sample_rate_hz=20_000.0,
        lpf_cutoff_hz=2.0,
        decimation=20,
        adc_bits=20,
    )
    rec = synthesize_sweep(device, config, 3.0, seed=5)
    assert_accurate(fitting.fit_sweep(rec), rec.truth)


# --- coverage: are the reported standard deviations honest? -----------------------

N_SEEDS = 24
COVERAGE_NAMES = ("f_hz", "Q", "loop_delay_s", "gain", "phase_delay_deg")


COVERAGE_CONFIG = SweepConfig(Chirp(3434.88, 3438.88, 5.0), adc_bits=20)


@pytest.fixture(scope="module")
def coverage_models():
    """The simulator and one compiled fitter for a 5 s chirp of the paper's resonator."""
    model = SweepModel(COVERAGE_CONFIG)
    return model, TimeDomainFitter(COVERAGE_CONFIG, model)


@pytest.fixture(scope="module")
def coverage_fitter(coverage_models):
    return coverage_models[1]


@pytest.fixture(scope="module")
def coverage_runs(coverage_models):
    """24 noisy recordings (1 M steps each) fitted with one compiled solve."""
    model, fitter = coverage_models
    device = DriveMode.paper()
    runs = []
    for seed in range(N_SEEDS):
        rec = synthesize_sweep(device, COVERAGE_CONFIG, 3.0, seed=1000 + seed, model=model)
        runs.append((rec, fitting.fit_sweep(rec, fitter=fitter)))
    return fitter, runs


@pytest.mark.slow
def test_coverage_of_reported_std(coverage_runs):
    """Errors over 24 seeds are N(0, std²): within-2σ fraction ~95 %, mean z² ~ 1.

    Bounds: for an honest std, the number within 2σ is Binomial(24, 0.954): P(< 20) =
    1.6 %. The mean of 24 z² is χ²₂₄/24: its 0.1 % and 99.9 % quantiles are 0.43 and
    2.13. A std too small by 2× would give mean z² ≈ 4 and ~16/24 within 2σ.
    """
    _, runs = coverage_runs
    z = np.array(
        [[(r.value(n) - rec.truth[n]) / r.std(n) for n in COVERAGE_NAMES] for rec, r in runs]
    )
    within = np.sum(np.abs(z) <= 2.0, axis=0)
    mean_z2 = np.mean(z**2, axis=0)
    for i, n in enumerate(COVERAGE_NAMES):
        assert within[i] >= 20, (n, within[i], z[:, i])
        assert 0.43 <= mean_z2[i] <= 2.13, (n, mean_z2[i])


@pytest.mark.slow
def test_independent_row_std_is_several_times_too_small(coverage_runs):
    """What the whitening buys: the naive covariance, rows treated as independent.

    Same Jacobian, un-whitened (`RowNoiseWhitener.color` of its columns), with the raw
    residual RMS as the row noise: its std on f and phi_e is several times smaller
    than the honest one, and its z-scores over the seeds are far too wide.
    """
    fitter, runs = coverage_runs
    W = fitter.whitener
    z_naive = []
    ratio = []
    for rec, r in runs[:8]:
        problem = fitter.problem(recording_rows(rec), r.device, rec.freq_hz)
        out = jax.device_get(solve_time_domain(problem, 64))
        J = np.asarray(out.jacobian).reshape(-1, 2, 4)
        J_raw = W.color(J).reshape(-1, 4)
        sigma_row = np.sqrt(np.mean(r.residual_rows**2))
        cov_naive = sigma_row**2 * np.linalg.inv(J_raw.T @ J_raw)
        std_f_naive = np.sqrt(cov_naive[0, 0])
        ratio.append(std_f_naive / r.std("f_hz"))
        z_naive.append((r.value("f_hz") - rec.truth["f_hz"]) / std_f_naive)
    assert np.median(ratio) < 0.5
    assert np.mean(np.square(z_naive)) > 4.0


# --- the machinery --------------------------------------------------------------


@pytest.fixture(scope="module")
def small():
    """A 1 s chirp of a Q = 400 resonator (ring-down 37 ms): 200 k steps."""
    config = SweepConfig(Chirp(3420.0, 3455.0, 1.0), adc_bits=20)
    device = DriveMode(3437.0, 400.0, 3e-6, 1e10)
    model = SweepModel(config)
    rec = synthesize_sweep(device, config, 3.0, seed=3, model=model)
    return config, device, model, rec


@eqx.filter_jit
def _jacobian(problem, y):
    return jax.jacfwd(lambda z: (problem.residual(z),) * 2, has_aux=True)(y)


def test_jacobian_matches_finite_differences(small):
    config, device, model, rec = small
    fitter = TimeDomainFitter(config, model)
    problem = fitter.problem(recording_rows(rec), device, rec.freq_hz)
    jac, _ = _jacobian(problem, jnp.zeros(4))
    jac = np.asarray(jac)
    residual = eqx.filter_jit(lambda p, y: p.residual(y))
    # Central differences at 1 solver unit (30 nominal std). Round-off: ~1e-4 σ per row,
    # |ε| ≈ 1e-4·sqrt(4000) over the rows, /2h → 3e-3 against a column norm of ~30:
    # 1e-4 relative. Truncation: O((h/L)²) with L the bandwidth-scale of the model's
    # curvature, ~1e-8. A wrong derivative (a missing factor, a sign) is O(1).
    h = 1.0
    for i in range(4):
        e = jnp.zeros(4).at[i].set(h)
        fd = (np.asarray(residual(problem, e)) - np.asarray(residual(problem, -e))) / (2 * h)
        err = np.linalg.norm(fd - jac[:, i]) / np.linalg.norm(jac[:, i])
        assert err < 1e-3, (i, err)


@pytest.mark.slow
def test_returned_point_is_converged(small):
    """Re-evaluated at the returned parameters, the Gauss-Newton step left is tiny."""
    config, device, model, rec = small
    fitter = TimeDomainFitter(config, model)
    result = fitting.fit_sweep(rec, fitter=fitter)
    problem = fitter.problem(recording_rows(rec), result.device, rec.freq_hz)
    jac, r = _jacobian(problem, jnp.zeros(4))
    jac, r = np.asarray(jac), np.asarray(r)
    step = np.linalg.lstsq(jac, -r, rcond=None)[0]
    sigma = np.sqrt(np.mean(r**2))
    assert np.linalg.norm(jac @ step) / sigma < 0.02


@pytest.mark.slow
def test_no_recompile_across_recordings(small):
    config, device, model, rec = small
    fitter = TimeDomainFitter(config, model)
    fitting.fit_sweep(rec, fitter=fitter)
    traces = []
    original = fitting.sweep.fit.TimeDomainProblem.residual_theta

    def counting(self, theta):
        traces.append(1)
        return original(self, theta)

    rec2 = synthesize_sweep(
        DriveMode(3436.0, 420.0, 1e-6, 1.1e10), config, 3.0, seed=4, model=model
    )
    try:
        fitting.sweep.fit.TimeDomainProblem.residual_theta = counting
        result = fitting.fit_sweep(rec2, fitter=fitter)
    finally:
        fitting.sweep.fit.TimeDomainProblem.residual_theta = original
    assert traces == []  # nothing was traced again: the compiled solve was reused
    assert_accurate(result, rec2.truth)


@pytest.mark.slow
def test_fit_many_matches_fit_sweep(small):
    config, _, model, _ = small
    fitter = TimeDomainFitter(config, model)
    devices = [DriveMode(3437.0 + 2 * i, 400.0 + 30 * i, 1e-6 * i, 1e10) for i in range(3)]
    recs = [
        synthesize_sweep(d, config, 3.0, seed=20 + i, model=model) for i, d in enumerate(devices)
    ]
    batch = fitting.fit_many(recs, fitter=fitter)
    for rec, b in zip(recs, batch, strict=True):
        single = fitting.fit_sweep(rec, fitter=fitter)
        assert_accurate(b, rec.truth)
        for n in ("f_hz", "Q", "phase_delay_deg"):
            assert abs(b.value(n) - single.value(n)) <= 1e-3 * single.std(n)
            assert b.std(n) == pytest.approx(single.std(n), rel=1e-3)


@pytest.mark.slow
def test_fit_many_rejects_mixed_configurations(small):
    config, device, model, rec = small
    other = synthesize_sweep(device, SweepConfig(Chirp(3420.0, 3455.0, 1.2)), 3.0, seed=1)
    with pytest.raises(ValueError, match="configuration"):
        fitting.fit_many([rec, other])


@pytest.mark.slow
def test_dc_offsets(small):
    config, device, model, rec = small
    rec.d_i = rec.d_i + 25.0
    rec.d_q = rec.d_q - 40.0
    result = fitting.fit_sweep(rec, fit_offsets=True, fitter=TimeDomainFitter(config, model))
    truth = dict(rec.truth, offset_i=25.0, offset_q=-40.0)
    assert_accurate(result, truth)
    for n in ("offset_i", "offset_q"):
        assert abs(result.value(n) - truth[n]) <= MAX_Z * result.std(n)


@pytest.mark.slow
def test_steady_state_response_matches_exact_chain():
    """At the end of each long dwell the exact chain has settled: the Lorentzian formula
    (signs, ZOH half-sample, demodulation phase) must match it there.

    Q = 400 rings down in 37 ms; after a 0.6 s dwell the transient is e^-16 of the
    step. What is left is the counter-rotating term and the 2f ripple through the LPF,
    ~1e-4 of |D| for a 2nd-order 20 Hz LPF.
    """
    device = DriveMode(3437.0, 400.0, 4e-6, 1e10)
    config = SweepConfig(Stepped(3430.0, 3444.0, 2.0, 0.6), demod_phase_deg=25.0)
    d_i, d_q = jax.jit(SweepModel(config).__call__)(device)
    dwell_rows = int(round(0.6 * 1000))
    last = np.arange(1, config.stimulus.n_levels + 1) * dwell_rows - 1
    exact = np.stack([np.asarray(d_i)[last], np.asarray(d_q)[last]], axis=-1)
    freq = config.freq_hz[last]
    model = np.asarray(steady_state_response(jnp.asarray(freq), device, config))
    err = np.max(np.abs(model - exact)) / np.max(np.abs(exact))
    assert err < 3e-4


@pytest.mark.slow
def test_envelope_model_tracks_exact_chain(small):
    """The coarse stage's model is within ~1e-3 of the exact chain (it drops O(1/Q))."""
    config, device, model, rec = small
    env = fitting.EnvelopeModel(config)
    basis = env.basis(float(device.f_hz), float(device.Q))
    d_i, d_q = jax.jit(model.__call__)(device)
    exact = np.asarray(d_i) + 1j * np.asarray(d_q)
    c = np.vdot(basis, exact) / np.vdot(basis, basis)
    assert np.linalg.norm(exact - c * basis) / np.linalg.norm(exact) < 5e-3
    # and the complex factor is gain * exp(-j omega0 (tau + Ts/2)).
    ts = config.sample_period_s
    expect = float(device.gain) * np.exp(
        -1j * 2 * np.pi * float(device.f_hz) * (float(device.loop_delay_s) + 0.5 * ts)
    )
    assert abs(c / expect - 1.0) < 5e-3


def test_parameter_space_round_trip():
    """theta <-> physical through the one parameter space: inverse transforms, units."""
    space = fitting.ParameterSpace.resonator(offsets=True)
    ref = fitting.ParameterReference.of(DriveMode(3437.0, 7900.0, 0.0, 1.1e10))
    device = DriveMode(3437.1, 8000.0, 2e-6, 1e10)
    theta = space.from_device(device, ref, [1.5, -2.0])
    assert space.coordinates == ("df_hz", "log_q", "tau_us", "log_gain", "offset_i", "offset_q")
    assert float(theta[space.index("loop_delay_s")]) == pytest.approx(2.0, rel=1e-12)  # µs
    assert float(theta[space.index("Q")]) == pytest.approx(np.log(8000.0 / 7900.0), rel=1e-12)
    back, offsets = space.to_device(theta, ref)
    for name in ("f_hz", "Q", "loop_delay_s", "gain"):
        assert float(getattr(back, name)) == pytest.approx(float(getattr(device, name)), rel=1e-14)
    np.testing.assert_array_equal(np.asarray(offsets), [1.5, -2.0])
    assert space.reported_names[4] == "phase_delay_deg" and space.has_offsets
    assert space.quantity("phase_delay_deg").unit == "deg"
    plain = fitting.ParameterSpace.resonator()
    assert not plain.has_offsets and len(plain) == 4
    np.testing.assert_array_equal(np.asarray(plain.to_device(theta[:4], ref)[1]), [0.0, 0.0])
    assert plain.with_noise().coordinates[-1] == "log_sigma"


def test_phase_delay_std_propagation(bundled_fit):
    """std of phi_e = -360 f (tau + Ts/2) from the joint covariance of f and tau."""
    r = bundled_fit
    i_f, i_t = r.index("f_hz"), r.index("loop_delay_s")
    ts = 1.0 / 200_000.0
    g = np.zeros(len(r.names))
    g[i_f] = -360.0 * (r.value("loop_delay_s") + 0.5 * ts)
    g[i_t] = -360.0 * r.value("f_hz")
    assert r.std("phase_delay_deg") == pytest.approx(float(np.sqrt(g @ r.covariance @ g)), rel=1e-9)


def test_result_json(bundled_fit):
    out = bundled_fit.to_json()
    assert out["format"] == "gyrojax-fit/1"
    assert set(out["parameters"]) == {"f_hz", "Q", "loop_delay_s", "gain", "phase_delay_deg"}
    for p in out["parameters"].values():
        assert set(p) == {"value", "std"} and p["std"] > 0
    assert out["converged"] is True and out["model"] == "time-domain"
    assert out["iterations"] >= 1 and out["residual_rms"] > 0
    assert out["input"].endswith("chirp_20s.csv")


# --- failures are loud ------------------------------------------------------------

PAPER = DriveMode.paper()


@pytest.mark.slow
@pytest.mark.parametrize(
    "stimulus, error",
    [
        (Chirp(3440.0, 3444.0, 2.0), fitting.ResonanceNotInSweep),  # resonance below
        (Chirp(3435.0, 3439.0, 0.5), fitting.ResonanceNotInSweep),  # peak at the end
        (Chirp(3434.88, 3437.25, 11.85), fitting.RecordingTooShort),  # no ring-down
    ],
    ids=["below", "peak-at-end", "no-ring-down"],
)
def test_recordings_without_a_resolved_resonance_are_refused(stimulus, error):
    rec = synthesize_sweep(PAPER, SweepConfig(stimulus, adc_bits=20), 3.0, seed=3)
    with pytest.raises(error):
        fitting.fit_sweep(rec)


@pytest.mark.slow
def test_weak_signal_does_not_identify_q(coverage_fitter):
    """Peak |D| ~ 0.2 LSB against 0.03 LSB row noise: Q's relative std is ~5 %."""
    device = DriveMode(PAPER.f_hz, PAPER.Q, PAPER.loop_delay_s, 3e4)
    rec = synthesize_sweep(device, COVERAGE_CONFIG, 3.0, 3)
    with pytest.raises(fitting.NotIdentified, match="does not identify Q") as e:
        fitting.fit_sweep(rec, fitter=coverage_fitter)
    # The failure says which parameter and why, as fields, not only in words.
    assert e.value.parameters == ("Q",) and e.value.reason == "std"
    assert e.value.relative_std > fitting.sweep.fit.MAX_RELATIVE_STD_Q


@pytest.mark.slow
def test_fit_that_does_not_converge_is_refused(small):
    """No signal at all (gain 0): the solver chases noise and runs out of steps.

    On the 1 s chirp of `small` (its compiled fit; 200 k steps, a fifth of the coverage
    chirp's, for each of the 64 steps the solver takes before it gives up)."""
    config, _, model, _ = small
    device = DriveMode(PAPER.f_hz, PAPER.Q, PAPER.loop_delay_s, 0.0)
    rec = synthesize_sweep(device, config, 3.0, 3, model=model)
    with pytest.raises(fitting.FitNotConverged, match="did not converge in 64 steps"):
        fitting.fit_sweep(rec, fitter=TimeDomainFitter(config, model))
