r"""The online compensator held against the sweep posterior (docs/design.md §1 item 3, §11).

"My FPGA compensator says $\varphi_0 = X$; how sure am I of the true phase delay, and is
the online estimate biased?"

- `online_reading`: $\varphi_0$ from a `gyrojax-telemetry/1` log, settled window, settling
  time after switch-on.
- `posterior_draws`, `compare_online`: $\varphi_e(f_d)$ per posterior draw, the P-F
  method's predicted bias $b = \varepsilon + [\varphi_e(f_r) - \varphi_e(f_d)]$ per draw,
  the bias-corrected estimate $\varphi_0 - b$, raw and corrected z-scores.
- `predict_online_phase`: the posterior predictive, the closed loop run `vmap`ped over
  posterior draws with the sidecar's compensator and drift model.

Why the bias has that form and what the z-scores assume: docs/design.md §11 ("The
comparison")."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import emcee
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm  # plain text bars: no widget warning in notebooks

from gyrojax.analytic import compensator_residual_phase_deg
from gyrojax.errors import CompensatorNotSettled
from gyrojax.loop import run_closed_loop, with_drive_mode
from gyrojax.params import phase_delay_deg

from ..posterior.sampling import summary_statistics

__all__ = [
    "COMPARE_FORMAT",
    "OnlineReading",
    "PredictedBias",
    "closed_loop_estimate",
    "compare_online",
    "online_reading",
    "posterior_draws",
    "predict_online_phase",
    "predicted_bias",
]

COMPARE_FORMAT = "gyrojax-compare/1"
SETTLE_FRACTION = 0.02
"""Settled: within this fraction of the compensator's total move of its final value ..."""
SETTLE_NOISE_SIGMAS = 4.0
"""... or within this many standard deviations of the settled trace, whichever is larger."""


@dataclass(frozen=True)
class OnlineReading:
    """The compensator's $\\varphi_0$ from a telemetry log.

    - `mean_deg`, `std_deg`: over the reading window (std of the trace itself: what a
      reading at any one moment scatters by).
    - `std_of_mean_deg`: std of the window mean (trace std over √ of the number of
      independent samples, from the trace's autocorrelation).
    - `settling_time_s`: from `switch_on_s` to the start of the settled window.
    - `drive_freq_hz`: mean DDS drive frequency over the reading window.
    - `window_from_s`: start of the reading window (see `online_reading`).
    """

    mean_deg: float
    std_deg: float
    std_of_mean_deg: float
    settled_from_s: float
    settling_time_s: float
    switch_on_s: float
    drive_freq_hz: float
    window_from_s: float
    tolerance_deg: float
    n_rows: int


def _independent_samples(x: np.ndarray) -> float:
    """Number of independent samples in `x`: its length over emcee's integrated
    autocorrelation time (Sokal's automatic window, the estimator the posterior uses)."""
    x = np.asarray(x, dtype=float)
    if len(x) < 4 or np.ptp(x) == 0:
        return float(len(x))
    tau = float(emcee.autocorr.integrated_time(x, tol=0, quiet=True)[0])
    return len(x) / max(tau, 1.0)


