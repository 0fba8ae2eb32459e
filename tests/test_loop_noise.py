"""The paper-calibrated instrument with noise: Fig. 13, the ZRO, the ARW.

These runs are long (tens of simulated seconds at 200 kHz) and statistical, so they
are marked slow; each states the spread it allows and why.
"""

import jax
import numpy as np
import pytest
import scipy.signal

from gyrojax import analytic
from gyrojax.calibration import (
    PAPER_ARW_DPH_RTHZ,
    PAPER_ZRO_COMPENSATED_DPS,
    PAPER_ZRO_RAW_DPS,
    PAPER_ZRO_TEMPCO_RAW_DPS_PER_C,
    paper_params,
    predicted_arw_dph_rthz,
)
from gyrojax.loop import LoopConfig, run_closed_loop

FX, QX = 3436.88, 8129.82
T_ON = 4.0  # compensator switch-on: drive and FTR settled (slowest pole 2.3 rad/s)


@pytest.fixture(scope="module")
def five_seeds():
    """The paper's default instrument, noise on (no delay drift: `DELAY_DRIFT_S` = 0),
    compensator on at 4 s with the default T_c = 2.5 s, five seeds (vmap over keys), 18 s."""
    cfg = LoopConfig(duration_s=18.0, noise=True, compensation=True, time_varying_plant=True)
    params = paper_params(cfg, design={"compensation_on_s": T_ON})
    keys = jax.random.split(jax.random.PRNGKey(2026), 5)
    tel = jax.jit(jax.vmap(lambda k: run_closed_loop(params, cfg, k)))(keys)
    return cfg, params, jax.tree.map(np.asarray, tel)


@pytest.mark.slow
def test_five_runs_settle_together(five_seeds):
    """Fig. 13: five runs settle within 0.1° of each other, in ≈10 s.

    The runs differ through their noise (1e-4° rms of φ0 after the 7 Hz LPF and the
    integrator; the 58 ns delay drift this test once allowed for, ≈0.025° after 18 s, is
    no longer in the instrument). Settling: the last exit from a ±2 % band around the final value
    (the mean of the last 2 s), 9 s for a first-order loop of T_c = 2.5 s with the LPF;
    7-12 s accepted as "≈10 s". Each run sits within 0.06° of its own fixed point
    (`analytic.compensator_fixed_point_deg` at its true delay): the loop's residual
    transient after 14 s (5.5° e^{-14/2.5} = 0.02°) and the LPF leakage bias (+0.005°).
    """
    cfg, params, tel = five_seeds
    final = tel.comp_phase_deg[:, -2000:].mean(axis=1)
    assert np.ptp(final) < 0.1
    for i in range(5):
        tau = tel.true_loop_delay_s[i, -2000:].mean()
        fd = tel.drive_freq_hz[i, -2000:].mean()
        fp = float(analytic.compensator_fixed_point_deg(fd, 80.0, FX, QX, tau, cfg.sample_rate_hz))
        assert final[i] == pytest.approx(fp, abs=0.06)
        outside = np.abs(tel.comp_phase_deg[i] - final[i]) > 0.02 * abs(final[i])
        settle = tel.time_s[i, np.nonzero(outside)[0][-1] + 1] - T_ON
        assert 7.0 < settle < 12.0


@pytest.mark.slow
def test_zero_rate_output_before_and_after(five_seeds):
    """ZRO -0.71 → -0.21 °/s (Fig. 16), the calibration of `gyrojax.scenario`.

    Before: the mean over the second before switch-on; after: the last 2 s. Allowed
    0.01 °/s: the compensator's residual transient moves the ZRO by 0.09 °/s per degree
    of lock phase (0.002 °/s for 0.02°), and the white noise averages to 2e-4 °/s in 1 s.
    """
    cfg, params, tel = five_seeds
    before = tel.rate_dps[:, int(T_ON * 1000) - 1000 : int(T_ON * 1000)].mean(axis=1)
    after = tel.rate_dps[:, -2000:].mean(axis=1)
    np.testing.assert_allclose(before, PAPER_ZRO_RAW_DPS, atol=0.01)
    np.testing.assert_allclose(after, PAPER_ZRO_COMPENSATED_DPS, atol=0.01)


