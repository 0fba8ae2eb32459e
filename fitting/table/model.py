r"""The steady-state model of a lab frequency-response table.

$z(f) = g\,H(f)\,e^{-i[2\pi(f - f_\mathrm{ref})\tau + \varphi_\mathrm{ref}]} + b$ with
$H(f) = 1/(\omega_0^2 - \omega^2 + i\omega\omega_0/Q)$: each row is a settled response, so
the steady state describes it exactly. $g$ absorbs mass, drive and converter gains,
$\tau$ is a phase slope, $\varphi_\mathrm{ref}$ the phase at $f_\mathrm{ref}$ of everything
that is not the resonator, and $b$ the drive-to-sense feedthrough (fitted by default;
`fit_background=False`, `fit_delay=False` hold $b = 0$, $\tau = 0$).

Public name: `response_model`. docs/design.md §5 ("Lab tables: model") says why each
term is there.
"""

from __future__ import annotations

import math

import numpy as np
from jaxtyping import ArrayLike

__all__ = ["response_model"]


def response_model(
    freq_hz,
    *,
    f_hz: ArrayLike,
    Q: ArrayLike,
    gain: ArrayLike,
    delay_slope_s: ArrayLike = 0.0,
    reference_phase_deg: ArrayLike = 0.0,
    background: ArrayLike = 0.0,
    reference_freq_hz: ArrayLike = 0.0,
):
    r"""The table model $g H(f) e^{-i[2\pi(f - f_\mathrm{ref})\tau + \varphi_\mathrm{ref}]} + b$.

    **Arguments:**

    - `freq_hz`: drive frequencies, Hz.
    - `f_hz`, `Q`, `gain`: the resonance and the gain $g$ (response unit·s⁻²).
    - `delay_slope_s`: $\tau$, s; `reference_phase_deg`: $\varphi_\mathrm{ref}$, degrees.
    - `background`: the complex background $b$.
    - `reference_freq_hz`: $f_\mathrm{ref}$ (0: the phase is referred to $f = 0$).

    **Returns:** the complex response at each frequency.
    """
    f = np.asarray(freq_hz, dtype=np.float64)
    w = 2.0 * math.pi * f
    w0 = 2.0 * math.pi * f_hz
    h = 1.0 / ((w0 - w) * (w0 + w) + 1j * w * w0 / Q)
    phase = 2.0 * math.pi * (f - reference_freq_hz) * delay_slope_s + math.radians(
        reference_phase_deg
    )
    return gain * h * np.exp(-1j * phase) + background
