"""Closed-loop identification: P-F relations, derivatives, accuracy, coverage, the CLI.

Oracles: the steady-state lock relations of a linear resonator (`locked_state`, closed
form), central finite differences of the simulator (derivatives), the simulated truth
(accuracy), binomial bounds over seeds (coverage), direct sums (Newey–West).
"""

from __future__ import annotations

import dataclasses
import decimal
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.stats import binom
from solver_cases import assert_matches_reference, summary

from fitting.closed_loop.fit import (
    autocorrelation,
    chi2_sf,
    fit_closed_loop,
    long_run_covariance,
)
from fitting.closed_loop.model import ClosedLoopModel
from fitting.closed_loop.start import locked_state, pf_start, settled_levels
from fitting.parameters import RESONATOR, ParameterReference
from gyrojax.cli import main
from gyrojax.errors import NotIdentified
from gyrojax.loop import simulate_closed_loop
from gyrojax.params import DriveMode
from gyrojax.scenario import build_scenario
from gyrojax.telemetry import read_telemetry, truth_block, write_telemetry

SHORT_S = 8.0
"""A short pf-sweep: the 3 s lock, then seven setpoints of 0.71 s (1.6 M steps)."""


def _record(tmp, sc, seed, name):
    tel = simulate_closed_loop(sc.params, sc.config, jax.random.PRNGKey(seed))
    stem = tmp / name
    write_telemetry(stem, tel, sc.params, sc.config, seed=seed, scenario=sc.name)
    return read_telemetry(f"{stem}.csv")


@pytest.fixture(scope="module")
def short_sweep():
    return build_scenario("pf-sweep", duration_s=SHORT_S)


@pytest.fixture(scope="module")
def short_recording(short_sweep, tmp_path_factory):
    return _record(tmp_path_factory.mktemp("pf"), short_sweep, 3, "pf_short")


def _truth_device(sc) -> DriveMode:
    t = truth_block(sc.params, sc.config)
    return DriveMode(t["f_hz"], t["Q"], t["loop_delay_s"], t["gain"])


@pytest.fixture(scope="module")
def exact_sweep():
    """The default pf-sweep (3 s dwells) without noise and with an ideal ADC."""
    sc = build_scenario("pf-sweep", noise=False)
    return dataclasses.replace(sc, config=sc.config.with_(adc_bits=None))


@pytest.fixture(scope="module")
def exact_recording(exact_sweep, tmp_path_factory):
    return _record(tmp_path_factory.mktemp("exact"), exact_sweep, 0, "pf_exact")


def test_settled_lock_obeys_the_pf_relations(exact_sweep, exact_recording):
    """Noise-free, ideal ADC, 3 s dwells: each settled level is the closed-form lock.

    Tolerance: the dwell tails are 1.8 s after a step, where the drive frequency has
    settled to 1e-3 of the step and the drive level to 2e-3 (the AGC is slower;
    `PF_SWEEP_DWELL_S`); steps are at most 30° here.
    """
    sc, rec = exact_sweep, exact_recording
    dev = _truth_device(sc)
    levels = settled_levels(rec)
    assert len(levels) == 8
    a_ref = float(sc.params.controller.amplitude_ref)
    prev = None
    for lv in levels:
        f, a = locked_state(
            dev.f_hz, dev.Q, dev.loop_delay_s, dev.gain, lv,
            fs=sc.config.sample_rate_hz, trim_deg=0.0, amplitude_ref=a_ref,
        )  # fmt: skip
        if prev is not None:
            step_f, step_a = abs(f - prev[0]), abs(a - prev[1])
            assert abs(lv.freq_hz - f) <= 1e-3 * step_f + 1e-9 * f
            assert abs(lv.drive_amplitude - a) <= 2e-3 * step_a + 1e-9 * a
        prev = (f, a)
    # f ≈ fx(1 + tan ψ / 2Q): the slope over ±30° is the P-F characteristic.
    phases = np.array([lv.control_phase_deg for lv in levels])
    f = np.array([lv.freq_hz for lv in levels])
    assert np.all(np.diff(f[1:]) > 0) and np.all(np.diff(phases[1:]) > 0)


