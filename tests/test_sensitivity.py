"""Derivatives of a sweep fit in its recording and its design, through the solve itself.

Oracles: exact equivariances of the least-squares fit (scaling every row scales the gain
and nothing else; the rows are linear in amplitude × gain), and central differences of
re-solves (`fitting.solver.solve` at a tight tolerance) in single rows and in the
demodulator phase.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

import fitting
from fitting.solver import solve
from fitting.sweep.model import recording_rows
from fitting.sweep.sensitivity import QUANTITIES, _design_tangents, sweep_sensitivity
from gyrojax import Chirp, DriveMode, SweepConfig
from gyrojax.params import phase_delay_deg
from gyrojax.synthetic import synthesize_sweep

CONFIG = SweepConfig(Chirp(3420.0, 3455.0, 1.0), adc_bits=20)
DEVICE = DriveMode(3437.0, 400.0, 3e-6, 1e10)


@pytest.fixture(scope="module")
def case():
    fitter = fitting.TimeDomainFitter(CONFIG)
    rec = synthesize_sweep(DEVICE, CONFIG, 3.0, seed=3)
    fit = fitting.fit_sweep(rec, fitter=fitter)
    problem = fitter.problem(recording_rows(rec), fit.device, rec.freq_hz)
    return rec, fit, problem, sweep_sensitivity(rec, fit, fitter)


@eqx.filter_jit
def _resolved(problem):
    # Solved far past the fit's 0.1 σ (1e-5 σ: above the whitened round-off's jitter of
    # the Gauss–Newton step), so re-solves differ by their data alone.
    out = solve(problem, atol=1e-5)
    device, _ = problem.device(out.theta)
    phi = phase_delay_deg(device.f_hz, device.loop_delay_s, CONFIG.sample_rate_hz)
    return jnp.stack([device.f_hz, device.Q, device.loop_delay_s, phi, device.gain])


@pytest.mark.slow
def test_scaling_the_rows_scales_only_the_gain(case):
    rec, fit, _, sens = case
    d = np.stack([rec.d_i, rec.d_q], axis=1)
    effect = np.array([sens.row_effect(n, d) for n in QUANTITIES])
    # θ̂(λd) has gain λĝ and the rest unchanged, exactly: d/dλ at λ = 1 is (0, …, ĝ).
    gain = fit.value("gain")
    np.testing.assert_allclose(effect[-1], gain, rtol=1e-8)
    # The others vanish to the round-off of a sum of 4000 terms of the derivative's size
    # times the rows' size (~1e-12 of the fitted std at most).
    for i, name in enumerate(QUANTITIES[:-1]):
        assert abs(effect[i]) <= 1e-3 * fit.std(name), name


@pytest.mark.slow
def test_amplitude_moves_the_gain_only(case):
    _, fit, _, sens = case
    # Rows ∝ a·g: ∂ĝ/∂a = -ĝ/a (a = 1), nothing else moves.
    amp = sens.design["amplitude"]
    np.testing.assert_allclose(amp[-1], -fit.value("gain") / CONFIG.stimulus.amplitude, rtol=1e-8)
    for i, name in enumerate(QUANTITIES[:-1]):
        assert abs(amp[i]) <= 1e-3 * fit.std(name), name


@pytest.mark.slow
def test_row_derivatives_match_central_differences(case):
    _, fit, problem, sens = case
    base = np.asarray(_resolved(problem))
    # h = 3 LSB in one row moves f̂ by ~0.1 σ: far above the re-solves' 1e-5 σ, while
    # the fit stays linear in the data to ~1e-3 (the curvature scale is > 100 σ).
    h = 3.0
    for row, ch in ((150, 0), (480, 1)):
        ups = []
        for s in (1.0, -1.0):
            data = problem.data.at[row, ch].add(s * h)
            ups.append(np.asarray(_resolved(eqx.tree_at(lambda p: p.data, problem, data))))
        fd = (ups[0] - ups[1]) / (2 * h)
        ad = sens.rows[:, row, ch]
        scale = np.array([fit.std(n) for n in QUANTITIES]) / h  # a 1σ move per h
        # Slack: 1e-3 of a 1σ-per-h derivative (the re-solves' 1e-5 σ over h, with margin).
        assert np.all(np.abs(ad - fd) <= 1e-2 * np.abs(fd) + 1e-3 * scale), (row, ad, fd)
        assert np.all(np.isfinite(base))


@pytest.mark.slow
def test_demodulator_phase_derivative_matches_central_differences(case):
    _, fit, problem, sens = case
    tangent = _design_tangents(problem)["demod_phase_deg"]
    delta = 1e-3  # degrees: φe moves by ~1e-3°, ~40 σ; the fit stays linear far beyond
    ups = []
    for s in (1.0, -1.0):
        moved = jax_tree_add(problem, tangent, s * delta)
        ups.append(np.asarray(_resolved(moved)))
    fd = (ups[0] - ups[1]) / (2 * delta)
    # Each re-solve ends within 1e-5 σ: the difference carries up to 2e-5 σ / 2δ of error
    # per quantity (1e-2 σ per degree); 1e-3 relative covers the tangent's second order.
    std = np.array([fit.std(n) for n in QUANTITIES])
    ad = sens.design["demod_phase_deg"]
    assert np.all(np.abs(ad - fd) <= 1e-3 * np.abs(fd) + 1e-5 * std / delta), (ad, fd)
    # A phase offset of the references is nearly a loop-phase offset (not exactly: a delay
    # gives a phase proportional to frequency across the band).
    assert sens.design["demod_phase_deg"][3] == pytest.approx(1.0, abs=1e-3)


def jax_tree_add(problem, tangent, step):
    import jax

    dyn, static = eqx.partition(problem, eqx.is_inexact_array)
    tdyn, _ = eqx.partition(tangent, eqx.is_inexact_array)
    moved = jax.tree_util.tree_map(lambda x, t: x + step * t, dyn, tdyn)
    return eqx.combine(moved, static)
