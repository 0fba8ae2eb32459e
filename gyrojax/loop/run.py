r"""The drivers: row and group scans over `control_block`, `run_closed_loop`, the host loop.

A scan over groups of output rows (`group_step`, one plant discretisation each) of a
scan over rows (`row_step`: the rate, the switch-on gates and the noise at the row
start, then `decimation`/$M$ control blocks); the telemetry is the registers at each
row's last step. `run_closed_loop` carries a `jax.custom_batching.custom_vmap` rule
that switches `control_block` to the batched layout under `vmap`;
`iter_closed_loop_chunks` runs the same scan in chunks from the host (memory O(chunk)),
`simulate_closed_loop` concatenates them.
"""

from __future__ import annotations

import functools
from collections.abc import Iterator
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

from .. import _x64  # noqa: F401
from ..errors import ConfigError
from ..noise import (
    RateNoiseCoefficients,
    gauss_markov_coefficients,
    pickoff_sigma,
    rate_noise_coefficients,
    rate_noise_update,
    thermomechanical_force_psd,
    white_sigma,
)
from ..params import Resonator, phase_delay_deg
from .channels import Telemetry
from .config import LoopConfig
from .params import DEG, LoopParams
from .plant import (
    BlockKernels,
    DelayedPlant,
    block_kernels_at_rate,
    delayed_plant,
    device_temperature_c,
    effective_loop_delay_s,
    effective_resonator,
    environment_phase_setpoint_deg,
    environment_rate_dps,
    placeholder_kernels,
)
from .step import (
    BlockInputs,
    LoopState,
    StepConstants,
    block_carriers,
    control_block,
    initial_state,
    rate_noise_on,
    step_constants,
)

# --- row and group scans -------------------------------------------------------------


class RunConstants(NamedTuple):
    """What the row and group scans read besides their carry, built once per run.

    - `params`: the run's `LoopParams`.
    - `step`: the `StepConstants` of `control_block`.
    - `temperature0_c`: $T(0)$.
    - `resonator0`, `loop_delay0_s`, `plant0`: the device at $T(0)$ (`None` when
      `time_varying_plant`, which rebuilds them every group).
    - `drift_rho`, `drift_kick`: Gauss–Markov coefficients of the delay drift per group,
      `key_rows`, `key_drift`: the noise keys (all `None` without `noise`); with the
      "splitmix" generator `key_rows` is the run's 64-bit seed (`row_normals`).
    - `rate_noise`, `key_rate`: the rate noise's per-row update and its own stream
      (`rate_noise_normals`), with `LoopConfig.rate_noise` only (else `None`).
    """

    params: LoopParams
    step: StepConstants
    temperature0_c: Array
    resonator0: Resonator | None
    loop_delay0_s: Array | None
    plant0: DelayedPlant | None
    drift_rho: Array | None
    drift_kick: Array | None
    key_rows: Array | None
    key_drift: Array | None
    rate_noise: RateNoiseCoefficients | None = None
    key_rate: Array | None = None


RATE_NOISE_STREAM = 0x52415445
"""`fold_in(key, RATE_NOISE_STREAM)` keys the rate noise: a stream apart from the loop's
draws, which stay as they were (`key_rows`, `key_drift` = `split(key)`)."""


