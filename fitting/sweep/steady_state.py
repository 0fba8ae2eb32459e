r"""Where a fit starts, read off the data, and the steady-state (Lorentzian) baseline fit.

`estimate_start` reads $f_0$ (the peak row), $Q_0$ (half-power points), $\varphi_e$ (the
phase at the peak, Eq. 22, on the branch $(-360^\circ, 0]$, i.e.
$\tau \in [-T_s/2, 1/f_0 - T_s/2)$) and the gain (peak height, docs/design.md §5) from the
recording alone, and refuses a resonance not inside the sweep (`ResonanceNotInSweep`)
or not rung down by its end (`RecordingTooShort`). `fit_steady_state` fits the
steady-state response to every row by unweighted least squares, as a `curve_fit` user
would: biased on a chirp, std not honest, kept for comparison.

Public names: `estimate_start`, `StartEstimate`, `fit_steady_state`,
`steady_state_jacobian`, `SteadyStateProblem`.

docs/design.md §11 ("The time-domain fit": *Start*, *Baseline*), §12 (refusals).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from gyrojax.errors import ConfigError
from gyrojax.io import SweepRecording
from gyrojax.params import DriveMode, loop_delay_from_phase
from gyrojax.sweep import SweepConfig

from ..covariance import covariance_from_jacobian
from ..errors import FitNotConverged, RecordingTooShort, ResonanceNotInSweep
from ..parameters import ParameterReference, ParameterSpace, wrap_degrees
from ..result import FitResult
from ..solver import ResidualProblem, solve
from .model import recording_rows, steady_state_response

__all__ = [
    "StartEstimate",
    "estimate_start",
    "fit_steady_state",
    "steady_state_jacobian",
]

MAX_STEADY_STEPS = 400
"""Most residual-and-Jacobian evaluations of the steady-state solve."""

EDGE_FRACTION = 0.01
"""A peak within this fraction of the rows from either end is 'at the edge'."""


@dataclass(frozen=True)
class StartEstimate:
    """The data-derived starting point and the features it was read from."""

    device: DriveMode
    peak_row: int
    peak_lsb: float
    half_power_hz: tuple[float, float]
    phase_at_peak_deg: float


def _crossing(freq, mag, i_in, i_out, level):
    """Frequency where |D| crosses `level` between rows i_in (above) and i_out (below)."""
    a, b = mag[i_in], mag[i_out]
    w = (a - level) / (a - b) if a != b else 0.5
    return float(freq[i_in] + w * (freq[i_out] - freq[i_in]))


def estimate_start(recording: SweepRecording) -> StartEstimate:
    """Starting `DriveMode` from the peak, half-power width and phase of the data.

    A multisine has no swept frequency: its start is `fitting.plan.multisine.multisine_start`.

    **Raises:** `ResonanceNotInSweep`, `RecordingTooShort` (see the module docstring).
    """
    cfg = recording.config
    if not cfg.stimulus.swept:  # a multisine: no swept frequency, the tones' responses
        from ..plan.multisine import multisine_start

        return multisine_start(recording)
    name = recording.name
    d_i = np.asarray(recording.d_i, dtype=np.float64)
    d_q = np.asarray(recording.d_q, dtype=np.float64)
    freq = np.asarray(recording.freq_hz, dtype=np.float64)
    mag = np.hypot(d_i, d_q)
    n = mag.size
    if n < 16:
        raise RecordingTooShort(f"{name}: only {n} rows; a fit needs a sweep across the peak")
    i_pk = int(np.argmax(mag))
    peak = float(mag[i_pk])
    st = cfg.stimulus
    edge = max(1, int(EDGE_FRACTION * n))
    if i_pk < edge:
        raise ResonanceNotInSweep(
            f"{name}: the largest |D| ({peak:.4g} LSB) is at row {i_pk} of {n} "
            f"({freq[i_pk]:.6f} Hz), at the start of the sweep {st.start_hz:g}–{st.stop_hz:g} "
            f"Hz: the resonance is not inside the sweep"
        )
    if i_pk >= n - edge:
        raise ResonanceNotInSweep(
            f"{name}: the largest |D| ({peak:.4g} LSB) is at row {i_pk} of {n} "
            f"({freq[i_pk]:.6f} Hz), at the end of the sweep {st.start_hz:g}–{st.stop_hz:g} Hz: "
            f"either the resonance lies beyond its end, or the sweep is too fast for the "
            f"resonator to ring up before the recording ends"
        )
    half = peak / math.sqrt(2.0)
    below_before = np.nonzero(mag[:i_pk] < half)[0]
    if below_before.size == 0:
        raise ResonanceNotInSweep(
            f"{name}: |D| never falls below half power (|D|max/√2 = {half:.4g} LSB) before "
            f"its peak at {freq[i_pk]:.6f} Hz: the sweep starts inside the resonance"
        )
    below_after = np.nonzero(mag[i_pk:] < half)[0]
    if below_after.size == 0:
        raise RecordingTooShort(
            f"{name}: |D| is still above half power ({half:.4g} LSB) at the end of the "
            f"recording ({recording.time_s[-1]:.4g} s): the response has not rung down, so "
            f"the sweep is too short or too fast to identify Q"
        )
    i_lo = int(below_before[-1])
    i_hi = i_pk + int(below_after[0])
    f_lo = _crossing(freq, mag, i_lo + 1, i_lo, half)
    f_hi = _crossing(freq, mag, i_hi - 1, i_hi, half)
    f0 = float(freq[i_pk])
    # A stepped sweep may put both crossings inside one step; the step bounds the width.
    df = np.abs(np.diff(freq))
    min_step = float(np.min(df[df > 0])) if np.any(df > 0) else 0.0
    f_lo, f_hi = min(f_lo, f_hi), max(f_lo, f_hi)  # a down-chirp crosses the top first
    bandwidth = max(f_hi - f_lo, min_step, 1e-9 * f0)
    q0 = f0 / bandwidth
    fs = cfg.sample_rate_hz
    phase_all = math.degrees(math.atan2(d_q[i_pk], d_i[i_pk]))
    phi_e = wrap_degrees(phase_all + 90.0 + cfg.demod_phase_deg, 0.0)  # in (-360, 0]
    tau0 = loop_delay_from_phase(phi_e, f0, fs)
    amp = st.amplitude
    zoh = abs(np.sinc(f0 / fs))
    gain0 = 2.0 * peak * (2.0 * math.pi * f0) ** 2 / (amp * q0 * zoh)
    return StartEstimate(
        device=DriveMode(f0, q0, tau0, gain0),
        peak_row=i_pk,
        peak_lsb=peak,
        half_power_hz=(f_lo, f_hi),
        phase_at_peak_deg=phase_all,
    )


def steady_state_jacobian(
    freq_hz, device: DriveMode, config: SweepConfig, space: ParameterSpace | None = None
):
    r"""$\partial[D_I, D_Q]/\partial\theta$ of the steady-state model at `device`, (rows, 2, p).

    **Arguments:**

    - `freq_hz`: the drive frequency per row.
    - `device`: where to evaluate it (also the reference point).
    - `config`: the sweep configuration.
    - `space`: the `ParameterSpace` of $\theta$ (default `ParameterSpace.resonator()`);
      its offsets, if any, are zero there.

    **Returns:** `(jacobian, ref, theta)`, $\theta$ around `ref = device`.
    """
    space = ParameterSpace.resonator() if space is None else space
    ref = ParameterReference.of(device)
    theta = space.from_device(device, ref)
    jac = _steady_jacobian(jnp.asarray(freq_hz), theta, ref, config, space)
    return jac, ref, theta


def _steady_rows(freq_hz, theta, ref, config, space: ParameterSpace):
    device, offsets = space.to_device(theta, ref)
    rows = steady_state_response(freq_hz, device, config)
    return rows + offsets if space.has_offsets else rows


@eqx.filter_jit
def _steady_jacobian(freq_hz, theta, ref, config, space):
    return jax.jacfwd(_steady_rows, argnums=1)(freq_hz, theta, ref, config, space)


class SteadyStateProblem(ResidualProblem):
    """Unweighted residual of the steady-state model against every row (LSB).

    **Arguments:** `theta0` (the start), `scale` (solver units, ones: the Marquardt
    scaling makes the iteration independent of them), `freq_hz`, `data` (rows, 2), the
    `ParameterReference` `ref`, the sweep `config` and the `ParameterSpace` `space`.
    """

    theta0: Float[Array, " p"]
    scale: Float[Array, " p"]
    freq_hz: Float[Array, " rows"]
    data: Float[Array, "rows 2"]
    ref: ParameterReference
    config: SweepConfig = eqx.field(static=True)
    space: ParameterSpace = eqx.field(static=True)

    def residual_theta(self, theta):
        rows = _steady_rows(self.freq_hz, theta, self.ref, self.config, self.space)
        return (rows - self.data).reshape(-1)


STEADY_ATOL = 1e-3
"""The steady-state solve stops at a Gauss–Newton step of 1e-3 σ (not 0.1 σ): one evaluation
costs microseconds, so it ends where the answer no longer moves at the scale of its std."""


@eqx.filter_jit
def _solve_steady(problem: SteadyStateProblem, max_steps: int):
    return solve(problem, max_steps=max_steps, atol=STEADY_ATOL)


def fit_steady_state(
    recording: SweepRecording,
    *,
    fit_offsets: bool = False,
    start: StartEstimate | None = None,
    stated_noise_lsb: float | None = None,
    quality: bool = True,
) -> FitResult:
    """The steady-state (Lorentzian with delay) baseline fit of every row.

    Unweighted least squares by the project's solver (`fitting.solver.solve`, optimistix)
    with the exact Jacobian by forward-mode autodiff of the model; the
    model is cheap (one complex number per row), so this is the quick coarse stage of
    the time-domain fit as well as the baseline.

    **Arguments:**

    - `recording`: a `SweepRecording` (`gyrojax.io.read_sweep` or synthetic).
    - `fit_offsets`: also fit DC offsets of $D_I$, $D_Q$.
    - `start`: a precomputed `estimate_start(recording)`.
    - `stated_noise_lsb`: the ADC noise to test the residual's level against
      (`fitting.sweep.fit.stated_noise_lsb`), or None.
    - `quality`: assess the residual (below; about a second on a 20 000-row chirp);
      `False` for a fit wanted only as a start.

    **Returns:** a `FitResult` (`model="steady-state"`) with the time-domain fit's
    verdict (`fitting.quality.assess` on the residual whitened for the LPF-correlated
    noise: whiteness, level, spikes); its std assume independent rows with the
    residual's RMS as their noise, widened by the verdict's `std_inflation` (the bias
    bound of the misfit) when the whitened residual is not white.

    **Raises:** the errors of `estimate_start`; `FitNotConverged`.
    """
    t0 = time.perf_counter()
    if not recording.config.stimulus.swept:
        raise ConfigError(
            f"{recording.name}: the steady-state model knows one drive frequency per row; a "
            f"multisine recording is fitted with the time-domain model"
        )
    start = estimate_start(recording) if start is None else start
    cfg = recording.config
    freq = jnp.asarray(recording.freq_hz)
    data = jnp.asarray(recording_rows(recording))
    space = ParameterSpace.resonator(fit_offsets)
    ref = ParameterReference.of(start.device)
    theta0 = np.asarray(space.from_device(start.device, ref))

    problem = SteadyStateProblem(
        theta0=jnp.asarray(theta0),
        scale=jnp.ones_like(jnp.asarray(theta0)),
        freq_hz=freq,
        data=data,
        ref=ref,
        config=cfg,
        space=space,
    )
    out = jax.device_get(_solve_steady(problem, MAX_STEADY_STEPS))
    if not bool(out.successful) or not np.all(np.isfinite(out.theta)):
        raise FitNotConverged(
            f"{recording.name}: steady-state fit did not converge in {int(out.num_steps)} "
            f"evaluations (last Gauss-Newton step {float(out.final_step_sigma):.3g} std)"
        )
    residual = np.asarray(out.residual)
    cov, _ = covariance_from_jacobian(out.jacobian, residual)
    verdict = (
        _quality(recording, residual.reshape(-1, 2), theta0.size, stated_noise_lsb)
        if quality
        else None
    )
    notes = (
        "steady-state model: ignores the sweep transient and the LPF dynamics; "
        "std assumes independent rows",
    )
    if verdict is not None:
        cov = cov * verdict.std_inflation**2
        notes = (*notes, *verdict.notes())
    return FitResult.from_theta(
        model="steady-state",
        theta=out.theta,
        theta_cov=cov,
        ref=ref,
        sample_rate_hz=cfg.sample_rate_hz,
        space=space,
        converged=True,
        iterations=int(out.num_steps),
        residual_rms=float(np.sqrt(np.mean(residual**2))),
        noise_lsb=None,
        start=start.device,
        input=recording.name,
        wall_s=time.perf_counter() - t0,
        residual_rows=residual.reshape(-1, 2),
        final_step_sigma=float(out.final_step_sigma),
        notes=notes,
        quality=verdict,
    )


def _quality(recording: SweepRecording, residual_rows, n_params: int, stated_noise_lsb):
    """The `FitQuality` of a steady-state residual (rows, 2), as the time-domain fit's:
    whitened for the row noise of the recording's chain (`fit_whitener`), or None when
    the residual is not finite or zero."""
    from ..quality import assess, find_outliers, outlier_threshold
    from .fit import fit_whitener

    if not np.all(np.isfinite(residual_rows)):
        return None
    whitener = fit_whitener(recording.config)
    white = np.asarray(whitener.whiten(jnp.asarray(residual_rows)), dtype=np.float64)
    effective = float(whitener.degrees_of_freedom(2, 0))
    dof = effective - n_params
    sigma = math.sqrt(float(np.sum(white**2)) / dof) if dof > 0 else 0.0
    if not sigma > 0:
        return None
    found, _, more = find_outliers(whitener, white)
    return assess(
        white,
        sigma=sigma,
        dof=dof,
        n_params=n_params,
        stated_noise_lsb=stated_noise_lsb,
        outliers=found,
        more_outliers=more,
        outlier_z=outlier_threshold(white.size),
        reference_deficit=white.size - effective,
    )
