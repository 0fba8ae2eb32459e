"""Online compensator vs posterior: settling detection and the P-F method's predicted bias."""

import numpy as np
import pytest

from fitting.compare.online import compare_online, online_reading, predicted_bias
from gyrojax.analytic import compensator_fixed_point_deg, compensator_residual_phase_deg
from gyrojax.errors import CompensatorNotSettled
from gyrojax.params import phase_delay_deg

FS = 200_000.0


def test_settling_of_a_first_order_approach():
    # phi0(t) = final + (start - final) exp(-(t - t_on)/T): it stays within tol of its final
    # value from t_on + T ln(|step|/tol); with 2 % of the step that is T ln 50.
    t = np.arange(0, 60.0, 1e-3)
    t_on, T, start, final = 20.0, 2.0, 0.0, -5.5
    phi = np.where(t < t_on, start, final + (start - final) * np.exp(-(t - t_on) / T))
    r = online_reading(t, phi, np.full_like(t, 3436.86), t_on)
    assert r.tolerance_deg == pytest.approx(0.02 * 5.5, rel=1e-3)
    # Row spacing 1 ms bounds the detection error.
    assert r.settling_time_s == pytest.approx(T * np.log(50.0), abs=2e-3)
    # The reading is the last quarter of the 40 s since switch-on, where exp(-30/2) ~ 3e-7.
    assert r.window_from_s == pytest.approx(50.0, abs=1e-3)
    assert r.mean_deg == pytest.approx(final, abs=5.5 * np.exp(-30.0 / T))
    assert r.drive_freq_hz == pytest.approx(3436.86)


def test_noisy_trace_mean_std_and_independent_samples(rng):
    # White noise on a settled value: mean within 4 std-of-mean, std recovered, and an
    # AR(1) trace with correlation time c has ~n/(2c) independent samples.
    t = np.arange(0, 40.0, 1e-3)
    a = np.exp(-1 / 50.0)  # 50-row correlation
    e = rng.normal(size=t.size) * 0.01
    x = np.empty_like(e)
    x[0] = e[0]
    for i in range(1, len(x)):
        x[i] = a * x[i - 1] + np.sqrt(1 - a * a) * e[i]
    phi = -5.5 + x
    r = online_reading(t, phi, np.full_like(t, 3436.9), 0.0)
    assert r.std_deg == pytest.approx(0.01, rel=0.1)
    n_ind = (r.std_deg / r.std_of_mean_deg) ** 2
    # integrated autocorrelation time of AR(1): (1 + a)/(1 - a) ~ 99 rows
    expected = r.n_rows / ((1 + a) / (1 - a))
    assert n_ind == pytest.approx(expected, rel=0.35)
    assert abs(r.mean_deg + 5.5) < 4 * r.std_of_mean_deg


def test_unsettled_log_is_an_error():
    t = np.arange(0, 10.0, 1e-3)
    phi = -t  # still ramping at the end
    with pytest.raises(CompensatorNotSettled, match="not settled"):
        online_reading(t, phi, np.full_like(t, 3436.9), 1.0)


def test_predicted_bias_is_the_compensator_fixed_point():
    # phi_e(f_d) + bias must be exactly the analytic fixed point phi_e(f_r) + epsilon.
    f, Q, tau, fd, dfr = 3436.88, 8129.82, 1.99374e-6, 3436.88, 80.0
    b = predicted_bias([f], [Q], [tau], fd, dfr, FS)
    fixed = compensator_fixed_point_deg(fd, dfr, f, Q, tau, FS)
    assert phase_delay_deg(fd, tau, FS) + b.total_deg[0] == pytest.approx(fixed, abs=1e-12)
    assert b.residual_phase_deg[0] == pytest.approx(
        compensator_residual_phase_deg(fd, dfr, f, Q), abs=1e-12
    )
    # Paper numbers (analytic.py): epsilon = +0.153 deg, dispersion -0.129 deg.
    assert b.residual_phase_deg[0] == pytest.approx(0.15317, abs=1e-4)
    assert b.dispersion_deg[0] == pytest.approx(-360 * 80 * (tau + 0.5 / FS), rel=1e-12)