def run_constants(params: LoopParams, config: LoopConfig, key) -> RunConstants:
    """The `RunConstants` of one run (`key`: the noise key of `run_closed_loop`)."""
    ts = config.sample_period_s
    step = step_constants(params, config)
    temperature0 = device_temperature_c(params, config, 0.0)
    res0 = tau0 = plant0 = None
    if not config.time_varying_plant:
        res0 = effective_resonator(params, temperature0)
        tau0 = effective_loop_delay_s(params, config, temperature0, 0.0)
        plant0 = delayed_plant(res0, tau0, config)
    drift_rho = drift_kick = key_rows = key_drift = None
    if config.noise:
        nz = params.noise
        drift_rho, drift_kick = gauss_markov_coefficients(
            nz.delay_drift_s, nz.delay_drift_time_s, config.rows_per_group * config.decimation * ts
        )
        key_rows, key_drift = jax.random.split(key)
        if config.noise_generator == "splitmix":
            key_rows = jax.random.bits(key_rows, (), jnp.uint64)
    rate_noise = key_rate = None
    if rate_noise_on(config):
        row_s = config.decimation * ts
        rate_noise = rate_noise_coefficients(params.noise, config.flicker_sections, row_s)
        key_rate = jax.random.fold_in(key, RATE_NOISE_STREAM)
        if config.noise_generator == "splitmix":
            key_rate = jax.random.bits(key_rate, (), jnp.uint64)
    return RunConstants(
        params,
        step,
        temperature0,
        res0,
        tau0,
        plant0,
        drift_rho,
        drift_kick,
        key_rows,
        key_drift,
        rate_noise,
        key_rate,
    )


class RowCarry(NamedTuple):
    """The carry of `row_step`: loop state, plant, its block kernels at `omega` (rad/s)."""

    state: LoopState
    plant: DelayedPlant
    kernels: BlockKernels
    omega: Array
    loop_delay_s: Array
    resonator: Resonator
    temperature_c: Array


class GroupCarry(NamedTuple):
    """The carry of `group_step`: loop state and the block kernels at `omega` (rad/s)."""

    state: LoopState
    kernels: BlockKernels
    omega: Array


# --- the per-sample Gaussians ----------------------------------------------------------

_SPLITMIX_GAMMA = np.uint64(0x9E3779B97F4A7C15)
_SPLITMIX_MUL1 = np.uint64(0xBF58476D1CE4E5B9)
_SPLITMIX_MUL2 = np.uint64(0x94D049BB133111EB)


def splitmix64_mix(z):
    """Stafford's "Mix13" finaliser of SplitMix64: a bijection of uint64 words."""
    z = (z ^ (z >> np.uint64(30))) * _SPLITMIX_MUL1
    z = (z ^ (z >> np.uint64(27))) * _SPLITMIX_MUL2
    return z ^ (z >> np.uint64(31))


def splitmix64(seed, counter):
    r"""Word `counter` of the SplitMix64 sequence of `seed` (uint64, wrapping arithmetic).

    $z_i = \mathrm{mix}(s + (i+1)\gamma)$ (Steele, Lea & Flood 2014,
    `java.util.SplittableRandom`), a sequence that passes BigCrush. Counter-based, so
    word $i$ costs the same whatever came before.
    """
    return splitmix64_mix(seed + (counter + np.uint64(1)) * _SPLITMIX_GAMMA)


def normals_from_bits(bits) -> Array:
    r"""Standard normals (float32) from uint32 words by the inverse error function.

    The top 25 bits give the odd integer $m \in (-2^{24}, 2^{24})$, $u = m/2^{24}$ is
    exact in float32 and symmetric about 0 (so the mean is exactly zero in distribution),
    and $z = \sqrt2\,\mathrm{erf}^{-1}(u)$: the transform of `jax.random.normal`, on a
    grid of $2^{24}$ equiprobable points, $|z| \le 5.42$ (what is cut off beyond it has
    probability 6e-8 and 4e-7 of the variance).
    """
    m = ((bits >> np.uint32(7)) | np.uint32(1)).astype(jnp.int32) - np.int32(1 << 24)
    u = m.astype(jnp.float32) * np.float32(2.0**-24)
    return np.float32(np.sqrt(2.0)) * jax.lax.erf_inv(u)


