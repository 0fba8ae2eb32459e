r"""Identify $f$, $Q$, loop delay and gain from a sweep by fitting the exact signal chain.

The residual is the whitened difference of `TimeDomainModel` and the data
(`RowNoiseWhitener`), so its sum of squares is the exact Gaussian negative
log-likelihood up to $\sigma$ and $\hat\sigma^2(J^\top J)^{-1}$ is the honest covariance.
`fit_sweep(..., model="time-domain")`, the one-recording case of `fitting.sweep.batch.fit_many`:
`estimate_start`, `fit_envelope`, the solver on the whitened residual, the delay-branch
refit, goodness of fit (`fitting.quality`; spikes profiled out with `robust=True`), and
the checks (`MAX_RELATIVE_STD_Q`, $f$ in the sweep).

Public names: `TimeDomainFitter`, `fit_sweep`, `solve_time_domain`, `fit_whitener`,
`check_result`, `check_recording_values`, `MAX_RELATIVE_STD_Q`, `SOLVER_UNIT`.
docs/design.md §11 ("The time-domain fit", "Goodness of fit"); §12 the refusals.
"""

from __future__ import annotations

import dataclasses
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import scipy.signal
from jaxtyping import Array, Float

from gyrojax.errors import RecordingError
from gyrojax.io import SweepRecording
from gyrojax.params import DriveMode
from gyrojax.sweep import SweepConfig, SweepModel

from ..covariance import covariance_from_jacobian
from ..errors import FitNotConverged, NotIdentified, ResonanceNotInSweep
from ..parameters import ParameterReference, ParameterSpace
from ..quality import (
    CHANNELS,
    MAX_OUTLIERS,
    assess,
    csv_row,
    find_outliers,
    lpf_peak_gain,
    outlier_threshold,
)
from ..result import FitResult
from ..solver import ResidualProblem, SolveOutput, solve
from ..whitening import FIT_FLOOR, RowNoiseWhitener, whiten_rows
from .model import TimeDomainModel
from .steady_state import steady_state_jacobian

__all__ = [
    "IDEAL_ADC_LIMIT_LSB",
    "MAX_RELATIVE_STD_Q",
    "MaskedTimeDomainProblem",
    "TimeDomainFitter",
    "TimeDomainProblem",
    "check_recording_values",
    "check_result",
    "delay_branch_shift",
    "fit_sweep",
    "solve_time_domain",
    "stated_noise_lsb",
]

MAX_RELATIVE_STD_Q = 0.01
"""A fit whose Q has a relative standard deviation above this refuses to report."""

MODELS = ("time-domain", "steady-state")

IDEAL_ADC_LIMIT_LSB = 2.0**53
"""Largest |D| accepted from an ideal (unquantised) ADC: beyond it a float64 count is no
longer exact, and no converter reads it."""

ROBUST_PASSES = 3
"""Most refits of a robust fit after the first (each with the spikes found at the last)."""

DESPIKE_WINDOW = 5
"""Rows of the running median a robust fit reads its start from (isolated spikes removed)."""

SOLVER_UNIT = 30.0
r"""One solver unit in nominal standard deviations. Levenberg–Marquardt starts with damping
$\lambda = 1$ in solver units, i.e. ~1e-3 of $J^\top J$: nearly Gauss–Newton, which the
close envelope start affords; how the step count depends on it is docs/design.md §11
(*Solver units*)."""