def online_reading(
    time_s, comp_phase_deg, drive_freq_hz, switch_on_s: float, *, source=None
) -> OnlineReading:
    """Settled value and settling time of a compensator trace.

    The final value is the median of the last quarter of the log; the trace is settled
    from the first time after `switch_on_s` after which it stays within
    max(2 % of its total move, 4 σ of the last quarter) of that value. The reading (mean,
    std) is taken over the last quarter of the time since switch-on, or from the settling
    time if that is later: a loop with a slow tail keeps creeping after it enters the 2 %
    band, and the reading should be its end point, not an average over the creep.

    **Arguments:**

    - `time_s`, `comp_phase_deg`, `drive_freq_hz`: the telemetry columns.
    - `switch_on_s`: when the compensator's integrator was switched on.
    - `source`: where the trace came from (a path), named in the error messages.

    **Returns:** an `OnlineReading`.

    **Raises:** `CompensatorNotSettled` if the log ends before the compensator settles
    or before it is switched on.
    """
    where = "" if source is None else f"{source}: "
    t = np.asarray(time_s, dtype=float)
    phi = np.asarray(comp_phase_deg, dtype=float)
    fd = np.asarray(drive_freq_hz, dtype=float)
    on = t >= switch_on_s
    if not np.any(on):
        raise CompensatorNotSettled(
            f"{where}the log ends at {t[-1]:.3g} s, before the switch-on at {switch_on_s} s"
        )
    tail = phi[-max(4, len(phi) // 4) :]
    final = float(np.median(tail))
    start = float(phi[np.argmax(on)])
    tol = max(SETTLE_FRACTION * abs(final - start), SETTLE_NOISE_SIGMAS * float(np.std(tail)))
    tol = max(tol, 1e-9)
    # A trace still drifting (a ramp, a slow loop) can look "settled" against a tolerance
    # set by its own spread: compare the two halves of the last quarter.
    h1, h2 = np.array_split(tail, 2)
    sem = math.hypot(
        np.std(h1) / math.sqrt(_independent_samples(h1)),
        np.std(h2) / math.sqrt(_independent_samples(h2)),
    )
    drift = abs(float(np.mean(h2) - np.mean(h1)))
    if drift > max(SETTLE_FRACTION * abs(final - start), 4.0 * sem):
        raise CompensatorNotSettled(
            f"{where}the compensator phase has not settled by the end of the log: it still "
            f"moves {drift:.3g} deg between the two halves of its last quarter"
        )
    outside = on & (np.abs(phi - final) > tol)
    first = int(np.nonzero(outside)[0][-1]) + 1 if np.any(outside) else int(np.argmax(on))
    if first >= len(phi) - 3:
        raise CompensatorNotSettled(
            f"{where}the compensator phase has not settled by the end of the log"
        )
    t_window = max(float(t[first]), t[-1] - 0.25 * (t[-1] - switch_on_s))
    w0 = max(first, int(np.searchsorted(t, t_window)))
    window = phi[w0:]
    n_ind = _independent_samples(window)
    return OnlineReading(
        mean_deg=float(np.mean(window)),
        std_deg=float(np.std(window, ddof=1)),
        std_of_mean_deg=float(np.std(window, ddof=1) / math.sqrt(n_ind)),
        settled_from_s=float(t[first]),
        settling_time_s=float(t[first] - switch_on_s),
        switch_on_s=float(switch_on_s),
        drive_freq_hz=float(np.mean(fd[w0:])),
        window_from_s=float(t[w0]),
        tolerance_deg=float(tol),
        n_rows=int(len(window)),
    )


@dataclass(frozen=True)
class PredictedBias:
    """Per-draw decomposition of the P-F method's systematic error (degrees)."""

    residual_phase_deg: np.ndarray  # epsilon
    dispersion_deg: np.ndarray  # phi_e(f_r) - phi_e(f_d)

    @property
    def total_deg(self) -> np.ndarray:
        return self.residual_phase_deg + self.dispersion_deg


def predicted_bias(f_hz, Q, loop_delay_s, drive_freq_hz, reference_offset_hz, sample_rate_hz):
    """`PredictedBias` for arrays of posterior draws of $f$, $Q$, $\\tau$ (Eqs. 5, 25–30)."""
    f_hz, Q, tau = (np.asarray(a, dtype=float) for a in (f_hz, Q, loop_delay_s))
    fd = float(drive_freq_hz)
    eps = compensator_residual_phase_deg(fd, reference_offset_hz, f_hz, Q)
    disp = phase_delay_deg(fd + reference_offset_hz, tau, sample_rate_hz) - phase_delay_deg(
        fd, tau, sample_rate_hz
    )
    return PredictedBias(np.asarray(eps, dtype=float), np.asarray(disp, dtype=float))


def closed_loop_estimate(
    result, reading: OnlineReading, posterior_phase: dict, reference_offset_hz, sample_rate_hz
) -> dict:
    r"""The third estimate: $\varphi_e(f_d)$ from a closed-loop fit of the telemetry itself.

    `result` is the `FitResult` of `fitting.closed_loop.fit.fit_closed_loop` on the same
    log. Its $\varphi_e(f_d) = -360^\circ f_d(\tau + T_s/2)$ (std $360^\circ f_d\sigma_\tau$)
    estimates what the sweep posterior does, from independent data: their predicted
    difference is 0 (unless the delay changed between the sweep and the log). The
    online $\varphi_0$ is predicted to sit at that value plus the P-F bias
    (`predicted_bias` at the fit's $f$, $Q$, $\tau$).

    **Returns:** the report's `closed_loop` block.
    """
    fd = reading.drive_freq_hz
    tau, s_tau = result.value("loop_delay_s"), result.std("loop_delay_s")
    phi = float(phase_delay_deg(fd, tau, sample_rate_hz))
    s_phi = 360.0 * fd * s_tau
    bias = predicted_bias(
        [result.value("f_hz")], [result.value("Q")], [tau], fd, reference_offset_hz, sample_rate_hz
    )
    b = float(bias.total_deg[0])
    d_post = phi - posterior_phase["mean"]
    s_post = math.hypot(s_phi, posterior_phase["std"])
    predicted_online = phi + b
    d_on = reading.mean_deg - predicted_online
    s_on = math.hypot(s_phi, reading.std_of_mean_deg)
    return {
        "phase_delay_at_drive_deg": {"value": phi, "std": s_phi},
        "phase_delay_deg": {
            "value": result.value("phase_delay_deg"),
            "std": result.std("phase_delay_deg"),
        },
        "minus_posterior_deg": float(d_post),
        "minus_posterior_z": float(d_post / s_post) if s_post > 0 else float("inf"),
        "predicted_bias_deg": b,
        "predicted_online_deg": float(predicted_online),
        "online_minus_predicted_deg": float(d_on),
        "online_minus_predicted_z": float(d_on / s_on) if s_on > 0 else float("inf"),
        "mismatch": bool(result.quality.widened),
        "std_inflation": float(result.quality.std_inflation),
        "fit": result.to_json(),
    }


DRAW_NAMES = ("f_hz", "Q", "loop_delay_s")
"""The posterior quantities the comparison needs (`posterior_draws`)."""


def posterior_draws(posterior) -> dict[str, np.ndarray]:
    """The draws of `DRAW_NAMES` from a converged sweep posterior, for `compare_online`.

    **Arguments:**

    - `posterior`: a `fitting.posterior.sweep.PosteriorResult`.

    **Returns:** `{name: draws}` for $f$, $Q$ and $\\tau$.

    **Raises:** `ChainNotConverged` if the posterior's chain did not converge: its draws
    are not a sample of the posterior to compare with.
    """
    return posterior.check_converged().draws(DRAW_NAMES)


def compare_online(
    posterior_samples: dict,
    reading: OnlineReading,
    reference_offset_hz: float,
    sample_rate_hz: float,
    predictive_deg=None,
    truth: dict | None = None,
) -> dict:
    """The `gyrojax-compare/1` report from posterior draws and an online reading.

    **Arguments:**

    - `posterior_samples`: arrays of draws keyed by `DRAW_NAMES` (`posterior_draws`).
    - `reading`: the `OnlineReading` of the telemetry log.
    - `reference_offset_hz`, `sample_rate_hz`: of the compensator that made the log.
    - `predictive_deg`: optional settled $\\varphi_0$ of closed-loop runs over posterior
      draws (`predict_online_phase`).
    - `truth`: the telemetry sidecar's `truth`, reported alongside when present.
    """
    f, q, tau = (np.asarray(posterior_samples[n]) for n in DRAW_NAMES)
    fd = reading.drive_freq_hz
    phi_fd = phase_delay_deg(fd, tau, sample_rate_hz)
    bias = predicted_bias(f, q, tau, fd, reference_offset_hz, sample_rate_hz)
    post = summary_statistics(phi_fd)
    b = summary_statistics(bias.total_deg)
    diff = reading.mean_deg - post["mean"]
    # The online estimate's uncertainty is the scatter of a single reading (what the
    # FPGA reports at any moment), combined with the posterior's.
    s_raw = math.hypot(reading.std_deg, post["std"])
    corrected = reading.mean_deg - b["mean"]
    s_cor = math.sqrt(reading.std_deg**2 + post["std"] ** 2 + b["std"] ** 2)
    out = {
        "format": COMPARE_FORMAT,
        "online": asdict(reading),
        "posterior_phase_delay_at_drive_deg": post,
        "difference_deg": float(diff),
        "z_score": float(diff / s_raw) if s_raw > 0 else float("inf"),
        "predicted_bias_deg": {
            **b,
            "residual_phase_deg": float(np.mean(bias.residual_phase_deg)),
            "dispersion_deg": float(np.mean(bias.dispersion_deg)),
            "reference_offset_hz": float(reference_offset_hz),
        },
        "bias_corrected_online_deg": float(corrected),
        "corrected_difference_deg": float(corrected - post["mean"]),
        "corrected_z_score": float((corrected - post["mean"]) / s_cor)
        if s_cor > 0
        else float("inf"),
        "posterior_predictive": None,
        "truth": truth,
    }
    if predictive_deg is not None:
        pred = summary_statistics(predictive_deg)
        s_pred = math.hypot(pred["std"], reading.std_of_mean_deg)
        out["posterior_predictive"] = {
            **pred,
            "draws": int(np.size(predictive_deg)),
            "observed_deg": reading.mean_deg,
            "observed_minus_predicted_deg": float(reading.mean_deg - pred["mean"]),
            "z_score": float((reading.mean_deg - pred["mean"]) / s_pred)
            if s_pred > 0
            else float("inf"),
            "formula_prediction_deg": float(post["mean"] + b["mean"]),
        }
    return out


def predict_online_phase(
    draws: dict,
    params,
    config,
    seed: int = 0,
    batch: int = 8,
    progress: bool = False,
):
    """Settled $\\varphi_0$ of the closed loop for each posterior draw (posterior predictive).

    Runs `gyrojax.loop.run_closed_loop` `vmap`ped over draws of (`f_hz`, `Q`,
    `loop_delay_s`) with everything else (compensator, loops, noise, duration) from the
    telemetry sidecar's `params` and `config`; each draw gets its own noise key, so the
    spread includes the run-to-run scatter of a real instrument. Each trace is read by
    `online_reading` exactly as the observed log is.

    **Returns:** `(settled_deg, traces)`: array (K,) and the `comp_phase_deg` traces (K, rows).
    """
    f, q, tau = (np.asarray(draws[n], dtype=float) for n in DRAW_NAMES)
    k = len(f)
    keys = jax.random.split(jax.random.PRNGKey(seed), k)

    def padded(a, sl):
        # Every call has the same batch size (one compilation); the last batch repeats.
        part = jnp.asarray(a[sl])
        return jnp.concatenate([part, jnp.repeat(part[-1:], batch - part.shape[0], 0)])

    switch_on = float(params.controller.compensation_on_s)
    settled, traces = [], []
    for i in tqdm(range(0, k, batch), desc="posterior predictive", disable=not progress):
        sl = slice(i, min(k, i + batch))
        args = (padded(a, sl) for a in (f, q, tau, keys))
        t, phi, fd = jax.device_get(_closed_loop_batch(params, config, *args))
        for j in range(sl.stop - sl.start):
            settled.append(online_reading(t[j], phi[j], fd[j], switch_on).mean_deg)
            traces.append(phi[j])
    return np.asarray(settled), np.asarray(traces)


@eqx.filter_jit
def _closed_loop_batch(params, config, f, q, tau, keys):
    """Closed-loop runs over a batch of drive-mode draws (one compilation per config)."""

    def one(f, q, tau, key):
        tel = run_closed_loop(with_drive_mode(params, f, q, tau), config, key)
        return tel.time_s, tel.comp_phase_deg, tel.drive_freq_hz

    return jax.vmap(one)(f, q, tau, keys)
