r"""Noise sources of the closed loop: densities and their per-sample equivalents.

- Thermomechanical force noise on each mode: one-sided PSD $S_f = 4k_BT\,c/m^2
  = 4k_BT\,\omega/(Q\,m)$ of force per unit mass, (m/s²)²/Hz.
- Pick-off noise referred to displacement: a density $e_n$ in m/√Hz (one-sided).
- A white sequence held for one sample (ZOH) with per-sample variance $\sigma^2$ has a
  one-sided PSD $2\sigma^2/f_s$ near DC, so $\sigma = \sqrt{S f_s/2}$.
- Loop-delay drift: a first-order Gauss–Markov process updated every $\Delta t$,
  $\delta_{n+1} = \rho\,\delta_n + \sqrt{1-\rho^2}\,\sigma\,w_n$, $\rho = e^{-\Delta t/T_c}$,
  stationary rms $\sigma$, correlation time $T_c$.
"""

from __future__ import annotations

import jax.numpy as jnp

from . import _x64  # noqa: F401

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