def test_pf_start_from_settled_levels(exact_sweep, exact_recording):
    """The P-F start on settled levels (the test above bounds how settled they are).

    Bounds from those: levels within 1e-3 of 0.04 Hz steps give fx to ~1e-4 Hz and the
    slope fx/2Q to 1e-3; the slope's zero crossing moves by δf/(fx/2Q) = 2e-4 rad,
    τ by 9 ns; drive levels within 2e-3 of their steps (scale 3e-4) give the gain to
    ~1e-3.
    """
    dev, levels = pf_start(exact_recording)
    truth = _truth_device(exact_sweep)
    assert len(levels) == 8
    assert abs(float(dev.f_hz) - truth.f_hz) < 1e-3
    assert abs(float(dev.Q) / truth.Q - 1) < 2e-3
    assert abs(float(dev.gain) / truth.gain - 1) < 5e-3
    assert abs(float(dev.loop_delay_s) - truth.loop_delay_s) < 20e-9


@pytest.mark.slow
def test_jacobian_matches_finite_differences(short_recording, short_sweep):
    """Forward-mode tangents of the loop against central differences, per parameter.

    From the locked state at 3 s (held fixed) through the five seconds of setpoint steps:
    the start from rest has discrete events (the AGC leaves its drive limit, the PLL's
    lock detector switches on) whose block moves with θ, so a finite difference across
    one is a jump, not a derivative; after lock the loop is smooth in θ. The fit's
    Jacobian is the same tangent code (`closed_loop_jvp`) over the whole run.

    Tolerance: with D(h) the central difference, D(h) - D'(θ) ≈ c h², so D(h/2) is off
    by about |D(h) - D(h/2)|/3, plus the simulator's round-off ε over h: D(h/2) carries
    up to 2ε/h. ε is measured, as the largest |y(θ+δ) - y(θ) - δ·J| at δ = 1e-5 h (the
    linear part, removed by the tangent, is then far below it): ~1e-10 of |D_I| after
    a million steps at Q = 8130. Allowance: |D(h) - D(h/2)|/3 + 4ε/h, which must also
    stay below 1e-3 of the derivative's size for the check to mean anything.
    """
    from gyrojax.loop.run import scan_rows
    from gyrojax.loop.step import initial_state

    truth = _truth_device(short_sweep)
    ref = ParameterReference.of(truth)
    model = ClosedLoopModel(short_recording.params, short_recording.config, ref)
    cfg, key = model.config, jax.random.PRNGKey(0)
    theta = np.asarray(RESONATOR.from_device(truth, ref))
    base = model.params_at(theta)
    lock = int(round(3.0 * cfg.output_rate_hz))
    locked, _ = scan_rows(base, cfg, key, initial_state(base, cfg), 0, lock)
    channels = model.channels

    @jax.jit
    def run(th):
        _, tel = scan_rows(model.params_at(th), cfg, key, locked, lock, cfg.n_rows - lock)
        return jnp.stack([getattr(tel, c) for c in channels])

    y = np.asarray(run(theta))
    jac = np.stack(
        [np.asarray(jax.jvp(run, (jnp.asarray(theta),), (jnp.eye(4)[i],))[1]) for i in range(4)],
        axis=-1,
    )
    # Large enough that round-off (4ε/h) stays below 1e-4 of each derivative; the
    # truncation term is then smaller still (measured: 1e-5 of it).
    steps = (1e-3, 1e-4, 1e-2, 1e-4)  # Hz, log Q, µs, log gain
    for i, h in enumerate(steps):
        e = np.zeros(4)
        e[i] = 1.0

        def central(hh, e=e):
            return (np.asarray(run(theta + hh * e)) - np.asarray(run(theta - hh * e))) / (2 * hh)

        d1, d2 = central(h), central(h / 2)
        delta = 1e-5 * h
        roundoff = np.max(np.abs(np.asarray(run(theta + delta * e)) - y - delta * jac[..., i]), 1)
        for c in range(y.shape[0]):
            allowance = np.max(np.abs(d1[c] - d2[c])) / 3 + 4 * roundoff[c] / h
            size = np.max(np.abs(jac[c, :, i]))
            assert allowance < 1e-3 * size, (i, c, allowance, size)
            assert np.max(np.abs(jac[c, :, i] - d2[c])) <= allowance, (i, c)
    # The fit's own Jacobian (from rest, vmapped tangents) is the same tangent code,
    # the DAC gain's kernel products skipped (it does not move the plant).
    assert model.plant_directions == (0, 1, 2)
    _, full = model.predict_and_jacobian(theta)
    assert full.shape == (len(channels), cfg.n_rows, 4) and np.all(np.isfinite(full))