class TimeDomainProblem(ResidualProblem):
    """Whitened residual of the exact chain against the rows, per unit ADC $\\sigma$.

    **Arguments:**

    - `model`, `whitener`: the chain and the row-noise whitener of the configuration.
    - `data`: the recorded rows, `(rows, 2)` (`fitting.sweep.model.recording_rows`).
    - `ref`: the `ParameterReference` of $\\theta$.
    - `theta0`, `scale`: the start and the solver units (`fitting.solver`).
    - `space`: the `ParameterSpace` of $\\theta$ (`ParameterSpace.resonator(offsets)`).
    """

    model: TimeDomainModel
    whitener: RowNoiseWhitener
    data: Float[Array, "rows 2"]
    ref: ParameterReference
    theta0: Float[Array, " p"]
    scale: Float[Array, " p"]
    space: ParameterSpace = eqx.field(static=True)

    def device(self, theta) -> tuple[DriveMode, Array]:
        """`(DriveMode, offsets)` at the parameter vector `theta` (offsets zero if not fitted)."""
        return self.space.to_device(jnp.asarray(theta), self.ref)

    def residual_size(self) -> int:
        return self.data.size

    def residual_theta(self, theta):
        device, offsets = self.device(theta)
        model = self.model(device, offsets if self.space.has_offsets else None)
        return self.whitener.whiten(model - self.data).reshape(-1)

    def residual_and_jacobian(self, y):
        r"""Residual and Jacobian with forward-mode tangents for $f$, $Q$, $\tau$ only.

        The rows are $g\,M(f, Q, \tau) + o$: linear in the gain and the offsets, so
        $\partial/\partial\log g = g M$ and $\partial/\partial o$ are constant columns.
        Only three tangents go through the 4 M-step chain (instead of 4, or 6 with
        offsets); residual and columns are whitened together. The columns are in the
        order of the resonator spaces: the parameters before the gain, the gain, the
        offsets.
        """
        theta = self.theta(y)
        space = self.space
        p = theta.shape[0]
        i_gain = space.index("gain")

        def unit_gain(t):
            device, _ = space.to_device(jnp.concatenate([t, theta[i_gain:]]), self.ref)
            x, valid = self.model.unit_displacement(device)
            return x, (x, valid)

        # Only the resonator goes through forward mode; the demodulator and LPF are
        # linear, so the displacement and its tangents are demodulated together.
        dx, (x, valid) = jax.jacfwd(unit_gain, has_aux=True)(theta[:i_gain])  # (dec, rows, 3)
        both = self.model.demodulate(jnp.concatenate([x[..., None], dx], axis=-1))
        m = jnp.where(valid, both[..., 0], jnp.nan)  # (rows, 2), NaN outside the delay line
        dm = jnp.where(valid, both[..., 1:], 0.0)  # (rows, 2, 3)
        gain = space.value("gain", theta, self.ref)
        rows = gain * m - self.data
        cols = [gain * dm, gain * m[..., None]]
        if space.has_offsets:
            rows = rows + space.offsets(theta)
            cols.append(jnp.broadcast_to(jnp.eye(2), (m.shape[0], 2, 2)))
        stacked = jnp.concatenate([rows[..., None], *cols], axis=-1)  # (rows, 2, 1 + p)
        white = self.whitener.whiten(stacked)
        r = white[..., 0].reshape(-1)
        jac = white[..., 1:].reshape(-1, p) * self.scale
        return r, jac

    @property
    def n_masked(self) -> int:
        """Entries profiled out of the fit (`MaskedTimeDomainProblem`); 0 here."""
        return 0

    def raw_residual(self, out: SolveOutput) -> np.ndarray:
        """Model − data per row, (rows, 2), LSB, at the solution (colouring the whitened)."""
        return self.whitener.color(np.asarray(out.residual).reshape(-1, 2))

    def fit_result(
        self,
        out: SolveOutput,
        *,
        stated_noise_lsb: float | None = None,
        outliers=None,
        robust: bool = False,
        **kw,
    ) -> FitResult:
        """The time-domain `FitResult` of a solve of this problem, with its `FitQuality`.

        The covariance is $\\hat\\sigma^2(J^\\top J)^{-1}$ of the whitened residual ($\\hat\\sigma$
        against the whitener's degrees of freedom, fewer than the entries where it has a
        floor), widened by `FitQuality.std_inflation` where the residual is not white
        (`fitting.quality`); `residual_rows` and `residual_rms` are of the coloured (raw)
        residual.

        **Arguments:**

        - `out`: the `SolveOutput` (`solve_time_domain`; on the host).
        - `stated_noise_lsb`: the ADC noise to test the residual's level against
          (quantisation included; `stated_noise_lsb`), or None.
        - `outliers`: `(outliers, more)` found beforehand (a robust fit's profiled
          spikes); None: sought in this residual (`fitting.quality.find_outliers`).
        - `robust`: the spikes were profiled out.
        - `**kw`: further `FitResult` fields (`start`, `input`, `wall_s`, `notes`).
        """
        n_p = self.theta0.shape[0]
        n_masked = self.n_masked
        white = np.asarray(out.residual, dtype=np.float64).reshape(-1, 2)
        # Pure noise's expected sum of squares in sigma^2: the entries, or fewer where the
        # whitener has a floor (`fitting.whitening`).
        effective = float(self.whitener.degrees_of_freedom(2, 0))
        cov, sigma = covariance_from_jacobian(
            out.jacobian, out.residual, n_p + n_masked, n_effective=effective
        )
        raw = self.raw_residual(out)
        finite = bool(np.all(np.isfinite(white)))
        if outliers is None:
            found, more = ((), False)
            if finite:
                found, _, more = find_outliers(self.whitener, white)
        else:
            found, more = outliers
        notes = tuple(kw.pop("notes", ()))
        kept = np.ones(raw.shape, dtype=bool)  # the rms leaves profiled-out spikes out
        if robust:
            for o in found:
                kept[o.index, o.channel] = False
        quality = None
        if finite and sigma > 0:
            quality = assess(
                white,
                sigma=sigma,
                dof=effective - n_p - n_masked,
                reference_deficit=white.size - effective,
                n_params=n_p,
                stated_noise_lsb=stated_noise_lsb,
                outliers=found,
                more_outliers=more,
                outlier_z=outlier_threshold(white.size),
                robust=robust,
            )
            cov = cov * quality.std_inflation**2
            notes = (*notes, *quality.notes())
        return FitResult.from_theta(
            model="time-domain",
            theta=out.theta,
            theta_cov=cov,
            ref=self.ref,
            sample_rate_hz=self.model.config.sample_rate_hz,
            space=self.space,
            converged=bool(out.successful),
            iterations=int(out.num_steps),
            residual_rms=float(np.sqrt(np.mean(raw[kept] ** 2))),
            noise_lsb=sigma,
            residual_rows=raw,
            final_step_sigma=float(out.final_step_sigma),
            notes=notes,
            quality=quality,
            **kw,
        )


