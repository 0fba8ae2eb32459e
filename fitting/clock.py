r"""The recording's frequency reference: what an error of the instrument's clock does to a fit.

Every fit reads frequencies and times in the units of the instrument that made the
recording: the controller's sample clock for sweeps and telemetry (the drive NCO, the
sample period, the LPFs), the lock-in's or network analyser's time base for tables. If
that clock runs at $(1 + \varepsilon)$ of its nominal rate, the recording is exactly the
nominal chain's recording of another device, and the fit returns that device:

$$f_\mathrm{fit} = \frac{f}{1+\varepsilon}, \qquad
\tau_\mathrm{fit} = (1+\varepsilon)\,\tau, \qquad
g_\mathrm{fit} = \frac{g}{(1+\varepsilon)^2},$$

with $Q$, $\varphi_e$ and every phase unchanged (a phase at the resonance is the same in
either time unit; $g$ carries $\omega^2$, `fitting.parameters.GAIN`). No residual can see
$\varepsilon$: it is a change of the parameters, not a misfit (`fitting.quality`). A
clock that drifts during the record acts like a constant $\varepsilon$ between 0 and its
largest excursion (the resonance is read where it is crossed).

So $f$ and its std are relative to the recording's frequency reference, and
`with_clock_uncertainty` adds a stated clock uncertainty: $\Sigma + (10^{-6}P)^2 vv^\top$
with $v_i = n_i x_i$, $n_i$ the power of $(1+\varepsilon)$ of quantity $i$ above
(`CLOCK_EXPONENT`; first order in $\varepsilon$, exact to $\varepsilon^2 \sim 10^{-12}$
for a crystal). `tests/test_clock.py` checks the exponents against a recording made with
a clock that is off.
"""

from __future__ import annotations

import dataclasses

import numpy as np

CLOCK_EXPONENT = {
    "f_hz": 1,
    "bandwidth_hz": 1,
    "loop_delay_s": -1,
    "delay_slope_s": -1,
    "gain": 2,
}
"""$d\\ln x_\\mathrm{true}/d\\varepsilon$ of each reported quantity; 0 for those not listed
($Q$, $\\varphi_e$, phases, offsets, backgrounds, the table's peak amplitude $gQ/\\omega^2$)."""


def clock_direction(result) -> np.ndarray:
    """$v$: the change of each reported value per unit $\\varepsilon$ of the true one."""
    return np.array(
        [
            CLOCK_EXPONENT.get(n, 0) * float(v)
            for n, v in zip(result.names, result.values, strict=True)
        ]
    )


def with_clock_uncertainty(result, ppm: float):
    """`result` (a `FitResult` or `ResponseFit`) with a clock uncertainty of `ppm` (1σ, parts
    per million) added to its covariance, and a note saying so. `ppm = 0`: unchanged."""
    if not ppm:
        return result
    if not (np.isfinite(ppm) and ppm > 0):
        raise ValueError(f"clock uncertainty must be a positive number of ppm, got {ppm!r}")
    v = clock_direction(result)
    cov = np.asarray(result.covariance) + (1e-6 * ppm) ** 2 * np.outer(v, v)
    note = (
        f"f, the delay and the gain include the frequency reference's {ppm:g} ppm (1 sigma, "
        f"--clock-ppm); Q and the phases (phi_e) do not depend on it"
    )
    return dataclasses.replace(result, covariance=cov, notes=(*result.notes, note))
