r"""The closed-loop simulator as a differentiable model of a telemetry recording.

`ClosedLoopModel` maps the fit's $\theta$ ($f$, $\log Q$, $\tau$, $\log g$ about a
`ParameterReference`) to the recorded channels by running the recording's own loop from
rest, noise-free with an ideal ADC, the drive mode replaced (`params_at`), and gives its
Jacobian by forward-mode tangents (`values_and_jacobian`); `noise_realisations`
simulates what the recording's noise does to the channels, `linearised_noise` propagates
it through the linearised loop (`sweep_states` runs its Gram's primal sweep apart,
`compile_linearised_noise` compiles its programs ahead); `fit_channels`, `model_config`.
Its `truth` block is never read. docs/design.md §15.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from gyrojax.loop import LoopConfig, LoopParams, closed_loop_jvp, run_closed_loop_jit
from gyrojax.loop.tangent import plant_tangents
from gyrojax.params import DriveMode

from ..parameters import RESONATOR, ParameterReference

CHANNELS = ("drive_freq_hz", "drive_amplitude", "d_i", "d_q")
"""What the fit compares: the locked frequency, the AGC's drive level and the drive
demodulator's $D_I$, $D_Q$ (the PLL's and AGC's inputs)."""

COMPENSATOR_CHANNELS = ("comp_phase_deg", "d_ref")
"""Added when the recording's compensator runs: its $\\varphi_0$ and its input $D_{ref}$."""


def model_config(config: LoopConfig, params: LoopParams) -> LoopConfig:
    """The recording's configuration without noise and with an ideal ADC (the mean).

    A time-varying plant is kept only where the temperature table moves it: without
    noise there is no delay drift, so a constant temperature gives the constant plant
    (the same numbers, without re-discretising every `plant_update_rows` rows).
    """
    moving = np.ptp(np.asarray(params.environment.temperature_c)) > 0
    tv = bool(config.time_varying_plant and moving)
    return config.with_(noise=False, adc_bits=None, time_varying_plant=tv)


def fit_channels(config: LoopConfig) -> tuple[str, ...]:
    """The channels a closed-loop fit of a recording with `config` compares."""
    return CHANNELS + (COMPENSATOR_CHANNELS if config.compensation else ())


@functools.partial(jax.jit, static_argnums=(1, 2))
def _primal(params: LoopParams, config: LoopConfig, channels: tuple[str, ...]):
    # One block per iteration (not `BLOCK_UNROLL`): the fit runs this a few times, so
    # the unrolled scan's longer compile outweighs its gain, and the tangent lanes of
    # `_with_tangents` (not unrolled) set the fit's cost.
    tel = run_closed_loop_jit(params, config, jax.random.PRNGKey(0), block_unroll=1)
    return jnp.stack([getattr(tel, c) for c in channels])


@functools.partial(jax.jit, static_argnums=(1, 2, 4))
def _with_tangents(params: LoopParams, config: LoopConfig, channels, tangents: LoopParams,
                   plant_lanes: tuple[int, ...]):  # fmt: skip
    tel, d = closed_loop_jvp(params, config, jax.random.PRNGKey(0), tangents, plant_lanes)
    return (
        jnp.stack([getattr(tel, c) for c in channels]),
        jnp.stack([getattr(d, c) for c in channels], axis=-1),  # (k, C, N) -> see below
    )


