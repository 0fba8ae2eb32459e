"""Forward mode through `run_closed_loop`: `jax.jacfwd`, `vmap` of `jvp`, the tangent lanes.

Oracles: JAX's own forward mode of the primal scan (`jax.jvp` of `run._run`, which does
not use the lanes) and central finite differences of the simulator.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gyrojax.loop import closed_loop_jvp, run_closed_loop
from gyrojax.loop.run import _run
from gyrojax.scenario import build_scenario

DRIVE = (
    lambda q: q.resonator.fx_hz,
    lambda q: q.resonator.Qx,
    lambda q: q.electronics.loop_delay_s,
    lambda q: q.electronics.dac_gain_x,
)
"""The leaves the closed-loop fit moves (f, Q, τ, gain)."""


@pytest.fixture(scope="module")
def case():
    sc = build_scenario("pf-sweep", duration_s=6.5, noise=False)
    cfg = sc.config.with_(duration_s=0.4, adc_bits=None)
    return sc.params, cfg, jax.random.PRNGKey(0)


def _basis(params, leaves, scales):
    zero = jax.tree.map(jnp.zeros_like, params)
    ts = [eqx.tree_at(f, zero, jnp.asarray(s, float)) for f, s in zip(leaves, scales, strict=True)]
    return jax.tree.map(lambda *a: jnp.stack(a), *ts)


def test_lanes_match_jax_forward_mode(case):
    """`closed_loop_jvp` (lanes) against `vmap(jax.jvp)` of the primal scan, 4 directions.

    Both differentiate the same arithmetic; they differ in summation order (one GEMM
    over lanes against separate products), so they agree to round-off grown over the
    run: measured ~1e-10 of each derivative's size; 1e-8 leaves room for other CPUs.
    """
    params, cfg, key = case
    scales = (1.0, float(params.resonator.Qx), 1e-6, float(params.electronics.dac_gain_x))
    T = _basis(params, DRIVE, scales)

    def plain(p, t):
        run = lambda q: _run(q, cfg, key, batched=False)  # noqa: E731
        return jax.vmap(lambda x: jax.jvp(run, (p,), (x,)), out_axes=(None, 0))(t)

    tel0, d0 = jax.jit(plain)(params, T)
    tel1, d1 = jax.jit(lambda p, t: closed_loop_jvp(p, cfg, key, t))(params, T)
    for c in ("drive_freq_hz", "drive_amplitude", "d_i", "d_q", "rate_out", "quad_out"):
        a, b = np.asarray(getattr(d0, c)), np.asarray(getattr(d1, c))
        size = np.max(np.abs(a), axis=1, keepdims=True)
        assert np.all(size > 0), c
        assert np.max(np.abs(a - b) / size) < 1e-8, c
        p0, p1 = np.asarray(getattr(tel0, c)), np.asarray(getattr(tel1, c))
        assert np.max(np.abs(p0 - p1)) <= 1e-9 * np.max(np.abs(p0)), c


def test_jacfwd_and_vmap_of_jvp_through_run_closed_loop(case):
    """`jax.jacfwd` and `vmap(jax.jvp)` of `run_closed_loop` itself (through its
    `custom_vmap` rule, which broke `jacfwd` before): the lanes' numbers."""
    params, cfg, key = case

    def d_i(x):
        p = eqx.tree_at(lambda q: (q.resonator.fx_hz, q.resonator.Qx), params, (x[0], x[1]))
        return run_closed_loop(p, cfg, key).d_i

    x0 = jnp.stack([params.resonator.fx_hz, params.resonator.Qx])
    jac = np.asarray(jax.jit(jax.jacfwd(d_i))(x0))  # (rows, 2)
    T = _basis(params, DRIVE[:2], (1.0, 1.0))
    _, ref = closed_loop_jvp(params, cfg, key, T)
    ref = np.asarray(ref.d_i).T
    np.testing.assert_allclose(jac, ref, rtol=0, atol=1e-9 * np.max(np.abs(ref)))
    vj = jax.jit(
        jax.vmap(lambda t: jax.jvp(d_i, (x0,), (t,))[1])  # one tangent per direction
    )(jnp.eye(2))
    np.testing.assert_allclose(np.asarray(vj).T, ref, rtol=0, atol=1e-9 * np.max(np.abs(ref)))


def test_jacfwd_against_central_differences(case):
    """`jax.jacfwd` of `run_closed_loop` against central differences of it.

    Along the sense mode's frequency and the FTR's integral gain, which the drive
    loops do not see: the acquisition's discrete events (the AGC leaving its limit, the
    lock detector) do not move with them, so the run is smooth and a difference
    quotient is a derivative from rest on. Tolerance as in
    tests/test_closed_loop_fit.py: the truncation error of D(h/2) is ~|D(h) - D(h/2)|/3,
    the round-off 2ε/h with ε the run's own round-off (measured as the departure from
    linearity at a tiny step); both must stay below 1e-3 of the derivative.
    """
    params, cfg, key = case
    leaves = (lambda q: q.resonator.fy_hz, lambda q: q.controller.ftr_ki)
    x0 = jnp.stack([params.resonator.fy_hz, params.controller.ftr_ki])

    @jax.jit
    def run(x):
        p = eqx.tree_at(lambda q: (leaves[0](q), leaves[1](q)), params, (x[0], x[1]))
        tel = run_closed_loop(p, cfg, key)
        return jnp.stack([tel.rate_out, tel.quad_out])

    jac = np.asarray(jax.jit(jax.jacfwd(run))(x0))  # (2, rows, 2)
    y = np.asarray(run(x0))
    for i, h in enumerate((1e-2 * 1.0, 1e-3 * float(x0[1]))):
        e = np.zeros(2)
        e[i] = h

        def central(s, e=e, h=h):
            return (np.asarray(run(x0 + s * e)) - np.asarray(run(x0 - s * e))) / (2 * s * h)

        d1, d2 = central(1.0), central(0.5)
        tiny = 1e-5
        eps = np.max(np.abs(np.asarray(run(x0 + tiny * e)) - y - tiny * h * jac[..., i]), 1)
        for c in range(2):
            allowance = np.max(np.abs(d1[c] - d2[c])) / 3 + 4 * eps[c] / h
            size = np.max(np.abs(jac[c, :, i]))
            assert size > 0 and allowance < 1e-3 * size, (i, c, allowance, size)
            assert np.max(np.abs(jac[c, :, i] - d2[c])) <= allowance, (i, c)
