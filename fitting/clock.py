r"""The recording's frequency reference: what an error of the instrument's clock does to a fit.

A clock running at $(1+\varepsilon)$ of nominal makes the recording the nominal chain's
recording of another device: $f/(1+\varepsilon)$, $(1+\varepsilon)\tau$,
$g/(1+\varepsilon)^2$, with $Q$, $\varphi_e$ and every phase unchanged; no residual sees it.

Public names: `CLOCK_EXPONENT` (the power of $(1+\varepsilon)$ of each reported quantity),
`with_clock_uncertainty` (adds a stated `--clock-ppm` to the covariance).

docs/design.md §11 ("The clock") derives it; `tests/test_clock.py` checks the exponents.
"""

from __future__ import annotations

import dataclasses
import re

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


def clock_exponent(name: str) -> int:
    """`CLOCK_EXPONENT` of a reported name; a later mode's `f_hz_2`, `gain_3`, … as its first's."""
    return CLOCK_EXPONENT.get(re.sub(r"_\d+$", "", name), 0)


def clock_direction(result) -> np.ndarray:
    """$v$: the change of each reported value per unit $\\varepsilon$ of the true one."""
    return np.array(
        [clock_exponent(n) * float(v) for n, v in zip(result.names, result.values, strict=True)]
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
