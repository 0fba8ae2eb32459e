"""The closed loop against the paper's equations (noise-free; `gyrojax.analytic` oracles).

Every run here is noise-free with an ideal (unrounded) ADC unless stated, so the
steady states are exact up to the loops' residual transients and the reference tone's
leakage, and each tolerance below says which of the two it allows for. Values are
averaged over the last 0.5 s: 40 periods of the 80 Hz beat between drive and
reference tone, so the beat's ripple averages out exactly.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.signal

from gyrojax import analytic
from gyrojax.calibration import paper_electronics, paper_params, paper_resonator
from gyrojax.loop import (
    Environment,
    LoopConfig,
    design_controller,
    effective_loop_delay_s,
    effective_resonator,
    run_closed_loop,
    run_closed_loop_jit,
    simulate_closed_loop,
    with_drive_mode,
)
from gyrojax.loop.controller import ftr_baseband
from gyrojax.loop.plant import environment_rate_dps, environment_temperature_c
from gyrojax.params import DriveMode, Resonator, phase_delay_deg

FX, QX = 3436.88, 8129.82
KEY = jax.random.PRNGKey(0)
WINDOW = 500  # rows = 0.5 s = 40 beat periods of the 80 Hz reference offset


def tail_mean(x, n=WINDOW):
    return float(np.mean(np.asarray(x)[-n:]))


def delay_and_trim(phi_e_deg, fs):
    """A causal delay for `phi_e_deg` at f_x, or the carrier trim where the ZOH's Ts/2
    alone already lags more (phi_e = 0)."""
    tau = max(0.0, -phi_e_deg / (360.0 * FX) - 0.5 / fs)
    return tau, phi_e_deg - float(phase_delay_deg(FX, tau, fs))


# --- one batch of noise-free runs -----------------------------------------------------
#
# All the steady-state checks share one configuration and one compilation: a vmap over
# parameter sets. "No compensation" is the reference amplitude and the φ0 integrator gain
# set to zero in the same configuration (identical to `compensation=False`).

CONFIG = LoopConfig(duration_s=4.0, noise=False, compensation=True, adc_bits=None)
COMPENSATOR_DESIGN = {"compensation_on_s": 1.0, "compensator_time_constant_s": 0.25}
PHASES = (-20.0, -10.0, -5.56, 0.0)
RATES_DPS = (-100.0, -10.0, 0.0, 10.0, 100.0)
PLL_OFFSETS_HZ = (-1.0, 1.0)


def _raw(q):
    return eqx.tree_at(
        lambda q: (q.controller.reference_amplitude, q.controller.comp_ki), q, (0.0, 0.0)
    )


def _batch():
    """name -> LoopParams of every run in the batch."""
    fs = CONFIG.sample_rate_hz
    plain = paper_params(CONFIG, resonator=Resonator(), design=COMPENSATOR_DESIGN)
    coupled = paper_params(CONFIG, design=COMPENSATOR_DESIGN)
    quad_only = eqx.tree_at(lambda q: (q.resonator.dxy, q.resonator.dyx), coupled, (0.0, 0.0))
    in_phase_only = eqx.tree_at(lambda q: (q.resonator.kxy, q.resonator.kyx), coupled, (0.0, 0.0))
    runs = {}
    for phi in PHASES:
        tau, trim = delay_and_trim(phi, fs)
        runs[("phase", phi)] = _raw(
            eqx.tree_at(
                lambda q: (q.electronics.loop_delay_s, q.electronics.carrier_phase_deg),
                plain,
                (tau, trim),
            )
        )
    for df in PLL_OFFSETS_HZ:
        runs[("startup", df)] = _raw(
            eqx.tree_at(lambda q: q.controller.f_center_hz, plain, FX + df)
        )
    for rate in RATES_DPS:
        runs[("rate", rate)] = _raw(
            eqx.tree_at(lambda q: q.environment.rate_dps, quad_only, jnp.array([rate]))
        )
    runs["in_phase"] = _raw(in_phase_only)
    runs["compensator"] = plain
    runs["zro_raw"] = _raw(coupled)
    runs["zro_compensated"] = coupled
    return runs


@pytest.fixture(scope="module")
def runs():
    """name -> (params, telemetry) of the batch, simulated in one vmapped call."""
    batch = _batch()
    names = list(batch)
    stacked = jax.tree.map(lambda *a: jnp.stack(a), *batch.values())
    tel = jax.jit(jax.vmap(lambda q: run_closed_loop(q, CONFIG, KEY)))(stacked)
    tel = jax.tree.map(np.asarray, tel)
    return {n: (batch[n], jax.tree.map(lambda a, i=i: a[i], tel)) for i, n in enumerate(names)}


# --- drive loop: Eq. 9 and the AGC ----------------------------------------------------


@pytest.mark.slow
def test_locked_drive_frequency_follows_eq9(runs):
    """f_x - f_d = Δω/2π of Eq. 9 within 1 %, with φe the loop phase at the lock.

    After 4 s the slowest drive-loop pole (≈2.3 rad/s, `design_controller`) has
    decayed to 1e-4 of its start; measured residual 1e-4 relative at -20°. For
    φe = 0 the offset is zero: there |f_d - f_x| must stay below 1 % of the -5.56° offset.
    """
    ref_offset = float(analytic.drive_frequency_offset_hz(FX, QX, -5.56))
    for phi in PHASES:
        _, tel = runs[("phase", phi)]
        fd = tail_mean(tel.drive_freq_hz)
        phi_lock = tail_mean(tel.true_phase_delay_deg)
        assert phi_lock == pytest.approx(phi, abs=1e-3)
        expected = float(analytic.drive_frequency_offset_hz(FX, QX, phi_lock))
        if phi == 0.0:
            assert abs(FX - fd) < 0.01 * ref_offset
        else:
            assert FX - fd == pytest.approx(expected, rel=0.01)
            assert fd < FX  # a lag locks below resonance


@pytest.mark.slow
def test_agc_holds_amplitude(runs):
    """hypot(D_I, D_Q) at the AGC setpoint within 1e-4 relative on each of the last 500
    rows (no reference tone in these runs, so no beat ripple), and the drive it takes
    is the inverse of Eq. 10's locked gain."""
    for phi in PHASES:
        params, tel = runs[("phase", phi)]
        ref = float(params.controller.amplitude_ref)
        a = tel.amplitude[-WINDOW:]
        assert np.max(np.abs(a / ref - 1.0)) < 1e-4
        if phi == 0.0:
            continue
        gain = float(analytic.locked_amplitude_gain(FX, QX, phi))
        x = 2.0 * ref / float(params.electronics.adc_gain_x)
        force = tail_mean(tel.drive_amplitude) * float(params.electronics.dac_gain_x)
        sinc = np.sinc(FX / CONFIG.sample_rate_hz)  # the DAC's ZOH on the fundamental
        # 2e-4: the lock-frequency residual above moves A_g by < 1e-5; the rest is
        # slack for the AGC integrator's residual transient.
        assert force * sinc * gain == pytest.approx(x, rel=2e-4)