def test_long_run_covariance_against_direct_sums(rng):
    s = rng.standard_normal((500, 3)).cumsum(axis=0) * 0.01 + rng.standard_normal((500, 3))
    L = 7
    direct = s.T @ s
    for lag in range(1, L + 1):
        g = s[:-lag].T @ s[lag:]
        direct += (1 - lag / (L + 1)) * (g + g.T)
    np.testing.assert_allclose(long_run_covariance(s, L), direct, rtol=1e-10)
    x = rng.standard_normal((2, 300))
    g = autocorrelation(x, 5)
    np.testing.assert_allclose(g[1, 3], np.dot(x[1, :-3], x[1, 3:]) / 300, rtol=1e-10)


def _chi2_sf_decimal(x: float, dof: int) -> float:
    r"""$Q(\nu/2, x/2) = 1 - y^a e^{-y}\sum_n y^n/\Gamma(a+n+1)$ in decimal arithmetic,
    with digits to spare for the cancellation (the sum is $\sim e^y$: $y\log_{10}e$ digits)."""
    with decimal.localcontext() as ctx:
        ctx.prec = 40 + int(x)
        one = decimal.Decimal(1)
        y, a = decimal.Decimal(x) / 2, decimal.Decimal(dof) / 2
        if dof % 2:  # Γ(1/2) = √π, π by Machin's formula

            def atan_inv(n):
                total, k, power = decimal.Decimal(0), 0, one / n
                while power > decimal.Decimal(10) ** -(ctx.prec + 2):
                    total += (-1) ** k * power / (2 * k + 1)
                    power, k = power / (n * n), k + 1
                return total

            gamma, b = (16 * atan_inv(5) - 4 * atan_inv(239)).sqrt(), one / 2
        else:
            gamma, b = one, one
        while b < a + 1:  # Γ(b + 1) = b Γ(b), up to Γ(a + 1)
            gamma, b = gamma * b, b + 1
        term, total, n = one / gamma, decimal.Decimal(0), 0
        while term > total * decimal.Decimal(10) ** -(ctx.prec + 2):
            total += term
            n += 1
            term = term * y / (a + n)
        return float(one - y**a * (-y).exp() * total)


@pytest.mark.parametrize("dof", [1, 2, 3, 16, 17, 101, 400])
def test_chi2_sf_against_exact_decimal_arithmetic(dof):
    """The level test's p-value. Each term is exp(E) with |E| <= x/2 + dof/2 |ln(x/2)| +
    lgamma(dof/2 + 1), whose round-off eps|E| is the term's relative error; the terms are
    positive, so the sum's relative error is that bound, times a few (the sum, erfc). The
    oracle is exact to the last digit (`_chi2_sf_decimal`); scipy's `chi2.sf` is not:
    it is 2.6e-14 off at x = 2 for one degree of freedom."""
    for x in (1e-8, 0.01, 0.5, 1.0, 2.0, 3.0, dof - 0.5, dof, dof + 5.0, 2.0 * dof, 5.0 * dof + 50):
        e = x / 2 + dof / 2 * abs(math.log(x / 2)) + math.lgamma(dof / 2 + 1)
        rtol = 4 * np.finfo(float).eps * (e + 1.0)
        np.testing.assert_allclose(chi2_sf(float(x), dof), _chi2_sf_decimal(x, dof), rtol=rtol)
    assert chi2_sf(0.0, dof) == 1.0


def test_no_pf_sweep_is_not_identified(tmp_path):
    """Compensator off and no setpoint program: one settled lock, two equations."""
    sc = build_scenario("paper", duration_s=4.0, noise=False, compensation=False)
    rec = _record(tmp_path, sc, 0, "flat")
    with pytest.raises(NotIdentified, match="two or more phases"):
        fit_closed_loop(rec)
    assert main(["fit", str(tmp_path / "flat.csv")]) == 6


