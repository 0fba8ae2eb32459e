r"""What a fit compares: the two sweep models, and the recorded rows in their layout.

`TimeDomainModel` wraps the `gyrojax.sweep.SweepModel` of the configuration (one
precomputed chain for the simulator and the fit) with the drive mode's discretisation in
closed form (`discretize_drive`); it agrees with `SweepModel` to round-off.
`steady_state_response` is the Lorentzian with delay and ZOH a user would otherwise fit
(no transient, no LPF dynamics). Both give `(rows, 2)` =
$[D_I, D_Q]$, the layout of `recording_rows`.

Public names: `TimeDomainModel`, `discretize_drive`, `steady_state_response`,
`recording_rows`. The parameter vector is `fitting.parameters`.

docs/design.md §11 ("The time-domain fit") gives the closed form and why.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from gyrojax.io import SweepRecording
from gyrojax.params import DriveMode
from gyrojax.plant import DiscretePlant, split_delay
from gyrojax.sweep import SweepConfig, SweepModel

__all__ = ["TimeDomainModel", "discretize_drive", "recording_rows", "steady_state_response"]


def recording_rows(recording: SweepRecording) -> np.ndarray:
    """The recorded $[D_I, D_Q]$ as one `(rows, 2)` array, the layout of the models.

    **Arguments:**

    - `recording`: a `SweepRecording`.

    **Returns:** a numpy array of shape `(rows, 2)`.
    """
    return np.stack([np.asarray(recording.d_i), np.asarray(recording.d_q)], axis=-1)


def _oscillator(w, Q, t):
    r"""$e^{At}$ and $\Gamma(t)$ of the drive mode at the times `t` (any shape; module docstring).

    **Returns:** `(phi, gamma)`, shapes `(2, 2, *t.shape)` and `(2, *t.shape)`.
    """
    a = 0.5 * w / Q
    beta = w * w - a * a  # b², negative when overdamped
    under = beta > 0
    r = jnp.sqrt(jnp.abs(beta))
    r_safe = jnp.where(r > 0, r, 1.0)
    rt = r * t
    c = jnp.where(under, jnp.cos(rt), jnp.cosh(rt))
    s = jnp.where(r > 0, jnp.where(under, jnp.sin(rt), jnp.sinh(rt)) / r_safe, t)
    half = jnp.where(under, jnp.sin(0.5 * rt), jnp.sinh(0.5 * rt))
    one_minus_c = jnp.where(under, 2.0, -2.0) * half * half
    e = jnp.exp(-a * t)
    es = e * s
    phi = jnp.stack([jnp.stack([e * c + a * es, es]), jnp.stack([-(w * w) * es, e * c - a * es])])
    gx = (-jnp.expm1(-a * t) - a * es + e * one_minus_c) / (w * w)
    return phi, jnp.stack([gx, es])


def discretize_drive(device: DriveMode, sample_rate_hz: float) -> tuple[DiscretePlant, Array]:
    """`gyrojax.plant.discretize_drive_mode` in closed form: `(DiscretePlant, d)`.

    Same delay split (`gyrojax.plant.split_delay`), same plant to ~1e-15 (module
    docstring); the gain is not used.
    """
    d, alpha = split_delay(device.loop_delay_s, sample_rate_hz)
    ts = 1.0 / sample_rate_hz
    w = 2.0 * jnp.pi * device.f_hz
    t = jnp.stack([(1.0 - alpha) * ts, alpha * ts])
    phi, gamma = _oscillator(w, device.Q, t)
    phi0, phi1 = phi[..., 0], phi[..., 1]
    return (
        DiscretePlant(Ad=phi0 @ phi1, gamma0=gamma[:, 0:1], gamma1=phi0 @ gamma[:, 1:2]),
        d,
    )


class TimeDomainModel(eqx.Module):
    r"""The exact sweep chain, noise-free, as `(rows, 2)` = $[D_I, D_Q]$ per row.

    Wraps the `SweepModel` of the configuration (its precomputed drive code, references
    and LPF kernels, and its chain: `SweepModel.block_displacement`,
    `SweepModel.demodulate_rows`), with the drive mode discretised in closed form
    (`discretize_drive`) and the drive code read one sample ahead at $\tau + T_s$: the
    same arithmetic up to round-off, but delays down to $-T_s$ are representable
    (`SweepModel` clips the whole-sample delay at 0), so a loop without delay sits in
    the interior of the parameter space. Outside $(-T_s, \tau_\max)$
    (`max_loop_delay_s`, at least `gyrojax.sweep.MAX_LOOP_DELAY_S`) the output is NaN,
    which the least-squares solver rejects as a failed step.

    **Arguments:**

    - `config`: the sweep description.
    - `sweep_model`: a prebuilt `SweepModel(config)` to wrap (optional).
    """

    sweep: SweepModel
    sample_period_s: float = eqx.field(static=True)
    max_loop_delay_s: float = eqx.field(static=True)

    def __init__(self, config: SweepConfig, sweep_model: SweepModel | None = None):
        if sweep_model is None:
            sweep_model = SweepModel(config)
        elif sweep_model.config != config:
            raise ValueError("sweep_model was built for another sweep configuration")
        self.sweep = sweep_model
        self.sample_period_s = config.sample_period_s
        # SweepModel clips the whole-sample delay at delay_line_length - 2.
        self.max_loop_delay_s = (config.delay_line_length - 2) * config.sample_period_s

    @property
    def config(self) -> SweepConfig:
        return self.sweep.config

    def displacement(self, device: DriveMode) -> Float[Array, "dec rows"]:
        """Drive displacement $x(kT_s)$ of the drive code one sample ahead, `[j, n]` for
        $k = nD + j$ (`SweepModel.block_displacement` with the closed-form plant)."""
        plant, d = discretize_drive(device, self.config.sample_rate_hz)
        return self.sweep.block_displacement(plant, d, advance=1)

    def demodulate(self, x_m: Float[Array, "dec rows *c"]) -> Float[Array, "rows 2 *c"]:
        """`SweepModel.demodulate_rows`: $[D_I, D_Q]$ at the rows, linear in `x_m`."""
        return self.sweep.demodulate_rows(x_m)

    def unit_displacement(self, device: DriveMode):
        r"""`(x, valid)`: the displacement at $\tau + T_s$ (gain not applied) and whether
        $\tau$ lies in $(-T_s, \tau_\max)$."""
        ts = self.sample_period_s
        tau = device.loop_delay_s
        valid = (tau > -ts) & (tau < self.max_loop_delay_s)
        shifted = DriveMode(device.f_hz, device.Q, jnp.clip(tau, -ts, None) + ts, device.gain)
        return self.displacement(shifted), valid

    def __call__(self, device: DriveMode, offsets=None) -> Float[Array, "rows 2"]:
        x, valid = self.unit_displacement(device)
        d = device.gain * self.demodulate(x)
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