@pytest.mark.slow
def test_startup_from_off_centre_pll(runs):
    """From rest with the PLL centre ±1 Hz (2.4 bandwidths) off f_x: lock and amplitude
    without help, 1e-4 relative amplitude and 1e-4 Hz after 4 s."""
    params, _ = runs[("startup", 1.0)]
    f_lock = float(
        analytic.locked_drive_frequency_for_delay_hz(
            FX, QX, float(params.electronics.loop_delay_s), CONFIG.sample_rate_hz
        )
    )
    for df in PLL_OFFSETS_HZ:
        params, tel = runs[("startup", df)]
        assert tel.drive_freq_hz[0] == pytest.approx(FX + df)
        assert tail_mean(tel.amplitude) == pytest.approx(
            float(params.controller.amplitude_ref), rel=1e-4
        )
        assert tail_mean(tel.drive_freq_hz) == pytest.approx(f_lock, abs=1e-4)


# --- sense mode: Eq. 17 ----------------------------------------------------------------


def _eq17(params, tel, rate_dps):
    """Eq. 17 at the simulated lock: drive amplitude and frequency from the telemetry.

    Sign of the Coriolis term: docs/design.md §2 writes the sense equation with -2Ωẋ on
    the right and the couplings on the left, so balancing the FTR feedback
    -(V_Ω sin θ + V_Q cos θ) gives V_Ω k_dac = +2ΩA_xω sin φx* - k A_x cos φx* +
    d A_x ω sin φx*: Eq. 17 with Ω → -Ω (the paper's signs of the force terms in
    Eq. 13 are not consistent with its Eq. 1). The feedback's ZOH scales the force by
    sinc(f/fs) (5e-4), so K_vf = k_dac sinc(f/fs).
    """
    fd = tail_mean(tel.drive_freq_hz)
    x = 2.0 * tail_mean(tel.amplitude) / float(params.electronics.adc_gain_x)
    phi = float(analytic.resonator_phase_deg(fd, FX, QX))
    k_vf = float(params.electronics.dac_gain_y) * np.sinc(fd / CONFIG.sample_rate_hz)
    r = params.resonator
    out = analytic.ftr_rate_output(
        -np.radians(rate_dps), x, fd, phi, float(r.kyx), float(r.dyx), K_vf=k_vf
    )
    w = 2.0 * np.pi * fd
    ph = np.radians(phi)
    v_q = (
        -float(r.kyx) * x * np.sin(ph)
        - (2.0 * np.radians(rate_dps) + float(r.dyx)) * x * w * np.cos(ph)
    ) / k_vf
    return out, v_q, phi


