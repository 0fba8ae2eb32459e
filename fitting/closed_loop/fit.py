r"""Identify $f$, $Q$, loop delay and drive gain from closed-loop telemetry.

`fit_closed_loop(recording)` fits a `gyrojax-telemetry/1` recording whose lock phase
moves (a P-F sweep of the phase setpoint, or the compensator switching on) by
differentiating the closed-loop simulator, rows from the first lock on, each channel in
units of its noise (`channel_noise`); `ClosedLoopProblem` is solved by
`fitting.solver.solve_stepwise`. The covariance is the score's sandwich with the noise
propagated through the linearised loop (`COVARIANCES`), over simulated noise runs, or
Newey–West (`long_run_covariance`, `hac_bandwidth`); a settled-level χ² test flags a
mismatch (`ClosedLoopQuality`). docs/design.md §15.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass
from typing import NamedTuple

import equinox as eqx
import jax
import numpy as np
from jaxtyping import Array, Float

from gyrojax.errors import FitNotConverged, NotIdentified
from gyrojax.params import DriveMode

from ..covariance import robust_sigma
from ..interfaces import AbstractQuality
from ..parameters import RESONATOR, ParameterReference
from ..result import FitResult
from ..solver import ResidualProblem, solve_stepwise
from .model import (
    ClosedLoopModel,
    compile_linearised_noise,
    linearised_noise,
    noise_realisations,
    sweep_states,
)
from .start import SettledLevel, at_a_loop_limit, first_lock_row, pf_start

__all__ = [
    "COVARIANCES",
    "ClosedLoopQuality",
    "fit_closed_loop",
    "hac_bandwidth",
    "long_run_covariance",
]

NOISE_LAG_ROWS = 25
"""`channel_noise` reads the spread of the data at this lag: beyond the demodulator LPF's
correlation (the residual's autocorrelation falls below 0.05 by ~40 rows at 1 kHz, 20 Hz
LPF), short against the settling of a step (seconds)."""

ACF_THRESHOLD = 0.05
"""`hac_bandwidth`: a channel's correlation length is the first lag where its residual's
autocorrelation falls below this."""

BANDWIDTH_FACTOR = 8
"""Bartlett weights $1 - l/(L+1)$ bias a long-run variance by about $-\\sum_l |l|\\gamma_l /
(L\\sum_l\\gamma_l)$, i.e. by ~ℓ/L for a correlation length ℓ; L = 8ℓ keeps that near
10 % of the variance (5 % of the std) while the estimate's own scatter,
$\\sqrt{4L/3N}$, stays ~10 % on a 24 s run."""

MISMATCH_P = 1e-3
"""The settled-level test flags a mismatch (and widens the std) below this p-value."""

DEFAULT_ATOL = 0.1
"""Stop when the Gauss–Newton step is shorter than this, in standard deviations."""

DEFAULT_NOISE_RUNS = 32
r"""Simulated noise realisations for the covariance: a second moment over K runs has a
relative std of $\sqrt{2/K}$ = 25 % in variance, 12.5 % in std."""

COVARIANCES = ("linearised", "simulated")
r"""How the noise reaches the score (`fit_closed_loop(covariance=)`): "linearised", the
exact second moment of the linearised loop's response to the stated force, pick-off and
ADC-rounding noise (one forward and one adjoint sweep, no sampling error); "simulated",
`noise_runs` runs of the recording's own configuration (nonlinearity included, ~12 % in
std at K = 32). Either falls back to Newey–West when the recording has no noise."""

LINEAR_PROBES = 4
r"""Tangent-linear realisations the linearised covariance draws to read the simulated
noise's variance per channel (the data's over it is `noise_ratio`): each carries ~N/ℓ
independent rows of a channel of correlation length ℓ, so the ratio's scatter is the
data's own (one realisation) times $\sqrt{1 + 1/4}$, ~1.1."""


