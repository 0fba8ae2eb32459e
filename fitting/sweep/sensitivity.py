r"""How a sweep fit's answer moves with its recording and its design.

`sweep_sensitivity(recording, fit)` differentiates the time-domain fit itself, the solve
included, by the implicit function theorem (`optx.ImplicitAdjoint` through
`fitting.solver.solve`): `rows`, $\partial(f, Q, \tau, \varphi_e)/\partial(D_I, D_Q)$ per
row (reverse mode, one pass per quantity), and `design`, the derivatives along the
sweep's stimulus amplitude and demodulator phase (forward mode). docs/design.md §11.
"""

from __future__ import annotations

from dataclasses import dataclass

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from gyrojax.io import SweepRecording
from gyrojax.params import phase_delay_deg

from ..result import FitResult
from ..solver import solve
from .fit import TimeDomainFitter, TimeDomainProblem
from .model import recording_rows

__all__ = ["QUANTITIES", "SweepSensitivity", "sweep_sensitivity"]

QUANTITIES = ("f_hz", "Q", "loop_delay_s", "phase_delay_deg", "gain")
"""The fitted quantities differentiated, in the names of `gyrojax-fit/1`."""

DESIGN = ("amplitude", "demod_phase_deg")
"""The design values differentiated: the stimulus amplitude $a$ and the demodulator phase
$\\varphi_0$ (degrees)."""


@dataclass(frozen=True)
class SweepSensitivity:
    """Derivatives of a sweep fit's answer.

    - `quantities`: `QUANTITIES`; `values`: the fitted values they are taken at.
    - `rows`: shape (quantities, rows, 2), $\\partial q/\\partial [D_I, D_Q]_n$ (per LSB).
    - `design`: {design value: (quantities,)} $\\partial q/\\partial$ amplitude (per unit
      code) and $\\partial q/\\partial\\varphi_0$ (per degree).
    """

    quantities: tuple[str, ...]
    values: np.ndarray
    rows: np.ndarray
    design: dict

    def row_effect(self, name: str, delta_rows) -> float:
        """The first-order change of `name` if the rows moved by `delta_rows` (rows, 2)."""
        return float(np.sum(self.rows[self.quantities.index(name)] * np.asarray(delta_rows)))


def _quantities(problem: TimeDomainProblem):
    out = solve(problem)
    device, _ = problem.device(out.theta)
    fs = 1.0 / problem.model.sample_period_s
    phi = phase_delay_deg(device.f_hz, device.loop_delay_s, fs)
    return jnp.stack([device.f_hz, device.Q, device.loop_delay_s, phi, device.gain])


@eqx.filter_jit
def _values_and_row_jacobian(problem: TimeDomainProblem):
    def of_data(data):
        return _quantities(eqx.tree_at(lambda p: p.data, problem, data))

    values, vjp = jax.vjp(of_data, problem.data)
    rows = jax.vmap(lambda ct: vjp(ct)[0])(jnp.eye(values.shape[0]))
    return values, rows


@eqx.filter_jit
def _design_jvp(problem: TimeDomainProblem, tangent: TimeDomainProblem):
    return jax.jvp(_quantities, (problem,), (tangent,))[1]


def _design_tangents(problem: TimeDomainProblem) -> dict:
    """Tangents of the problem's arrays along each design value (zero elsewhere)."""
    m = problem.model.sweep
    amplitude = problem.model.config.stimulus.amplitude
    zero = jax.tree_util.tree_map(
        lambda x: jnp.zeros_like(x) if eqx.is_inexact_array(x) else x, problem
    )
    deg = jnp.pi / 180.0
    return {
        # The drive code is a sin θ: ∂/∂a is the code over a.
        "amplitude": eqx.tree_at(
            lambda p: p.model.sweep.drive_code, zero, m.drive_code / amplitude
        ),
        # The references are sin/cos(θ + φ0): ∂/∂φ0 (deg) rotates them by 90°.
        "demod_phase_deg": eqx.tree_at(
            lambda p: (p.model.sweep.ref_sin, p.model.sweep.ref_cos),
            zero,
            (m.ref_cos * deg, -m.ref_sin * deg),
        ),
    }


def sweep_sensitivity(
    recording: SweepRecording,
    fit: FitResult,
    fitter: TimeDomainFitter | None = None,
    *,
    design: bool = True,
) -> SweepSensitivity:
    """The derivatives of `fit` (a time-domain `fit_sweep` of `recording`) in its data and design.

    The solve is restarted at the fitted point (it ends in one or two evaluations) and
    differentiated through `optx.ImplicitAdjoint`: exact for the least-squares optimum,
    second-order terms of the residual included.

    **Arguments:**

    - `recording`, `fit`: the recording and its time-domain `FitResult`.
    - `fitter`: the `TimeDomainFitter` of the fit (default: built for the recording).
    - `design`: also the derivatives along `DESIGN` (one forward pass each).

    **Returns:** a `SweepSensitivity`.
    """
    if fit.model != "time-domain":
        raise ValueError(f"{recording.name}: sensitivities are of a time-domain fit")
    fitter = TimeDomainFitter(recording.config) if fitter is None else fitter
    problem = fitter.problem(
        recording_rows(recording), fit.device, recording.freq_hz, fit.space.has_offsets
    )
    values, rows = jax.device_get(_values_and_row_jacobian(problem))
    out = {}
    if design:
        for name, tangent in _design_tangents(problem).items():
            out[name] = np.asarray(_design_jvp(problem, tangent))
    return SweepSensitivity(QUANTITIES, np.asarray(values), np.asarray(rows), out)