@pytest.mark.slow
def test_ftr_rate_output_follows_eq17(runs):
    """V_Ω linear in Ω, scale factor ∝ sin φx* and quadrature leakage ∝ cos φx* (Eq. 17)
    within 0.5 %; V_Q from the same force balance. Measured agreement 1e-5 (scale
    factor) and 2e-4 (intercept, the FTR's residual transient)."""
    v = np.array([tail_mean(runs[("rate", r)][1].rate_out) for r in RATES_DPS])
    omega = np.radians(RATES_DPS)
    slope, intercept = np.polyfit(omega, v, 1)
    # Linear: the straight line's residuals are far inside the 0.5 % budget.
    assert np.max(np.abs(v - (slope * omega + intercept))) < 1e-4 * np.max(np.abs(v))
    out0, _, phi0 = _eq17(*runs[("rate", 0.0)], 0.0)
    out1, _, _ = _eq17(*runs[("rate", 100.0)], 100.0)
    assert slope == pytest.approx(float(out1.coriolis) / np.radians(100.0), rel=5e-3)
    assert intercept == pytest.approx(float(out0.quadrature), rel=5e-3)
    assert float(out0.in_phase) == 0.0  # dxy = 0 in these runs
    # The scale factor is cut by sin φx* (≈ -cos 5.56°), the leakage is k A cos φx*.
    assert np.sin(np.radians(phi0)) == pytest.approx(-np.cos(np.radians(5.56)), abs=1e-4)
    for rate in RATES_DPS:
        params, tel = runs[("rate", rate)]
        out, v_q, _ = _eq17(params, tel, rate)
        assert tail_mean(tel.rate_out) == pytest.approx(
            float(out.total), rel=5e-3, abs=5e-3 * abs(float(out0.total))
        )
        assert tail_mean(tel.quad_out) == pytest.approx(v_q, rel=5e-3)


@pytest.mark.slow
def test_in_phase_error_term_of_eq17(runs):
    """The damping coupling d enters V_Ω as d A_x ω sin φx* (Eq. 17, in-phase term)."""
    params, tel = runs["in_phase"]
    out, v_q, _ = _eq17(params, tel, 0.0)
    assert float(out.quadrature) == 0.0
    assert tail_mean(tel.rate_out) == pytest.approx(float(out.in_phase), rel=5e-3)
    assert tail_mean(tel.quad_out) == pytest.approx(v_q, rel=5e-3)


# --- the online compensator: Eqs. 25-30 -------------------------------------------------


def _fixed_point(params, tel):
    fd = tail_mean(tel.drive_freq_hz)
    tau = float(params.electronics.loop_delay_s)
    return fd, float(
        analytic.compensator_fixed_point_deg(fd, 80.0, FX, QX, tau, CONFIG.sample_rate_hz)
    )