@pytest.mark.slow
def test_fit_of_a_device_unlike_the_default(tmp_path, capsys):
    """The issue's acceptance case, through the CLI as a user runs it (statistical, on
    the scenario's 24 s: slow).

    fx +0.7 Hz, Q −20 %, delay +1.1 µs, a new seed, the truth stripped from the sidecar:
    f within 2 mHz, Q within 0.5 %, φe within 0.02°, each within 4 reported σ.
    """
    from gyrojax.telemetry import telemetry_sidecar

    sc = build_scenario("pf-sweep")  # the sidecar `simulate --scenario pf-sweep` writes
    meta = telemetry_sidecar(sc.params, sc.config, seed=0, scenario=sc.name)
    del meta["truth"]
    meta["resonator"]["fx_hz"] += 0.7
    meta["resonator"]["Qx"] *= 0.8
    meta["electronics"]["loop_delay_s"] += 1.1e-6
    meta["simulation"]["seed"] = 977
    (tmp_path / "device.json").write_text(json.dumps(meta))
    dev = tmp_path / "dev"
    like = ["simulate", "closed-loop", "--like", str(tmp_path / "device.json")]
    assert main([*like, "--out", str(dev)]) == 0
    written = json.loads((tmp_path / "dev.json").read_text())
    truth = written.pop("truth")  # written afresh from the edited configuration
    assert truth["f_hz"] == pytest.approx(meta["resonator"]["fx_hz"], abs=1e-9)
    (tmp_path / "dev.json").write_text(json.dumps(written))  # stripped for the fit
    out = tmp_path / "fit.json"
    # The default covariance: the linearised loop's.
    assert main(["fit", str(tmp_path / "dev.csv"), "--json", str(out)]) == 0
    fit = json.loads(out.read_text())
    assert fit["model"] == "closed-loop" and fit["converged"]
    assert fit["quality"]["covariance"] == "linearised"
    p = fit["parameters"]
    err = {k: p[k]["value"] - truth[k] for k in ("f_hz", "Q", "loop_delay_s", "phase_delay_deg")}
    assert abs(err["f_hz"]) < 2e-3
    assert abs(err["Q"]) < 5e-3 * truth["Q"]
    assert abs(err["phase_delay_deg"]) < 0.02
    for k, e in err.items():
        assert abs(e) < 4 * p[k]["std"], (k, e, p[k]["std"])
    assert "closed-loop telemetry" in capsys.readouterr().out


@pytest.mark.slow
def test_device_far_from_the_controller_centre_fits_to_round_off(tmp_path):
    """A device the controller was not designed for, noise off and an ideal ADC (a fit
    of the scenario's 24 s: slow).

    fx 5.4 Hz below the controller's centre, Q +48 %, delay 3.4 µs: the PLL pulls in
    through −85° of phase error with the AGC at its limit. The recording is the model's
    own output, so the fit must return the truth to round-off (the fit stops at 1e-8 of
    each channel's spread, `ROUNDOFF`; the chain's round-off is ~1e-10): |ΔQ/Q| < 1e-8.
    With the acquisition fitted as well, this case stopped at a local minimum with
    ΔQ/Q = −1.5e-4 (12 reported σ at noise on), which is why the fit starts at lock.
    """
    from gyrojax.telemetry import telemetry_sidecar

    # The scenario's 24 s (3 s dwells): where the local minimum was found (the 8 s
    # sweep, with its shorter dwells, happens to miss it).
    sc = build_scenario("pf-sweep", noise=False)
    meta = telemetry_sidecar(sc.params, sc.config, seed=0, scenario=sc.name)
    meta["resonator"].update(fx_hz=meta["resonator"]["fx_hz"] - 5.38, Qx=12000.0)
    meta["electronics"]["loop_delay_s"] = 3.4e-6
    meta["controller"]["adc_bits"] = None
    (tmp_path / "far.json").write_text(json.dumps(meta))
    stem = tmp_path / "far_run"
    assert (
        main(["simulate", "closed-loop", "--like", str(tmp_path / "far.json"), "--out", str(stem)])
        == 0
    )
    truth = json.loads(stem.with_suffix(".json").read_text())["truth"]
    rec = read_telemetry(f"{stem}.csv")
    r = fit_closed_loop(rec)
    assert r.value("Q") == pytest.approx(truth["Q"], rel=1e-8)
    # f: 1e-8 of the locked frequency's ~0.1 Hz spread over the setpoints.
    assert r.value("f_hz") == pytest.approx(truth["f_hz"], abs=1e-9)
    assert r.value("loop_delay_s") == pytest.approx(truth["loop_delay_s"], rel=1e-8)
    assert r.value("gain") == pytest.approx(truth["gain"], rel=1e-8)
    assert r.quality.fit_from_s > 1.0  # the acquisition (|phase error| > 2°) is not fitted


