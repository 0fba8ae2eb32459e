r"""The loop's linear response to its noise sources, by forward and adjoint sweeps.

About a noise-free run the channels move by $e = L w$, $w$ the per-sample additive
noise (force per unit mass on x, y; measurement LSB on x, y; `noise_variances`, the
ADC's rounding as uniform noise of LSB²/12). `noise_gram` gives the Gram matrix
$U L \Sigma_w L^\top U^\top$ of cotangents $U$ on the channels exactly, by an adjoint
sweep (pulled back by `adjoint.control_block_adjoint` from the block states a primal
sweep stored, memory O(rows)); `linear_realisations`
gives $L w_k$ for random $w_k$ at $\Sigma_w$, by forward tangents. docs/design.md §15.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from .. import _x64  # noqa: F401
from .adjoint import control_block_adjoint
from .config import LoopConfig
from .params import DEG, LoopParams
from .plant import block_kernels_at_rate, effective_resonator, environment_rate_dps
from .run import (
    RowCarry,
    noise_sigma,
    row_inputs,
    row_step,
    row_telemetry,
    run_constants,
    splitmix64,
    start_groups,
)
from .step import (
    REG_FREQ,
    REG_PHASE,
    BlockInputs,
    LoopState,
    block_carriers,
    control_block,
    initial_state,
)

ROUNDING_VARIANCE_LSB2 = 1.0 / 12.0
"""Variance of rounding to integer LSB, the error uniform on ±½ LSB."""

ADJOINT_UNROLL = 1
"""The adjoint sweep's scan of a row's block transposes, not unrolled: unrolled, the
program holds a copy of the block adjoint per block of the row (half its kernels, twice
its compile time) and runs no faster (docs/design.md §15)."""


def linear_noise_supported(config: LoopConfig) -> str | None:
    """Why the linear response cannot stand for `config`'s noise (None: it can).

    It carries the force, pick-off and rounding noise; the delay drift (with
    `time_varying_plant`) and the rate noise are not inputs of a constant-plant row.
    """
    if not config.noise:
        return "the recording has no noise"
    if config.time_varying_plant:
        return "a time-varying plant (its delay drift is not a per-sample input)"
    if config.rate_noise:
        return "rate noise (bias instability, rate random walk)"
    return None


@functools.partial(jax.jit, static_argnums=1)
def noise_variances(params: LoopParams, config: LoopConfig):
    """Per-sample variances (4,) of the additive noise of a run of `config` at T(0).

    Force per unit mass on x, y ((m/s²)²) and measurement on x, y (LSB²: pick-off
    noise, plus `ROUNDING_VARIANCE_LSB2` when `config.adc_bits` rounds).
    """
    rc = run_constants(params, config.with_(noise=False), jax.random.PRNGKey(0))
    res = effective_resonator(params, rc.temperature0_c)
    var = noise_sigma(params, config, res, rc.temperature0_c, rc.step.adc_gain) ** 2
    if config.adc_bits is not None:
        var = var + jnp.array([0.0, 0.0, ROUNDING_VARIANCE_LSB2, ROUNDING_VARIANCE_LSB2])
    return var


def _check_noise_free(config: LoopConfig) -> None:
    if config.noise or config.time_varying_plant:
        raise ValueError("the linear noise response needs a noise-free, constant-plant config")


def _row_kernels(rc, g0, omega, config):
    """The block kernels of a row at rate `omega`: the start's, unless the rate moved."""
    return jax.lax.cond(
        omega == g0.omega,
        lambda: g0.kernels,
        lambda: block_kernels_at_rate(rc.plant0, omega, config),
    )


def _rows(params, config, channels):
    """The constant-plant run as `row(state, noise, n) -> (state, channels)` and its start."""
    _check_noise_free(config)
    rc = run_constants(params, config, jax.random.PRNGKey(0))
    g0 = start_groups(rc, config, initial_state(params, config))
    env = params.environment
    row_s = config.decimation * config.sample_period_s

    def row(state, noise, n):
        omega = environment_rate_dps(env, config, n * row_s) * DEG
        carry = RowCarry(
            state, rc.plant0, _row_kernels(rc, g0, omega, config), omega, rc.loop_delay0_s,
            rc.resonator0, rc.temperature0_c,
        )  # fmt: skip
        new, tel = row_step(rc, config, False, carry, (n, jnp.zeros(()), noise))
        return new.state, jnp.stack([getattr(tel, c) for c in channels])

    return row, g0.state