class MaskedTimeDomainProblem(TimeDomainProblem):
    r"""A `TimeDomainProblem` with isolated spikes profiled out (a robust fit).

    Every spike $j$ gets a free additive amplitude in its (row, channel) entry; the
    amplitudes enter linearly, so they are eliminated by projecting the whitened residual
    and Jacobian onto the orthogonal complement of their whitened impulse responses
    (variable projection): $r \mapsto (I - UU^\top)r$, $U$ orthonormal
    (`fitting.quality.find_outliers`). For Gaussian noise that is exactly the likelihood
    of the other entries (`fitting.quality`, item 5).

    **Arguments:** those of `TimeDomainProblem`, and

    - `basis`: $U$, shape (rows · 2, `MAX_OUTLIERS`), zero columns past the spikes (one
      compiled solve for any number of them).
    - `masked`: how many columns are spikes (an array: no recompilation per count).
    """

    basis: Float[Array, "n k"]
    masked: Array

    @classmethod
    def of(cls, problem: TimeDomainProblem, basis) -> MaskedTimeDomainProblem:
        """`problem` with the spikes of the orthonormal `basis` (rows · 2, m) profiled out."""
        basis = np.asarray(basis, dtype=np.float64)
        padded = np.zeros((basis.shape[0], MAX_OUTLIERS))
        padded[:, : basis.shape[1]] = basis
        fields = {f.name: getattr(problem, f.name) for f in dataclasses.fields(problem)}
        return cls(**fields, basis=jnp.asarray(padded), masked=jnp.asarray(basis.shape[1]))

    @property
    def n_masked(self) -> int:
        return int(self.masked)

    def _project(self, x):
        return x - self.basis @ (self.basis.T @ x)

    def residual_theta(self, theta):
        return self._project(super().residual_theta(theta))

    def residual_and_jacobian(self, y):
        r, jac = super().residual_and_jacobian(y)
        return self._project(r), self._project(jac)

    def raw_residual(self, out: SolveOutput) -> np.ndarray:
        # The projected residual has lost the spikes: evaluate the model instead.
        return np.asarray(_raw_residual(self, jnp.asarray(out.theta)))


@eqx.filter_jit
def _raw_residual(problem: TimeDomainProblem, theta):
    device, offsets = problem.device(theta)
    model = problem.model(device, offsets if problem.space.has_offsets else None)
    return model - problem.data


@eqx.filter_jit
def _unmasked_whitened(problem: TimeDomainProblem, theta):
    return problem.whitener.whiten(_raw_residual(problem, theta))


