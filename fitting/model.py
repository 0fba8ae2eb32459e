r"""What a fit compares: the two sweep models, and the recorded rows in their layout.

`TimeDomainModel` is the exact chain of `gyrojax.sweep.SweepModel` written for a fit: the
same recurrences in the same order, with the drive mode's discretisation in closed form
(`discretize_drive`) and the demodulator's block kernels as matrix products; it agrees
with `SweepModel` to round-off. `steady_state_response` is the Lorentzian with delay and
ZOH a user would otherwise fit (no transient, no LPF dynamics). Both give `(rows, 2)` =
$[D_I, D_Q]$, the layout of `recording_rows`.

Public names: `TimeDomainModel`, `discretize_drive`, `steady_state_response`,
`recording_rows`. The parameter vector is `fitting.parameters`.

docs/design.md §11 ("The time-domain fit") gives the closed form and why.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from gyrojax.dsp import block_filter
from gyrojax.io import SweepRecording
from gyrojax.params import DriveMode
from gyrojax.plant import DiscretePlant, split_delay
from gyrojax.sweep import SweepConfig, SweepModel, check_memory, delayed_codes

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

    The chain of `SweepModel` with its drive code advanced by one sample and evaluated at
    $\tau + T_s$: identical arithmetic up to round-off (module docstring), but delays
    down to $-T_s$ are representable (`SweepModel` clips the whole-sample delay at 0),
    so a loop without delay sits in the interior of the parameter space. Outside
    $(-T_s, \tau_\max)$ (`max_loop_delay_s`, at least `gyrojax.sweep.MAX_LOOP_DELAY_S`)
    the output is NaN, which the least-squares solver rejects as a failed step.

    **Arguments:**

    - `config`: the sweep description.
    - `sweep_model`: a prebuilt `SweepModel(config)` whose references and filter
      kernels to share (optional).
    """

    config: SweepConfig = eqx.field(static=True)
    drive_code: Float[Array, " n"]  # u_{k+1} for k = -nbuf .. rows*dec - 1
    ref_sin: Float[Array, "dec rows"]
    ref_cos: Float[Array, "dec rows"]
    filt_A_L: Float[Array, "q q"]
    filt_c_last: Float[Array, " q"]
    filt_k: Float[Array, " dec"]
    filt_M: Float[Array, "dec q"]
    sample_period_s: float = eqx.field(static=True)
    max_loop_delay_s: float = eqx.field(static=True)

    def __init__(self, config: SweepConfig, sweep_model: SweepModel | None = None):
        dec, rows = config.decimation, config.n_rows
        nbuf = config.delay_line_length
        n = rows * dec
        self.config = config
        if sweep_model is None:
            check_memory(config)
            # One DDS phase for the drive code (u_k = a sin 2π θ_k, 0 before the sweep)
            # and the references, as `SweepConfig.drive_code` and `SweepModel` compute it.
            phase = config.stimulus.phase_cycles(np.arange(n + 1), config.sample_rate_hz)
            u = config.drive_code(np.arange(n + 1))
            # drive_code[nbuf + k] = u_{k+1}, k = -nbuf .. n - 1.
            self.drive_code = jnp.asarray(np.concatenate([np.zeros(nbuf - 1), u]))
            arg = 2.0 * np.pi * phase[:n] + np.deg2rad(config.demod_phase_deg)
            self.ref_sin = jnp.asarray(np.sin(arg).reshape(rows, dec).T)
            self.ref_cos = jnp.asarray(np.cos(arg).reshape(rows, dec).T)
            bf = block_filter(config.lowpass.sos(), dec)
            self.filt_A_L = jnp.asarray(bf.A_L)
            self.filt_c_last = jnp.asarray(bf.c_last)
            self.filt_k = jnp.asarray(bf.k)
            self.filt_M = jnp.asarray(bf.M)
        else:
            last = config.drive_code(np.array([n]))
            self.drive_code = jnp.asarray(
                np.concatenate([np.asarray(sweep_model.drive_code)[1:], last])
            )
            self.ref_sin = sweep_model.ref_sin
            self.ref_cos = sweep_model.ref_cos
            self.filt_A_L = sweep_model.filt_A_L
            self.filt_c_last = sweep_model.filt_c_last
            self.filt_k = sweep_model.filt_k
            self.filt_M = sweep_model.filt_M
        self.sample_period_s = config.sample_period_s
        # SweepModel clips the whole-sample delay at delay_line_length - 2.
        self.max_loop_delay_s = (nbuf - 2) * config.sample_period_s

    def displacement(self, device: DriveMode) -> Float[Array, "dec rows"]:
        """Drive displacement $x(kT_s)$ of the advanced drive code, `[j, n]` for $k = nD + j$.

        `SweepModel.displacement` with the closed-form plant; its 2×2 products written
        out elementwise (XLA:CPU runs the tiny batched dots of a forward-mode Jacobian
        ~8× slower than the fused elementwise arithmetic, in the same order).
        """
        cfg = self.config
        dec, rows = cfg.decimation, cfg.n_rows
        plant, d = discretize_drive(device, cfg.sample_rate_hz)
        u0, u1 = delayed_codes(self.drive_code, d, cfg)
        Ad = plant.Ad
        g0 = plant.gamma0[:, 0]
        g1 = plant.gamma1[:, 0]

        # Response of every block from zero state, all blocks at once.
        def within(p, xs):
            a, b = xs
            x0 = Ad[0, 0] * p[0] + Ad[0, 1] * p[1] + g0[0] * a + g1[0] * b
            x1 = Ad[1, 0] * p[0] + Ad[1, 1] * p[1] + g0[1] * a + g1[1] * b
            return (x0, x1), p[0]

        zeros = jnp.zeros(rows, self.drive_code.dtype)
        (e0, e1), x_part = jax.lax.scan(within, (zeros, zeros), (u0, u1))

        # Block-start states s_n, then the free response A_d^j s_n inside each block.
        Ad_L = jnp.linalg.matrix_power(Ad, dec)

        def across(s, p):
            s0 = Ad_L[0, 0] * s[0] + Ad_L[0, 1] * s[1] + p[0]
            s1 = Ad_L[1, 0] * s[0] + Ad_L[1, 1] * s[1] + p[1]
            return (s0, s1), s

        zero = jnp.zeros((), self.drive_code.dtype)
        _, (s0, s1) = jax.lax.scan(across, (zero, zero), (e0, e1))

        def powers(P, _):
            return _mul2(P, Ad), P[0]

        _, first_rows = jax.lax.scan(powers, jnp.eye(2), None, length=dec)
        return x_part + (first_rows[:, 0:1] * s0[None, :] + first_rows[:, 1:2] * s1[None, :])

    def demodulate(self, x_m: Float[Array, "dec rows *c"]) -> Float[Array, "rows 2 *c"]:
        """LPF'd mixer outputs $[D_I, D_Q]$ at the rows from ADC readings `x_m`.

        Linear in `x_m`: every trailing index of `x_m` is an independent reading (a
        Jacobian column), demodulated by the same matrix products.
        """
        dec, rows = x_m.shape[:2]
        tail = x_m.shape[2:]
        x = x_m.reshape(dec, rows, -1)
        v = jnp.stack([x * self.ref_sin[..., None], x * self.ref_cos[..., None]], axis=2)
        v = v.reshape(dec, -1)  # (dec, rows · 2 · c)
        direct = (self.filt_k @ v).reshape(rows, -1)
        drive = (self.filt_M.T @ v).reshape(-1, rows, direct.shape[1])  # (q, rows, 2c)

        def across(q, xs):
            g, dk = xs
            y = self.filt_c_last @ q + dk
            return self.filt_A_L @ q + g, y

        q0 = jnp.zeros((self.filt_A_L.shape[0], direct.shape[1]), x.dtype)
        _, y = jax.lax.scan(across, q0, (jnp.moveaxis(drive, 1, 0), direct))
        return y.reshape(rows, 2, *tail)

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


def _mul2(P, A):
    """2×2 matrix product written out (same order as a dot of length 2)."""
    return jnp.stack(
        [
            jnp.stack(
                [P[0, 0] * A[0, 0] + P[0, 1] * A[1, 0], P[0, 0] * A[0, 1] + P[0, 1] * A[1, 1]]
            ),
            jnp.stack(
                [P[1, 0] * A[0, 0] + P[1, 1] * A[1, 0], P[1, 0] * A[0, 1] + P[1, 1] * A[1, 1]]
            ),
        ]
    )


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