class ClosedLoopModel(eqx.Module):
    """$\\theta \\mapsto$ the recorded channels, and their Jacobian, by the closed loop.

    **Arguments:**

    - `params`: the recording's `LoopParams` (from its sidecar).
    - `config`: the recording's `LoopConfig`; the model runs `model_config(config)`.
    - `ref`: the `ParameterReference` of $\\theta$ (the start).
    - `channels`: the compared channels (default `fit_channels(config)`).

    `plant_directions` are the entries of $\theta$ that move the plant ($f$, $Q$, $\tau$;
    not the gain, which `params_at` puts in the DAC): the Jacobian's run skips the block
    kernels' products along the others (`closed_loop_jvp`'s `plant_lanes`).
    """

    params: LoopParams
    config: LoopConfig = eqx.field(static=True)
    ref: ParameterReference
    channels: tuple[str, ...] = eqx.field(static=True)
    plant_directions: tuple[int, ...] = eqx.field(static=True)

    def __init__(self, params, config, ref, channels=None):
        self.params = params
        self.config = model_config(config, params)
        self.ref = ref
        self.channels = fit_channels(config) if channels is None else tuple(channels)
        # From `params_at`'s tangents at two points (a structural zero is zero at both),
        # in one program: eagerly, the tangents' many small operations each dispatch.
        p = len(RESONATOR.names)
        thetas = np.stack([np.zeros(p), np.full(p, 0.1)])
        both = jax.device_get(_tangents_at(self.params, self.ref, thetas))
        moved = set()
        for i in range(2):
            moved.update(plant_tangents(jax.tree.map(lambda a, i=i: a[i], both)))
        self.plant_directions = tuple(sorted(moved))

    def device(self, theta) -> DriveMode:
        """The drive mode at $\\theta$ (at the temperature of $t = 0$)."""
        return RESONATOR.to_device(jnp.asarray(theta), self.ref)[0]

    def params_at(self, theta) -> LoopParams:
        """The recording's `LoopParams` with the drive mode of $\\theta$ (differentiable)."""
        return _params_at(self.params, self.ref, theta)

    def predict(self, theta) -> np.ndarray:
        """The channels at $\\theta$, shape (C, rows)."""
        return np.asarray(_primal(self.params_at(theta), self.config, self.channels))

    def values_and_jacobian(self, theta):
        """The channels (C, rows) and their derivatives along $\theta$ (C, rows, p), traceable."""
        theta = jnp.asarray(theta, float)
        # One forward-mode run of the loop carrying the tangents of every θ direction.
        values, jac = _with_tangents(
            self.params_at(theta), self.config, self.channels, self._tangents(theta),
            self.plant_directions,
        )  # fmt: skip
        # `jac` is (k, N, C) from stacking (k, N) channels on the last axis.
        return values, jnp.transpose(jac, (2, 1, 0))

    def _tangents(self, theta) -> LoopParams:
        """The `LoopParams`' tangents along each θ direction (leading axis p): a cheap
        `jvp` of `params_at`; leaves that θ does not move have zero tangents."""
        return _tangents(self.params, self.ref, theta)

    def predict_and_jacobian(self, theta) -> tuple[np.ndarray, np.ndarray]:
        """`values_and_jacobian` on the host (numpy arrays)."""
        values, jac = self.values_and_jacobian(theta)
        return np.asarray(values), np.asarray(jac)


@jax.jit
def _params_at(p: LoopParams, ref: ParameterReference, theta) -> LoopParams:
    """`ClosedLoopModel.params_at` of the recording's `p` about `ref` (one program where
    it runs eagerly)."""
    d = RESONATOR.to_device(jnp.asarray(theta), ref)[0]
    th, env = p.thermal, p.environment
    dT = jnp.asarray(env.temperature_c)[0] - th.reference_c
    # The fitted values hold at T(0); the resonator states them at T_ref.
    fx = d.f_hz - th.fx_hz_per_c * dT
    qx = d.Q / (1.0 + th.qx_rel_per_c * dT)
    tau = d.loop_delay_s - th.loop_delay_s_per_c * dT
    dac_x = d.gain / p.electronics.adc_gain_x
    return eqx.tree_at(
        lambda q: (
            q.resonator.fx_hz,
            q.resonator.Qx,
            q.electronics.loop_delay_s,
            q.electronics.dac_gain_x,
        ),
        p,
        (fx, qx, tau, dac_x),
    )


def _tangents(p: LoopParams, ref: ParameterReference, theta) -> LoopParams:
    """`ClosedLoopModel._tangents`: `_params_at`'s tangents along each θ direction."""
    theta = jnp.asarray(theta, float)
    basis = jnp.eye(theta.shape[0])
    return jax.vmap(lambda e: jax.jvp(lambda t: _params_at(p, ref, t), (theta,), (e,))[1])(basis)


@jax.jit
def _tangents_at(p: LoopParams, ref: ParameterReference, thetas) -> LoopParams:
    """`_tangents` at each of `thetas` (leading axis)."""
    return jax.vmap(lambda t: _tangents(p, ref, t))(thetas)


@functools.partial(jax.jit, static_argnums=(1, 2))
def _noisy(params: LoopParams, config: LoopConfig, channels: tuple[str, ...], keys):
    tel = jax.vmap(lambda k: run_closed_loop_jit(params, config, k))(keys)
    return jnp.stack([getattr(tel, c) for c in channels], axis=1)  # (K, C, N)