def _shape(config: LoopConfig):
    dec, M = config.decimation, config.control_decimation
    return (dec // M, M, 4)


def _probe_noise(config, variances, seed, n, probes):
    """Row `n`'s probe noise (probes, dec/M, M, 4): ±σ with equal odds (Rademacher, the
    variances of `variances`), one sign per bit of the SplitMix64 words of `seed` (64
    samples a word, a 64th of the hashes of a word per sample)."""
    shape = _shape(config)
    size = probes * int(np.prod(shape))
    words = -(-size // 64)
    counter = jnp.asarray(n).astype(jnp.uint64) * np.uint64(words) + np.arange(
        words, dtype=np.uint64
    )
    bits = (splitmix64(seed, counter)[:, None] >> np.arange(64, dtype=np.uint64)) & np.uint64(1)
    sign = jnp.where(bits.reshape(-1)[:size] == 1, 1.0, -1.0)
    return jnp.sqrt(variances) * sign.reshape(probes, *shape)


@functools.partial(jax.jit, static_argnums=(1, 2, 5))
def linear_realisations(params: LoopParams, config: LoopConfig, channels, variances, seed,
                        probes: int):  # fmt: skip
    r"""The noise-free channels (C, rows) and `probes` realisations $L w_k$ of their linear
    noise response (probes, C, rows), from one run on tangent lanes.

    $w_k$ has the per-sample `variances` (4,) (`noise_variances`), ±σ with equal odds
    (second moments are what the covariance reads); `seed` a uint64. Lane $k$ of
    `tangent.closed_loop_lanes` carries zero parameter tangents (`tangents=probes`: the
    plant and row inputs built for the primal only) and the additive noise $w_k$, so it
    is the tangent-linear response at the noise-free run (lane 0). `params`, `config`:
    the noise-free run (`config.noise` False, constant plant); `channels`: `Telemetry`
    names (static).
    """
    from .tangent import closed_loop_lanes

    _check_noise_free(config)

    def noise_lanes(n):
        w = _probe_noise(config, variances, seed, n, probes)
        return jnp.moveaxis(jnp.concatenate([jnp.zeros_like(w[:1]), w]), 1, 0)

    tel, d = closed_loop_lanes(params, config, jax.random.PRNGKey(0), probes, noise_lanes)
    mean = jnp.stack([getattr(tel, c) for c in channels])
    return mean, jnp.stack([getattr(d, c) for c in channels], axis=1)


class _Sweep:
    """The constant-plant run's rows as the adjoint sweep reads them (`noise_gram`)."""

    def __init__(self, params: LoopParams, config: LoopConfig):
        _check_noise_free(config)
        self.params, self.config = params, config
        self.rc = run_constants(params, config, jax.random.PRNGKey(0))
        self.g0 = start_groups(self.rc, config, initial_state(params, config))
        self.row_s = config.decimation * config.sample_period_s

    def inputs(self, n):
        """Row `n`'s kernels and gates (`row_inputs`), as `row_step` makes them."""
        env, t0 = self.params.environment, n * self.row_s
        omega = environment_rate_dps(env, self.config, t0) * DEG
        kern = _row_kernels(self.rc, self.g0, omega, self.config)
        return (kern, *row_inputs(self.params, self.config, t0))

    def telemetry(self, n, end, reg, setpoint_deg, channels):
        """Row `n`'s channels from its end state `end` with registers `reg`."""
        rc, env = self.rc, self.params.environment
        rate_dps = environment_rate_dps(env, self.config, n * self.row_s)
        tel = row_telemetry(
            self.params, self.config, end._replace(reg=reg), n, setpoint_deg, rate_dps,
            rc.loop_delay0_s, rc.temperature0_c,
        )  # fmt: skip
        return jnp.stack([getattr(tel, c) for c in channels])

    def states(self) -> tuple[LoopState, LoopState]:
        """Every block's starting state (rows, dec/M, ...) and every row's end (rows, ...),
        without carriers (`with_carriers` recomputes them): ~60 numbers a block."""
        config = self.config
        n_blocks = config.decimation // config.control_decimation

        def row(state, n):
            kern, ref_amp, comp_gate, _, setpoint = self.inputs(n)
            inputs = BlockInputs(kern, ref_amp, comp_gate, setpoint, None)

            def body(s, _):
                return control_block(s, inputs, self.rc.step, config), s

            end, starts = jax.lax.scan(body, state, None, length=n_blocks)
            return end, (starts._replace(carrier=None), end._replace(carrier=None))

        _, out = jax.lax.scan(row, self.g0.state, jnp.arange(config.n_rows))
        return out

    def with_carriers(self, st: LoopState) -> LoopState:
        """Block states `st` (leading axis) with the carriers `block_update` made them."""
        consts, config = self.rc.step, self.config
        carrier = jax.vmap(
            lambda dds, reg: block_carriers(consts, config, dds, reg[REG_FREQ], reg[REG_PHASE])
        )(st.dds, st.reg)
        return st._replace(carrier=carrier)


@functools.partial(jax.jit, static_argnums=1)
def block_states(params: LoopParams, config: LoopConfig) -> tuple[LoopState, LoopState]:
    """The primal sweep of `noise_gram` alone: its `states`, to run beside other work."""
    return _Sweep(params, config).states()


@functools.partial(jax.jit, static_argnums=(1, 2, 6))
def noise_gram(params: LoopParams, config: LoopConfig, channels, cotangents, variances,
               seed=None, probes: int = 0, states=None):  # fmt: skip
    r"""$U L \Sigma_w L^\top U^\top$ (m, m): the covariance of $U e$ under the linear response.

    **Arguments:** `params`, `config`, `channels` as `linear_realisations`;
    `cotangents` $U$ (m, C, rows); `variances` (4,) the diagonal of $\Sigma_w$. With
    `probes` > 0 also returns $\langle L^\top U, w_k\rangle$ (m, probes) for the $w_k$
    of `linear_realisations(..., seed, probes)`: equal to $U L w_k$ (duality, a check of
    the adjoint against the forward tangents). `states`: `block_states(params, config)`,
    when already run (else the sweep runs it).

    A primal sweep stores every block's starting state but its carriers; the reverse
    sweep recomputes the carriers (`step.block_carriers`) and pulls the $m$ cotangents
    back through the blocks with `adjoint.control_block_adjoint`, accumulating the Gram
    sum row by row.
    """
    sweep = _Sweep(params, config)
    all_starts, all_ends = sweep.states() if states is None else states
    rc = sweep.rc
    m = cotangents.shape[0]
    sd = jnp.sqrt(variances)

    def backward(carry, x):
        bar, gram, cross = carry
        n, starts, end, u = x
        starts = sweep.with_carriers(starts)
        kern, ref_amp, comp_gate, setpoint_deg, setpoint = sweep.inputs(n)
        _, pullback = jax.vjp(
            lambda reg: sweep.telemetry(n, end, reg, setpoint_deg, channels), end.reg
        )
        bar = bar._replace(reg=bar.reg + jax.vmap(pullback)(u)[0])
        integ_next = jnp.concatenate([starts.integ[1:], end.integ[None]])
        K = kern.matrix

        def body(b, x):
            s, integ = x
            return control_block_adjoint(
                s, integ, b, K, ref_amp, comp_gate, setpoint, rc.step, config
            )

        bar, ct_w = jax.lax.scan(
            body, bar, (starts, integ_next), reverse=True, unroll=ADJOINT_UNROLL
        )
        ct_w = jnp.moveaxis(ct_w, 1, 0).reshape(m, -1)  # (m, dec/M * M * 4), as the probes
        a = ct_w * jnp.tile(sd, ct_w.shape[1] // 4)
        if probes:
            w = _probe_noise(config, variances, seed, n, probes).reshape(probes, -1)
            cross = cross + ct_w @ w.T
        return (bar, gram + a @ a.T, cross), None

    bar0 = jax.tree.map(lambda a: jnp.zeros((m, *a.shape), a.dtype), sweep.g0.state)
    bar0 = bar0._replace(carrier=jnp.zeros((m, 4)))  # in phase (`adjoint.phase_pullback`)
    init = (bar0, jnp.zeros((m, m)), jnp.zeros((m, probes)))
    u_rows = jnp.moveaxis(cotangents, 2, 0)  # (rows, m, C)
    xs = (jnp.arange(config.n_rows), all_starts, all_ends, u_rows)
    (_, gram, cross), _ = jax.lax.scan(backward, init, xs, reverse=True)
    gram = 0.5 * (gram + gram.T)
    return (gram, cross) if probes else gram


@functools.partial(jax.jit, static_argnums=(1, 2))
def driven_channels(params: LoopParams, config: LoopConfig, channels, noise):
    """The channels (C, rows) of the noise-free run with the additive `noise` given.

    `noise`: (rows, dec/M, M, 4), each row's `step_noise` (force per unit mass on x, y,
    measurement LSB on x, y). Differentiable in `noise` (forward and reverse): the map
    whose derivative `noise_gram` and `linear_realisations` propagate.
    """
    row, state0 = _rows(params, config, channels)

    def one(state, x):
        n, w = x
        return row(state, w, n)

    _, ch = jax.lax.scan(one, state0, (jnp.arange(config.n_rows), noise))
    return ch.T


def drawn_noise(params: LoopParams, config: LoopConfig, key):
    """The additive noise (rows, dec/M, M, 4) a run of `config` (with noise) draws from `key`.

    The same numbers `run_closed_loop(params, config, key)` adds (`step_noise`), for a
    constant plant.
    """
    from .run import step_noise

    rc = run_constants(params, config, key)

    def one(n):
        key_n = jax.random.fold_in(rc.key_rows, n) if config.noise_generator == "threefry" else n
        return step_noise(rc, config, rc.resonator0, rc.temperature0_c, key_n)

    return jax.vmap(one)(jnp.arange(config.n_rows))
