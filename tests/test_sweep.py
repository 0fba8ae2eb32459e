"""The sweep simulators (`SweepModel`, `simulate_sweep_reference`) against oracles.

- Steady state after settling vs the exact sampled-chain formula
  (`gyrojax.analytic.sweep_steady_state`), across resonance.
- Phase linear in the loop delay with slope $-360^\\circ f$, continuous across
  integer-sample boundaries.
- An independent scipy/numpy implementation of the chain (`helpers.scipy_sweep`).
- Forward-mode derivatives vs central finite differences; continuity in $\\tau$.
- Jitted vs eager, and no retracing when parameter values change.

**Round-off budget of the chain** (used by several tolerances): the 20 Hz Butterworth
LPF at 200 kHz has poles at $|p| \\approx 1 - 4.4\\times10^{-4}$; each DF2T register
rounding ($\\varepsilon|y|$) reaches the output with gain up to
$\\sum|h| \\sim (1-|p|)^{-2} \\approx 5\\times10^6$, so two correct implementations that
round differently can differ by up to $\\sim 5\\times10^{6}\\varepsilon \\approx 10^{-9}$
of $\\max|D|$ (measured 1–3e-10). Hence the 1e-9 agreement criterion below.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import (
    PAPER_FS_HZ,
    fast_device,
    paper_device,
    relative_error,
    scipy_sweep,
    short_chirp_config,
)

import gyrojax
from gyrojax import analytic
from gyrojax.params import PAPER_FX_HZ
from gyrojax.stimulus import Chirp, Stepped

FX = PAPER_FX_HZ
TS = 1.0 / PAPER_FS_HZ
CHAIN_RTOL = 1e-9  # see the module docstring


@jax.jit
def _run(model, device):
    return model(device)


def _level_ends(config):
    """(level, frequency, sample index, row) of the last recorded row of each dwell."""
    st = config.stimulus
    m = st.dwell_steps(config.sample_rate_hz)
    out = []
    for level in range(st.n_levels):
        k = (level + 1) * m - 1
        n = int(np.searchsorted(config.row_steps, k))
        assert config.row_steps[n] == k
        out.append((level, st.start_hz + level * st.step_hz, k, n))
    return out


@pytest.mark.slow
@pytest.mark.parametrize(
    "device, stimulus, options",
    [
        # Q = 400: ring-down Q/(pi f) = 37 ms, 0.6 s dwell = 16 ring-downs; +-12 Hz is
        # +-1.4 half-power bandwidths (f/Q = 8.6 Hz).
        (fast_device(), Stepped(FX - 12.0, FX + 12.0, 4.0, 0.6), {}),
        # Same with a demodulation phase and an order-4 LPF (slowest pole 48/s: e^-29).
        (
            fast_device(),
            Stepped(FX - 12.0, FX + 12.0, 4.0, 0.6),
            dict(demod_phase_deg=40.0, lpf_order=4),
        ),
        # The paper's Q = 8130: ring-down 0.75 s, 10 s dwell = 13 ring-downs; +-0.4 Hz is
        # +-1 bandwidth (0.42 Hz).
        (paper_device(), Stepped(FX - 0.4, FX + 0.4, 0.2, 10.0), {}),
    ],
    ids=["Q400", "Q400-phi0-order4", "paper"],
)
def test_settled_sweep_matches_sampled_steady_state(device, stimulus, options):
    # After a step the free response at fx has amplitude at most
    # (|X_prev| + |X_new|) (position and velocity mismatch, f ~ fx) and decays as
    # exp(-pi fx t / Q); the LPF passes it (beat < cutoff) with gain <= 1. The LPF's own
    # transient (slowest pole 89/s) is e^-53 after 0.6 s. So the relative error of the
    # last row of each dwell is below 2 (1 + |X_prev|/|X_new|) exp(-pi fx T_dwell / Q)
    # (factor 2 for the LPF's passband overshoot and velocity ratio ~ f/fx), plus the
    # chain's round-off. The criteria (1e-4 amplitude, 1e-3 deg) must hold too.
    config = gyrojax.SweepConfig(stimulus, decimation=200, **options)
    d_i, d_q = (np.asarray(v) for v in _run(gyrojax.SweepModel(config), device))
    decay = np.exp(-np.pi * float(device.f_hz) * stimulus.dwell_s / float(device.Q))
    prev_amp = 0.0
    for _, f, k, n in _level_ends(config):
        ss = analytic.sweep_steady_state(f, device, config, sample_index=k)
        amp = float(ss.amplitude)
        bound = 2.0 * (1.0 + prev_amp / amp) * decay + CHAIN_RTOL
        rel = np.hypot(d_i[n] - float(ss.d_i), d_q[n] - float(ss.d_q)) / amp
        dphase = np.degrees(np.arctan2(d_q[n], d_i[n]) - np.arctan2(float(ss.d_q), float(ss.d_i)))
        assert rel < min(bound, 1e-4), (f - FX, rel, bound)
        assert abs(dphase) < min(np.degrees(bound), 1e-3), (f - FX, dphase)
        prev_amp = amp
    # The oracle's phase really spans resonance: -90 deg + phi_e - phi0 at fx.
    mid = analytic.sweep_steady_state(FX, device, config)
    expected = -90.0 - 5.56 - config.demod_phase_deg
    assert float(mid.phase_deg) == pytest.approx(expected, abs=1e-3)


@pytest.mark.slow
def test_phase_is_linear_in_loop_delay_across_sample_boundaries():
    # A constant tone at fx - 1 Hz, Q = 400 (settled: 0.8 s = 22 ring-downs, e^-22), LPF
    # order 4 so the 2f ripple is |L(2f)| = (20/6870)^4 = 7e-11 and negligible. The
    # sampled phase is -360 f tau plus the aliasing term of `sampled_drive_response`,
    # whose variation with tau bounds the departure from a straight line; it is computed
    # by the oracle and added to a 1e-7 deg allowance for transient and round-off.
    f = FX - 1.0
    config = gyrojax.SweepConfig(Stepped(f, f, 1.0, 0.8), lpf_order=4, decimation=400)
    model = gyrojax.SweepModel(config)
    taus = np.concatenate(
        [np.linspace(0.5, 3.5, 13), [b + s * 1e-9 for b in (1, 2, 3) for s in (-1, 1)]]
    )
    taus = np.sort(taus) * TS
    phases = []
    alias = []
    for tau in taus:
        dev = fast_device(loop_delay_s=tau)
        d_i, d_q = _run(model, dev)
        phases.append(np.degrees(np.arctan2(float(d_q[-1]), float(d_i[-1]))))
        alias.append(
            float(
                analytic.sampled_phase_deg(f, dev, PAPER_FS_HZ)
                - analytic.continuous_phase_deg(f, dev, PAPER_FS_HZ)
            )
        )
    phases = np.unwrap(np.radians(phases))
    phases = np.degrees(phases)
    line = phases[0] - 360.0 * f * (taus - taus[0])
    tol = 2 * np.ptp(alias) + 1e-7
    assert np.max(np.abs(phases - line)) < tol, (np.max(np.abs(phases - line)), tol)
    # Sharper: the departure from the line *is* the aliasing term (measured: it swings by
    # 4e-7 deg and is matched to ~3e-9 deg). Transient 2 e^-22 rad = 3e-8 deg; 1e-7 deg.
    alias = np.array(alias)
    assert np.max(np.abs(phases - line - (alias - alias[0]))) < 1e-7
    # Continuity: tau = b Ts -+ 1e-9 Ts differ in phase by 360 f 2e-9 Ts = 1.2e-8 deg.
    for b in (1, 2, 3):
        lo = np.argmin(np.abs(taus - (b - 1e-9) * TS))
        hi = np.argmin(np.abs(taus - (b + 1e-9) * TS))
        assert abs(phases[hi] - phases[lo]) < 1e-7


CHAIN_CASES = {
    "paper-chirp": gyrojax.SweepConfig(Chirp(FX - 2.0, FX + 2.0, 2.0)),
    "stepped-phi0-order4": gyrojax.SweepConfig(
        Stepped(FX - 1.0, FX + 1.0, 0.5, 0.4),
        demod_phase_deg=-37.5,
        lpf_order=4,
        lpf_cutoff_hz=30.0,
        decimation=125,
    ),
}


@pytest.mark.parametrize("case", list(CHAIN_CASES))
def test_chain_matches_independent_scipy_reference(case):
    # Budget: CHAIN_RTOL of max|D| (module docstring). The stepped case also moves tau
    # to 2.7 samples so the whole-sample delay line is exercised.
    config = CHAIN_CASES[case]
    device = paper_device() if case == "paper-chirp" else paper_device(loop_delay_s=2.7 * TS)
    ref = scipy_sweep(device, config)
    fast = _run(gyrojax.SweepModel(config), device)
    literal = gyrojax.simulate_sweep_reference(device, config)
    assert relative_error(fast, ref) < CHAIN_RTOL
    assert relative_error(literal, ref) < CHAIN_RTOL
    assert relative_error(fast, literal) < CHAIN_RTOL
    assert np.max(np.hypot(*ref)) > 1e3  # a real signal, not two empty arrays


# --- derivatives -----------------------------------------------------------------

PARAM_NAMES = ("f_hz", "Q", "loop_delay_s", "gain")


def _as_function(model):
    def F(p):
        d_i, d_q = model(gyrojax.DriveMode(p[0], p[1], p[2], p[3]))
        return jnp.concatenate([d_i, d_q])

    return F


@pytest.fixture(scope="module")
def chirp_model():
    return gyrojax.SweepModel(short_chirp_config())


@pytest.mark.slow
def test_forward_derivatives_match_central_differences(chirp_model):
    # Central differences err by truncation (c^2/6 in units where the parameter's natural
    # scale is 1) plus the function's computational noise eta over the step, eta / c.
    # Here eta is not eps: the LPF round-off (module docstring) changes pattern under
    # any parameter change, measured eta ~ 4e-11 of max|D| (from the small-step end of
    # the error curve). So c = eta^(1/3) ~ 3e-4 of each scale (bandwidth f/Q for f, Q
    # for Q, 1/(2 pi f) for tau), expected error ~ 2 eta^(2/3) ~ 2.5e-7 (measured
    # 2-5e-7); tolerance 5e-6 of max|column|. gain enters linearly: exact differences,
    # error eta / c at c = 1e-3 (measured 7e-14); tolerance 1e-10.
    dev = paper_device()
    p0 = np.array([float(getattr(dev, n)) for n in PARAM_NAMES])
    F = _as_function(chirp_model)
    Fj = jax.jit(F)
    J = np.asarray(jax.jit(jax.jacfwd(F))(jnp.asarray(p0)))
    scales = np.array([p0[0] / p0[1], p0[1], 1 / (2 * np.pi * p0[0]), p0[3]])
    steps = np.array([3e-4, 3e-4, 3e-4, 1e-3]) * scales
    tols = [5e-6, 5e-6, 5e-6, 1e-10]
    for i, name in enumerate(PARAM_NAMES):
        e = np.zeros(4)
        e[i] = steps[i]
        fd = (np.asarray(Fj(p0 + e)) - np.asarray(Fj(p0 - e))) / (2 * steps[i])
        err = np.max(np.abs(fd - J[:, i])) / np.max(np.abs(J[:, i]))
        assert err < tols[i], (name, err)


@pytest.mark.slow
def test_delay_derivative_is_continuous_across_sample_boundary(chirp_model):
    # x(kTs) depends on tau through the held input's edges, -sum_j (u_j - u_{j-1})
    # g(kTs - jTs - tau), continuous in tau, so dD/dtau at 2 Ts -+ 1e-9 Ts must agree to
    # the change over 2e-9 Ts (relative ~ 2e-9 Ts * 2 pi f ~ 2e-10) plus the forward-mode
    # round-off (~eta = 4e-11 relative); a branch error would be O(1). Tolerance 1e-8.
    def dtau(tau):
        dev = paper_device(loop_delay_s=tau)
        tangent = gyrojax.DriveMode(0.0, 0.0, 1.0, 0.0)
        return jax.jvp(lambda d: chirp_model(d), (dev,), (tangent,))[1]

    dtau = jax.jit(dtau)
    lo = np.concatenate(dtau(2 * TS * (1 - 1e-9)))
    hi = np.concatenate(dtau(2 * TS * (1 + 1e-9)))
    assert relative_error(hi, lo) < 1e-8
    # And it is the derivative: the phase slope -360 f per second of delay shows up as a
    # nonzero column of the size 2 pi f |D|.
    d = np.concatenate(chirp_model(paper_device(loop_delay_s=2 * TS)))
    assert 0.5 < np.max(np.abs(lo)) / (2 * np.pi * FX * np.max(np.abs(d))) < 2.0


# --- compilation ------------------------------------------------------------------


@pytest.mark.slow
def test_jitted_and_eager_agree():
    # Same arithmetic, possibly fused differently by XLA: agreement to CHAIN_RTOL.
    config = gyrojax.SweepConfig(Chirp(FX - 2.0, FX + 2.0, 0.05), decimation=50)
    model = gyrojax.SweepModel(config)
    dev = paper_device()
    assert relative_error(model(dev), _run(model, dev)) < CHAIN_RTOL


@pytest.mark.slow
def test_new_parameter_values_do_not_retrace(monkeypatch):
    # Count traces: the plant is discretised once per trace of either simulator, so a
    # counter on `discretize_drive_mode` counts traces. New f, Q, gain and a tau across
    # an integer-sample boundary (d changes) must reuse the first trace.
    import gyrojax.sweep as sweep_module

    traces = []
    original = sweep_module.discretize_drive_mode

    def counting(*args, **kwargs):
        traces.append(1)
        return original(*args, **kwargs)

    monkeypatch.setattr(sweep_module, "discretize_drive_mode", counting)
    # A configuration no other test uses, so no cached trace exists.
    config = gyrojax.SweepConfig(Chirp(FX - 1.0, FX + 1.0, 0.01), decimation=20)
    model = gyrojax.SweepModel(config)
    run = jax.jit(lambda m, d: m(d))
    devices = [
        paper_device(),
        paper_device(f_hz=FX + 0.3, Q=5000.0),
        paper_device(loop_delay_s=2.5 * TS, gain=3e9),
    ]
    outs = [run(model, d) for d in devices]
    assert len(traces) == 1
    assert relative_error(outs[0], outs[1]) > 1e-3  # the values did change the output
    traces.clear()
    for d in devices:
        gyrojax.simulate_sweep_reference(d, config)
    assert len(traces) == 1