def noise_realisations(
    model: ClosedLoopModel,
    recording_config: LoopConfig,
    theta,
    keys,
    batch: int = 8,
    on_batch=None,
) -> np.ndarray:
    """What the recording's noise does to the channels, by simulation: (K, C, rows).

    Each realisation is a run of the recording's own configuration (noise, ADC
    rounding, delay drift as recorded) at $\\theta$ with one of `keys`, minus the model's
    noise-free, ideal-ADC run at $\\theta$: the noise as the loops filter it, plus what
    the ADC's rounding leaves after the LPFs (which the model's mean does not contain).
    Runs `batch` keys at a time under `vmap`; `on_batch(n)` is called after each.
    """
    params = model.params_at(theta)
    mean = model.predict(theta)
    keys = jnp.asarray(keys)
    out = []
    for i in range(0, keys.shape[0], batch):
        part = keys[i : i + batch]
        out.append(np.asarray(_noisy(params, recording_config, model.channels, part)) - mean)
        if on_batch is not None:
            on_batch(part.shape[0])
    return np.concatenate(out, axis=0)


def linearised_noise(model: ClosedLoopModel, recording_config: LoopConfig, theta, probes: int,
                     seed: int = 0, cotangents=None, states=None):  # fmt: skip
    r"""What the recording's noise does to the channels, through the linearised loop.

    The loop linearised about the model's noise-free run at $\theta$, driven by the
    recording's force, pick-off and ADC-rounding noise (`gyrojax.loop.noise_response`;
    `linear_noise_supported(recording_config)` must be None): with `probes` > 0 the
    noise-free channels (C, rows; `predict` to round-off) and `probes` tangent-linear
    realisations $e_k$ (probes, C, rows) from one run on lanes (else None, None); given
    `cotangents` $U$ (m, C, rows), the exact $\mathrm{Cov}(U e)$ (m, m) (else None),
    from the adjoint sweep's `states` at $\theta$ where given (`sweep_states`). On the
    host: `(mean, realisations, gram)`.
    """
    from gyrojax.loop.noise_response import linear_realisations, noise_gram, noise_variances

    params = model.params_at(theta)
    var = noise_variances(params, recording_config)
    cfg, ch = model.config, model.channels
    mean = real = gram = None
    if probes:
        mean, real = linear_realisations(params, cfg, ch, var, jnp.uint64(seed), probes)
        mean, real = np.asarray(mean), np.asarray(real)
    if cotangents is not None:
        u = jnp.asarray(cotangents)
        gram = np.asarray(noise_gram(params, cfg, ch, u, var, states=states))
    return mean, real, gram


def sweep_states(model: ClosedLoopModel, theta):
    """The primal sweep of `linearised_noise`'s Gram at $\\theta$
    (`noise_response.block_states`), on the device: it can run while the probes do."""
    from gyrojax.loop.noise_response import block_states

    return jax.block_until_ready(block_states(model.params_at(theta), model.config))


def compile_linearised_noise(model: ClosedLoopModel, recording_config: LoopConfig, theta,
                             probes: int, seed: int = 0) -> None:  # fmt: skip
    r"""Compile the programs `linearised_noise` and `sweep_states` run at this
    recording's shapes (`probes` realisations, the sweep, a Gram of $p$ cotangents from
    it), without running them.

    A program depends on $\theta$ only through its values, so any $\theta$ (the start)
    compiles what the fit's final one calls; `fit_closed_loop` does this in a thread
    while the solver's runs, which keep one core busy, go on.
    """
    from gyrojax.loop.noise_response import block_states, linear_realisations, noise_gram

    params = model.params_at(theta)
    cfg, ch = model.config, model.channels
    var = jax.ShapeDtypeStruct((4,), jnp.float64)
    linear_realisations.lower(params, cfg, ch, var, jnp.uint64(seed), probes).compile()
    sweep = block_states.lower(params, cfg)
    sweep.compile()
    u = jax.ShapeDtypeStruct((len(RESONATOR.names), len(ch), cfg.n_rows), jnp.float64)
    noise_gram.lower(params, cfg, ch, u, var, states=sweep.out_info).compile()
