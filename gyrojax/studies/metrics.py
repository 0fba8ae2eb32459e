r"""Per-point metrics, accumulated chunk by chunk so that memory does not grow with time.

Inside the compiled chunk, `chunk_statistics` reduces one trajectory's telemetry to
window moments (merged across chunks by `merge_statistics`, Chan's formula), Hann
lock-in sums of `rate_dps` at $\Delta f_r$, and decimated traces of φ0 and the rate. On
the host, `trajectory_metrics` turns them into a trajectory's metrics and `point_metrics`
combines a point's kinds (ARW penalty against `off`, scale factor from `rated`).

Public names: `chunk_statistics`, `merge_statistics`, `trajectory_metrics`,
`point_metrics`, `settling_time_s`, `band_density_dph_rthz`, `WindowSpec`,
`WINDOW_CHANNELS`, `POINT_METRICS`, `METRIC_UNITS`, `LOCK_PHASE_DEG`,
`LOCK_AMPLITUDE_REL`.

docs/design.md §14 ("Metric definitions") defines every metric.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
import scipy.signal

from ..analytic import compensator_fixed_point_deg
from ..loop import TWO_PI

WINDOW_CHANNELS = (
    "phi0_deg",
    "rate_dps",
    "drive_freq_hz",
    "true_phase_delay_deg",
    "true_loop_delay_us",
    "pll_error_deg",
    "amplitude_error_rel",
)
"""Channels whose window moments a chunk returns (their order in the arrays)."""
LOCK_PHASE_DEG = 2.0
"""A locked PLL holds its phase error within this (far wider than a locked loop's error)."""
LOCK_AMPLITUDE_REL = 0.02
"""A locked AGC holds the amplitude within this fraction of its setpoint."""
LOCK_RANGE_FRACTION = 0.95
"""A drive frequency this close to the PLL's range limit counts as not locked."""


class WindowSpec(NamedTuple):
    """Static layout of the chunked metrics (rows are telemetry rows)."""

    n_rows: int
    window_row0: int
    rows_per_chunk: int
    trace_rows: int
    row_period_s: float

    @property
    def window_rows(self) -> int:
        return self.n_rows - self.window_row0

    @property
    def traces_per_chunk(self) -> int:
        return self.rows_per_chunk // self.trace_rows

    @property
    def n_traces(self) -> int:
        return self.n_rows // self.trace_rows


def chunk_statistics(tel, params, row0, spec: WindowSpec) -> dict:
    """The statistics of one chunk of one trajectory (see the module docstring).

    `tel`: the chunk's `Telemetry` (`spec.rows_per_chunk` rows from global row `row0`);
    `params`: the trajectory's `LoopParams`.
    """
    ctl = params.controller
    rows = row0 + jnp.arange(spec.rows_per_chunk)
    win = (rows >= spec.window_row0) & (rows < spec.n_rows)
    chans = jnp.stack(
        [
            tel.comp_phase_deg,
            tel.rate_dps,
            tel.drive_freq_hz,
            tel.true_phase_delay_deg,
            tel.true_loop_delay_s * 1e6,
            jnp.degrees(jnp.arctan2(tel.d_i, -tel.d_q)),
            tel.amplitude / ctl.amplitude_ref - 1.0,
        ]
    )  # (channels, rows)
    m = win.astype(chans.dtype)
    count = jnp.sum(m)
    safe = jnp.maximum(count, 1.0)
    mean = jnp.sum(chans * m, axis=1) / safe
    m2 = jnp.sum(((chans - mean[:, None]) * m) ** 2, axis=1)
    # Non-finite values must survive into min/max (a diverged loop is then not locked).
    big = jnp.inf
    cmin = jnp.min(jnp.where(win, chans, big), axis=1)
    cmax = jnp.max(jnp.where(win, chans, -big), axis=1)
    nonfinite = jnp.sum(jnp.where(win, ~jnp.isfinite(chans), False), axis=1)
    # Lock-in of rate_dps at Δf_r, Hann-weighted over the whole window.
    u = (rows - spec.window_row0 + 0.5) / spec.window_rows
    w = jnp.where(win, jnp.sin(jnp.pi * u) ** 2, 0.0)
    x = jnp.where(win, tel.rate_dps, 0.0)
    ph = TWO_PI * ctl.reference_offset_hz * tel.time_s
    c, s = jnp.cos(ph), -jnp.sin(ph)
    lock = jnp.stack(
        [
            jnp.sum(w),
            jnp.sum(w * x),
            jnp.sum(w * x * c),
            jnp.sum(w * x * s),
            jnp.sum(w * c),
            jnp.sum(w * s),
        ]
    )
    blocks = (spec.traces_per_chunk, spec.trace_rows)
    trace = jnp.stack(
        [tel.comp_phase_deg.reshape(blocks).mean(1), tel.rate_dps.reshape(blocks).mean(1)]
    )
    return {
        "count": count,
        "mean": mean,
        "m2": m2,
        "min": cmin,
        "max": cmax,
        "nonfinite": nonfinite,
        "lockin": lock,
        "trace": trace,
    }


def merge_statistics(chunks: list[dict], spec: WindowSpec) -> dict:
    """Merge the per-chunk statistics of one trajectory (numpy dicts, in chunk order)."""
    n = 0.0
    mean = np.zeros(len(WINDOW_CHANNELS))
    m2 = np.zeros(len(WINDOW_CHANNELS))
    cmin = np.full(len(WINDOW_CHANNELS), np.inf)
    cmax = np.full(len(WINDOW_CHANNELS), -np.inf)
    nonfinite = np.zeros(len(WINDOW_CHANNELS))
    lock = np.zeros(6)
    traces = []
    for c in chunks:
        nb = float(c["count"])
        if nb > 0:
            delta = c["mean"] - mean
            tot = n + nb
            mean = mean + delta * (nb / tot)
            m2 = m2 + c["m2"] + delta**2 * (n * nb / tot)
            n = tot
        cmin = np.minimum(cmin, c["min"])
        cmax = np.maximum(cmax, c["max"])
        nonfinite = nonfinite + c["nonfinite"]
        lock = lock + c["lockin"]
        traces.append(c["trace"])
    trace = np.concatenate(traces, axis=1)[:, : spec.n_traces]
    return {
        "count": n,
        "mean": mean,
        "m2": m2,
        "min": cmin,
        "max": cmax,
        "nonfinite": nonfinite,
        "lockin": lock,
        "trace": trace,
    }


def settling_time_s(trace_phi0, trace_t, final_deg, band_deg, on_s) -> float:
    """Time after `on_s` from which `trace_phi0` stays within `band_deg` of `final_deg`."""
    after = trace_t >= on_s
    phi, t = trace_phi0[after], trace_t[after]
    if not len(phi) or not np.isfinite(final_deg):
        return float("nan")
    out = np.abs(phi - final_deg) > band_deg
    if not out.any():
        return 0.0
    last = int(np.nonzero(out)[0][-1])
    if last == len(phi) - 1:
        return float("nan")
    return float(t[last + 1] - on_s)


def band_density_dph_rthz(trace, rate_hz: float, band_hz: tuple) -> float:
    r"""$\sqrt{S/2}$ in °/h/√Hz, $S$ the one-sided Welch PSD of `trace` (°/s) over `band_hz`.

    Segments of $\max(2/f_{lo}, \ldots)$ seconds (at most the whole trace), Hann window,
    linear detrend (the compensator's slow residual moves are not noise).
    """
    x = np.asarray(trace, float)
    lo, hi = band_hz
    nper = min(len(x), int(round(2.0 * rate_hz / lo)))
    if nper < 8 or not np.all(np.isfinite(x)):
        return float("nan")
    f, p = scipy.signal.welch(x, fs=rate_hz, nperseg=nper, detrend="linear")
    sel = (f >= lo) & (f <= hi)
    if not sel.any():
        return float("nan")
    return float(np.sqrt(np.mean(p[sel]) / 2.0) * 3600.0)


def trajectory_metrics(stats: dict, study, spec: WindowSpec, traj: dict) -> dict:
    """The metrics of one trajectory from its merged statistics.

    `traj`: `offset_hz`, `f_center_hz`, `pll_range_hz`, `fx_hz`, `Qx`, `trim_deg`,
    `on_s` (the integrator's switch-on) of the trajectory.
    """
    ch = {name: i for i, name in enumerate(WINDOW_CHANNELS)}
    n = stats["count"]
    mean, m2 = stats["mean"], stats["m2"]
    std = np.sqrt(m2 / max(n - 1.0, 1.0))
    phi0 = mean[ch["phi0_deg"]]
    fd = mean[ch["drive_freq_hz"]]
    tau = mean[ch["true_loop_delay_us"]] * 1e-6
    fs = study.sample_rate_hz
    fp = (
        float(
            compensator_fixed_point_deg(fd, traj["offset_hz"], traj["fx_hz"], traj["Qx"], tau, fs)
        )
        + traj["trim_deg"]
    )
    sw, swx, zr, zi, er, ei = stats["lockin"]
    ripple = float("nan")
    if sw > 0:
        xm = swx / sw
        ripple = float(2.0 * np.hypot(zr - xm * er, zi - xm * ei) / sw)
    trace = stats["trace"]
    trace_s = spec.trace_rows * spec.row_period_s
    # Block b covers rows [b·L, (b+1)·L); its time is the block's middle row time.
    t = (np.arange(trace.shape[1]) + 0.5) * trace_s
    settle = settling_time_s(trace[0], t, phi0, study.settle_band_deg, traj["on_s"])
    window0_s = spec.window_row0 * spec.row_period_s
    first = int(np.ceil(spec.window_row0 / spec.trace_rows))
    density = float("nan")
    if study.noise:
        density = band_density_dph_rthz(trace[1, first:], 1.0 / trace_s, study.arw_band_hz)
    finite = n > 0 and not stats["nonfinite"].any() and np.all(np.isfinite(mean))
    pll_max = max(abs(stats["min"][ch["pll_error_deg"]]), abs(stats["max"][ch["pll_error_deg"]]))
    amp_max = max(
        abs(stats["min"][ch["amplitude_error_rel"]]), abs(stats["max"][ch["amplitude_error_rel"]])
    )
    df = max(
        abs(stats["min"][ch["drive_freq_hz"]] - traj["f_center_hz"]),
        abs(stats["max"][ch["drive_freq_hz"]] - traj["f_center_hz"]),
    )
    locked = bool(
        finite
        and pll_max < LOCK_PHASE_DEG
        and amp_max < LOCK_AMPLITUDE_REL
        and df < LOCK_RANGE_FRACTION * traj["pll_range_hz"]
    )
    return {
        "settling_time_s": settle,
        "phi0_final_deg": float(phi0),
        "true_phase_delay_deg": float(mean[ch["true_phase_delay_deg"]]),
        "fixed_point_deg": fp,
        "bias_true_deg": float(phi0 - mean[ch["true_phase_delay_deg"]]),
        "bias_fixed_point_deg": float(phi0 - fp),
        "phi0_jitter_deg": float(std[ch["phi0_deg"]]),
        "ripple_dps": ripple,
        "rate_mean_dps": float(mean[ch["rate_dps"]]),
        "rate_noise_dph_rthz": density,
        "drive_freq_hz": float(fd),
        "pll_error_max_deg": float(pll_max),
        "amplitude_error_max_rel": float(amp_max),
        "locked": locked,
        "settled": bool(locked and np.isfinite(settle) and traj["on_s"] + settle <= window0_s),
    }


POINT_METRICS = (
    "settling_time_s",
    "phi0_final_deg",
    "true_phase_delay_deg",
    "fixed_point_deg",
    "bias_true_deg",
    "bias_fixed_point_deg",
    "phi0_jitter_deg",
    "ripple_dps",
    "rate_mean_dps",
    "rate_noise_dph_rthz",
    "rate_noise_off_dph_rthz",
    "arw_penalty",
    "scale_factor_error_ppm",
    "drive_freq_hz",
    "pll_error_max_deg",
    "amplitude_error_max_rel",
    "locked",
    "settled",
)
"""The variables of a study's dataset per point, in order."""
METRIC_UNITS = {
    "settling_time_s": "s",
    "phi0_final_deg": "deg",
    "true_phase_delay_deg": "deg",
    "fixed_point_deg": "deg",
    "bias_true_deg": "deg",
    "bias_fixed_point_deg": "deg",
    "phi0_jitter_deg": "deg",
    "ripple_dps": "deg/s",
    "rate_mean_dps": "deg/s",
    "rate_noise_dph_rthz": "deg/h/sqrt(Hz)",
    "rate_noise_off_dph_rthz": "deg/h/sqrt(Hz)",
    "arw_penalty": "1",
    "scale_factor_error_ppm": "ppm",
    "drive_freq_hz": "Hz",
    "pll_error_max_deg": "deg",
    "amplitude_error_max_rel": "1",
    "locked": "bool",
    "settled": "bool",
}


def point_metrics(kinds: dict, applied_rate_dps) -> dict:
    """One point's metrics from its kinds' trajectory metrics (`{"main": ..., ...}`).

    A point is locked (and settled) only when every one of its runs is.
    """
    out = dict(kinds["main"])
    out["rate_noise_off_dph_rthz"] = float("nan")
    out["arw_penalty"] = float("nan")
    out["scale_factor_error_ppm"] = float("nan")
    runs = list(kinds.values())
    out["locked"] = all(r["locked"] for r in runs)
    out["settled"] = out["locked"] and kinds["main"]["settled"]
    if "off" in kinds:
        off = kinds["off"]["rate_noise_dph_rthz"]
        out["rate_noise_off_dph_rthz"] = off
        out["arw_penalty"] = out["rate_noise_dph_rthz"] / off if off > 0 else float("nan")
    if "rated" in kinds:
        sf = (kinds["rated"]["rate_mean_dps"] - out["rate_mean_dps"]) / applied_rate_dps
        out["scale_factor_error_ppm"] = (sf - 1.0) * 1e6
    return {k: out[k] for k in POINT_METRICS}
