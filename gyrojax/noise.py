r"""Noise sources of the closed loop: densities and their per-sample equivalents.

- Thermomechanical force noise on each mode: one-sided PSD $S_f = 4k_BT\,c/m^2
  = 4k_BT\,\omega/(Q\,m)$ of force per unit mass, (m/s²)²/Hz.
- Pick-off noise referred to displacement: a density $e_n$ in m/√Hz (one-sided).
- A white sequence held for one sample (ZOH) with per-sample variance $\sigma^2$ has a
  one-sided PSD $2\sigma^2/f_s$ near DC, so $\sigma = \sqrt{S f_s/2}$.
- Loop-delay drift: a first-order Gauss–Markov process updated every $\Delta t$,
  $\delta_{n+1} = \rho\,\delta_n + \sqrt{1-\rho^2}\,\sigma\,w_n$, $\rho = e^{-\Delta t/T_c}$,
  stationary rms $\sigma$, correlation time $T_c$.
- Rate noise (IEEE Std 952): flicker $B^2/(2\pi f)$ as a sum of such processes with
  log-spaced corners, a random walk $K^2/(2\pi f)^2$, both two-sided; a warm-up trend.
- Host-side closed forms of what the warm-up and a Gauss–Markov rate do to a record:
  its 1 s means and Allan variance (`warmup_bias_stability`, `warmup_allan_variance`).
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

from . import _x64  # noqa: F401

DPH_PER_DPS = 3600.0
"""°/h per °/s."""
DPH_RTH_PER_DPS_RTS = 3600.0 * 60.0
"""°/h/√h per °/s/√s (rate random walk)."""
BOLTZMANN_J_PER_K = 1.380649e-23
ZERO_CELSIUS_K = 273.15


def thermomechanical_force_psd(res, temperature_c):
    r"""$[S_{f,x}, S_{f,y}]$ = $4k_BT\,\omega/(Qm)$ per unit mass, one-sided, (m/s²)²/Hz.

    **Arguments:**

    - `res`: a `gyrojax.params.Resonator` (`fx_hz`, `fy_hz`, `Qx`, `Qy`, `mass_kg`).
    - `temperature_c`: temperature in °C.
    """
    kt4 = 4.0 * BOLTZMANN_J_PER_K * (temperature_c + ZERO_CELSIUS_K)
    wx = 2.0 * jnp.pi * res.fx_hz
    wy = 2.0 * jnp.pi * res.fy_hz
    return jnp.stack([kt4 * wx / (res.Qx * res.mass_kg), kt4 * wy / (res.Qy * res.mass_kg)])


def white_sigma(psd_one_sided, sample_rate_hz):
    """Per-sample rms of a ZOH white sequence with the given one-sided PSD: √(S fs/2)."""
    return jnp.sqrt(psd_one_sided * (0.5 * sample_rate_hz))


def pickoff_sigma(density_m_rthz, sample_rate_hz):
    """Per-sample displacement rms of pick-off noise of density `density_m_rthz` (m/√Hz)."""
    return density_m_rthz * jnp.sqrt(0.5 * sample_rate_hz)


def gauss_markov_coefficients(rms, correlation_time_s, step_s):
    r"""$(\rho, \sqrt{1-\rho^2}\,\sigma)$ of a Gauss–Markov process sampled every `step_s`."""
    rho = jnp.exp(-step_s / correlation_time_s)
    return rho, jnp.sqrt(1.0 - rho**2) * rms


# --- rate noise of the IEEE Std 952 form -------------------------------------------


def flicker_corners_hz(low_hz, high_hz, sections: int):
    """The `sections` corner frequencies, log-spaced from `low_hz` to `high_hz` (Hz)."""
    u = jnp.linspace(0.0, 1.0, sections)
    return low_hz * (high_hz / low_hz) ** u


def flicker_section_variance(bias_instability, low_hz, high_hz, sections: int):
    r"""Variance of each section, $B^2\Delta/\pi$, $\Delta = \ln(f_h/f_l)/(n-1)$.

    Lorentzians of equal variance $\sigma^2$, corners $\Delta$ apart in $\ln f$, sum to
    $\sum_i 2\sigma^2T_i/(1+(2\pi fT_i)^2) \to \pi\sigma^2/(\Delta\,2\pi f)$ between the
    corners (the sum over $\ln T_i$ of $\int_0^\infty du/(1+u^2) = \pi/2$), so
    $\sigma^2 = B^2\Delta/\pi$ gives $B^2/(2\pi f)$. Units: those of $B^2$.
    """
    spacing = jnp.log(high_hz / low_hz) / (sections - 1)
    return bias_instability**2 * spacing / jnp.pi


def flicker_psd(f_hz, bias_instability, low_hz, high_hz, sections: int):
    r"""Two-sided PSD of the sum of sections at `f_hz`, in the units of $B^2$/Hz.

    The closed form of the continuous-time sum, $\sum_i 2\sigma^2T_i/(1+(2\pi fT_i)^2)$
    with $T_i = 1/(2\pi f_i)$; it follows $B^2/(2\pi f)$ between the corners.
    """
    fc = flicker_corners_hz(low_hz, high_hz, sections)
    var = flicker_section_variance(bias_instability, low_hz, high_hz, sections)
    T = 1.0 / (2.0 * jnp.pi * fc)
    f = jnp.asarray(f_hz)[..., None]
    return jnp.sum(2.0 * var * T / (1.0 + (2.0 * jnp.pi * f * T) ** 2), axis=-1)


class RateNoiseCoefficients(NamedTuple):
    r"""One update of the rate-noise state $x_{n+1} = \rho\,x_n + \kappa\,w_n$ (°/s).

    Entries: the flicker sections, lowest corner first, then the random walk
    ($\rho = 1$, $\kappa = K\sqrt{\Delta t}$). `kick0` replaces `kick` at the first
    update: the sections start from their stationary law ($\sigma$), the walk from 0.
    """

    rho: Array
    kick: Array
    kick0: Array


def rate_noise_coefficients(noise, sections: int, step_s) -> RateNoiseCoefficients:
    r"""`RateNoiseCoefficients` of `noise` (a `gyrojax.loop.NoiseParams`) every `step_s`.

    The sections are sampled exactly (`gauss_markov_coefficients`: the sampled sequence
    has the continuous process's autocovariance at every lag), the walk as its
    increments' variance $K^2\Delta t$. A level of 0 gives kicks of exactly 0.
    """
    b = noise.bias_instability_dph / DPH_PER_DPS
    k = noise.rate_random_walk_dph_rth / DPH_RTH_PER_DPS_RTS
    lo, hi = noise.flicker_corner_low_hz, noise.flicker_corner_high_hz
    fc = flicker_corners_hz(lo, hi, sections)
    rms = jnp.sqrt(flicker_section_variance(b, lo, hi, sections))
    rho, kick = gauss_markov_coefficients(rms, 1.0 / (2.0 * jnp.pi * fc), step_s)
    one, walk = jnp.ones(1), k * jnp.sqrt(step_s) * jnp.ones(1)
    return RateNoiseCoefficients(
        rho=jnp.concatenate([rho, one]),
        kick=jnp.concatenate([kick, walk]),
        kick0=jnp.concatenate([rms * jnp.ones(sections), jnp.zeros(1)]),
    )


def rate_noise_update(state, coefficients: RateNoiseCoefficients, z, first):
    """The next rate-noise state from standard normals `z`; `first`: the run's first update."""
    kick = jnp.where(first, coefficients.kick0, coefficients.kick)
    return coefficients.rho * state + kick * z


def warmup_offset_c(noise, t_s):
    r"""The warm-up's offset $A(1 - e^{-t/\tau_w})$ (K) at `t_s`; a step for $\tau_w = 0$."""
    tau = noise.warmup_time_s
    safe = jnp.where(tau > 0, tau, 1.0)
    return noise.warmup_c * jnp.where(tau > 0, -jnp.expm1(-t_s / safe), 1.0)


# --- closed forms of the warm-up seen in a rate record (host-side, numpy) ----------


def warmup_rate_means(amplitude, warmup_time_s, start_s, record_s, averaging_s=1.0):
    r"""Means over consecutive `averaging_s` of $a(1 - e^{-t/\tau_w})$ from `start_s` (exact).

    $a$ = `amplitude` is the warm-up's rate offset (e.g. its temperature times a ZRO
    tempco); the mean over $[t, t+T]$ is $a(1 - \tau_w e^{-t/\tau_w}(1 - e^{-T/\tau_w})/T)$.
    """
    n = int(round(record_s / averaging_s))
    t = start_s + averaging_s * np.arange(n)
    tw = float(warmup_time_s)
    return amplitude * (1.0 - tw / averaging_s * np.exp(-t / tw) * -np.expm1(-averaging_s / tw))


def warmup_bias_stability(
    amplitude, warmup_time_s, start_s, record_s, averaging_s=1.0, white_density=0.0
):
    r"""Expected std (ddof 1) of the `averaging_s` means of the warm-up plus white noise.

    The warm-up's means are deterministic (`warmup_rate_means`); white rate noise of
    two-sided density $N$ (`white_density`, rate·√s) adds $N^2/T$ to the expected sample
    variance. Units: those of `amplitude`.
    """
    means = warmup_rate_means(amplitude, warmup_time_s, start_s, record_s, averaging_s)
    return float(np.sqrt(np.var(means, ddof=1) + white_density**2 / averaging_s))


def warmup_allan_variance(taus, amplitude, warmup_time_s, start_s, record_s):
    r"""Overlapping Allan variance of the warm-up over a record (continuous-time limit).

    The difference of consecutive τ-means of $a(1 - e^{-t/\tau_w})$ is
    $a(\tau_w/\tau)(1 - e^{-\tau/\tau_w})^2e^{-t/\tau_w}$; half its square, averaged over
    the $T - 2\tau$ of start times, is
    $\tfrac12 a^2(\tau_w/\tau)^2(1-e^{-\tau/\tau_w})^4\,\tau_w(e^{-2t_0/\tau_w} -
    e^{-2(t_0+T-2\tau)/\tau_w})/2(T-2\tau)$. For $\tau_w \gg T$ it is a ramp's
    $R^2\tau^2/2$, $R = a/\tau_w$. Units: those of $a^2$.
    """
    tau = np.asarray(taus, dtype=float)
    tw = float(warmup_time_s)
    span = record_s - 2.0 * tau
    decay = tw / (2.0 * span) * (np.exp(-2.0 * start_s / tw) - np.exp(-2.0 * (start_s + span) / tw))
    return 0.5 * (amplitude * tw / tau) ** 2 * np.expm1(-tau / tw) ** 4 * decay


def gauss_markov_allan_variance(taus, rms, correlation_time_s):
    r"""Allan variance of a first-order Gauss–Markov rate of stationary rms $\sigma$, time $T_c$.

    $\sigma^2(\tau) = \frac{\sigma^2}{x^2}\left(2x - 3 + 4e^{-x} - e^{-2x}\right)$,
    $x = \tau/T_c$ (IEEE Std 952 Annex C); $2\sigma^2\tau/3T_c$ for $\tau \ll T_c$ (a random
    walk), $2\sigma^2T_c/\tau$ for $\tau \gg T_c$ (white). Written with `expm1`: no
    cancellation at small $x$.
    """
    x = np.asarray(taus, dtype=float) / correlation_time_s
    return rms**2 / x**2 * (2.0 * x + 4.0 * np.expm1(-x) - np.expm1(-2.0 * x))