@pytest.mark.slow
def test_linearised_covariance_agrees_with_simulated_runs(short_recording):
    """The default (linearised) std against 32 simulated noise runs' on one recording.

    The linearised covariance has no sampling error (the adjoint's Gram matrix; its κ
    from 4 probes scatters the std by ~1/√(4·N/ℓ), a few %). The simulated one is a
    second moment over K = 32 runs of Gaussian scores: its variance has relative std
    √(2/K) = 0.25, its std ~0.125 (delta method). Four parameters at 3.3 of those
    (two-sided 1e-3 each): |std_lin/std_sim − 1| ≤ 0.41. The Q–gain and f–τ pairs are
    correlated at ~0.95 and ~−0.88: a correlation estimated from K runs scatters by
    (1 − ρ²)/√K, ≤ 0.04 there, so they must agree within 3.3 of it, 0.15.
    """
    names = ("f_hz", "Q", "loop_delay_s", "gain")
    lin = fit_closed_loop(short_recording)
    assert lin.quality.covariance == "linearised" and lin.quality.noise_runs == 0
    # The point estimate recorded before the solver moved onto optimistix (the case
    # fitted this recording with simulated noise runs: the covariance does not move it).
    assert_matches_reference("closed_loop_pf_8s", summary(lin))
    start = DriveMode(*(lin.value(n) for n in names))
    sim = fit_closed_loop(short_recording, covariance="simulated", start=start)
    assert sim.quality.covariance == "simulated" and sim.quality.noise_runs == 32
    ratio = np.array([lin.std(n) / sim.std(n) for n in names])
    assert np.all(np.abs(ratio - 1) <= 0.41), ratio
    at = list(lin.names).index

    def rho(r, a, b):
        c = np.asarray(r.covariance)
        return c[at(a), at(b)] / np.sqrt(c[at(a), at(a)] * c[at(b), at(b)])

    for a, b in (("Q", "gain"), ("f_hz", "loop_delay_s")):
        assert abs(rho(sim, a, b)) > 0.8, (a, b, rho(sim, a, b))
        assert abs(rho(lin, a, b) - rho(sim, a, b)) <= 0.15, (a, b, rho(lin, a, b), rho(sim, a, b))
    # The same point estimate either way (the covariance does not move the fit).
    for n in names:
        assert abs(lin.value(n) - sim.value(n)) < 0.1 * lin.std(n)


def test_unknown_covariance_is_refused(short_recording):
    with pytest.raises(ValueError, match="covariance must be one of"):
        fit_closed_loop(short_recording, covariance="bootstrap")


@pytest.mark.slow
def test_coverage_over_seeds(short_sweep, tmp_path):
    """The reported std are honest: 20 seeds of the short pf-sweep.

    Every error within 4σ; per quantity, the count within 1σ and 2σ inside the central
    99.9 % binomial interval of 20 draws at 68.3 % and 95.4 %. The covariance is the
    CLI's default, each fit's own linearised covariance (no sampling error; the
    simulated runs' coverage was checked this way with 32 runs shared by the seeds).
    """
    truth = truth_block(short_sweep.params, short_sweep.config)
    names = ("f_hz", "Q", "loop_delay_s", "gain", "phase_delay_deg")
    start, z = None, []
    for seed in range(100, 120):
        rec = _record(tmp_path, short_sweep, seed, f"s{seed}")
        # Seeds after the first start from the first one's estimate, ~1σ from their own
        # optimum: two Jacobians instead of three, and the same estimator (the fit ends
        # at a Gauss–Newton step under 0.1σ whatever the start; the P-F start is tested
        # by the acceptance case above).
        r = fit_closed_loop(rec, start=start)
        if start is None:
            start = DriveMode(*(r.value(n) for n in ("f_hz", "Q", "loop_delay_s", "gain")))
        assert r.quality.covariance == "linearised"
        z.append([(r.value(n) - truth[n]) / r.std(n) for n in names])
    z = np.abs(np.asarray(z))
    assert np.all(z < 4.0), z.max(axis=0)
    for k, p in ((1.0, 0.683), (2.0, 0.954)):
        lo, hi = binom.interval(0.999, len(z), p)
        inside = np.sum(z < k, axis=0)
        assert np.all((inside >= lo) & (inside <= hi)), (k, inside, lo, hi)


