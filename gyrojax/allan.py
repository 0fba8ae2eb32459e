r"""Overlapping Allan deviation of a rate record, and the figures read off it (IEEE 952).

For a rate $\Omega_k$ sampled every $\tau_0$, with $\theta_k = \tau_0\sum_{j<k}\Omega_j$ its
integral and $\tau = m\tau_0$,

$\sigma^2(\tau) = \dfrac{1}{2\tau^2(N-2m)}\sum_{k=0}^{N-2m-1}
(\theta_{k+2m} - 2\theta_{k+m} + \theta_k)^2$

over all $N-2m$ overlapping triples ($N$ + 1 points of $\theta$). White rate noise of
two-sided PSD $N^2$ gives $\sigma(\tau) = N/\sqrt\tau$, so the angle random walk is
$\sigma(1\,\mathrm{s})$ in the rate's unit·√s ("°/h/√Hz" = °/h at τ = 1 s; divide by 60
for °/√h). Bias instability is the flat floor, reported as $\min_\tau\sigma/0.664$.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

BIAS_INSTABILITY_FACTOR = 0.664
"""$\\sqrt{2\\ln 2/\\pi}$: the Allan floor of flicker rate noise over its coefficient."""


def octave_taus(n_samples: int, sample_period_s: float, per_octave: int = 4) -> np.ndarray:
    """Averaging times $m\\tau_0$, `per_octave` per factor of two, up to a third of the record."""
    m_max = max(1, n_samples // 3)
    m = np.unique(np.round(2.0 ** np.arange(0.0, np.log2(m_max) + 1e-9, 1.0 / per_octave)))
    return m.astype(np.int64) * sample_period_s


def allan_deviation(rate, sample_period_s: float, taus=None):
    """Overlapping Allan deviation of `rate` at averaging times `taus` (s).

    **Arguments:**

    - `rate`: 1-D array, one rate sample per `sample_period_s`.
    - `sample_period_s`: $\\tau_0$.
    - `taus`: averaging times; rounded to whole multiples of $\\tau_0$ (default
      `octave_taus`). Times longer than a third of the record are dropped.

    **Returns:** `(taus, adev)` with the taus actually used.
    """
    y = np.asarray(rate, dtype=np.float64)
    if y.ndim != 1 or y.size < 3:
        raise ValueError(f"rate must be a 1-D record of at least 3 samples, got {y.shape}")
    n = y.size
    if taus is None:
        taus = octave_taus(n, sample_period_s)
    m = np.unique(np.round(np.asarray(taus, dtype=np.float64) / sample_period_s).astype(np.int64))
    m = m[(m >= 1) & (m <= (n - 1) // 2)]
    theta = np.concatenate([[0.0], np.cumsum(y)]) * sample_period_s
    adev = np.empty(m.size)
    for i, mi in enumerate(m):
        d = theta[2 * mi :] - 2.0 * theta[mi:-mi] + theta[: -2 * mi]
        tau = mi * sample_period_s
        adev[i] = np.sqrt(np.mean(d * d) / (2.0 * tau * tau))
    return m * sample_period_s, adev


class NoiseFigures(NamedTuple):
    """`arw`: σ at τ = 1 s (rate unit·√s); `bias_instability`: min σ / 0.664 (rate unit)
    and `bias_instability_tau_s` where the minimum lies."""

    arw: float
    bias_instability: float
    bias_instability_tau_s: float


def noise_figures(rate, sample_period_s: float) -> NoiseFigures:
    """ARW and bias instability of a rate record (its unit, e.g. °/h → °/h/√Hz and °/h).

    The ARW is read at τ = 1 s (interpolated in log-log between the neighbouring
    octave points if 1 s is not on the grid), the bias instability at the minimum.
    """
    taus, adev = allan_deviation(rate, sample_period_s)
    if taus[0] > 1.0 or taus[-1] < 1.0:
        raise ValueError(
            f"the record spans taus {taus[0]:g}..{taus[-1]:g} s, which does not include 1 s"
        )
    arw = float(np.exp(np.interp(0.0, np.log(taus), np.log(adev))))
    i = int(np.argmin(adev))
    return NoiseFigures(arw, float(adev[i] / BIAS_INSTABILITY_FACTOR), float(taus[i]))