@pytest.mark.slow
def test_angle_random_walk_matches_noise_budget():
    """The rate noise's low-frequency level is the paper's 0.77 °/h/√Hz, the sum of the
    thermomechanical (0.62), pick-off (0.43) and ADC-rounding (0.15) terms of
    `predicted_arw_dph_rthz`.

    Estimate: Welch PSD of 4 seeds × 20 s in the 0.1-0.3 Hz band, N = √(S₁/2). About 55
    independent periodogram values give 7 % rms on N; the FTR's closed-loop response
    (crossover 0.8 Hz) lifts the band by up to 10 %. 20 % allowed.
    """
    cfg = LoopConfig(duration_s=22.0, noise=True, compensation=False)
    params = paper_params(cfg)
    budget = predicted_arw_dph_rthz(params, cfg)
    assert budget["total"] == pytest.approx(PAPER_ARW_DPH_RTHZ, rel=1e-9)
    keys = jax.random.split(jax.random.PRNGKey(77), 4)
    tel = jax.jit(jax.vmap(lambda k: run_closed_loop(params, cfg, k)))(keys)
    rate = np.asarray(tel.rate_dps)[:, 2000:] * 3600.0  # °/h, after 2 s of settling
    f, psd = scipy.signal.welch(rate, fs=cfg.output_rate_hz, nperseg=2**13, axis=-1)
    band = (f >= 0.1) & (f < 0.3)
    arw = np.sqrt(psd[:, band].mean() / 2.0)
    assert arw == pytest.approx(budget["total"], rel=0.2)


@pytest.mark.slow
def test_zro_record_reads_the_budget_arw_and_the_warmup_trend():
    """Fig. 17's −½ region in the `zro` scenario (FTR crossover 2 Hz, warm-up on, raw):
    two seeds × 100 s after 20 s of settling, 0.1 s means.

    ARW: the −½ line fitted over τ = 0.5-5 s (`allan.angle_random_walk`) against the
    budget 0.77 °/h/√Hz. Allowed: 3× the estimate's bound `ln_sd` (correlated points,
    Minkowski) over √2 for the two seeds, plus 8 % for the loop: the FTR's integral loop
    passes the white force as $1/(1 + jf/f_c)$, which at f ≈ 1/(2τ) = 1 Hz and f_c = 2 Hz
    lowers σ by up to 1 − 1/√1.25 = 11 % at τ = 0.5 s and 1 % at 5 s; the fit weights
    the longer τ, 8 % covers it. Trend: the 1 s means' least-squares slope is the warm-up's
    closed-form slope $a e^{-t/\\tau_w}/\\tau_w$ at the record's middle (the curvature over
    100 s changes it by < 0.2 %) within 4σ of the white noise's slope estimate
    (σ = N√(12/T³) for 1 s means of white density N).
    """
    from gyrojax import allan
    from gyrojax.calibration import WARMUP_TIME_S, paper_warmup_c
    from gyrojax.scenario import build_scenario

    settle, record = 20.0, 100.0
    sc = build_scenario("zro", duration_s=settle + record, compensation=False)
    keys = jax.random.split(jax.random.PRNGKey(17), 2)
    tel = jax.jit(jax.vmap(lambda k: run_closed_loop(sc.params, sc.config, k)))(keys)
    rate = np.asarray(tel.rate_dps)[:, int(settle * 1000) :] * 3600.0  # °/h, 1 kHz rows
    tenth = rate.reshape(2, -1, 100).mean(axis=2)
    fits = [
        allan.angle_random_walk(
            allan.overlapping_adev(r, 10.0), rate_unit="deg/h", fit_range=(0.5, 5.0)
        )
        for r in tenth
    ]
    arw = np.exp(np.mean([np.log(f.density) for f in fits]))
    ln_sd = np.mean([f.ln_sd for f in fits]) / np.sqrt(2.0)
    n = PAPER_ARW_DPH_RTHZ
    assert abs(np.log(arw / n)) < 3.0 * ln_sd + 0.08, (arw, ln_sd)
    one_s = rate.reshape(2, -1, 1000).mean(axis=2)
    t = settle + 0.5 + np.arange(one_s.shape[1])
    slopes = np.polyfit(t, one_s.T, 1)[0]
    a = paper_warmup_c() * PAPER_ZRO_TEMPCO_RAW_DPS_PER_C * 3600.0
    expect = a * np.exp(-(settle + record / 2) / WARMUP_TIME_S) / WARMUP_TIME_S
    sd = n * np.sqrt(12.0 / record**3)
    np.testing.assert_allclose(slopes, expect, atol=4.0 * sd)
