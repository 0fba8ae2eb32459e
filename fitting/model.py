r"""What a fit moves and what it compares: the parameter vector and the two sweep models.

**Parameter vector.** The solver never sees $f$, $Q$, $\tau$ and the gain in SI units
(their magnitudes span 1e-6 to 1e10). It sees the O(1) vector

$\theta = [f - f_\mathrm{ref}\ (\mathrm{Hz}),\ \log(Q/Q_\mathrm{ref}),\ \tau\ (\mu\mathrm{s}),
\ \log(g/g_\mathrm{ref}),\ o_I\ (\mathrm{LSB}),\ o_Q\ (\mathrm{LSB})]$

around a reference point (the starting estimate), where $o_I, o_Q$ are optional DC
offsets of $D_I$, $D_Q$. Logs keep $Q$ and the gain positive; the delay is free
($\tau > -T_s$ is representable, so a fit of a delay-free loop is not pinned at a
boundary).

**Models.** `TimeDomainModel` is the exact signal chain of `gyrojax.sweep.SweepModel`
(delayed-ZOH resonator with its transient, DDS, mixers, LPF from zero state, decimation).
`steady_state_response` is the Lorentzian-with-delay a user would otherwise fit,
$D_I + jD_Q = \tfrac12 a\,g\,H(f)\,\mathrm{sinc}(fT_s)\,e^{-j2\pi f(\tau+T_s/2)}e^{-j\varphi_0}$,
$H(f) = 1/(\omega_0^2-\omega^2+j\omega\omega_0/Q)$ (Eqs. 18–21 with the resonator's
steady state), which ignores the sweep's transient and the LPF's dynamics.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from gyrojax.params import DriveMode, phase_delay_deg
from gyrojax.sweep import SweepConfig, SweepModel

__all__ = [
    "PARAMETER_NAMES",
    "ParameterReference",
    "TimeDomainModel",
    "derived_parameters",
    "device_to_theta",
    "steady_state_response",
    "theta_to_device",
]

PARAMETER_NAMES = ("f_hz", "Q", "loop_delay_s", "gain", "offset_i", "offset_q")
"""Names of the entries of the parameter vector $\\theta$ (the first 4 without offsets)."""

DERIVED_NAMES = ("f_hz", "Q", "loop_delay_s", "gain", "phase_delay_deg", "offset_i", "offset_q")
"""Physical quantities a fit reports, in the order of `derived_parameters`."""


class ParameterReference(eqx.Module):
    r"""Centre of the O(1) parameter vector: $f_\mathrm{ref}$, $Q_\mathrm{ref}$, $g_\mathrm{ref}$.

    The starting estimate; $\theta = 0$ there apart from the delay.
    """

    f_hz: Float[Array, ""] = eqx.field(converter=jnp.asarray)
    Q: Float[Array, ""] = eqx.field(converter=jnp.asarray)
    gain: Float[Array, ""] = eqx.field(converter=jnp.asarray)

    @classmethod
    def of(cls, device: DriveMode) -> ParameterReference:
        return cls(device.f_hz, device.Q, device.gain)


def theta_to_device(theta: Float[Array, " p"], ref: ParameterReference):
    """$\\theta \\mapsto$ (`DriveMode`, `(offset_i, offset_q)` in LSB); offsets 0 if absent."""
    device = DriveMode(
        ref.f_hz + theta[0],
        ref.Q * jnp.exp(theta[1]),
        theta[2] * 1e-6,
        ref.gain * jnp.exp(theta[3]),
    )
    if theta.shape[0] > 4:
        offsets = theta[4:6]
    else:
        offsets = jnp.zeros(2, theta.dtype)
    return device, offsets


def device_to_theta(device: DriveMode, ref: ParameterReference, offsets=None) -> Array:
    """Inverse of `theta_to_device`; `offsets=None` gives the 4-vector without offsets."""
    head = jnp.stack(
        [
            device.f_hz - ref.f_hz,
            jnp.log(device.Q / ref.Q),
            device.loop_delay_s * 1e6,
            jnp.log(device.gain / ref.gain),
        ]
    )
    if offsets is None:
        return head
    return jnp.concatenate([head, jnp.asarray(offsets, head.dtype)])


def derived_parameters(theta, ref: ParameterReference, sample_rate_hz: float) -> Array:
    """The reported quantities (`DERIVED_NAMES`) as a differentiable function of $\\theta$.

    `phase_delay_deg` is $\\varphi_e = -360^\\circ f(\\tau + T_s/2)$ at the fitted $f$
    (DESIGN Sec. 3); its uncertainty follows from the joint covariance of $f$ and $\\tau$.
    """
    device, offsets = theta_to_device(theta, ref)
    phi = phase_delay_deg(device.f_hz, device.loop_delay_s, sample_rate_hz)
    return jnp.stack(
        [device.f_hz, device.Q, device.loop_delay_s, device.gain, phi, offsets[0], offsets[1]]
    )


class TimeDomainModel(eqx.Module):
    r"""The exact sweep chain, noise-free, as `(rows, 2)` = $[D_I, D_Q]$ per row.

    Wraps a `SweepModel` whose drive code is advanced by one sample and evaluates it at
    $\tau + T_s$: identical arithmetic, but delays down to $-T_s$ are representable
    (`SweepModel` clips the whole-sample delay at 0), so a loop without delay sits in
    the interior of the parameter space. Outside $(-T_s, \tau_\max)$ (`max_loop_delay_s`,
    at least `gyrojax.sweep.MAX_LOOP_DELAY_S`) the output is NaN, which the least-squares
    solver rejects as a failed step.

    **Arguments:**

    - `config`: the sweep description (or pass a prebuilt `sweep_model=`).
    """

    sweep: SweepModel
    sample_period_s: float = eqx.field(static=True)
    max_loop_delay_s: float = eqx.field(static=True)

    def __init__(self, config: SweepConfig, sweep_model: SweepModel | None = None):
        sweep = SweepModel(config) if sweep_model is None else sweep_model
        n = config.n_rows * config.decimation
        # drive_code[nbuf + k] = u_k; the advanced code holds u_{k+1} there.
        last = jnp.asarray(config.drive_code(np.array([n])))
        advanced = jnp.concatenate([sweep.drive_code[1:], last])
        self.sweep = eqx.tree_at(lambda m: m.drive_code, sweep, advanced)
        self.sample_period_s = config.sample_period_s
        # SweepModel clips the whole-sample delay at delay_line_length - 2.
        self.max_loop_delay_s = (config.delay_line_length - 2) * config.sample_period_s

    @property
    def config(self) -> SweepConfig:
        return self.sweep.config

    def __call__(self, device: DriveMode, offsets=None) -> Float[Array, "rows 2"]:
        ts = self.sample_period_s
        tau = device.loop_delay_s
        valid = (tau > -ts) & (tau < self.max_loop_delay_s)
        shifted = DriveMode(device.f_hz, device.Q, jnp.clip(tau, -ts, None) + ts, device.gain)
        d_i, d_q = self.sweep(shifted)
        d = jnp.stack([d_i, d_q], axis=-1)
        if offsets is not None:
            d = d + offsets
        return jnp.where(valid, d, jnp.nan)


def steady_state_response(
    freq_hz: Float[Array, " rows"], device: DriveMode, config: SweepConfig
) -> Float[Array, "rows 2"]:
    r"""Steady-state $[D_I, D_Q]$ at drive frequencies `freq_hz` (the Lorentzian baseline).

    $D_I + jD_Q = \tfrac12 a g H(f)\,\mathrm{sinc}(fT_s)\,e^{-j2\pi f(\tau+T_s/2)}e^{-j\varphi_0}$,
    $H = 1/(\omega_0^2 - \omega^2 + j\omega\omega_0/Q)$ per unit modal mass.
    """
    ts = config.sample_period_s
    w0 = 2.0 * jnp.pi * device.f_hz
    w = 2.0 * jnp.pi * jnp.asarray(freq_hz)
    re_h = w0**2 - w**2
    im_h = w * w0 / device.Q
    den = re_h**2 + im_h**2
    # H = (re_h - j im_h)/den; rotate by the delay, the ZOH and the demodulation phase.
    phase = -w * (device.loop_delay_s + 0.5 * ts) - jnp.deg2rad(config.demod_phase_deg)
    scale = 0.5 * config.stimulus.amplitude * device.gain * jnp.sinc(jnp.asarray(freq_hz) * ts)
    cos_p, sin_p = jnp.cos(phase), jnp.sin(phase)
    d_i = scale * (re_h * cos_p + im_h * sin_p) / den
    d_q = scale * (re_h * sin_p - im_h * cos_p) / den
    return jnp.stack([d_i, d_q], axis=-1)