@pytest.mark.slow
def test_compensator_converges_to_fixed_point(runs):
    """φ0 → φe(f_r) + ε (Eqs. 25-30 with the exact ε of Eq. 5) within 0.01°.

    What remains is the reference tone's leakage through the 4th-order drive LPFs (the
    PLL/AGC sidebands at f_d ± 80 Hz, see `test_drive_lpf_order_sets_leakage_bias`):
    +0.005° measured. The sampled chain's exact fixed point differs from the continuous
    one by 1.4e-5°.
    """
    params, tel = runs["compensator"]
    fd, expected = _fixed_point(params, tel)
    phi0 = tail_mean(tel.comp_phase_deg)
    assert phi0 == pytest.approx(expected, abs=0.01)
    device = DriveMode(FX, QX, float(params.electronics.loop_delay_s), 1.0)
    sampled = float(
        analytic.sampled_compensator_fixed_point_deg(fd, 80.0, device, CONFIG.sample_rate_hz)
    )
    assert phi0 == pytest.approx(sampled, abs=0.01)
    # Not φe(f_x) = -5.56° but 0.024° above it (φe read at f_r, plus ε = +0.153°).
    assert expected - (-5.56) == pytest.approx(0.0237, abs=2e-4)


@pytest.mark.slow
def test_drive_sits_at_resonance_after_compensation(runs):
    """With φ0 in the demodulation the PLL locks where φx* = -90° - (φe(f_d) - φ0) (Eq. 6):
    within 1e-5 Hz of Eq. 8 at that residual phase, i.e. 0.09 mHz from f_x instead of
    the 20.6 mHz of Eq. 9. The 1e-5 Hz allows for the PLL's slowest pole (2.3 rad/s)
    3 s after φ0 stepped by 5.5° (a 20 mHz disturbance): 20 mHz · e^{-6.9} = 2e-5 Hz at
    most; measured 3e-6 Hz."""
    params, tel = runs["compensator"]
    fd = tail_mean(tel.drive_freq_hz)
    phi0 = tail_mean(tel.comp_phase_deg)
    tau = float(params.electronics.loop_delay_s)
    residual = float(phase_delay_deg(fd, tau, CONFIG.sample_rate_hz)) - phi0
    expected = float(analytic.locked_drive_frequency_hz(FX, QX, residual))
    assert fd == pytest.approx(expected, abs=1e-5)
    uncompensated = float(analytic.drive_frequency_offset_hz(FX, QX, -5.56))
    assert abs(FX - fd) < 0.01 * uncompensated


@pytest.mark.slow
def test_compensator_step_response(runs):
    """The φ0 loop responds as designed: an integrator of gain 1/(T_c·slope) on the
    7 Hz 6th-order LPF'd D_ref (slope ½g x_r per radian, Eq. 29 linearised).

    Oracle: that linear loop simulated by scipy with the analog Butterworth, its LPF
    settled on the tone before switch-on (the tone is on from t = 0). The time to 63 %
    agrees within 10 ms (1e-4 s control hold, 1 ms telemetry grid, the analog/digital
    LPF difference at 7 Hz/200 kHz). The LPF's lag makes it faster than the e^{-t/T_c}
    of a bare integrator loop.
    """
    params, tel = runs["compensator"]
    _, final = _fixed_point(params, tel)
    t_on = COMPENSATOR_DESIGN["compensation_on_s"]
    frac = np.asarray(tel.comp_phase_deg) / final
    t63 = tel.time_s[np.argmax(frac >= 1.0 - np.exp(-1.0))] - t_on

    rep = design_controller(Resonator(), params.electronics, CONFIG, **COMPENSATOR_DESIGN)
    slope = rep.report["compensator"]["d_ref_slope_lsb_per_rad"]
    kc = float(params.controller.comp_ki)
    b, a = scipy.signal.butter(6, 2 * np.pi * 7.0, analog=True)
    A, B, C, D = scipy.signal.tf2ss(b, a)
    n = A.shape[0]
    # state [q (LPF), e = φ0 - φ_final]; LPF input slope·e, φ0' = -kc·D_ref.
    Acl = np.zeros((n + 1, n + 1))
    Acl[:n, :n] = A
    Acl[:n, n] = B[:, 0] * slope
    Acl[n, :n] = -kc * C[0]
    Acl[n, n] = -kc * D[0, 0] * slope
    e0 = -np.radians(final)
    x0 = np.concatenate([-np.linalg.solve(A, B[:, 0] * slope * e0), [e0]])
    t = np.linspace(0.0, 1.5, 15001)
    sys = (Acl, np.zeros((n + 1, 1)), np.eye(n + 1), np.zeros((n + 1, 1)))
    _, _, x = scipy.signal.lsim(sys, 0 * t, t, x0)
    t63_model = t[np.argmax(x[:, n] / e0 <= np.exp(-1.0))]
    assert t63 == pytest.approx(t63_model, abs=0.01)
    assert t63 < COMPENSATOR_DESIGN["compensator_time_constant_s"]