def row_normals(config: LoopConfig, key_rows, n) -> Array:
    r"""Row `n`'s standard normals, shape (decimation, 4), a function of `key_rows`, `n` only.

    Entry `[k, c]` is channel $c$ (force x, force y, pick-off x, pick-off y) at step $k$
    of the row.

    - "splitmix": `key_rows` is the run's uint64 seed. One SplitMix64 stream serves the
      whole run, indexed by the global sample: entry `[k, c]` of row $n$ is word
      $4(Dn + k) + c$ (`splitmix64`), its high 32 bits through `normals_from_bits`,
      then float64: on a CPU cheaper than threefry normals
      (`benchmarks/results/closed_loop.md` times both).
    - "threefry": `jax.random.normal(fold_in(key_rows, n), (decimation, 4))` in float64,
      the earlier generator (bit for bit).
    """
    dec = config.decimation
    if config.noise_generator == "threefry":
        return jax.random.normal(jax.random.fold_in(key_rows, n), (dec, 4))
    words = 4 * dec
    # (counter + 1)·γ with the row's part and the constant table summed apart: one
    # 64-bit multiply fewer per word than `splitmix64`, the same words (wrapping).
    n = jnp.asarray(n)
    start = n.astype(jnp.uint64) * np.uint64(words) * _SPLITMIX_GAMMA
    table = np.arange(1, words + 1, dtype=np.uint64) * _SPLITMIX_GAMMA

    def normals():
        z = splitmix64_mix(key_rows + start + table)
        return normals_from_bits((z >> np.uint64(32)).astype(jnp.uint32))

    # Both branches the same: the `cond` keeps the float32 transform out of its
    # consumers' float64 loops, which XLA:CPU would otherwise fuse it into and vectorise
    # at the float64 width (half the float32 lanes: the generator costs about twice as
    # much).
    z = jax.lax.cond(n >= 0, normals, normals)
    return z.reshape(dec, 4).astype(jnp.float64)


def rate_noise_normals(config: LoopConfig, key_rate, n) -> Array:
    r"""Row `n`'s standard normals of the rate noise, shape (`flicker_sections` + 1,).

    The generator of `row_normals` on a stream of its own: "splitmix" words
    $(S+1)n + i$ of the seed `key_rate`, "threefry" `normal(fold_in(key_rate, n))`.
    """
    count = config.flicker_sections + 1
    if config.noise_generator == "threefry":
        return jax.random.normal(jax.random.fold_in(key_rate, n), (count,))
    counter = jnp.asarray(n).astype(jnp.uint64) * np.uint64(count)
    z = splitmix64(key_rate, counter + np.arange(count, dtype=np.uint64))
    return normals_from_bits((z >> np.uint64(32)).astype(jnp.uint32)).astype(jnp.float64)


def rate_noise_row(rc: RunConstants, config: LoopConfig, state, n):
    r"""Row `n`'s rate-noise state (updated at the row start) and its offset in sense code.

    The offset is $\Omega_n$ = the sum of the sections (°/s) times `rate_scale_factor`,
    held for the row (`BlockInputs.rate_offset`).
    """
    z = rate_noise_normals(config, rc.key_rate, n)
    state = rate_noise_update(state, rc.rate_noise, z, n == 0)
    return state, rc.params.controller.rate_scale_factor * jnp.sum(state)


def noise_sigma(params: LoopParams, config: LoopConfig, res: Resonator, temperature, adc_gain):
    """Per-sample std (4,) of `step_noise`: force per unit mass on x, y, pick-off LSB on x, y."""
    fs = config.sample_rate_hz
    nz = params.noise
    force_psd = nz.thermomechanical * thermomechanical_force_psd(res, temperature)
    pick = jnp.stack(
        [pickoff_sigma(nz.pickoff_x_m_rthz, fs), pickoff_sigma(nz.pickoff_y_m_rthz, fs)]
    )
    return jnp.concatenate([white_sigma(force_psd, fs), adc_gain * pick])


