"""The row-noise whitener: an exact Kalman whitening of LPF'd, decimated ADC noise.

Oracles: the dense row covariance written out from the block filter (Cholesky
whitening, Gaussian log-density from scipy), the exact covariance with the mixers'
$\\sin^2\\theta_k$ weights (for the white-mixing approximation), and noise-only
recordings through the real chain (whitened innovations must be white with the
injected variance, quantisation's 1/12 LSB² included).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
import scipy.signal
import scipy.stats

from fitting.whitening import RowNoiseWhitener, row_noise_covariance
from gyrojax.params import DriveMode
from gyrojax.stimulus import Chirp
from gyrojax.sweep import SweepConfig, SweepModel, adc_noise, paper_chirp_config


@pytest.fixture(scope="module")
def short_config():
    # 0.2 s at 1 kHz rows: 200 rows, enough for the dense oracle on the first 60.
    return paper_chirp_config(0.2)


def test_whiten_matches_dense_cholesky(short_config, rng):
    n = 60
    cov = row_noise_covariance(short_config, n)
    chol = np.linalg.cholesky(cov)
    W = RowNoiseWhitener.from_config(short_config)
    r = rng.normal(size=(short_config.n_rows, 3))
    w = np.asarray(W.whiten(jnp.asarray(r)))[:n]
    expect = scipy.linalg.solve_triangular(chol, r[:n], lower=True)
    # Both are the unique lower-triangular whitening; cond(cov) ~ 1e6 bounds the
    # disagreement of two float64 factorisations at ~1e-10 of the result.
    assert np.max(np.abs(w - expect)) <= 1e-9 * np.max(np.abs(expect))


def test_log_likelihood_matches_scipy(short_config, rng):
    n = short_config.n_rows
    cov = row_noise_covariance(short_config, n)
    W = RowNoiseWhitener.from_config(short_config)
    sigma = 2.5
    r = rng.normal(size=(n, 2)) * 0.01
    ll = float(W.log_likelihood(jnp.asarray(r), sigma))
    dist = scipy.stats.multivariate_normal(mean=np.zeros(n), cov=sigma**2 * cov)
    expect = float(dist.logpdf(r[:, 0]) + dist.logpdf(r[:, 1]))
    assert ll == pytest.approx(expect, rel=1e-9, abs=1e-6)


def test_color_inverts_whiten(short_config, rng):
    W = RowNoiseWhitener.from_config(short_config)
    r = rng.normal(size=(short_config.n_rows, 2))
    back = W.color(np.asarray(W.whiten(jnp.asarray(r))))
    assert np.max(np.abs(back - r)) <= 1e-10 * np.max(np.abs(r))


@pytest.mark.slow
def test_white_mixing_approximation_is_accurate():
    """Exact row covariance (mixer weights sin²θ_k, cos²θ_k, sinθ cosθ) vs the model's.

    The whitener assumes each mixer output is white with variance σ²/2 and I, Q
    uncorrelated. The exact covariance of rows m, n is
    σ² Σ_k h_m(k) h_n(k) sin²(θ_k + φ0) (I) and σ² Σ_k h_m h_n sinθ cosθ (I–Q), h_n the
    LPF's impulse response from sample k to row n. The difference is the 2f part of the
    weights summed against h_m h_n, which is cut off at each row's last sample: like a
    first-order edge, it leaves a fraction ~ f_c/(2f) of the main term (2.9e-3 here;
    measured 1.7e-3). Its effect on σ̂² and on the parameter covariance is of that order.
    """
    cfg = SweepConfig(Chirp(3430.0, 3440.0, 0.05), lpf_cutoff_hz=20.0, decimation=200)
    fs = cfg.sample_rate_hz
    n_rows = cfg.n_rows  # 50 rows, 10 000 samples
    n_samp = n_rows * cfg.decimation
    sos = cfg.lowpass.sos()
    # Impulse responses of every row to every sample: filter the identity (columns = k).
    rows = cfg.row_steps
    H = scipy.signal.sosfilt(sos, np.eye(n_samp), axis=0)[rows]  # (rows, samples)
    theta = 2 * np.pi * cfg.stimulus.phase_cycles(np.arange(n_samp), fs)
    exact_ii = (H * np.sin(theta) ** 2) @ H.T
    exact_qq = (H * np.cos(theta) ** 2) @ H.T
    exact_iq = (H * (np.sin(theta) * np.cos(theta))) @ H.T
    model = row_noise_covariance(cfg, n_rows)
    scale = np.max(np.abs(model))
    bound = cfg.lpf_cutoff_hz / (2.0 * cfg.stimulus.start_hz)
    for exact in (exact_ii, exact_qq):
        assert np.max(np.abs(exact - model)) <= bound * scale
    assert np.max(np.abs(exact_iq)) <= bound * scale


@pytest.fixture(scope="module")
def noise_only():
    """Noise-only recordings through the real chain (gain 0): 6 s, 6000 rows a channel."""
    cfg = SweepConfig(Chirp(3430.0, 3440.0, 6.0), adc_bits=20)
    model = SweepModel(cfg)
    silent = DriveMode(3435.0, 8000.0, 2e-6, 0.0)
    measure = jax.jit(lambda m, n: m.measure(silent, n))
    W = RowNoiseWhitener.from_config(cfg)
    return cfg, model, measure, W


@pytest.mark.slow
@pytest.mark.parametrize("quantised", [False, True], ids=["gaussian", "quantised"])
def test_whitened_noise_is_white_with_injected_variance(noise_only, quantised):
    cfg, model, measure, W = noise_only
    sigma = 1.0
    if not quantised:
        cfg_q = SweepConfig(cfg.stimulus, adc_bits=None)
        model = SweepModel(cfg_q)
        silent = DriveMode(3435.0, 8000.0, 2e-6, 0.0)
        measure = jax.jit(lambda m, n: m.measure(silent, n))
    ws, raws = [], []
    for seed in range(3):
        noise = adc_noise(jax.random.PRNGKey(100 + seed), cfg, sigma)
        d_i, d_q = measure(model, noise)
        raws.append(jnp.stack([d_i, d_q], axis=-1))
        ws.append(np.asarray(W.whiten(raws[-1])))
    w = np.concatenate([x.T for x in ws], axis=0)  # (6 series, rows)
    n = w.size
    # Rounding to integer LSB adds uniform noise of variance 1/12 (Sheppard; exact to
    # ~1e-4 for sigma = 1 LSB).
    expect_var = sigma**2 + (1.0 / 12.0 if quantised else 0.0)
    var = float(np.mean(w**2))
    # Sampling std of a variance estimate from n Gaussian draws: sqrt(2/n) relative.
    assert abs(var / expect_var - 1.0) <= 4.0 * np.sqrt(2.0 / n)
    sig_hat = float(W.estimate_sigma(raws[0]))
    assert abs(sig_hat**2 / expect_var - 1.0) <= 4.0 * np.sqrt(2.0 / ws[0].size)
    # Autocorrelation at lags 1..10, pooled over the 6 series: sampling std 1/sqrt(n).
    # The LPF'd rows themselves have lag-1 correlation ~0.9; the whitened ones must not.
    for lag in range(1, 11):
        rho = np.sum(w[:, lag:] * w[:, :-lag]) / np.sum(w**2)
        assert abs(rho) <= 4.0 / np.sqrt(n), (lag, rho)
    # I and Q innovations are uncorrelated.
    rho_iq = np.sum(ws[0][:, 0] * ws[0][:, 1]) / np.sqrt(
        np.sum(ws[0][:, 0] ** 2) * np.sum(ws[0][:, 1] ** 2)
    )
    assert abs(rho_iq) <= 4.0 / np.sqrt(ws[0].shape[0])


def test_raw_rows_are_strongly_correlated(noise_only):
    """The reason for whitening: independent-row statistics are badly wrong on D_I/D_Q."""
    cfg, model, measure, W = noise_only
    noise = adc_noise(jax.random.PRNGKey(7), cfg, 3.0)
    d_i, _ = measure(model, noise)
    d = np.asarray(d_i)
    rho1 = np.sum(d[1:] * d[:-1]) / np.sum(d**2)
    assert rho1 > 0.8