def test_compare_report_z_scores(rng):
    n = 4000
    draws = {
        "f_hz": 3436.88 + rng.normal(size=n) * 1e-8,
        "Q": 8129.82 + rng.normal(size=n) * 5e-4,
        "loop_delay_s": 1.99374e-6 + rng.normal(size=n) * 2e-12,
    }
    t = np.arange(0, 40.0, 1e-3)
    fixed = compensator_fixed_point_deg(3436.88, 80.0, 3436.88, 8129.82, 1.99374e-6, FS)
    phi = fixed + rng.normal(size=t.size) * 0.01
    r = online_reading(t, phi, np.full_like(t, 3436.88), 0.0)
    rep = compare_online(draws, r, 80.0, FS, predictive_deg=fixed + rng.normal(size=16) * 1e-3)
    assert rep["format"] == "gyrojax-compare/1"
    # An unbiased compensator reading sits at the fixed point: raw difference = predicted
    # bias (+0.024 deg for Table 1), corrected difference ~ 0 within the reading's scatter.
    assert rep["difference_deg"] == pytest.approx(rep["predicted_bias_deg"]["mean"], abs=1e-3)
    assert abs(rep["corrected_z_score"]) < 0.5
    # Table 1: epsilon - 360 deg * 80 Hz * (tau + Ts/2) = 0.15313 - 0.12942 = +0.0237 deg
    expected = fixed - phase_delay_deg(3436.88, 1.99374e-6, FS)
    assert rep["predicted_bias_deg"]["mean"] == pytest.approx(expected, abs=1e-6)
    assert expected == pytest.approx(0.0237, abs=1e-4)
    assert abs(rep["posterior_predictive"]["z_score"]) < 4


def test_closed_loop_estimate_is_the_fits_phase_at_the_drive():
    """The third estimate: φe(f_d) of the closed-loop fit, its std 360° f_d σ_τ, the
    difference from the posterior (predicted 0) and the online φ0 predicted at φe(f_d)
    plus the P-F bias (`predicted_bias`, itself tested against Eq. 25-30 above)."""
    from types import SimpleNamespace

    from fitting.compare.online import OnlineReading, closed_loop_estimate

    fs, fd, df_r = 200_000.0, 3436.86, 80.0
    values = {"f_hz": 3436.88, "Q": 8129.82, "loop_delay_s": 1.99374e-6, "phase_delay_deg": -5.56}
    stds = {"f_hz": 1e-6, "Q": 0.01, "loop_delay_s": 2e-11, "phase_delay_deg": 2.5e-5}
    quality = SimpleNamespace(widened=False, std_inflation=1.0)
    result = SimpleNamespace(
        value=values.__getitem__, std=stds.__getitem__, quality=quality, to_json=dict
    )
    reading = OnlineReading(
        mean_deg=-5.53, std_deg=1e-3, std_of_mean_deg=1e-4, settled_from_s=25.0,
        settling_time_s=5.0, switch_on_s=20.0, drive_freq_hz=fd, window_from_s=30.0,
        tolerance_deg=0.01, n_rows=1000,
    )  # fmt: skip
    post = {"mean": -5.5601, "std": 3e-5}
    out = closed_loop_estimate(result, reading, post, df_r, fs)
    phi = float(phase_delay_deg(fd, values["loop_delay_s"], fs))
    s_phi = 360.0 * fd * stds["loop_delay_s"]
    bias = float(
        predicted_bias(
            [values["f_hz"]], [values["Q"]], [values["loop_delay_s"]], fd, df_r, fs
        ).total_deg[0]
    )
    assert out["phase_delay_at_drive_deg"]["value"] == pytest.approx(phi, abs=1e-12)
    assert out["phase_delay_at_drive_deg"]["std"] == pytest.approx(s_phi, rel=1e-12)
    assert out["minus_posterior_z"] == pytest.approx((phi + 5.5601) / np.hypot(s_phi, 3e-5))
    assert out["predicted_online_deg"] == pytest.approx(phi + bias, abs=1e-12)
    z = (-5.53 - phi - bias) / np.hypot(s_phi, 1e-4)
    assert out["online_minus_predicted_z"] == pytest.approx(z, rel=1e-12)
