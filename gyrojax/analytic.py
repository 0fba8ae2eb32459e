r"""Steady-state formulas of the paper, used as test oracles (Eqs. 4, 5, 8–10, 17, 25–30).

- Continuous-time closed forms: `resonator_gain`, `resonator_phase_deg` (Eqs. 4, 5), the
  phase-locked drive (`locked_drive_frequency_hz`, `drive_frequency_offset_hz`,
  `locked_amplitude_gain`; Eqs. 7–10), `ftr_rate_output` (Eq. 17) and the compensator
  (`reference_demodulation`, `compensator_residual_phase_deg`,
  `compensator_fixed_point_deg`; Eqs. 25–30); elementwise on numpy or JAX arrays.
- The sampled chain exactly: `sampled_drive_response` (DAC code to $x(kT_s)$ of the
  delayed-ZOH plant), `sampled_phase_deg`, `sampled_compensator_fixed_point_deg`, and
  `sweep_steady_state` ($D_I$, $D_Q$ at a constant drive frequency, 2f ripple included).

Phases in degrees, a lag negative, $\varphi_x^* \in (-180^\circ, 0^\circ]$,
$\varphi_e(f) = -360^\circ f(\tau + T_s/2)$. The signs are derived, not copied (the printed
Eqs. 8–10 have typos): docs/design.md §2–§4.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import _x64  # noqa: F401
from .params import DriveMode, phase_delay_deg
from .plant import discretize_drive_mode


def _xp(*args):
    """numpy for plain numbers/arrays, jax.numpy as soon as one argument is a JAX array."""
    return jnp if any(isinstance(a, jax.Array) for a in args) else np


def _wrap_deg(x, xp=np):
    """Wrap an angle to $(-180^\\circ, 180^\\circ]$."""
    return 180.0 - xp.mod(180.0 - x, 360.0)


# --- drive resonator: Eqs. 4 and 5 -------------------------------------------------


def _detuning(f_drive_hz, f_hz, xp):
    r"""$\omega_x^2-\omega_d^2$ as $4\pi^2(f_x-f_d)(f_x+f_d)$: no cancellation near resonance.

    (The difference of squares loses $\log_{10}(f/2|f_x-f_d|)$ digits, 4 at 0.1 Hz.)
    """
    return (2.0 * xp.pi) ** 2 * (f_hz - f_drive_hz) * (f_hz + f_drive_hz)


def resonator_gain(f_drive_hz, f_hz, Q, mass=1.0):
    r"""Displacement amplitude per unit force amplitude of the drive resonator (Eq. 4).

    $A_g = \dfrac{1/m}{\sqrt{(\omega_x^2-\omega_d^2)^2 + \omega_x^2\omega_d^2/Q_x^2}}$,
    the magnitude of Eq. 2 at $s = j\omega_d$.

    **Arguments:**

    - `f_drive_hz`: drive frequency $\omega_d/2\pi$.
    - `f_hz`: natural frequency $\omega_x/2\pi$.
    - `Q`: quality factor $Q_x$.
    - `mass`: modal mass $m_x$ (1 gives the per-unit-mass gain of `gyrojax.plant`).

    **Returns:** $A_g$ in metres per newton (per unit force per unit mass when `mass=1`).
    """
    xp = _xp(f_drive_hz, f_hz, Q, mass)
    wd = 2.0 * xp.pi * f_drive_hz
    wx = 2.0 * xp.pi * f_hz
    return (1.0 / mass) / xp.sqrt(_detuning(f_drive_hz, f_hz, xp) ** 2 + (wx * wd / Q) ** 2)


def resonator_phase_deg(f_drive_hz, f_hz, Q):
    r"""Phase of the drive resonator $\varphi_x^* = \angle G(j\omega_d)$ in degrees (Eq. 5).

    Eq. 5's two branches ($-\arctan$ below resonance, $-180^\circ + \arctan$ above) are
    one expression, $\varphi_x^* = -\mathrm{atan2}(\omega_x\omega_d/Q_x,\;
    \omega_x^2-\omega_d^2)$, which lies in $(-180^\circ, 0^\circ]$: $0^\circ$ at DC,
    $-90^\circ$ at $\omega_d=\omega_x$, towards $-180^\circ$ far above.

    **Arguments:**

    - `f_drive_hz`: drive frequency in Hz.
    - `f_hz`: natural frequency in Hz.
    - `Q`: quality factor.

    **Returns:** $\varphi_x^*$ in degrees.
    """
    xp = _xp(f_drive_hz, f_hz, Q)
    wd = 2.0 * xp.pi * f_drive_hz
    wx = 2.0 * xp.pi * f_hz
    return -xp.degrees(xp.arctan2(wx * wd / Q, _detuning(f_drive_hz, f_hz, xp)))


# --- phase-locked drive: Eqs. 6-10 -------------------------------------------------


def _lock_ratio(Q, phase_delay_deg, xp):
    """$\\omega_d/\\omega_x = \\sqrt{1+r^2} + r$ with $r = \\tan(\\varphi_e)/(2Q)$."""
    r = xp.tan(xp.radians(phase_delay_deg)) / (2.0 * Q)
    return xp.sqrt(1.0 + r**2) + r


def locked_drive_frequency_hz(f_hz, Q, phase_delay_deg):
    r"""Drive frequency where a PLL holding the total phase at $-90^\circ$ locks (Eq. 8).

    The PLL (with $\varphi_0 = 0$) holds $\varphi_x^* + \varphi_e = -90^\circ$ (Eq. 6), so
    the resonator runs at $\varphi_x^* = -90^\circ - \varphi_e$. For a lag
    ($\varphi_e < 0$) that is *above* $-90^\circ$, i.e. on the low-frequency side of the
    phase curve: **the drive locks below resonance**, $f_d < f_x$ (as the paper states
    under Eq. 6); a lead locks above it.

    Eq. 7, $\tan(90^\circ + \varphi_e) = \omega_x\omega_d/(Q_x(\omega_x^2-\omega_d^2))$,
    is a quadratic in $\omega_d$ whose positive root is

    $\omega_d = \omega_x\left(\sqrt{1 + r^2} + r\right)$, $\quad r = \tan\varphi_e/(2Q_x)$,

    which is Eq. 8, $\omega_d = \omega_x\,(1 - \sqrt{1 + (2Q_x\cot\varphi_e)^2})/
    (2Q_x\cot\varphi_e)$, written without the $\cot$ singularity at $\varphi_e = 0$. (The
    paper prints Eq. 8 with $\omega_x^2$ under the root and $\omega_x$ in the numerator
    instead of the factor $\omega_x$ in front: dimensionally inconsistent, a typo.)

    $\varphi_e$ is the loop phase *at the lock frequency*; for a pure delay it changes by
    $-360^\circ\,\Delta f\,(\tau+T_s/2)$ between $f_x$ and $f_d$ (about $3\times10^{-5}$
    degrees for Table 1), see `locked_drive_frequency_for_delay_hz`.

    **Arguments:**

    - `f_hz`: natural frequency $f_x$ in Hz.
    - `Q`: quality factor $Q_x$.
    - `phase_delay_deg`: loop phase $\varphi_e$ in degrees, in $(-90^\circ, 90^\circ)$.

    **Returns:** the locked drive frequency $f_d$ in Hz.
    """
    xp = _xp(f_hz, Q, phase_delay_deg)
    return f_hz * _lock_ratio(Q, phase_delay_deg, xp)


def drive_frequency_offset_hz(f_hz, Q, phase_delay_deg):
    r"""$\Delta\omega/2\pi = f_x - f_d$ of the phase-locked drive (Eq. 9), in Hz.

    $\Delta\omega = \omega_x\,(1 - r - \sqrt{1+r^2})$ with $r = \tan\varphi_e/(2Q_x)$;
    positive for a lag. To first order $\Delta f \approx -f_x\tan\varphi_e/(2Q_x)$:
    20.6 mHz for Table 1 at $\varphi_e = -5.56^\circ$. Computed in this form (not as
    $f_x - f_d$) so that it keeps full relative precision.

    **Arguments:** as `locked_drive_frequency_hz`.

    **Returns:** $f_x - f_d$ in Hz.
    """
    xp = _xp(f_hz, Q, phase_delay_deg)
    r = xp.tan(xp.radians(phase_delay_deg)) / (2.0 * Q)
    # 1 - sqrt(1 + r^2) = -r^2 / (1 + sqrt(1 + r^2)) avoids cancellation.
    return f_hz * (-r - r**2 / (1.0 + xp.sqrt(1.0 + r**2)))


def locked_amplitude_gain(f_hz, Q, phase_delay_deg, mass=1.0):
    r"""Resonator gain $A_g$ at the phase-locked drive frequency (Eq. 10).

    Eq. 4 at $\omega_d = \omega_x - \Delta\omega$:

    $A_g = \dfrac{1/m}{\sqrt{\Delta\omega^2(2\omega_x - \Delta\omega)^2
    + \omega_x^2(\omega_x-\Delta\omega)^2/Q_x^2}}$

    (the paper prints $2\omega_x + \Delta\omega$, a sign typo given its definition
    $\Delta\omega = \omega_x - \omega_d$; the two differ by a relative $10^{-5}$ in the
    first term). Equivalently $A_g = \cos\varphi_e \cdot Q_x/(m\,\omega_x\omega_d)$, since
    $|\sin\varphi_x^*| = \cos\varphi_e$ at the lock.

    **Arguments:** as `locked_drive_frequency_hz`, plus `mass` (see `resonator_gain`).

    **Returns:** $A_g$ at the lock.
    """
    xp = _xp(f_hz, Q, phase_delay_deg, mass)
    wx = 2.0 * xp.pi * f_hz
    dw = 2.0 * xp.pi * drive_frequency_offset_hz(f_hz, Q, phase_delay_deg)
    return (1.0 / mass) / xp.sqrt((dw * (2.0 * wx - dw)) ** 2 + (wx * (wx - dw) / Q) ** 2)


def locked_drive_frequency_for_delay_hz(f_hz, Q, loop_delay_s, sample_rate_hz, iterations=4):
    r"""Lock frequency of Eq. 8 with $\varphi_e$ evaluated self-consistently at $f_d$.

    For a pure transport delay $\varphi_e(f) = -360^\circ f(\tau+T_s/2)$ depends on the
    frequency the PLL settles at; a fixed-point iteration $f \leftarrow$ Eq. 8 with
    $\varphi_e(f)$ contracts by $\sim 360^\circ(\tau + T_s/2)\,\partial f_d/\partial\varphi_e
    \approx 10^{-5}$ per step, so four iterations reach round-off.

    **Arguments:**

    - `f_hz`, `Q`: the resonator.
    - `loop_delay_s`: $\tau$ in seconds.
    - `sample_rate_hz`: $f_s$ (for the ZOH's $T_s/2$).
    - `iterations`: fixed-point iterations.

    **Returns:** $f_d$ in Hz (continuous-time model; see `sampled_drive_response` for the
    sampled chain).
    """
    fd = f_hz
    for _ in range(iterations):
        fd = locked_drive_frequency_hz(f_hz, Q, phase_delay_deg(fd, loop_delay_s, sample_rate_hz))
    return fd


# --- sense mode under double-loop FTR: Eq. 17 --------------------------------------


class RateOutput(NamedTuple):
    """The terms of Eq. 17: $V_\\Omega$ = `coriolis` + `quadrature` + `in_phase` = `total`."""

    coriolis: object
    quadrature: object
    in_phase: object
    total: object


def ftr_rate_output(
    omega_rad_s, A_x, f_drive_hz, phi_x_star_deg, kxy, cxy, K_vf=1.0, m_y=1.0
) -> RateOutput:
    r"""In-phase FTR feedback $V_\Omega$ of the sense mode, split into its terms (Eq. 17).

    $V_\Omega K_{vf} = \underbrace{-2m_yA_x\omega_d\Omega\sin\varphi_x^*}_{\text{Coriolis}}
    \;\underbrace{-\,k_{xy}A_x\cos\varphi_x^*}_{\text{quadrature}}
    \;+\underbrace{c_{xy}A_x\omega_d\sin\varphi_x^*}_{\text{in-phase}}$.

    At $\varphi_x^* = -90^\circ$ the quadrature term vanishes and the Coriolis term is
    $2m_yA_x\omega_d\Omega$; a loop phase error tilts $\varphi_x^*$ and leaks
    $k_{xy}A_x\cos\varphi_x^*$ into the rate channel. With the per-unit-mass couplings
    of `gyrojax.params.Resonator` (`kxy` in rad²/s², `dxy` in rad/s) use `m_y=1`;
    with the paper's forces (N/m, N·s/m) pass the modal mass.

    Conventions: this is Eq. 17 as the paper derives it, with its Eq. 14 balance
    $F_y + K_{vf}(V_\Omega\sin + V_Q\cos) = 0$ and its forces $F_i = +c_{xy}\dot x$,
    $F_q = +k_{xy}x$ (Eq. 11). `gyrojax.loop` follows docs/design.md §§2 and 4 instead: the
    couplings sit on the left of Eq. 1 (forces $-d_{yx}\dot x$, $-k_{yx}x$) and the
    feedback code is $u_y = -(V_\Omega\sin\theta + V_Q\cos\theta)$. Both flips cancel
    in the quadrature and in-phase terms, but the Coriolis force $-2\Omega\dot x$ has the
    same sign in both, so in `gyrojax.loop` the Coriolis term of $V_\Omega$ is the
    negative of the one returned here (`tests/test_loop.py` compares with
    $\Omega\to-\Omega$ for that reason).

    **Arguments:**

    - `omega_rad_s`: input rate $\Omega$ in rad/s.
    - `A_x`: drive displacement amplitude in m.
    - `f_drive_hz`: drive frequency $\omega_d/2\pi$.
    - `phi_x_star_deg`: resonator phase $\varphi_x^*$ at the drive frequency (Eq. 5).
    - `kxy`: anisoelastic coupling; `cxy`: nonproportional damping coupling.
    - `K_vf`: feedback transfer coefficient, force per code.
    - `m_y`: sense-mode mass.

    **Returns:** `RateOutput(coriolis, quadrature, in_phase, total)` in feedback codes.
    """
    xp = _xp(omega_rad_s, A_x, f_drive_hz, phi_x_star_deg, kxy, cxy, K_vf, m_y)
    wd = 2.0 * xp.pi * f_drive_hz
    phi = xp.radians(phi_x_star_deg)
    coriolis = -2.0 * m_y * A_x * wd * omega_rad_s * xp.sin(phi) / K_vf
    quadrature = -kxy * A_x * xp.cos(phi) / K_vf
    in_phase = cxy * A_x * wd * xp.sin(phi) / K_vf
    return RateOutput(coriolis, quadrature, in_phase, coriolis + quadrature + in_phase)


# --- online compensator: Eqs. 25-30 ------------------------------------------------


def reference_demodulation(A_r, K_d, phi_r_deg, phi0_deg):
    r"""DC part of the reference-tone demodulation (Eq. 27).

    $D_{ref} = \tfrac12K_dA_r\sin(\varphi_r-\varphi_0)$: $x_m$'s component
    $A_r\sin(\omega_rt+\varphi_r)$ times $\cos(\omega_rt+\varphi_0)$,
    low-pass filtered (the LPF's DC gain is taken as 1).

    **Arguments:**

    - `A_r`: reference displacement amplitude; `K_d`: demodulation gain.
    - `phi_r_deg`: total phase of the reference tone, $\varphi_e + \varphi_r^*$ (Eq. 25).
    - `phi0_deg`: demodulation initial phase $\varphi_0$.

    **Returns:** $D_{ref}$.
    """
    xp = _xp(A_r, K_d, phi_r_deg, phi0_deg)
    return 0.5 * K_d * A_r * xp.sin(xp.radians(phi_r_deg - phi0_deg))


def compensator_residual_phase_deg(f_drive_hz, reference_offset_hz, f_hz, Q):
    r"""Systematic error $\varepsilon = \varphi_r^* + 180^\circ$ of the P-F method (Eq. 28).

    The paper approximates the resonator phase at $f_r = f_d + \Delta f_r$ by
    $\varphi_r^* \approx -180^\circ$ (Eq. 28); the exact value from Eq. 5 is
    $\varphi_r^* = -180^\circ + \arctan(\omega_x\omega_r/(Q_x(\omega_r^2-\omega_x^2)))$,
    so $\varepsilon = \arctan(\omega_x\omega_r/(Q_x(\omega_r^2-\omega_x^2)))
    \approx f_x/(2Q_x\Delta f_r)$ rad: $+0.153^\circ$ for Table 1 and $\Delta f_r$ = 80 Hz.

    **Arguments:**

    - `f_drive_hz`: drive frequency $f_d$; `reference_offset_hz`: $\Delta f_r = f_r - f_d$
      (> 0, the paper's $\omega_r > \omega_d$).
    - `f_hz`, `Q`: the resonator.

    **Returns:** $\varepsilon$ in degrees (positive).
    """
    fr = f_drive_hz + reference_offset_hz
    return resonator_phase_deg(fr, f_hz, Q) + 180.0


def compensator_fixed_point_deg(
    f_drive_hz, reference_offset_hz, f_hz, Q, loop_delay_s, sample_rate_hz
):
    r"""Demodulation phase $\varphi_0$ where the compensator's $D_{ref}$ is nulled (Eqs. 25–30).

    With $\varphi_r = \varphi_e(f_r) + \varphi_r^*$ (Eq. 25), $D_{ref} = 0$ (Eq. 27) at
    $\varphi_0 = \varphi_r - 180^\circ = \varphi_e(f_r) + \varepsilon$, with
    $\varepsilon$ = `compensator_residual_phase_deg` (docs/design.md §4). Eq. 30's
    $\varphi_0 = \varphi_e$ is this with $\varepsilon = 0$ and $\varphi_e$ read at $f_r$,
    not at $f_x$: for Table 1, $\varphi_e(f_r) = -5.689^\circ$ and the method settles at
    $-5.536^\circ$, $+0.024^\circ$ from $\varphi_e(f_x) = -5.56^\circ$.

    This is the continuous-time model ($\varphi_e$ of docs/design.md §3); the sampled chain's
    exact value is `sampled_compensator_fixed_point_deg`.

    **Arguments:**

    - `f_drive_hz`, `reference_offset_hz`: as `compensator_residual_phase_deg`.
    - `f_hz`, `Q`: the resonator.
    - `loop_delay_s`, `sample_rate_hz`: the loop delay $\tau$ and $f_s$.

    **Returns:** $\varphi_0$ in degrees.
    """
    fr = f_drive_hz + reference_offset_hz
    return phase_delay_deg(fr, loop_delay_s, sample_rate_hz) + compensator_residual_phase_deg(
        f_drive_hz, reference_offset_hz, f_hz, Q
    )


# --- the sampled chain, exactly ----------------------------------------------------


def sampled_drive_response(f_drive_hz, device: DriveMode, sample_rate_hz: float):
    r"""Steady-state complex gain from DAC code $u_k$ to $x(kT_s)$ of the sampled drive mode.

    With the delayed-ZOH recurrence of `gyrojax.plant`
    ($s_{k+1} = A_ds_k + \Gamma_1u_{k-d-1} + \Gamma_0u_{k-d}$) and $x = e_1^Ts$,

    $H(z) = e_1^T(zI - A_d)^{-1}(\Gamma_0z^{-d} + \Gamma_1z^{-d-1})$,
    $\quad z = e^{j2\pi fT_s}$,

    so $u_k = a\sin\theta_k$ at constant $f$ gives $x(kT_s) = a|H|\sin(\theta_k+\angle H)$
    once transients have decayed. The ADC gain $g$ is *not* included.

    $\angle H$ differs from `continuous_phase_deg` (Eq. 5 plus $\varphi_e$) only through
    aliasing of the ZOH staircase: $H = \tfrac{1-z^{-1}}{T_s}\sum_n
    G(j\omega_n)e^{-j\omega_n\tau}/(j\omega_n)$, $\omega_n = \omega + 2\pi nf_s$, and the
    $n\neq0$ terms are small where $|G|$ is large: for Table 1 at 200 kHz the two phases
    differ by $3\times10^{-9}$ degrees at $f_x$, $2\times10^{-7}$ degrees within ±1 Hz
    and $2\times10^{-5}$ degrees at ±100 Hz, growing to 0.06° at 20 kHz (tested). The
    magnitudes differ by the ZOH's $\mathrm{sinc}(\pi f/f_s)$, a relative $5\times10^{-4}$.

    **Arguments:**

    - `f_drive_hz`: drive frequency (scalar or array).
    - `device`: the drive mode (its `gain` is ignored).
    - `sample_rate_hz`: controller rate $f_s$.

    **Returns:** complex $H$ (JAX array, differentiable in `device`).
    """
    (plant, d) = discretize_drive_mode(device, sample_rate_hz)
    f = jnp.asarray(f_drive_hz, dtype=jnp.float64)
    z = jnp.exp(2j * jnp.pi * f / sample_rate_hz)
    Ad = plant.Ad
    g0 = plant.gamma0[:, 0]
    g1 = plant.gamma1[:, 0]
    # e1^T (zI - Ad)^{-1} for a 2x2 matrix: first row of adj(zI - Ad) / det.
    det = (z - Ad[0, 0]) * (z - Ad[1, 1]) - Ad[0, 1] * Ad[1, 0]
    row0 = z - Ad[1, 1]
    row1 = Ad[0, 1]
    zd = z ** (-d.astype(jnp.float64))
    v0 = g0[0] * zd + g1[0] * zd / z
    v1 = g0[1] * zd + g1[1] * zd / z
    return (row0 * v0 + row1 * v1) / det


def continuous_phase_deg(f_drive_hz, device: DriveMode, sample_rate_hz: float):
    r"""Eq. 5's resonator phase plus the loop phase $\varphi_e(f) = -360^\circ f(\tau+T_s/2)$.

    The phase a continuous-time model of the sweep predicts for $\mathrm{atan2}(D_Q, D_I)$
    at $\varphi_0 = 0$ (Eq. 20 with $\varphi_l = \varphi_x^*$); not wrapped, so it runs
    below $-180^\circ$ above resonance when $\varphi_e < 0$. See
    `sampled_drive_response` for how it differs from the sampled chain.

    **Arguments:**

    - `f_drive_hz`: drive frequency in Hz.
    - `device`: the drive mode.
    - `sample_rate_hz`: $f_s$.

    **Returns:** phase in degrees.
    """
    return resonator_phase_deg(f_drive_hz, device.f_hz, device.Q) + phase_delay_deg(
        f_drive_hz, device.loop_delay_s, sample_rate_hz
    )


def sampled_phase_deg(f_drive_hz, device: DriveMode, sample_rate_hz: float):
    """$\\angle$`sampled_drive_response` in degrees, unwrapped to lie within 180° of
    `continuous_phase_deg` (so the two compare directly)."""
    h = sampled_drive_response(f_drive_hz, device, sample_rate_hz)
    ref = continuous_phase_deg(jnp.asarray(f_drive_hz), device, sample_rate_hz)
    return ref + _wrap_deg(jnp.degrees(jnp.angle(h)) - ref, jnp)


def sampled_compensator_fixed_point_deg(
    f_drive_hz, reference_offset_hz, device: DriveMode, sample_rate_hz: float
):
    r"""Exact $\varphi_0$ nulling $D_{ref}$ in the sampled chain: $\angle H(f_r) + 180^\circ$.

    $x_m \supset g\,a_r|H(f_r)|\sin(\theta_r + \angle H(f_r))$ demodulated with
    $\cos(\theta_r+\varphi_0)$ has DC part $\propto\sin(\angle H(f_r) - \varphi_0)$, zero
    at $\varphi_0 = \angle H(f_r) - 180^\circ$ (the branch the paper's integrator holds,
    Eq. 29), returned wrapped to $(-180^\circ, 180^\circ]$. Agrees with
    `compensator_fixed_point_deg` to the aliasing difference of `sampled_drive_response`.

    **Arguments:** as `compensator_fixed_point_deg`, with the resonator and delay from
    `device`.

    **Returns:** $\varphi_0$ in degrees.
    """
    fr = f_drive_hz + reference_offset_hz
    h = sampled_drive_response(fr, device, sample_rate_hz)
    return _wrap_deg(jnp.degrees(jnp.angle(h)) - 180.0, jnp)


class SteadyState(NamedTuple):
    """Steady-state demodulator outputs (LSB) of a sweep at one constant frequency.

    `d_i`, `d_q`: the LPF outputs at the requested sample (DC + 2f ripple);
    `dc_i`, `dc_q`: their DC parts; `amplitude`, `phase_deg`: hypot and atan2 of the DC
    parts (phase as `sampled_phase_deg` minus $\\varphi_0$, unwrapped).
    """

    d_i: object
    d_q: object
    dc_i: object
    dc_q: object
    amplitude: object
    phase_deg: object


def sweep_steady_state(f_drive_hz, device: DriveMode, config, sample_index=None) -> SteadyState:
    r"""Steady-state $(D_I, D_Q)$ of `gyrojax.sweep` at a constant drive frequency.

    With $x_m(k) = g\,a|H|\sin(\theta_k+\psi)$, $\psi = \angle H$ (`sampled_drive_response`),
    the mixers of docs/design.md §3 give (Eqs. 18, 19)

    $x_m\sin(\theta_k+\varphi_0) = \tfrac12ga|H|[\cos(\psi-\varphi_0)
    - \cos(2\theta_k+\psi+\varphi_0)]$,

    $x_m\cos(\theta_k+\varphi_0) = \tfrac12ga|H|[\sin(\psi-\varphi_0)
    + \sin(2\theta_k+\psi+\varphi_0)]$,

    and the Butterworth LPF $L(z)$ passes the DC terms with gain $L(1)$ and the 2f terms
    with $L(e^{j4\pi fT_s})$ (`scipy.signal.sosfreqz`), exactly, because the DDS phase
    advances by $2\pi fT_s$ per sample. The ripple is evaluated at the DDS phase
    $\theta_k$ = `config.stimulus.phase_cycles(sample_index)`; with
    `sample_index=None` only the DC part is returned (`d_i = dc_i`). Noise-free and
    unquantised (no ADC rounding).

    **Arguments:**

    - `f_drive_hz`: the (constant) drive frequency in Hz, a Python/numpy scalar.
    - `device`: the drive mode (differentiable: everything in `device` stays in JAX).
    - `config`: a `gyrojax.sweep.SweepConfig` (rate, $\varphi_0$, LPF, amplitude).
    - `sample_index`: controller sample $k$ at which to evaluate the 2f ripple.

    **Returns:** a `SteadyState`.
    """
    fs = config.sample_rate_hz
    amp = config.stimulus.amplitude
    phi0 = np.deg2rad(config.demod_phase_deg)
    sos = config.lpf_sos
    f = float(f_drive_hz)
    import scipy.signal  # here: a closed-loop fit imports this module, never scipy

    _, L = scipy.signal.sosfreqz(sos, worN=np.array([0.0, 2.0 * f]), fs=fs)
    h = sampled_drive_response(f, device, fs)
    half = 0.5 * device.gain * amp * jnp.abs(h)
    psi = jnp.angle(h)
    dc_i = half * jnp.real(L[0]) * jnp.cos(psi - phi0)
    dc_q = half * jnp.real(L[0]) * jnp.sin(psi - phi0)
    if sample_index is None:
        d_i, d_q = dc_i, dc_q
    else:
        theta = 2.0 * np.pi * float(config.stimulus.phase_cycles(sample_index, fs))
        arg = 2.0 * theta + psi + phi0 + np.angle(L[1])
        d_i = dc_i - half * np.abs(L[1]) * jnp.cos(arg)
        d_q = dc_q + half * np.abs(L[1]) * jnp.sin(arg)
    phase = sampled_phase_deg(f, device, fs) - config.demod_phase_deg
    return SteadyState(d_i, d_q, dc_i, dc_q, jnp.hypot(dc_i, dc_q), phase)