WHITENER_GAIN_LIMIT = 1e5
"""RMS whitening gain (per unit σ) above which a fit models the row noise with the floor
`fitting.whitening.FIT_FLOOR`. The chain's float64 round-off is ~1e-12 of |D|; with |D|/σ up
to ~1e4 it stays below 1e-3 σ after an exact whitening of gain ≤ 1e5. Beyond (narrow,
high-order LPFs at the row rate: 4th order 10 Hz at 1 kHz rows reaches 1.4e8 at the row
Nyquist frequency) the exact likelihood is decided by round-off and the floor caps it;
the residual can then not be tested for whiteness at the noise level, which the
result's quality line says (docs/design.md §11, "Conditioning of the whitener")."""


def fit_whitener(config: SweepConfig) -> RowNoiseWhitener:
    """The row-noise whitener a fit of `config` uses: exact unless its gain amplifies the
    model's round-off toward the noise (`WHITENER_GAIN_LIMIT`), then floored."""
    exact = RowNoiseWhitener.from_config(config)
    if exact.rms_gain() <= WHITENER_GAIN_LIMIT:
        return exact
    return RowNoiseWhitener.from_config(config, FIT_FLOOR)


class TimeDomainFitter(eqx.Module):
    """Everything about a sweep configuration a time-domain fit reuses across recordings.

    Build once per configuration (`TimeDomainFitter(config)`); `fit`, `fit_many` and the
    CLI take it as an optional argument so a batch of recordings of the same shape
    compiles once.
    """

    model: TimeDomainModel
    whitener: RowNoiseWhitener

    def __init__(self, config: SweepConfig, sweep_model: SweepModel | None = None):
        self.model = TimeDomainModel(config, sweep_model)
        self.whitener = fit_whitener(config)

    @property
    def config(self) -> SweepConfig:
        return self.model.config

    def problem(self, data, start: DriveMode, freq_hz, fit_offsets=False, offsets0=None):
        """The `TimeDomainProblem` for `data` (rows, 2) starting at `start`.

        **Arguments:**

        - `data`: the recorded rows (`fitting.sweep.model.recording_rows`).
        - `start`: the starting `DriveMode` (also the `ParameterReference`).
        - `freq_hz`: the drive frequency per row.
        - `fit_offsets`: fit DC offsets too (`ParameterSpace.resonator(offsets=True)`).
        - `offsets0`: their start, LSB (default zeros).
        """
        cfg = self.config
        space = ParameterSpace.resonator(fit_offsets)
        ts = cfg.sample_period_s
        tau_max = self.model.max_loop_delay_s - ts
        tau = float(np.clip(float(start.loop_delay_s), -0.5 * ts, tau_max))
        start = DriveMode(start.f_hz, start.Q, tau, start.gain)
        jac, ref, theta0 = steady_state_jacobian(jnp.asarray(freq_hz), start, cfg, space)
        if fit_offsets and offsets0 is not None:
            theta0 = theta0.at[space.offset_slice].set(jnp.asarray(offsets0))
        # Nominal standard deviations for unit ADC noise, from the whitened steady-state
        # Jacobian. They only set the solver's units (convergence is tested in the
        # Mahalanobis metric of the actual Jacobian, see `fitting.solver`).
        wj = whiten_rows(self.whitener, jac).reshape(-1, theta0.shape[0])
        scale = SOLVER_UNIT / jnp.sqrt(jnp.sum(wj**2, axis=0))
        return TimeDomainProblem(
            model=self.model,
            whitener=self.whitener,
            data=jnp.asarray(data),
            ref=ref,
            theta0=theta0,
            scale=scale,
            space=space,
        )


@eqx.filter_jit
def solve_time_domain(problem: TimeDomainProblem, max_steps: int = 64) -> SolveOutput:
    """Levenberg–Marquardt solve of a `TimeDomainProblem`, jitted.

    Compiled once per configuration and parameter space: problems of other recordings
    of the same shapes reuse the compiled solve.

    **Arguments:**

    - `problem`: from `TimeDomainFitter.problem`.
    - `max_steps`: most Levenberg–Marquardt steps.

    **Returns:** the `fitting.solver.SolveOutput` (on the device; `jax.device_get` it).
    """
    return solve(problem, max_steps=max_steps)