def step_noise(rc: RunConstants, config: LoopConfig, res: Resonator, temperature, key) -> Array:
    """One row's noise for `control_block`, shape (decimation/M, M, 4).

    `key`: the row's noise key ("threefry": `fold_in(key_rows, n)`) or its index $n$
    ("splitmix"); see `row_normals`.
    """
    dec, M = config.decimation, config.control_decimation
    sigma = noise_sigma(rc.params, config, res, temperature, rc.step.adc_gain)
    if config.noise_generator == "threefry":
        z = jax.random.normal(key, (dec, 4))
    else:
        z = row_normals(config, rc.key_rows, key)
    return (sigma * z).reshape(dec // M, M, 4)


def row_inputs(params, config, t0):
    """The row's gates and phase setpoint at its start `t0`: `(a_r, gate, φs°, [cos, sin] φs)`."""
    ctl, env = params.controller, params.environment
    if config.compensation:
        ref_amp = jnp.where(t0 >= ctl.reference_on_s, ctl.reference_amplitude, 0.0)
        comp_gate = jnp.where(t0 >= ctl.compensation_on_s, 1.0, 0.0)
    else:
        ref_amp = jnp.zeros(())
        comp_gate = jnp.zeros(())
    setpoint_deg = environment_phase_setpoint_deg(env, t0)
    setpoint = jnp.stack([jnp.cos(setpoint_deg * DEG), jnp.sin(setpoint_deg * DEG)])
    return ref_amp, comp_gate, setpoint_deg, setpoint


BLOCK_UNROLL = 4
"""Control blocks per iteration of a long single trajectory's block scan (`row_step`'s
`unroll`; `run_closed_loop`'s `block_unroll`). XLA:CPU runs a scan body as a graph of
small kernels, and dispatching them (the executor's bookkeeping per iteration, the
carry's copies) is most of a block's time, not its arithmetic: four blocks per
iteration share that. The values are the same bit for bit (`tests/test_loop.py`). The
batched layout and the tangent lanes keep one block (unrolled, the batched runs gained
little, the lanes lost, and both compiled longer), and so do runs shorter than
`UNROLL_MIN_STEPS` and the closed-loop fit's model run (docs/design.md §7)."""

UNROLL_MIN_STEPS = 20_000_000
"""The shortest run (`LoopConfig.n_steps`, chunks counted together) whose block scan is
unrolled by default: the four-block body compiles longer than a one-block body, and only
a run of about this length gains that time back (`benchmarks/bench_closed_loop.py`
measures both; docs/design.md §7)."""


def default_block_unroll(config: LoopConfig, batched: bool = False) -> int:
    """`BLOCK_UNROLL` for a single trajectory of at least `UNROLL_MIN_STEPS`, else 1."""
    return BLOCK_UNROLL if not batched and config.n_steps >= UNROLL_MIN_STEPS else 1


def row_step(
    rc: RunConstants, config: LoopConfig, batched: bool, carry: RowCarry, xs, unroll: int = 1
) -> tuple[RowCarry, Telemetry]:
    """One telemetry row: rate and switch-on gates at the row start, then dec/M blocks
    (a scan unrolled by `unroll`)."""
    ts = config.sample_period_s
    dec, M = config.decimation, config.control_decimation
    env = rc.params.environment
    st, plant, kern, omega_prev, tau, res, temperature = carry
    # `xs` is `(n, key)`, or `(n, key, noise)` with the row's noise given (the additive
    # inputs of `step_noise`'s shape; `noise_response` differentiates through them).
    n, key_steps, *given = xs
    t0 = n * dec * ts
    rate_dps = environment_rate_dps(env, config, t0)
    omega = rate_dps * DEG
    # The block kernels are rebuilt only when the rate changes (a real `cond` under
    # `vmap` too, as long as the rate table is not batched).
    kern = jax.lax.cond(
        omega != omega_prev, lambda: block_kernels_at_rate(plant, omega, config), lambda: kern
    )
    ref_amp, comp_gate, setpoint_deg, setpoint = row_inputs(rc.params, config, t0)
    if given:
        noise = given[0]
    elif config.noise:
        noise = step_noise(rc, config, res, temperature, key_steps)
    else:
        noise = None
    rate_offset = None
    if rate_noise_on(config):
        rate_state, rate_offset = rate_noise_row(rc, config, st.rate_noise, n)
        st = st._replace(rate_noise=rate_state)

    def blk(s, nk):
        inputs = BlockInputs(kern, ref_amp, comp_gate, setpoint, nk, rate_offset)
        return control_block(s, inputs, rc.step, config, batched)

    def scan_body(s, nk):
        return blk(s, nk), None

    st, _ = jax.lax.scan(scan_body, st, noise, length=dec // M, unroll=unroll)
    tel = row_telemetry(rc.params, config, st, n, setpoint_deg, rate_dps, tau, temperature)
    return RowCarry(st, plant, kern, omega, tau, res, temperature), tel


def row_telemetry(params, config, st, n, setpoint_deg, rate_dps, tau, temperature) -> Telemetry:
    """Row `n`'s telemetry from the loop state at its last step."""
    fs = config.sample_rate_hz
    ts = config.sample_period_s
    dec = config.decimation
    ctl, el = params.controller, params.electronics
    f = st.drive_freq_hz
    return Telemetry(
        time_s=((n + 1) * dec - 1) * ts,
        drive_freq_hz=f,
        comp_phase_deg=st.demod_phase_rad / DEG,
        phase_setpoint_deg=setpoint_deg,
        drive_amplitude=st.drive_amplitude,
        amplitude=jnp.hypot(st.d_i, st.d_q),
        d_i=st.d_i,
        d_q=st.d_q,
        d_ref=st.d_ref,
        rate_out=st.rate_out,
        quad_out=st.quad_out,
        rate_dps=st.rate_out / ctl.rate_scale_factor,
        temperature_c=temperature,
        input_rate_dps=rate_dps,
        true_loop_delay_s=tau,
        true_phase_delay_deg=phase_delay_deg(f, tau, fs) + el.carrier_phase_deg,
    )


def group_step(
    rc: RunConstants, config: LoopConfig, batched: bool, carry: GroupCarry, g, unroll: int = 1
) -> tuple[GroupCarry, Telemetry]:
    """`rows_per_group` rows on one discretisation of the plant (`unroll`: `row_step`'s)."""
    ts = config.sample_period_s
    dec = config.decimation
    rows_per_group = config.rows_per_group
    params, env = rc.params, rc.params.environment
    st, kern, omega_prev = carry
    rows = g * rows_per_group + jnp.arange(rows_per_group)
    t0 = rows[0] * dec * ts
    if config.noise and config.noise_generator == "threefry":
        keys = jax.vmap(lambda n: jax.random.fold_in(rc.key_rows, n))(rows)
    elif config.noise:
        keys = rows
    else:
        keys = jnp.zeros((rows_per_group,))
    if config.time_varying_plant:
        temperature = device_temperature_c(params, config, t0)
        drift = st.drift
        if config.noise:
            kick = jax.random.normal(jax.random.fold_in(rc.key_drift, g))
            drift = rc.drift_rho * drift + rc.drift_kick * kick
        res = effective_resonator(params, temperature)
        tau = effective_loop_delay_s(params, config, temperature, drift)
        plant = delayed_plant(res, tau, config)
        st = st._replace(drift=drift)
        omega_prev = environment_rate_dps(env, config, t0) * DEG
        kern = block_kernels_at_rate(plant, omega_prev, config)
    else:
        temperature, res, tau, plant = rc.temperature0_c, rc.resonator0, rc.loop_delay0_s, rc.plant0
    row_carry = RowCarry(st, plant, kern, omega_prev, tau, res, temperature)
    row_carry, tel = jax.lax.scan(
        functools.partial(row_step, rc, config, batched, unroll=unroll), row_carry, (rows, keys)
    )
    return GroupCarry(row_carry.state, row_carry.kernels, row_carry.omega), tel


def start_groups(
    rc: RunConstants, config: LoopConfig, st: LoopState, build_kernels: bool = True
) -> GroupCarry:
    """The group carry at the start of a run (or chunk): kernels, carriers.

    `build_kernels=False` carries `placeholder_kernels` and a NaN rate instead, for the
    row scan: its first row's rebuild (or, with `time_varying_plant`, its first group's)
    makes them, so the program builds them in one place.
    """
    params, env = rc.params, rc.params.environment
    st = st._replace(
        carrier=block_carriers(rc.step, config, st.dds, st.drive_freq_hz, st.demod_phase_rad)
    )
    omega0 = environment_rate_dps(env, config, 0.0) * DEG
    if not build_kernels:
        return GroupCarry(st, placeholder_kernels(config), jnp.full_like(omega0, jnp.nan))
    if config.time_varying_plant:
        res = effective_resonator(params, rc.temperature0_c)
        tau = effective_loop_delay_s(params, config, rc.temperature0_c, st.drift)
        kern = block_kernels_at_rate(delayed_plant(res, tau, config), omega0, config)
    else:
        kern = block_kernels_at_rate(rc.plant0, omega0, config)
    return GroupCarry(st, kern, omega0)


def scan_rows(params, config, key, state, group0, n_groups, batched=False, unroll=None):
    """`n_groups` groups of rows from `state`, starting at group `group0`; `unroll`
    blocks per iteration of the block scan (default `default_block_unroll`)."""
    rc = run_constants(params, config, key)
    if unroll is None:
        unroll = default_block_unroll(config, batched)
    group = functools.partial(group_step, rc, config, batched, unroll=unroll)
    (state, *_), tel = jax.lax.scan(
        group, start_groups(rc, config, state, False), group0 + jnp.arange(n_groups)
    )
    rows = n_groups * config.rows_per_group
    return state, jax.tree.map(lambda a: a.reshape(rows), tel)


# --- the public runners ----------------------------------------------------------------


def _run(params, config, key, batched, unroll=None):
    state = initial_state(params, config)
    _, tel = scan_rows(params, config, key, state, 0, config.n_groups, batched, unroll)
    return jax.tree.map(lambda a: a[: config.n_rows], tel)


@functools.lru_cache(maxsize=64)
def _vmappable(config: LoopConfig, block_unroll: int | None = None):
    """`_run` for one config, with a `vmap` rule that switches to the batched layout.

    Unbatched arguments stay unbatched inside (`in_axes=None`), so for example the
    block kernels of a shared plant are built once for the whole batch.
    """

    @jax.custom_batching.custom_vmap
    def run(params, key):
        return _run(params, config, key, batched=False, unroll=block_unroll)

    @run.def_vmap
    def _rule(axis_size, in_batched, params, key):
        p_axes, k_axis = in_batched
        in_axes = (jax.tree.map(lambda b: 0 if b else None, p_axes), 0 if k_axis else None)
        out = jax.vmap(
            lambda p, k: _run(p, config, k, batched=True), in_axes=in_axes, axis_size=axis_size
        )(params, key)
        return out, jax.tree.map(lambda _: True, out)

    # Forward mode through the custom_vmap: a custom JVP whose tangents run on lanes
    # (`tangent.tangent_run`), so `jax.jacfwd` and `vmap` of `jvp` batch them there.
    @jax.custom_jvp
    def differentiable(params, key):
        return run(params, key)

    @differentiable.defjvp
    def _jvp(primals, tangents):
        from .tangent import tangent_run

        params, key = primals
        return tangent_run(config)(params, key, tangents[0])

    return differentiable


def run_closed_loop(
    params: LoopParams, config: LoopConfig, key, block_unroll: int | None = None
) -> Telemetry:
    """Simulate the closed loop from rest for `config.duration_s`; pure, jittable, vmappable.

    **Arguments:**

    - `params`: a `LoopParams` (array leaves: `vmap` over any of them, e.g. posterior
      draws of `resonator.fx_hz`, `resonator.Qx`, `electronics.loop_delay_s`; see
      `with_drive_mode`).
    - `config`: the static `LoopConfig` (mark it static: `jax.jit(run_closed_loop,
      static_argnums=1)`, or use `run_closed_loop_jit`).
    - `key`: PRNG key of the noise (ignored when `config.noise` is False). Row $n$'s
      Gaussians depend on the key and $n$ only (`row_normals`), so the result does not
      depend on how the run is chunked.
    - `block_unroll`: control blocks per iteration of a single trajectory's block scan
      (static; default `default_block_unroll`: `BLOCK_UNROLL` for runs of at least
      `UNROLL_MIN_STEPS`, else 1). The same values whatever it is.

    Under `jax.vmap` a custom batching rule runs the same arithmetic with batch-friendly
    contractions (`control_block`'s `batched`); results agree with single runs to
    round-off. Keep the rate table unbatched where you can: a batched rate makes the
    block kernels' rebuild condition batched, and they are then rebuilt every row
    (57 µs each). `jax.jvp`, `jax.jacfwd` and `vmap` of `jvp` work (a custom JVP that
    runs the tangents as lanes of one run, `closed_loop_jvp`); reverse mode does not.

    **Returns:** `Telemetry`, arrays of length `config.n_rows`.
    """
    return _vmappable(config, block_unroll)(params, key)


run_closed_loop_jit = jax.jit(run_closed_loop, static_argnums=1, static_argnames="block_unroll")
"""`run_closed_loop` under `jax.jit` with `config` and `block_unroll` static."""


def closed_loop_jvp(params: LoopParams, config: LoopConfig, key, tangents: LoopParams,
                    plant_lanes: tuple[int, ...] | None = None):  # fmt: skip
    r"""`run_closed_loop` and its directional derivatives along a batch of `tangents`.

    Forward mode with the tangents batched as lanes of one run
    (`gyrojax.loop.tangent.closed_loop_lanes`): the primal is computed once, each
    derivative is carried beside it through the same matrix products (memory O(rows),
    not O(steps) as reverse mode would need), the block kernels' tangents built once per
    rate change. A `time_varying_plant` falls back to `vmap` of `jax.jvp` of the run.
    The same numbers as `jax.jacfwd`/`jax.jvp` of `run_closed_loop` (which use it).
    Mark `config` static under `jit`.

    **Arguments:**

    - `params`, `config`, `key`: as `run_closed_loop`.
    - `tangents`: a `LoopParams` whose every leaf has a leading axis $k$ (zeros where a
      leaf is held), e.g. $\partial/\partial f_x$ as `resonator.fx_hz` = 1, rest 0.
    - `plant_lanes`: optional (static), the indices of the tangents that may move the
      plant, from `gyrojax.loop.tangent.plant_tangents` on concrete tangents; the
      kernel products of the others are skipped (their plant tangent taken as zero).

    **Returns:** `(telemetry, derivatives)`: the primal `Telemetry` and a `Telemetry`
    whose channels have shape (k, rows), $\partial$channel$/\partial$tangent.
    """
    from .tangent import _jvp_any

    return _jvp_any(params, config, key, tangents, plant_lanes)


def check_noise_terms(params: LoopParams, config: LoopConfig) -> None:
    """Raise `ConfigError` where `params.noise`'s IEEE 952 terms cannot run under `config`.

    Host-side (concrete values; the drivers call it): levels ≥ 0; bias instability or rate
    random walk only with `LoopConfig.rate_noise`; flicker corners 0 < low < high ≤ a tenth
    of the output rate (the sections are updated once per row); a warm-up only with
    `time_varying_plant` (the plant sees the temperature only then). Nothing without
    `config.noise`, where `NoiseParams` is unused.
    """
    if not config.noise:
        return
    nz = params.noise
    v = {k: float(np.asarray(getattr(nz, k))) for k in nz.__dataclass_fields__}
    for k in ("bias_instability_dph", "rate_random_walk_dph_rth", "warmup_time_s"):
        if not v[k] >= 0.0:
            raise ConfigError(f"NoiseParams.{k} must be >= 0, got {v[k]}")
    for k in ("bias_instability_dph", "rate_random_walk_dph_rth"):
        if v[k] > 0.0 and not config.rate_noise:
            raise ConfigError(
                f"NoiseParams.{k} is {v[k]} but LoopConfig.rate_noise is False: "
                "set rate_noise=True to simulate it"
            )
    lo, hi = v["flicker_corner_low_hz"], v["flicker_corner_high_hz"]
    top = 0.1 * config.output_rate_hz
    if v["bias_instability_dph"] > 0.0 and not 0.0 < lo < hi <= top:
        raise ConfigError(
            "NoiseParams.flicker_corner_low_hz, flicker_corner_high_hz must satisfy "
            f"0 < low < high <= {top:g} Hz (a tenth of the output rate), got {lo}, {hi}"
        )
    if v["warmup_c"] != 0.0 and not config.time_varying_plant:
        raise ConfigError(
            f"NoiseParams.warmup_c is {v['warmup_c']} but LoopConfig.time_varying_plant is "
            "False: the plant sees the temperature only with time_varying_plant=True"
        )


_chunk = jax.jit(scan_rows, static_argnums=(1, 5))


def iter_closed_loop_chunks(
    params: LoopParams,
    config: LoopConfig,
    key,
    *,
    chunk_s: float = 1.0,
    progress: bool = False,
) -> Iterator[Telemetry]:
    """`run_closed_loop` in chunks on the host, yielded one numpy `Telemetry` at a time.

    Memory is O(chunk): the driver keeps only the loop state between chunks, so a
    consumer that writes each chunk out (`gyrojax.telemetry.TelemetryWriter`) and lets
    it go runs an hour as easily as a second. The same numbers as `run_closed_loop`
    (noise keys depend on the global row index only; tested). Chunks have equal length
    (one compilation) except the last, whose rows past the end of the run are
    simulated and dropped; together they hold the run's `config.n_rows` rows in order.

    **Arguments:**

    - `params`, `config`, `key`: as `run_closed_loop`.
    - `chunk_s`: simulated seconds per jitted call (rounded to whole plant groups).
    - `progress`: show a tqdm bar in simulated seconds (rate and ETA), updated per chunk.

    **Yields:** `Telemetry` of 1-D numpy arrays, rows `[start, start + len)` of the run.
    """
    from tqdm import tqdm  # plain text bars: no widget warning in notebooks

    check_noise_terms(params, config)
    row_s = config.decimation * config.sample_period_s
    per_chunk = max(1, min(int(round(chunk_s / (row_s * config.rows_per_group))), config.n_groups))
    rows_per_chunk = per_chunk * config.rows_per_group
    n_chunks = -(-config.n_groups // per_chunk)
    state = initial_state(params, config)
    total = round(config.n_rows * row_s, 6)
    with tqdm(total=total, unit="s", disable=not progress, desc="closed loop") as bar:
        done = 0.0
        pending = _chunk(params, config, key, state, 0, per_chunk)
        for c in range(n_chunks):
            state, tel = pending
            # Dispatch the next chunk before reading this one: under JAX's asynchronous
            # dispatch it runs while the consumer writes this one out (two chunks live).
            if c + 1 < n_chunks:
                pending = _chunk(params, config, key, state, (c + 1) * per_chunk, per_chunk)
            else:
                pending = None
            keep = min(rows_per_chunk, config.n_rows - c * rows_per_chunk)
            # Owned numpy copies (not views of the device buffers, not a jax slice op).
            chunk = Telemetry(*(np.array(np.asarray(a)[:keep]) for a in tel))
            del tel
            now = round(min(total, (c * rows_per_chunk + keep) * row_s), 6)
            bar.update(round(now - done, 6))
            done = now
            yield chunk


def simulate_closed_loop(
    params: LoopParams,
    config: LoopConfig,
    key,
    *,
    chunk_s: float = 1.0,
    progress: bool = False,
) -> Telemetry:
    """`run_closed_loop` in chunks on the host, with a tqdm progress bar; numpy output.

    The chunks of `iter_closed_loop_chunks`, concatenated: the whole run in memory
    (16 float64 channels, 128 bytes a row). For long runs stream the chunks instead
    (`iter_closed_loop_chunks` into `gyrojax.telemetry.TelemetryWriter`).

    **Arguments:**

    - `params`, `config`, `key`: as `run_closed_loop`.
    - `chunk_s`: simulated seconds per jitted call.
    - `progress`: show a tqdm bar in simulated seconds.

    **Returns:** `Telemetry` of numpy arrays, of length `config.n_rows`.
    """
    parts = list(iter_closed_loop_chunks(params, config, key, chunk_s=chunk_s, progress=progress))
    return Telemetry(*(np.concatenate(col) for col in zip(*parts, strict=True)))
