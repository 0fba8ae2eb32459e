"""A closed-loop fit against its telemetry: the P-F characteristic, channels and residuals.

matplotlib is imported inside the function (Agg backend when writing a file).
"""

from __future__ import annotations

import numpy as np

from gyrojax.figures import save_figure, use_agg

from ..result import FitResult
from .start import settled_levels

__all__ = ["plot_closed_loop_fit"]

UNITS = {
    "drive_freq_hz": "Hz",
    "drive_amplitude": "code",
    "d_i": "LSB",
    "d_q": "LSB",
    "comp_phase_deg": "deg",
    "d_ref": "LSB",
}


def plot_closed_loop_fit(recording, result: FitResult, path=None):
    """The P-F characteristic (settled frequency and drive level against the lock phase,
    data and model) and, per channel, data and model against time with the residual.

    **Arguments:**

    - `recording`: the fitted `TelemetryRecording`.
    - `result`: its closed-loop `FitResult` (`residual_rows` in channel order of
      `result.quality.channels`).
    - `path`: write the figure there (PNG, PDF or SVG by suffix, atomically).

    **Returns:** the matplotlib `Figure`.
    """
    if path is not None:
        use_agg()
    import matplotlib.pyplot as plt

    channels = result.quality.channels
    t = np.asarray(recording["time_s"])
    data = np.stack([np.asarray(recording[c], float) for c in channels], axis=1)
    model = data + result.residual_rows
    n = len(channels)
    fig, axes = plt.subplots(n + 1, 1, figsize=(8.0, 2.2 * (n + 1)), constrained_layout=True)
    ax_pf = axes[0]
    levels = settled_levels(recording)
    phases = np.array([lv.control_phase_deg for lv in levels])
    i_f, i_a = channels.index("drive_freq_hz"), channels.index("drive_amplitude")
    data_f, model_f, model_a = [], [], []
    for lv in levels:
        tail = (t >= lv.stop_s - 0.4 * (lv.stop_s - lv.start_s)) & (t < lv.stop_s)
        data_f.append(lv.freq_hz)
        model_f.append(np.mean(model[tail, i_f]))
        model_a.append(np.mean(model[tail, i_a]))
    order = np.argsort(phases)
    ax_pf.plot(phases[order], np.asarray(data_f)[order], "ko", label="settled data")
    ax_pf.plot(phases[order], np.asarray(model_f)[order], "-", color="tab:orange", label="model")
    ax_pf.set_xlabel("phase setpoint - phi_0 (deg)")
    ax_pf.set_ylabel("locked f (Hz)")
    twin = ax_pf.twinx()
    drive = np.array([lv.drive_amplitude for lv in levels])
    twin.plot(phases[order], drive[order], "s", color="0.5", mfc="none", label="drive level")
    twin.plot(phases[order], np.asarray(model_a)[order], "--", color="tab:blue")
    twin.set_ylabel("drive level (code)")
    ax_pf.legend(loc="upper left", fontsize=8)
    f, q = result.value("f_hz"), result.value("Q")
    phi = result.value("phase_delay_deg")
    ax_pf.set_title(
        f"{recording.path}\nclosed-loop fit: f = {f:.6f} ± {result.std('f_hz'):.2g} Hz, "
        f"Q = {q:.1f}, phi_e = {phi:.4f} ± {result.std('phase_delay_deg'):.2g} deg"
    )
    # The residual over the fitted rows only: the acquisition before the first lock is
    # simulated but not fitted (`fitting.closed_loop.start.first_lock_row`).
    fitted = t >= result.quality.fit_from_s
    for ax, c, k in zip(axes[1:], channels, range(n), strict=True):
        ax.axvspan(t[0], result.quality.fit_from_s, color="0.9", label="acquisition (not fitted)")
        ax.plot(t, data[:, k], color="k", lw=1.5, label="data")
        ax.plot(t, model[:, k], color="tab:orange", lw=0.8, label="model")
        ax.set_ylabel(f"{c} ({UNITS.get(c, '')})")
        tw = ax.twinx()
        tw.plot(t[fitted], -result.residual_rows[fitted, k], color="tab:red", lw=0.4, alpha=0.6)
        tw.set_ylabel("data - model", color="tab:red", fontsize=8)
    axes[1].legend(loc="upper right", fontsize=8)
    axes[-1].set_xlabel("time (s)")
    if path is not None:
        save_figure(fig, path)
    return fig