def delay_branch_shift(device: DriveMode, sample_period_s: float) -> int:
    """Periods $1/f$ to add to $\\tau$ to bring it onto the branch $[-T_s/2, 1/f - T_s/2)$.

    A sweep sees $\\tau$ modulo $1/f$; 0 when `device`'s delay is on the reported branch.

    **Arguments:**

    - `device`: a fitted `DriveMode`.
    - `sample_period_s`: the controller's $T_s$.

    **Returns:** the number of periods (an int, negative to shorten the delay).
    """
    f = float(device.f_hz)
    cycles = f * (float(device.loop_delay_s) + 0.5 * sample_period_s)
    return -math.floor(cycles)


def _spike_hint(result: FitResult) -> str:
    """What a failure message adds when the residual has spikes a robust fit would drop."""
    q = result.quality
    if q is None or not q.outliers or q.robust:
        return ""
    rows = ", ".join(f"{o.row} ({o.column})" for o in q.outliers[:5])
    if len(q.outliers) > 5 or q.more_outliers:
        rows += ", ..."
    one = len(q.outliers) == 1
    which = f"row {rows} is an isolated spike" if one else f"rows {rows} are spikes"
    return f"; {which}: fit with robust=True (CLI --robust)"


def check_result(result: FitResult, recording: SweepRecording) -> FitResult:
    """Refuse numbers a fit cannot stand behind (see the module docstring, step 6)."""
    name = recording.name
    hint = _spike_hint(result)
    if not result.converged:
        raise FitNotConverged(
            f"{name}: {result.model} fit did not converge in {result.iterations} steps "
            f"(last f = {result.value('f_hz'):.6f} Hz, Q = {result.value('Q'):.6g}){hint}"
        )
    if not np.all(np.isfinite(result.values)):
        raise FitNotConverged(f"{name}: {result.model} fit produced non-finite values{hint}")
    if not np.all(np.isfinite(result.covariance)):
        raise NotIdentified(
            f"{name}: {result.model} fit has a singular Jacobian: the recording does not "
            f"identify all of {', '.join(result.names)}{hint}",
            parameters=tuple(result.names),
            reason="singular",
        )
    st = recording.config.stimulus
    f = result.value("f_hz")
    if not st.band_hz[0] < f < st.band_hz[1]:
        raise ResonanceNotInSweep(
            f"{name}: fitted f = {f:.6f} Hz lies outside the sweep "
            f"{st.start_hz:g}–{st.stop_hz:g} Hz: the resonance is not inside the sweep{hint}"
        )
    rel_q = result.std("Q") / result.value("Q")
    if not rel_q <= MAX_RELATIVE_STD_Q:
        widened = ""
        if result.quality is not None and result.quality.widened:
            widened = f", widened ×{result.quality.std_inflation:.3g} for the misfit"
        raise NotIdentified(
            f"{name}: Q = {result.value('Q'):.6g} ± {result.std('Q'):.3g} "
            f"(relative std {rel_q:.3g} > {MAX_RELATIVE_STD_Q:g}{widened}): the recording "
            f"does not identify Q (too short, too fast or too noisy for the ring-down){hint}",
            parameters=("Q",),
            relative_std=float(rel_q),
            reason="std",
        )
    return result


def check_recording_values(recording: SweepRecording) -> None:
    r"""Refuse values of $D_I$, $D_Q$ that no ADC reading can produce (`RecordingError`).

    A $b$-bit ADC reads at most $2^{b-1}$ LSB; the mixer multiplies by a unit sine and the
    LPF can overshoot by its peak gain $\lVert h\rVert_1$ (`fitting.quality.lpf_peak_gain`),
    so $|D| \le 2^{b-1}\lVert h\rVert_1$. An ideal ADC has no full scale:
    `IDEAL_ADC_LIMIT_LSB`. Non-finite values are refused too. The message names the file,
    the row (its CSV line: data index + 2) and the column.
    """
    cfg = recording.config
    bits = cfg.adc_bits
    if bits is None:
        bound = IDEAL_ADC_LIMIT_LSB
        reach = f"{bound:.6g} LSB (2^53), the most an ideal ADC's count can be exactly"
    else:
        gain = lpf_peak_gain(cfg.lpf_sos)
        bound = 2.0 ** (bits - 1) * gain * (1.0 + 1e-9)
        reach = (
            f"{bound:.6g} LSB, the {bits}-bit ADC's full scale {2 ** (bits - 1)} LSB times the "
            f"LPF's peak gain {gain:.4g}"
        )
    for column, values in zip(CHANNELS, (recording.d_i, recording.d_q), strict=True):
        v = np.asarray(values, dtype=np.float64)
        bad = np.nonzero(~(np.abs(v) <= bound))[0]
        if bad.size:
            i = int(bad[0])
            what = "is not finite" if not np.isfinite(v[i]) else f"is beyond |D| <= {reach}"
            raise RecordingError(
                f"{recording.name}: row {csv_row(i)}, column '{column}': {float(v[i])!r} {what}: "
                f"not a reading of this recording's ADC"
            )