@pytest.mark.slow
def test_drive_lpf_order_sets_leakage_bias(runs):
    """Issue #3 item 7: the reference tone leaks through the drive LPFs into PLL/AGC.

    2nd-order 20 Hz drive LPFs (-24 dB at 80 Hz) bias φ0 by more than 0.05° (measured
    -0.082°); the default 4th-order (-48 dB) keeps it under 0.01° (+0.005°): the bias
    falls with the LPF's attenuation at 80 Hz.
    """
    cfg = CONFIG.with_(demod_lpf_order=2)
    params = paper_params(cfg, resonator=Resonator(), design=COMPENSATOR_DESIGN)
    tel = jax.tree.map(np.asarray, run_closed_loop_jit(params, cfg, KEY))
    bias2 = tail_mean(tel.comp_phase_deg) - _fixed_point(params, tel)[1]
    p4, t4 = runs["compensator"]
    bias4 = tail_mean(t4.comp_phase_deg) - _fixed_point(p4, t4)[1]
    assert abs(bias2) > 0.05
    assert abs(bias4) < 0.01
    assert abs(bias2) > 8 * abs(bias4)


@pytest.mark.slow
def test_compensation_removes_quadrature_leakage(runs):
    """Paper-calibrated couplings: uncompensated, V_Ω carries k A_x cos φx* of Eq. 17;
    compensated, only the in-phase term and k A_x sin(0.024°) are left, and the ZRO
    moves from the paper's -0.71 to -0.21 °/s (the calibration of `gyrojax.scenario`)."""
    leak = {}
    for name in ("zro_raw", "zro_compensated"):
        params, tel = runs[name]
        out, _, _ = _eq17(params, tel, 0.0)
        assert tail_mean(tel.rate_out) == pytest.approx(float(out.total), rel=5e-3), name
        leak[name] = float(out.quadrature)
    # The quadrature leakage falls by sin(0.024°)/sin(5.56°) ≈ 1/230.
    assert abs(leak["zro_compensated"]) < abs(leak["zro_raw"]) / 100
    assert tail_mean(runs["zro_raw"][1].rate_dps) == pytest.approx(-0.71, abs=0.01)
    assert tail_mean(runs["zro_compensated"][1].rate_dps) == pytest.approx(-0.21, abs=0.01)


# --- structure: control rate, chunking, batching, recompilation --------------------------


@pytest.mark.slow
def test_control_block_matches_every_sample_update(runs):
    """M = 20 (default) against M = 1 (registers updated every step): the lock frequency
    within 1e-6 Hz and φ0 within 2e-4° (the hold adds 1.5 M Ts = 0.15 ms of lag to loops
    of ≤ 2 Hz bandwidth; measured 8e-5°)."""
    cfg = CONFIG.with_(control_decimation=1)
    params, t20 = runs["compensator"]
    t1 = jax.tree.map(np.asarray, run_closed_loop_jit(params, cfg, KEY))
    assert tail_mean(t1.drive_freq_hz) == pytest.approx(tail_mean(t20.drive_freq_hz), abs=1e-6)
    assert tail_mean(t1.comp_phase_deg) == pytest.approx(tail_mean(t20.comp_phase_deg), abs=2e-4)


@pytest.mark.slow
def test_chunked_simulation_is_the_same_run():
    """`simulate_closed_loop` in chunks gives the numbers of one `run_closed_loop` call
    (noise on: the keys depend on the global row index), to round-off of the two
    compilations (1e-9 relative)."""
    cfg = LoopConfig(duration_s=0.2, noise=True, time_varying_plant=True, plant_update_rows=5)
    params = paper_params(cfg)
    key = jax.random.PRNGKey(7)
    whole = jax.tree.map(np.asarray, run_closed_loop_jit(params, cfg, key))
    parts = simulate_closed_loop(params, cfg, key, chunk_s=0.03)
    for name in whole._fields:
        a, b = getattr(whole, name), getattr(parts, name)
        assert a.shape == b.shape == (cfg.n_rows,)
        np.testing.assert_allclose(b, a, rtol=1e-9, atol=1e-9 * np.max(np.abs(a)) + 1e-300)