def test_like_resimulates_the_sidecar_exactly(short_recording, tmp_path):
    """`--like` reruns what the sidecar says, bit for bit (CSV text), truth ignored."""
    side = json.loads(short_recording.path.with_suffix(".json").read_text())
    side["truth"] = {"f_hz": -1.0}  # ignored on input
    (tmp_path / "in.json").write_text(json.dumps(side))
    out = tmp_path / "again"
    like = ["simulate", "closed-loop", "--like", str(tmp_path / "in.json")]
    assert main([*like, "--out", str(out)]) == 0
    assert (tmp_path / "again.csv").read_text() == short_recording.path.read_text()
    again = json.loads((tmp_path / "again.json").read_text())
    assert again["truth"]["f_hz"] == pytest.approx(side["resonator"]["fx_hz"], abs=1e-9)
    # --scenario does not combine with --like: a usage error.
    assert main([*like, "--scenario", "paper", "--out", str(out)]) == 2


def test_old_sidecars_read_with_setpoint_zero(short_recording):
    """A sidecar from before the setpoint program holds φs = 0 throughout."""
    from gyrojax.telemetry import config_from_telemetry_sidecar

    meta = json.loads(short_recording.path.with_suffix(".json").read_text())
    for k in ("phase_setpoint_times_s", "phase_setpoint_deg"):
        del meta["controller"][k]
    _, params = config_from_telemetry_sidecar(meta, "old.json")
    np.testing.assert_array_equal(np.asarray(params.environment.phase_setpoint_deg), [0.0])
    meta["controller"]["phase_setpoint_times_s"] = [0.0, 1.0]
    meta["controller"]["phase_setpoint_deg"] = [0.0]
    from gyrojax.errors import RecordingError

    with pytest.raises(RecordingError, match="controller.phase_setpoint"):
        config_from_telemetry_sidecar(meta, "bad.json")


def test_rows_at_a_loop_limit_are_found(short_recording):
    """The fit notes fitted rows where the AGC sits at its drive limit or the PLL at its
    range (there the model is not smooth in θ): found by row, none in a normal sweep."""
    from fitting.closed_loop.fit import _rows_at_a_limit

    window = slice(100, None)
    assert _rows_at_a_limit(short_recording, window).size == 0

    class Clipped:
        params, path = short_recording.params, short_recording.path

        def __getitem__(self, name):
            col = np.array(short_recording[name], float)
            if name == "drive_amplitude":
                col[5000:5010] = float(self.params.controller.drive_limit)
            return col

    assert np.array_equal(_rows_at_a_limit(Clipped(), window), np.arange(4900, 4910))


def test_covariance_programs_compile_before_they_run(caplog):
    """`compile_linearised_noise` at one θ compiles what `linearised_noise` and
    `sweep_states` then run at another: the fit's covariance, compiled during its solve,
    compiles nothing after it.

    The shortest pf-sweep (6.5 s), of its own: no other test has compiled its programs.
    """
    import logging

    from fitting.closed_loop.model import (
        compile_linearised_noise,
        linearised_noise,
        sweep_states,
    )

    sc = build_scenario("pf-sweep", duration_s=6.5)
    model = ClosedLoopModel(sc.params, sc.config, ParameterReference.of(_truth_device(sc)))
    compile_linearised_noise(model, sc.config, np.zeros(4), 4, seed=5)
    theta = np.array([1e-7, -1e-4, 1e-3, 2e-4])
    u = np.ones((4, len(model.channels), model.config.n_rows))
    with jax.log_compiles(), caplog.at_level(logging.DEBUG):
        mean, real, _ = linearised_noise(model, sc.config, theta, 4, seed=5)
        states = sweep_states(model, theta)
        *_, gram = linearised_noise(model, sc.config, theta, 0, cotangents=u, states=states)
    compiled = [r.getMessage() for r in caplog.records if r.getMessage().startswith("Compiling")]
    assert compiled, "no compilation was logged: the check below would be vacuous"
    names = ("linear_realisations", "block_states", "noise_gram")
    assert not [c for c in compiled if any(f"jit({n})" in c for n in names)], compiled
    assert real.shape == (4, len(model.channels), model.config.n_rows) and gram.shape == (4, 4)
