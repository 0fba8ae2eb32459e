"""The loop's linear noise response (`gyrojax.loop.noise_response`) against its oracles.

Oracles: the simulator itself (the noise a run draws, re-injected), central differences
along that noise (the tangent-linear response), JAX's own reverse mode of the whole
run (the row-by-row adjoint sweep and its Gram sum) and of a few blocks (the block's
hand-written transpose), duality $\\langle U, Lw\\rangle =
\\langle L^\\top U, w\\rangle$ (the adjoint against the forward tangents).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fitting.closed_loop.model import ClosedLoopModel, noise_realisations
from fitting.parameters import RESONATOR, ParameterReference
from gyrojax.loop.adjoint import control_block_adjoint, phase_pullback
from gyrojax.loop.noise_response import (
    block_states,
    drawn_noise,
    driven_channels,
    linear_noise_supported,
    linear_realisations,
    noise_gram,
    noise_variances,
)
from gyrojax.loop.run import row_inputs, run_constants, start_groups
from gyrojax.loop.step import BlockInputs, control_block, initial_state
from gyrojax.params import DriveMode
from gyrojax.scenario import build_scenario
from gyrojax.telemetry import truth_block

SECONDS = 0.6
"""The pf-sweep's configuration cut to 0.6 s (600 rows, through the acquisition from
rest: the PLL locks and the AGC leaves its limit inside it)."""


@pytest.fixture(scope="module")
def case():
    sc = build_scenario("pf-sweep")
    cfg = sc.config.with_(duration_s=SECONDS, adc_bits=None)
    t = truth_block(sc.params, cfg)
    dev = DriveMode(t["f_hz"], t["Q"], t["loop_delay_s"], t["gain"])
    ref = ParameterReference.of(dev)
    model = ClosedLoopModel(sc.params, cfg, ref)
    theta = RESONATOR.from_device(dev, ref)
    params = model.params_at(theta)
    key = jax.random.PRNGKey(5)
    return model, cfg, theta, params, key, drawn_noise(params, cfg, key)


@pytest.mark.slow
def test_driven_run_reproduces_the_simulated_noise(case):
    """The drawn noise re-injected as an input gives the simulated run's noise.

    `noise_realisations` (a run with noise, `vmap` layout, minus the noise-free run) and
    `driven_channels(w) - driven_channels(0)` are the same arithmetic up to summation
    order; both cancel signals ~1e6 x the noise (|D_I| ~ 1e3 LSB against its 1e-3 LSB
    noise), so they agree to that round-off: 1e-9 of the signal, here 1e-2 of the noise.
    """
    model, cfg, theta, params, key, w = case
    ch = model.channels
    e_sim = noise_realisations(model, cfg, theta, key[None])[0]
    e_lin = np.asarray(driven_channels(params, model.config, ch, w)) - np.asarray(
        driven_channels(params, model.config, ch, jnp.zeros_like(w))
    )
    scale = np.std(e_sim, axis=1)
    signal = np.max(np.abs(model.predict(theta)), axis=1)
    assert np.all(scale > 0)
    assert np.all(np.max(np.abs(e_lin - e_sim), axis=1) <= np.maximum(1e-2 * scale, 1e-9 * signal))


@pytest.mark.slow
def test_tangent_response_matches_central_differences(case):
    """$L w$ (forward tangents along the drawn noise) against central differences.

    D(h) = (y(hw) - y(-hw))/2h differs from Lw by c h² (third order) plus the round-off
    ε/h; D(1) is the noise itself, where the loop is linear to ~1e-4. As in the fit's
    Jacobian test: allowance |D(h) - D(h/2)|/3 + 4ε/h, ε measured as the largest
    |y(δw) - y(0) - δ Lw| at δ = 1e-5 (whose linear part is then far below round-off).
    """
    model, cfg, theta, params, key, w = case
    ch = model.channels

    def y(x):
        return np.asarray(driven_channels(params, model.config, ch, x))

    lw = np.asarray(
        jax.jvp(lambda x: driven_channels(params, model.config, ch, x), (jnp.zeros_like(w),), (w,))[
            1
        ]
    )
    y0 = y(jnp.zeros_like(w))
    delta = 1e-5
    roundoff = np.max(np.abs(y(delta * w) - y0 - delta * lw), axis=1)
    h = 1.0
    d1 = (y(h * w) - y(-h * w)) / (2 * h)
    d2 = (y(0.5 * h * w) - y(-0.5 * h * w)) / h
    size = np.max(np.abs(lw), axis=1)
    allowance = np.max(np.abs(d1 - d2), axis=1) / 3 + 4 * roundoff / (0.5 * h)
    assert np.all(allowance < 0.05 * size), (allowance, size)
    assert np.all(np.max(np.abs(lw - d2), axis=1) <= allowance), (lw - d2, allowance)


@pytest.mark.slow
def test_adjoint_gram_matches_reverse_mode_and_duality(case):
    """`noise_gram` against JAX's reverse mode of the whole run, and its probes' duality.

    $g_i = \\nabla_w \\langle U_i, y(w)\\rangle$ at 0 by `jax.grad` of `driven_channels`
    (one reverse pass of the whole scan, the pullbacks stored): $\\sum_k \\sigma_k^2 g_{ik}
    g_{jk}$ is the Gram matrix. Both are float64 sums of the same products in other
    orders: 1e-9 of the diagonal's scale. Duality: $\\langle L^\\top U, w_k\\rangle$ from
    the adjoint sweep equals $U L w_k$ from `linear_realisations`' tangent lanes to
    the same 1e-9 of $\\|U\\|\\|Lw_k\\|$.
    """
    model, cfg, theta, params, key, w = case
    ch = model.channels
    var = noise_variances(params, cfg)
    rows = model.config.n_rows
    u = jax.random.normal(jax.random.PRNGKey(9), (3, len(ch), rows))
    u = u * (1.0 / np.std(np.asarray(model.predict(theta)), axis=1))[None, :, None]
    seed, probes = jnp.uint64(31), 3
    gram, cross = noise_gram(params, model.config, ch, u, var, seed, probes)
    gram = np.asarray(gram)

    @jax.jit
    def grad(ui):
        return jax.grad(lambda x: jnp.sum(ui * driven_channels(params, model.config, ch, x)))(
            jnp.zeros_like(w)
        )

    g = np.stack([np.asarray(grad(ui)).reshape(-1, 4) for ui in u])
    direct = np.einsum("ink,jnk,k->ij", g, g, np.asarray(var))
    scale = np.sqrt(np.outer(np.diag(direct), np.diag(direct)))
    assert np.all(np.abs(gram - direct) <= 1e-9 * scale), (gram, direct)

    mean, real = linear_realisations(params, model.config, ch, var, seed, probes)
    real = np.asarray(real)
    # Lane 0 is the noise-free run (the fit's mean, from it): the primal's arithmetic
    # with the lanes' matrix products, equal to round-off (1e-9 of each channel's range).
    primal = np.asarray(model.predict(theta))
    span = np.ptp(primal, axis=1)[:, None]
    assert np.all(np.abs(np.asarray(mean) - primal) <= 1e-9 * span)
    forward = np.einsum("icn,kcn->ik", np.asarray(u), real)
    bound = 1e-9 * np.sqrt(np.sum(np.asarray(u) ** 2, axis=(1, 2)))[:, None]
    bound = bound * np.sqrt(np.sum(real**2, axis=(1, 2)))[None, :]
    assert np.all(np.abs(np.asarray(cross) - forward) <= bound), (cross, forward)
    # The probes carry the stated variances: their score variance is the Gram's diagonal
    # within the 3 probes' sampling error (a loose sanity bound, chi2 with 3 dof).
    assert np.all(np.mean(forward**2, axis=1) < 10 * np.diag(gram))


def test_noise_the_linear_response_does_not_carry_is_named():
    sc = build_scenario("pf-sweep")
    assert linear_noise_supported(sc.config) is None
    assert "time-varying" in linear_noise_supported(sc.config.with_(time_varying_plant=True))
    assert "rate noise" in linear_noise_supported(sc.config.with_(rate_noise=True))
    assert "no noise" in linear_noise_supported(sc.config.with_(noise=False))
    # The rounding enters as uniform noise of 1/12 LSB² on each measurement.
    p = sc.params
    v16 = np.asarray(noise_variances(p, sc.config))
    ideal = np.asarray(noise_variances(p, sc.config.with_(adc_bits=None)))
    np.testing.assert_allclose(v16 - ideal, [0, 0, 1 / 12, 1 / 12], rtol=1e-12, atol=0)


@pytest.mark.parametrize(
    ("scenario", "adc_bits", "inputs_at_s"),
    [
        ("pf-sweep", None, 0.3),
        pytest.param("pf-sweep", 16, 0.3, marks=pytest.mark.slow),
        # The compensator's path (its gate open: the row inputs of t = 25 s, after its
        # switch-on at 20 s), which a constant-plant recording with compensation on
        # sends through the linearised covariance.
        pytest.param("paper", None, 25.0, marks=pytest.mark.slow),
    ],
)
def test_block_adjoint_matches_reverse_mode(scenario, adc_bits, inputs_at_s):
    """`control_block_adjoint`, block by block, against `jax.vjp` of 5 `control_block`s.

    At a state 0.3 s into the run (locked, the AGC at work) with random cotangents on
    the last state (none on its carriers: no channel reads them), the pullbacks to the
    first state and to every block's noise. The same products summed in other orders:
    1e-9 of each field's scale. The carriers' cotangent is compared in the phase form
    the sweep carries (`phase_pullback` of $\\bar S C - \\bar C S$).
    """
    sc = build_scenario(scenario)
    cfg = sc.config.with_(duration_s=0.3, noise=False, adc_bits=adc_bits)
    rc = run_constants(sc.params, cfg, jax.random.PRNGKey(0))
    g0 = start_groups(rc, cfg, initial_state(sc.params, cfg))
    ref_amp, comp_gate, _, setpoint = row_inputs(sc.params, cfg, inputs_at_s)
    assert float(comp_gate) == (1.0 if scenario == "paper" else 0.0)
    inputs = BlockInputs(g0.kernels, ref_amp, comp_gate, setpoint, None)
    M, blocks, m = cfg.control_decimation, 5, 3

    @jax.jit
    def advance(s):
        return jax.lax.scan(
            lambda s, _: (control_block(s, inputs, rc.step, cfg), None), s, None, length=3000
        )[0]

    st = advance(g0.state)

    def chain(s, w):
        for k in range(blocks):
            s = control_block(s, inputs._replace(noise=w[k]), rc.step, cfg)
        return s

    keys = iter(jax.random.split(jax.random.PRNGKey(4), 8))
    bar = jax.tree.map(lambda a: jax.random.normal(next(keys), (m, *a.shape)), st)
    bar = bar._replace(carrier=jnp.zeros_like(bar.carrier))
    _, pullback = jax.vjp(chain, st, jnp.zeros((blocks, M, 4)))
    ref_state, ref_noise = jax.vmap(pullback)(bar)

    step = jax.jit(lambda s: control_block(s, inputs, rc.step, cfg))
    K = g0.kernels.matrix
    adjoint = jax.jit(
        lambda s, integ, b: control_block_adjoint(
            s, integ, b, K, ref_amp, comp_gate, setpoint, rc.step, cfg
        )
    )
    starts = [st]
    for _ in range(blocks):
        starts.append(step(starts[-1]))
    b = bar._replace(carrier=jnp.zeros((m, 4)))
    noise = []
    for k in reversed(range(blocks)):
        b, w = adjoint(starts[k], starts[k + 1].integ, b)
        noise.insert(0, w)
    S, C = st.carrier[0], st.carrier[1]
    psi = (ref_state.carrier[:, 0] * C - ref_state.carrier[:, 1] * S).reshape(m, -1)
    pairs = [(getattr(ref_state, f), getattr(b, f)) for f in st._fields if f != "carrier"]
    pairs += [(psi @ phase_pullback(cfg), b.carrier), (ref_noise, jnp.stack(noise, axis=1))]
    for ref, mine in pairs:
        if ref is None:
            continue
        scale = np.max(np.abs(np.asarray(ref)))
        assert np.max(np.abs(np.asarray(ref) - np.asarray(mine))) <= 1e-9 * scale
    assert np.max(np.abs(np.asarray(ref_noise))) > 0


def test_gram_from_a_separate_sweep_is_the_same(case):
    """`noise_gram` given `block_states` (the fit's two programs) against `noise_gram`
    running its own sweep (one program): the same arithmetic in the same order, so the
    same numbers bit for bit."""
    model, cfg, theta, params, key, w = case
    ch = model.channels
    var = noise_variances(params, cfg)
    u = jax.random.normal(jax.random.PRNGKey(4), (2, len(ch), model.config.n_rows))
    whole = noise_gram(params, model.config, ch, u, var)
    states = block_states(params, model.config)
    np.testing.assert_array_equal(
        noise_gram(params, model.config, ch, u, var, states=states), whole
    )