@pytest.mark.slow
def test_vmap_matches_single_run_and_values_do_not_recompile(runs):
    """A trajectory of the vmapped batch equals the same parameters run alone (1e-9), and
    new parameter values reuse the compiled function (`jit` cache size unchanged)."""
    params, tel = runs["compensator"]
    single = jax.tree.map(np.asarray, run_closed_loop_jit(params, CONFIG, KEY))
    for name in ("drive_freq_hz", "comp_phase_deg", "amplitude", "rate_out"):
        np.testing.assert_allclose(getattr(single, name), getattr(tel, name), rtol=1e-9)
    n = run_closed_loop_jit._cache_size()
    moved = with_drive_mode(params, FX + 0.01, 0.9 * QX, 2.1e-6)
    assert float(moved.resonator.fx_hz) == FX + 0.01
    assert float(moved.electronics.loop_delay_s) == 2.1e-6
    assert float(moved.resonator.kxy) == float(params.resonator.kxy)
    jax.block_until_ready(run_closed_loop_jit(moved, CONFIG, KEY))
    assert run_closed_loop_jit._cache_size() == n


def test_design_report_margins():
    """The numbers `design_controller`'s docstring states, recomputed."""
    cfg = LoopConfig()
    rep = design_controller(paper_resonator(), paper_electronics(), cfg).report
    for loop in ("pll", "agc"):
        assert rep[loop]["crossover_hz"] == 2.0
        assert rep[loop]["phase_margin_deg"] == pytest.approx(69.7, abs=0.1)
        assert rep[loop]["gain_margin_db"] == pytest.approx(15.2, abs=0.1)
    assert rep["ftr"]["gain_margin_factor"] > 6.2
    # FTR robustness: mode splits 10-50 Hz, loop rotations ±20° (φe - φ0 and the sense
    # mode's own phase), the designed integral gain 2π·0.8 Hz.
    wi = 2 * np.pi * 0.8
    for split in (10.0, 20.24, 50.0):
        for rot in (-20.0, 0.0, 20.0):
            poles = ftr_baseband(FX, FX + split, 1262.92, 4, 20.0, wi, rot)
            assert -poles.real.max() > 4.5
            poles = ftr_baseband(FX, FX + split, 1262.92, 4, 20.0, 1.9 * wi, rot)
            assert poles.real.max() < 0  # a 6 dB gain margin everywhere
            if split == 20.24:
                poles = ftr_baseband(FX, FX + split, 1262.92, 4, 20.0, 6.0 * wi, rot)
                assert poles.real.max() < 0  # 16 dB at the Table 1 split
    assert rep["compensator"]["phase_margin_deg"] == pytest.approx(88.0, abs=0.1)


@pytest.mark.slow
def test_temperature_moves_resonator_and_delay():
    """A 25 → 35 °C ramp (t = 2-3 s) moves f_x by -30 ppm/°C, Q_x by -0.3 %/°C and τ by
    10.3 ns/°C (`gyrojax.scenario`); the plant is re-discretised every 10 ms. 3 s later φ0
    sits at the fixed point of the warm device within 0.01° (the leakage bias, +0.005°),
    having moved by the predicted -0.124°, and the drive at Eq. 8's lock of the warm
    resonator within 1e-4 Hz (the PLL's transient after tracking a -1 Hz/s ramp)."""
    cfg = CONFIG.with_(duration_s=6.0, time_varying_plant=True)
    env = Environment(
        np.array([0.0]), np.array([0.0]), np.array([0.0, 2.0, 3.0]), np.array([25.0, 25.0, 35.0])
    )
    params = paper_params(cfg, environment=env, resonator=Resonator(), design=COMPENSATOR_DESIGN)
    tel = jax.tree.map(np.asarray, run_closed_loop_jit(params, cfg, KEY))
    assert tel.temperature_c[-1] == 35.0
    warm = effective_resonator(params, 35.0)
    tau = float(effective_loop_delay_s(params, cfg, 35.0, 0.0))
    assert tail_mean(tel.true_loop_delay_s) == pytest.approx(tau, rel=1e-12)
    fd = tail_mean(tel.drive_freq_hz)
    phi0 = tail_mean(tel.comp_phase_deg)
    fx, q = float(warm.fx_hz), float(warm.Qx)
    fixed = float(analytic.compensator_fixed_point_deg(fd, 80.0, fx, q, tau, cfg.sample_rate_hz))
    assert phi0 == pytest.approx(fixed, abs=0.01)
    cold = float(
        analytic.compensator_fixed_point_deg(
            FX, 80.0, FX, QX, float(params.electronics.loop_delay_s), cfg.sample_rate_hz
        )
    )
    assert fixed - cold == pytest.approx(-0.1236, abs=1e-3)
    residual = tail_mean(tel.true_phase_delay_deg) - phi0
    assert fd == pytest.approx(float(analytic.locked_drive_frequency_hz(fx, q, residual)), abs=1e-4)