def channel_noise(data: np.ndarray, lag: int = NOISE_LAG_ROWS) -> np.ndarray:
    """Noise scale per channel: the robust σ (`fitting.covariance.robust_sigma`) of the
    lag-`lag` difference, over √2."""
    d = data[:, lag:] - data[:, :-lag]
    sigma = robust_sigma(d, axis=1) / math.sqrt(2.0)
    # A channel that does not move at all (e.g. phi_0 held) gets the scale of its values.
    floor = 1e-12 * np.maximum(np.max(np.abs(data), axis=1), 1.0)
    return np.maximum(sigma, floor)


def autocorrelation(x: np.ndarray, max_lag: int) -> np.ndarray:
    """Autocovariance $\\gamma_0 \\ldots \\gamma_{L}$ of each row of `x` (C, N), by FFT."""
    n = x.shape[-1]
    size = 1 << (2 * n - 1).bit_length()
    f = np.fft.rfft(x, size, axis=-1)
    return np.fft.irfft(f * np.conj(f), size, axis=-1)[..., : max_lag + 1] / n


def hac_bandwidth(residual: np.ndarray) -> int:
    """Newey–West bandwidth $L$ (rows) from the correlation length of the residuals (C, N)."""
    n = residual.shape[-1]
    max_lag = max(1, n // 10)
    g = autocorrelation(residual - residual.mean(axis=1, keepdims=True), max_lag)
    rho = g / np.maximum(g[:, :1], 1e-300)
    below = rho < ACF_THRESHOLD
    lengths = [int(np.argmax(b)) if np.any(b) else max_lag for b in below]
    return int(np.clip(BANDWIDTH_FACTOR * max(lengths + [1]), 10, max_lag))


def long_run_covariance(scores: np.ndarray, bandwidth: int) -> np.ndarray:
    r"""The Newey–West long-run covariance of a score series (N, p), positive semidefinite:

    $\hat\Omega = \Gamma_0 + \sum_{l=1}^{L} (1 - \tfrac{l}{L+1})(\Gamma_l + \Gamma_l^\top)$,
    $\Gamma_l = \sum_n s_n s_{n+l}^\top$.
    """
    n, p = scores.shape
    size = 1 << (n + bandwidth).bit_length()
    f = np.fft.rfft(scores, size, axis=0)  # (F, p)
    # Cross-covariances Γ_l[i, j] = Σ_n s_i(n) s_j(n + l), l = 0..L.
    cross = np.fft.irfft(np.conj(f)[:, :, None] * f[:, None, :], size, axis=0)[: bandwidth + 1]
    w = 1.0 - np.arange(bandwidth + 1) / (bandwidth + 1.0)
    omega = cross[0] + np.einsum("l,lij->ij", w[1:], cross[1:] + np.transpose(cross[1:], (0, 2, 1)))
    return 0.5 * (omega + omega.T)


@dataclass(frozen=True)
class ClosedLoopQuality(AbstractQuality):
    """Goodness of a closed-loop fit: noise, correlation, the settled-level test.

    - `channels`, `noise`: the compared channels and their residual rms (channel units).
    - `noise_ratio`: per channel, the residual's variance over the simulated noise's
      (1 where the sidecar's noise model describes the recording; 1s without runs).
    - `bandwidth_rows`: the Newey–West bandwidth.
    - `correlation_inflation`: per parameter, the reported std over the std that
      independent rows would give (how much the loops' filtering matters).
    - `hac_ratio`: per parameter, the data-driven Newey–West std over the reported one
      (a cross-check of the simulated noise: ~1 within the Newey–West's own ~20 %).
    - `level_chi2`, `level_dof`, `level_p`: the settled-level test.
    - `std_inflation`: the factor the std were widened by (1 unless a mismatch).
    - `noise_runs`: the simulated realisations behind the covariance (0: none).
    - `fit_from_s`: the first fitted row's time (`first_lock_row`); the rows before it,
      the acquisition, are simulated but not fitted.
    - `covariance`: "linearised", "simulated" (`COVARIANCES`) or "newey-west".
    """

    channels: tuple[str, ...]
    noise: tuple[float, ...]
    noise_ratio: tuple[float, ...]
    bandwidth_rows: int
    correlation_inflation: tuple[float, ...]
    hac_ratio: tuple[float, ...]
    level_chi2: float
    level_dof: int
    level_p: float
    std_inflation: float
    noise_runs: int
    fit_from_s: float = 0.0
    covariance: str = "simulated"

    @property
    def mismatch(self) -> bool:
        return self.level_p < MISMATCH_P

    @property
    def widened(self) -> bool:
        return self.std_inflation > 1.0

    widening_reason = "the settled levels are off the model by more than the noise"

    @property
    def flags(self) -> tuple[str, ...]:
        return ("settled-level-mismatch",) if self.widened else ()

    @property
    def chi2_dof(self) -> float:
        """The settled-level test's $\\chi^2$ over its degrees of freedom."""
        return self.level_chi2 / self.level_dof if self.level_dof else float("nan")

    def summary(self) -> str:
        rms = ", ".join(f"{c} {v:.3g}" for c, v in zip(self.channels, self.noise, strict=True))
        verdict = (
            f"MISMATCH: the settled levels are off the model by more than the noise "
            f"(chi2 {self.level_chi2:.1f} for {self.level_dof}, p {self.level_p:.2g}); std "
            f"widened x{self.std_inflation:.3g}"
            if self.mismatch
            else f"settled levels consistent with the noise (chi2 {self.level_chi2:.1f} for "
            f"{self.level_dof}, p {self.level_p:.2g})"
        )
        return (
            f"residual rms: {rms}; loop-filtered noise (std x"
            f"{max(self.correlation_inflation):.2g} against independent rows); {verdict}"
        )

    def notes(self) -> tuple[str, ...]:
        out = []
        lo, hi = NOISE_RATIO_RANGE
        if self.covariance != "newey-west" and any(not lo <= k <= hi for k in self.noise_ratio):
            ratios = ", ".join(
                f"{c} x{k:.3g}" for c, k in zip(self.channels, self.noise_ratio, strict=True)
            )
            out.append(
                f"the residual's noise differs from the sidecar's noise model ({ratios} in "
                f"variance); the covariance is scaled to the data"
            )
        if self.mismatch:
            out.append(
                "model mismatch: the recording's settled levels differ from the closed-loop "
                "model by more than its noise; the std are chi2-scaled"
            )
        return tuple(out)

    def to_json(self) -> dict:
        return {
            "channels": list(self.channels),
            "residual_rms": [float(v) for v in self.noise],
            "noise_ratio": [float(v) for v in self.noise_ratio],
            "noise_runs": int(self.noise_runs),
            "covariance": self.covariance,
            "hac_bandwidth_rows": int(self.bandwidth_rows),
            "correlation_inflation": [float(v) for v in self.correlation_inflation],
            "hac_ratio": [float(v) for v in self.hac_ratio],
            "level_chi2": float(self.level_chi2),
            "level_dof": int(self.level_dof),
            "level_p": float(self.level_p),
            "mismatch": bool(self.mismatch),
            "std_inflation": float(self.std_inflation),
            "fit_from_s": float(self.fit_from_s),
        }


def _tails(time_s, levels: list[SettledLevel]):
    for lv in levels:
        tail = (time_s >= lv.stop_s - 0.4 * (lv.stop_s - lv.start_s)) & (time_s < lv.stop_s)
        if tail.sum() >= 2:
            yield tail


LEVEL_CHANNELS = ("drive_freq_hz", "drive_amplitude")
"""The settled-level test reads these (their noises are uncorrelated with each other)."""


def _level_tails(channels, time_s, levels) -> list[tuple[int, np.ndarray]]:
    """The settled-level test's means: (channel index, rows of the tail) pairs."""
    return [
        (channels.index(name), tail) for name in LEVEL_CHANNELS for tail in _tails(time_s, levels)
    ]


def _level_test(residual, tails, bandwidth, variances=None):
    """χ² of the settled levels' mean residuals against the noise of such a mean.

    The variance of each tail's mean (`_level_tails`) is given (from simulated
    realisations, their tails' mean squares, or from the linearised loop), else it is
    the residual's Bartlett long-run variance over the tail's length.
    """
    w = 1.0 - np.arange(bandwidth + 1) / (bandwidth + 1.0)
    stat, dof = 0.0, 0
    for k, (c, tail) in enumerate(tails):
        r = residual[c]
        if variances is not None:
            var = float(variances[k])
        else:
            g = autocorrelation(r[None] - r.mean(), bandwidth)[0]
            var = (g[0] + 2.0 * np.dot(w[1:], g[1:])) / int(tail.sum())
        if var > 0:
            stat += float(np.mean(r[tail]) ** 2 / var)
            dof += 1
    p = chi2_sf(stat, dof) if dof else 1.0
    return stat, dof, p


def chi2_sf(x: float, dof: int) -> float:
    r"""$P(\chi^2_\nu > x)$, the regularised upper gamma function $Q(\nu/2, x/2)$.

    By its recurrence $Q(a+1, y) = Q(a, y) + y^a e^{-y}/\Gamma(a+1)$ from $Q(1, y) =
    e^{-y}$ or $Q(\tfrac12, y) = \mathrm{erfc}\sqrt y$: a finite sum of positive terms
    for an integer $\nu$, each formed in logarithms (no overflow for large $x$). Here,
    not `scipy.stats.chi2`, so that a closed-loop fit's process never imports scipy.
    """
    y = 0.5 * float(x)
    if y <= 0.0:
        return 1.0
    if dof % 2:
        total, a = math.erfc(math.sqrt(y)), 0.5
    else:
        total, a = math.exp(-y), 1.0
    while a < 0.5 * dof:
        total += math.exp(a * math.log(y) - y - math.lgamma(a + 1.0))
        a += 1.0
    return min(total, 1.0)


class _Evaluation(NamedTuple):
    theta: np.ndarray
    residual: np.ndarray  # (C, N), whitened by the channel scales
    jacobian: np.ndarray  # (C, N, p), likewise
    chi2: float

    @property
    def hessian(self) -> np.ndarray:
        j = self.jacobian.reshape(-1, self.jacobian.shape[-1])
        return j.T @ j

    @property
    def gradient(self) -> np.ndarray:
        j = self.jacobian.reshape(-1, self.jacobian.shape[-1])
        return j.T @ self.residual.reshape(-1)

    def scores(self, residual=None) -> np.ndarray:
        """Per-row scores $s_n = \\sum_c J_{cn} r_{cn}$, (N, p)."""
        r = self.residual if residual is None else residual
        return np.einsum("cnp,cn->np", self.jacobian, r)


def _hac_covariance(ev: _Evaluation, residual=None):
    r = ev.residual if residual is None else residual
    bw = hac_bandwidth(r)
    a_inv = np.linalg.inv(ev.hessian)
    return a_inv @ long_run_covariance(ev.scores(r), bw) @ a_inv, bw


def _check_identified(ev: _Evaluation, name: str) -> None:
    h = ev.hessian
    d = np.diag(h)
    if not np.all(np.isfinite(h)) or np.min(d) <= 0:
        raise NotIdentified(f"{name}: the closed loop does not depend on every parameter")
    cond = np.linalg.cond(h / np.sqrt(np.outer(d, d)))
    if cond > 1e14:
        raise NotIdentified(
            f"{name}: f, Q, loop delay and gain are not separately identified by this "
            f"recording (condition number {cond:.3g})"
        )


class ClosedLoopProblem(ResidualProblem):
    """The closed-loop residual from the first lock on, each channel in units of its noise.

    **Arguments:** `model` (the `ClosedLoopModel`), `data` (C, rows) from the first lock
    row `start_row` on, `sigma` (C,) the channels' noise levels (`channel_noise`),
    `theta0` (the P-F start) and `scale` (ones: the Marquardt scaling makes the
    iteration independent of the units).
    """

    model: ClosedLoopModel
    data: Float[Array, "C rows"]
    sigma: Float[Array, " C"]
    theta0: Float[Array, " p"]
    scale: Float[Array, " p"]
    start_row: int = eqx.field(static=True)

    def residual_theta(self, theta):
        values, _ = self.model.values_and_jacobian(theta)
        return ((values[:, self.start_row :] - self.data) / self.sigma[:, None]).reshape(-1)

    def residual_and_jacobian(self, y):
        values, jac = self.model.values_and_jacobian(self.theta(y))
        r = (values[:, self.start_row :] - self.data) / self.sigma[:, None]
        j = jac[:, self.start_row :] / self.sigma[:, None, None] * self.scale
        return r.reshape(-1), j.reshape(-1, j.shape[-1])


def fit_closed_loop(
    recording,
    *,
    max_steps: int = 20,
    atol: float = DEFAULT_ATOL,
    noise_runs: int = DEFAULT_NOISE_RUNS,
    covariance: str = "linearised",
    start: DriveMode | None = None,
    progress: bool = False,
    seed: int = 0,
    realisations: np.ndarray | None = None,
) -> FitResult:
    """Fit $f$, $Q$, $\\tau$ and the drive gain of a telemetry recording by the closed loop.

    **Arguments:**

    - `recording`: a `gyrojax.telemetry.TelemetryRecording` (`read_telemetry`).
    - `max_steps`: most Jacobian evaluations (Levenberg–Marquardt trial points).
    - `atol`: stop when the Gauss–Newton step is shorter than this many std.
    - `noise_runs`: simulated noise realisations for `covariance="simulated"` (0: the
      data-driven Newey–West sandwich alone, whatever `covariance`; also used when the
      recording's noise is off).
    - `covariance`: how the noise reaches the score (`COVARIANCES`): "linearised"
      (default; falls back to "simulated" with a note for noise it does not carry:
      delay drift, rate noise) or "simulated".
    - `start`: the starting drive mode (default: `pf_start` of the recording).
    - `progress`: tqdm bars over evaluations and noise runs.
    - `seed`: seed of the simulated noise realisations (never the recording's own).
    - `realisations`: precomputed `fitting.closed_loop.model.noise_realisations` of this
      configuration (K, channels, rows), in place of `noise_runs` new ones (the
      "simulated" covariance, whatever `covariance` says): recordings
      of one configuration and nearly one device (a production batch) can share them
      (they depend on θ only through the loop's small-signal gains).

    **Returns:** a `FitResult` (`model = "closed-loop"`), `parameters.{f_hz, Q,
    loop_delay_s, gain, phase_delay_deg}`. Raises `NotIdentified` (the lock never
    moved, or the Jacobian is singular) or `FitNotConverged`.
    """
    from tqdm import tqdm

    from gyrojax.loop.noise_response import linear_noise_supported

    if covariance not in COVARIANCES:
        raise ValueError(f"covariance must be one of {COVARIANCES}, got {covariance!r}")
    t0 = time.perf_counter()
    start_device, levels = pf_start(recording)
    if start is not None:
        start_device = start
    ref = ParameterReference.of(start_device)
    model = ClosedLoopModel(recording.params, recording.config, ref)
    channels = model.channels
    recorded = np.stack([np.asarray(recording[c], float) for c in channels])
    # The rows from the first lock on (`first_lock_row`): the acquisition is simulated,
    # not fitted.
    window = slice(first_lock_row(recording), None)
    data = recorded[:, window]
    sigma = channel_noise(data)
    name = str(recording.path) if recording.path is not None else "<memory>"

    theta0 = np.asarray(_theta_of(start_device, ref))
    # `device_put`, not `jnp.asarray`: the host arrays reach the device without a program.
    problem = ClosedLoopProblem(
        model=model,
        data=jax.device_put(data),
        sigma=jax.device_put(sigma),
        theta0=jax.device_put(theta0),
        scale=jax.device_put(np.ones(len(theta0))),
        start_row=window.start,
    )
    cfg = recording.config
    given = realisations is not None
    unsupported = linear_noise_supported(cfg)
    linear = covariance == "linearised" and not given and noise_runs > 0 and cfg.noise
    background = _Background()

    def on_step(n):
        bar.update(1)
        # Once the first evaluation has run (its tracing done), the covariance's
        # programs compile beside the next ones, on the core the loop leaves idle.
        if n == 1 and linear and unsupported is None:
            background.start(compile_linearised_noise, model, cfg, theta0, LINEAR_PROBES, seed)

    # The residual is in units of each channel's noise, so the solver's step lengths are
    # read against noise 1 (it also ends a noise-free recording of the model itself,
    # whose residual is round-off).
    with tqdm(total=max_steps, unit="eval", desc="closed-loop fit", disable=not progress) as bar:
        out = solve_stepwise(
            problem, max_steps=max_steps, atol=atol, noise=1.0, contraction=True, on_step=on_step
        )
    background.join()
    evaluations = int(out.num_steps)
    jac_final = np.asarray(out.jacobian).reshape(len(channels), -1, len(theta0))
    ev = _Evaluation(np.asarray(out.theta), np.zeros(data.shape), jac_final, float("nan"))
    _check_identified(ev, name)
    if not bool(out.successful):
        raise FitNotConverged(
            f"{name}: the closed-loop fit did not converge in {evaluations} evaluations "
            f"(last Gauss-Newton step {float(out.final_step_sigma):.3g} std)"
        )
    theta = np.asarray(out.theta)
    step_sigma = float(out.final_step_sigma)
    remaining = float(out.remaining_sigma)
    # The residual at the final point (one primal run) with the last Jacobian: within
    # `atol` std the model is linear far below the noise. The linearised covariance's
    # probes run on lanes beside that primal run (one program, one run), and its Gram's
    # primal sweep beside them, in a thread (on the other core).
    states = None
    if linear and unsupported is None:
        background.start(sweep_states, model, theta)
        predicted, real, _ = linearised_noise(model, cfg, theta, LINEAR_PROBES, seed)
        states = background.join()
    else:
        predicted = model.predict(theta)
    res = (predicted[:, window] - data) / sigma[:, None]
    hac, bw = _hac_covariance(ev, res)
    a_inv = np.linalg.inv(ev.hessian)
    naive = a_inv * float(np.sum(res**2)) / max(res.size - len(theta), 1)
    notes = []
    limited = _rows_at_a_limit(recording, window)
    if limited.size:
        t_lim = np.asarray(recording["time_s"])[window][limited]
        notes.append(
            f"the drive loops reach a limit (AGC drive limit or PLL range) in {limited.size} "
            f"fitted rows, t = {t_lim[0]:.3g} .. {t_lim[-1]:.3g} s: the model is not smooth "
            f"there and the fit may stop off the optimum; keep the setpoint program inside "
            f"what the drive limit can hold"
        )
    time_s = np.asarray(recording["time_s"])[window]
    tails = _level_tails(channels, time_s, levels)
    tail_var = None
    method_used = "newey-west"
    if linear and unsupported is not None:
        notes.append(f"the linearised covariance does not carry {unsupported}: simulated runs")
        linear = False
    if linear:
        cov, ratio = _linearised_covariance(
            model, cfg, theta, ev, res, sigma, window, a_inv, real, states
        )
        method = (
            "the score's covariance through the linearised loop (force, pick-off and ADC noise)"
        )
        method_used = "linearised"
    elif given or (noise_runs > 0 and cfg.noise):
        if not given:
            keys = jax.random.split(jax.random.PRNGKey(seed), noise_runs)
            runs = tqdm(total=noise_runs, unit="run", desc="noise runs", disable=not progress)
            with runs:
                realisations = noise_realisations(model, cfg, theta, keys, on_batch=runs.update)
        elif np.shape(realisations)[1:] != recorded.shape:
            raise ValueError(
                f"realisations have shape {np.shape(realisations)}, expected (K, "
                f"{recorded.shape[0]}, {recorded.shape[1]}) for this recording"
            )
        noise_runs = int(np.shape(realisations)[0])
        realisations = np.asarray(realisations)[:, :, window] / sigma[None, :, None]
        cov, ratio = _simulated_covariance(ev, res, realisations, a_inv)
        # The level test then reads the noise as scaled to the data, as the covariance.
        tail_var = [
            ratio[c] * np.mean(np.mean(realisations[:, c, tail], axis=1) ** 2) for c, tail in tails
        ]
        method = f"the score's covariance over {noise_runs} simulated noise runs"
        method_used = "simulated"
    else:
        cov, ratio = hac, np.ones(len(channels))
        method = f"the Newey-West sandwich (bandwidth {bw} rows)"
        if cfg.noise is False:
            notes.append(
                "the recording has no noise model (noise off): std from the residual"
                + (
                    "; its ADC's rounding is then deterministic, not noise, and its bias "
                    "(up to ~4 std seen at 16 bits) is not covered"
                    if cfg.adc_bits is not None
                    else ""
                )
            )
    stat, dof, p = _level_test(res, tails, bw, tail_var)
    widen = math.sqrt(stat / dof) if (p < MISMATCH_P and dof) else 1.0
    cov = cov * widen**2
    quality = ClosedLoopQuality(
        channels=channels,
        noise=tuple(float(v) for v in np.sqrt(np.mean((res * sigma[:, None]) ** 2, axis=1))),
        noise_ratio=tuple(float(v) for v in ratio),
        bandwidth_rows=bw,
        correlation_inflation=tuple(float(v) for v in np.sqrt(np.diag(cov) / np.diag(naive))),
        hac_ratio=tuple(float(v) for v in np.sqrt(np.diag(hac) / np.diag(cov))),
        level_chi2=stat,
        level_dof=dof,
        level_p=p,
        std_inflation=widen,
        noise_runs=noise_runs if method_used == "simulated" else 0,
        fit_from_s=float(time_s[0]),
        covariance=method_used,
    )
    notes = [
        f"closed-loop fit: {len(levels)} settled levels, {data.shape[1]} rows of "
        f"{', '.join(channels)} from t = {time_s[0]:.3g} s (the first lock; the acquisition "
        f"before it is simulated, not fitted); std from {method}",
        f"the solve stopped after a Gauss-Newton step of {step_sigma:.3g} std"
        + (
            f"; the steps' contraction puts the result {remaining:.2g} std from the optimum"
            if math.isfinite(remaining)
            else ""
        ),
        *notes,
        *quality.notes(),
    ]
    q_rel = math.sqrt(cov[1, 1])
    if not q_rel < 0.5:
        raise NotIdentified(f"{name}: Q is not identified (relative std {q_rel:.3g})")
    d_rows = [channels.index("d_i"), channels.index("d_q")]
    return FitResult.from_theta(
        model="closed-loop",
        theta=theta,
        theta_cov=cov,
        ref=ref,
        sample_rate_hz=cfg.sample_rate_hz,
        space=RESONATOR,
        converged=True,
        iterations=evaluations,
        residual_rms=float(np.sqrt(np.mean((res[d_rows] * sigma[d_rows, None]) ** 2))),
        noise_lsb=None,
        start=start_device,
        input=name,
        wall_s=time.perf_counter() - t0,
        notes=tuple(notes),
        residual_rows=(predicted - recorded).T,
        final_step_sigma=step_sigma,
        quality=quality,
    )


@jax.jit
def _theta_of(device: DriveMode, ref: ParameterReference):
    """$\\theta$ of `device` about `ref` (`RESONATOR.from_device`), one program."""
    return RESONATOR.from_device(device, ref)


class _Background:
    """One function at a time run in a daemon thread (a failing fit does not wait for
    it); `join` waits for it and returns what it returned or raises what it raised."""

    def __init__(self):
        self._thread = None
        self._out = self._error = None

    def start(self, fn, *args) -> None:
        self.join()

        def run():
            try:
                self._out = fn(*args)
            except BaseException as e:  # re-raised by `join`, in the caller's thread
                self._error = e

        self._thread = threading.Thread(target=run, daemon=True)
        self._thread.start()

    def join(self):
        if self._thread is not None:
            self._thread.join()
            self._thread = None
        out, error = self._out, self._error
        self._out = self._error = None
        if error is not None:
            raise error
        return out


def _rows_at_a_limit(recording, window) -> np.ndarray:
    """Fitted rows (indices within `window`) where a drive loop sits at a limit."""
    return np.flatnonzero(at_a_loop_limit(recording)[window])


NOISE_RATIO_RANGE = (0.5, 2.0)
"""A recording whose residual variance is outside this multiple of the simulated noise's
(per channel) gets a note: the sidecar's noise model does not describe it."""


def _simulated_covariance(ev: _Evaluation, res, realisations, a_inv):
    r"""$A^{-1}\,\mathrm{E}[S S^\top]\,A^{-1}$ over simulated noise, scaled to the data.

    $S^{(k)} = \sum_{c,n} J_{cn} e^{(k)}_{cn}$ is the score the noise of realisation $k$
    puts on the parameters. Per channel $c$ the realisations are scaled by
    $\sqrt{\kappa_c}$, $\kappa_c$ the data residual's variance over theirs, so that a
    recording noisier or quieter than its sidecar says is still covered; the raw
    second moment (not centred) keeps what the rounding does alike in every run.

    **Returns:** `(covariance, kappa)`.
    """
    var_data = np.mean(res**2, axis=1)
    var_sim = np.mean(realisations**2, axis=(0, 2))
    kappa = var_data / np.maximum(var_sim, 1e-300)
    scaled = realisations * np.sqrt(kappa)[None, :, None]
    s = np.einsum("cnp,kcn->kp", ev.jacobian, scaled)
    omega = s.T @ s / s.shape[0]
    return a_inv @ omega @ a_inv, kappa


def _linearised_covariance(model, cfg, theta, ev: _Evaluation, res, sigma, window, a_inv, real,
                           states):  # fmt: skip
    r"""$A^{-1}\,\mathrm{Cov}(S)\,A^{-1}$ with the noise through the linearised loop.

    $S_i = \sum_c \sqrt{\kappa_c} \sum_n J_{cni}\, e_{cn}/\sigma_c$ is linear in the
    channels' noise $e = L w$, so $\mathrm{Cov}(S)$ is the Gram matrix of the cotangents
    $U_i = \sqrt{\kappa_c} J_{c\cdot i}/\sigma_c$ (`linearised_noise`, exact); $\kappa_c$
    is the data residual's variance over that of `LINEAR_PROBES` tangent-linear
    realisations `real` (probes, C, rows; as `_simulated_covariance` scales its runs);
    `states`: the Gram's primal sweep at $\theta$ (`sweep_states`).

    **Returns:** `(covariance, kappa)`.
    """
    n_ch, rows, p = ev.jacobian.shape
    real = real[:, :, window] / sigma[None, :, None]
    kappa = np.mean(res**2, axis=1) / np.maximum(np.mean(real**2, axis=(0, 2)), 1e-300)
    u = np.zeros((p, n_ch, model.config.n_rows))
    u[:, :, window] = np.transpose(ev.jacobian * (np.sqrt(kappa) / sigma)[:, None, None], (2, 0, 1))
    *_, omega = linearised_noise(model, cfg, theta, 0, cotangents=u, states=states)
    return a_inv @ omega @ a_inv, kappa