def stated_noise_lsb(recording: SweepRecording, noise_lsb: float | None = None) -> float | None:
    r"""The ADC noise a fit's residual level is tested against, quantisation included.

    `noise_lsb` if given, else the recording's stated ADC noise (`controller.adc_noise_lsb`;
    never its `truth`);
    $\sqrt{\sigma^2 + 1/12}$ for a quantised ADC (rounding to integer LSB). None when
    neither is known, or the result is 0 (an ideal ADC without noise).
    """
    if noise_lsb is None:
        noise_lsb = recording.adc_noise_lsb
    if noise_lsb is None:
        return None
    var = float(noise_lsb) ** 2 + (1.0 / 12.0 if recording.config.adc_bits is not None else 0.0)
    return math.sqrt(var) if var > 0 and math.isfinite(var) else None


def _despiked(recording: SweepRecording) -> SweepRecording:
    """The recording with every row replaced by the running median of `DESPIKE_WINDOW` rows."""
    return dataclasses.replace(
        recording,
        d_i=scipy.signal.medfilt(np.asarray(recording.d_i, np.float64), DESPIKE_WINDOW),
        d_q=scipy.signal.medfilt(np.asarray(recording.d_q, np.float64), DESPIKE_WINDOW),
    )


def _find_spikes(problem: TimeDomainProblem, theta):
    """`find_outliers` in the unprojected whitened residual of `problem` at `theta`."""
    white = np.asarray(_unmasked_whitened(problem, jnp.asarray(theta)))
    if not np.all(np.isfinite(white)):
        return (), np.zeros((white.size, 0)), False
    return find_outliers(problem.whitener, white)


def _with_spikes(problem: TimeDomainProblem, basis) -> TimeDomainProblem:
    return MaskedTimeDomainProblem.of(problem, basis) if basis.shape[1] else problem


def fit_sweep(
    recording: SweepRecording,
    *,
    model: str = "time-domain",
    fit_offsets: bool = False,
    fitter: TimeDomainFitter | None = None,
    max_steps: int = 64,
    check: bool = True,
    robust: bool = False,
    noise_lsb: float | None = None,
) -> FitResult:
    """Fit $f$, $Q$, loop delay and gain (and optionally DC offsets) to a sweep recording.

    **Arguments:**

    - `recording`: a `SweepRecording` (`gyrojax.io.read_sweep`, `synthesize_sweep`).
    - `model`: `"time-domain"` (the exact chain, honest uncertainty) or `"steady-state"`
      (the Lorentzian baseline, kept for comparison).
    - `fit_offsets`: also fit constant offsets of $D_I$ and $D_Q$.
    - `fitter`: a prebuilt `TimeDomainFitter(recording.config)` to reuse across
      recordings of the same configuration (no rebuild, no recompile).
    - `max_steps`: most Levenberg–Marquardt steps.
    - `check`: raise a `FitError` for results that cannot be trusted (default).
    - `robust`: profile isolated spikes out of the time-domain fit (module docstring,
      step 5; `fitting.quality`). Without it they are found and reported (notes,
      `result.quality.outliers`) but fitted.
    - `noise_lsb`: the ADC noise per controller sample, LSB, to test the residual's
      level against (default: the sidecar's `controller.adc_noise_lsb`;
      `stated_noise_lsb`).

    **Returns:** a `FitResult`; a time-domain one carries its `FitQuality` (`quality`).

    **Raises:** `RecordingError` (values no ADC reading can have), `ResonanceNotInSweep`,
    `RecordingTooShort`, `FitNotConverged`, `NotIdentified` (all `FitError`).
    """
    from .batch import fit_many  # the pipeline; fit_sweep is its one-recording case

    (result,) = fit_many(
        [recording],
        model=model,
        fitter=fitter,
        fit_offsets=fit_offsets,
        max_steps=max_steps,
        check=check,
        robust=robust,
        noise_lsb=noise_lsb,
    )
    return result