def test_rate_and_temperature_tables():
    """Ω held from each breakpoint ("hold": constants and steps) or interpolated
    ("linear"), the first value before the first breakpoint; T always linear."""
    env = Environment(
        np.array([1.0, 2.0, 4.0]),
        np.array([10.0, -10.0, 30.0]),
        np.array([0.0, 10.0]),
        np.array([-20.0, 40.0]),
    )
    hold, linear = LoopConfig(), LoopConfig(rate_interpolation="linear")
    t = jnp.array([0.0, 1.0, 1.5, 2.0, 3.0, 5.0])
    np.testing.assert_array_equal(
        jax.vmap(lambda x: environment_rate_dps(env, hold, x))(t), [10, 10, 10, -10, -10, 30]
    )
    np.testing.assert_allclose(
        jax.vmap(lambda x: environment_rate_dps(env, linear, x))(t), [10, 10, 0, -10, 10, 30]
    )
    assert float(environment_temperature_c(env, 2.5)) == pytest.approx(-5.0)


def test_paper_calibration_numbers():
    """The couplings and coefficients `gyrojax.scenario` documents, and that they give the
    paper's ZRO through Eq. 17 (the closed-form check of what the simulation then meets in
    `test_compensation_removes_quadrature_leakage`)."""
    from gyrojax.calibration import paper_calibration

    cal = paper_calibration()
    assert cal.kxy == pytest.approx(-3.914e3, rel=1e-3)
    assert cal.dxy == pytest.approx(-7.26e-3, rel=1e-3)
    assert cal.loop_delay_s_per_c == pytest.approx(10.3e-9, rel=1e-2)
    assert cal.lock_phase_raw_deg == pytest.approx(5.56, abs=1e-4)
    assert cal.lock_phase_compensated_deg == pytest.approx(0.0237, abs=2e-4)
    w = 2 * np.pi * FX
    for delta, zro in ((cal.lock_phase_raw_deg, -0.71), (cal.lock_phase_compensated_deg, -0.21)):
        d = np.radians(delta)
        est = (cal.kxy * np.sin(d) + cal.dxy * w * np.cos(d)) / (2 * w)
        assert np.degrees(est) == pytest.approx(zro, abs=2e-4)  # ω_d vs ω_x: 1e-5


@pytest.mark.parametrize("decimation", [200, 160])  # 10 blocks a row (4 + 4 + 2), 8 (4 + 4)
def test_unrolled_block_scan_is_the_same_run(decimation):
    """The block scan unrolled by `BLOCK_UNROLL` (a long run's default) is the run of one
    block per iteration, bit for bit: noise, ADC rounding, the compensator's switch-on,
    and rows whose block count is not a multiple of the unroll."""
    from gyrojax.loop.run import BLOCK_UNROLL

    cfg = LoopConfig(duration_s=0.04, decimation=decimation, noise=True)
    params = paper_params(cfg, design={"reference_on_s": 0.01, "compensation_on_s": 0.02})
    key = jax.random.PRNGKey(11)
    assert BLOCK_UNROLL > 1
    unrolled = run_closed_loop_jit(params, cfg, key, block_unroll=BLOCK_UNROLL)
    one = run_closed_loop_jit(params, cfg, key)  # a short run's default
    for name in one._fields:
        np.testing.assert_array_equal(getattr(unrolled, name), getattr(one, name), err_msg=name)


def test_only_long_single_runs_unroll_by_default():
    from gyrojax.loop.run import BLOCK_UNROLL, UNROLL_MIN_STEPS, default_block_unroll

    fs = LoopConfig().sample_rate_hz
    long = LoopConfig(duration_s=UNROLL_MIN_STEPS / fs)
    short = LoopConfig(duration_s=(UNROLL_MIN_STEPS - 1000) / fs)
    assert long.n_steps >= UNROLL_MIN_STEPS > short.n_steps
    assert default_block_unroll(long) == BLOCK_UNROLL
    assert default_block_unroll(short) == 1
    assert default_block_unroll(long, batched=True) == 1
