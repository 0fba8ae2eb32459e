"""Posterior of a sweep: against the Laplace approximation, the exact chain and the truth.

Recordings here are a 1 kHz resonator (Q 2000, ring-down 0.64 s) swept ±2 Hz in 3 s at
50 kHz: 150 k controller steps, so that 20 seeded recordings fit and sample in about a
minute, and noisy enough (2 LSB per sample, 16-bit ADC, peak |D| ≈ 38 LSB) that the
posterior is wide (σ(φe) ≈ 0.015°).
"""

import json

import emcee
import numpy as np
import pytest
import scipy.stats

import gyrojax as gj
from fitting.compare.online import posterior_draws
from fitting.posterior.sweep import sweep_posterior
from fitting.sweep.fit import TimeDomainFitter, fit_sweep
from gyrojax.cli import main
from gyrojax.errors import ChainNotConverged
from gyrojax.io import read_sweep, write_sweep
from gyrojax.synthetic import synthesize_sweep

CONFIG = gj.SweepConfig(
    gj.Chirp(998.0, 1002.0, 3.0, 1.0),
    sample_rate_hz=50_000.0,
    decimation=50,
    lpf_order=2,
    lpf_cutoff_hz=20.0,
    adc_bits=16,
)
DEVICE = gj.DriveMode(1000.0, 2000.0, 4.0e-6, 2e6)
NOISE_LSB = 2.0


@pytest.fixture(scope="module")
def tools():
    model = gj.SweepModel(CONFIG)
    return model, TimeDomainFitter(CONFIG, model)


def _recording(seed, tools):
    return synthesize_sweep(DEVICE, CONFIG, NOISE_LSB, seed, model=tools[0])


@pytest.mark.slow
def test_posterior_agrees_with_laplace_and_exact_chain(tools):
    rec = _recording(100, tools)
    fit = fit_sweep(rec, fitter=tools[1])
    post = sweep_posterior(rec, n_walkers=16, seed=1, fit=fit, fitter=tools[1], progress=False)
    assert post.converged
    d = post.diagnostics
    assert d.n_steps >= 50 * np.max(d.autocorr_time)
    assert 0.2 < d.acceptance < 0.8
    # The fast likelihood against the carrier-rate chain at the draws that reach farthest:
    # far below one nat (the acceptance threshold is 0.1) and far below the noise.
    assert post.surrogate_check.max_loglik_error_nats < 1e-3
    assert post.surrogate_check.max_residual_error_sigma < 1e-4
    for name in ("f_hz", "Q", "loop_delay_s", "phase_delay_deg"):
        s = post.summary[name]
        # At this SNR the posterior is Gaussian to a few per cent, so its std must match the
        # least-squares (Laplace) std. Sampling error of a std with ESS draws: 1/sqrt(2 ESS);
        # allow 4 of those plus 5 % for the priors' and sigma's marginalisation.
        ess = float(np.min(d.ess))
        assert s["std"] == pytest.approx(fit.std(name), rel=4 / np.sqrt(2 * ess) + 0.05)
        assert abs(s["mean"] - fit.value(name)) < 0.2 * fit.std(name)
        assert abs(s["mean"] - rec.truth[name]) < 4 * s["std"]
    # The noise level is sampled: truth plus the 1/12 LSB² of rounding to LSB.
    sigma = post.summary["noise_lsb"]
    assert abs(sigma["mean"] - np.sqrt(NOISE_LSB**2 + 1 / 12)) < 4 * sigma["std"]


@pytest.mark.slow
def test_credible_intervals_are_calibrated(tools):
    """90 % intervals of φe, f and Q cover the truth in a fraction consistent with 90 %."""
    n = 20
    inside = {k: 0 for k in ("phase_delay_deg", "f_hz", "Q")}
    z2 = {k: [] for k in inside}
    for seed in range(n):
        rec = _recording(seed, tools)
        post = sweep_posterior(rec, n_walkers=16, seed=seed, fitter=tools[1], progress=False)
        assert post.converged
        for k in inside:
            s = post.summary[k]
            inside[k] += s["q05"] <= rec.truth[k] <= s["q95"]
            z2[k].append(((s["mean"] - rec.truth[k]) / s["std"]) ** 2)
    # Binomial(20, 0.9): a count outside its central 99 % range rejects calibration.
    lo, hi = scipy.stats.binom.ppf([0.005, 0.995], n, 0.9)
    # Mean squared z-score of a calibrated posterior ~ chi2(n)/n; central 99 % range.
    zlo, zhi = scipy.stats.chi2.ppf([0.005, 0.995], n) / n
    for k in inside:
        assert lo <= inside[k] <= hi, (k, inside[k])
        assert zlo <= np.mean(z2[k]) <= zhi, (k, np.mean(z2[k]))


@pytest.mark.slow
def test_short_chain_is_a_typed_failure(tools):
    """A fixed chain too short for 50 autocorrelation times is returned, marked as not
    converged; asking for its draws (or a converged result) raises `ChainNotConverged`."""
    rec = _recording(7, tools)
    post = sweep_posterior(rec, n_walkers=16, n_steps=100, fitter=tools[1], progress=False)
    assert not post.converged
    assert post.names == post.space.reported_names and post.column("Q").shape[0] > 0
    with pytest.raises(ChainNotConverged, match="autocorrelation times"):
        post.check_converged()
    with pytest.raises(ChainNotConverged):
        posterior_draws(post)


@pytest.mark.slow
def test_cli_reports_short_chain_and_resumes(tools, tmp_path, capsys):
    rec = _recording(7, tools)
    stem = tmp_path / "rec"
    write_sweep(stem, rec)
    out = tmp_path / "post.json"
    chain = tmp_path / "chain.h5"
    args = [str(stem) + ".csv", "--walkers", "16", "--json", str(out), "--chain", str(chain)]
    # 100 steps is ~2 autocorrelation times: reported, written, but exit code 7.
    code = main(["posterior", *args, "--steps", "100", "--no-progress"])
    assert code == 7
    assert "autocorrelation times" in capsys.readouterr().err
    first = json.loads(out.read_text())
    assert first["format"] == "gyrojax-posterior/1" and first["converged"] is False
    stored = emcee.backends.HDFBackend(str(chain), name="gyrojax", read_only=True)
    first_steps = stored.get_chain()
    assert first_steps.shape == (100, 16, 5)
    # Without --steps the chain is extended until it spans 50 autocorrelation times,
    # continuing the 100 steps in the file instead of starting over.
    plot = tmp_path / "corner.png"
    code = main(["posterior", *args, "--plot", str(plot), "--no-progress"])
    assert code == 0
    res = json.loads(out.read_text())
    diag = res["diagnostics"]
    assert res["converged"] is True
    assert diag["n_steps"] >= 50 * max(diag["autocorr_time"].values())
    resumed = emcee.backends.HDFBackend(str(chain), name="gyrojax", read_only=True)
    np.testing.assert_array_equal(resumed.get_chain()[:100], first_steps)
    for k in ("mean", "std", "q05", "q50", "q95"):
        assert k in res["parameters"]["phase_delay_deg"]
    assert plot.stat().st_size > 10_000
    assert read_sweep(stem.with_suffix(".csv")).truth == rec.truth
