"""Data against the fitted model: magnitude and phase against frequency, residuals in time.

matplotlib is imported inside the function (Agg backend), so importing `fitting` stays
free of plotting libraries.
"""

from __future__ import annotations

import numpy as np

from gyrojax.figures import save_figure, use_agg
from gyrojax.io import SweepRecording

from ..result import FitResult
from .model import recording_rows

__all__ = ["plot_fit"]


def plot_fit(recording: SweepRecording, result: FitResult, path=None, *, extra=()):
    """Three panels: $|D|$ and phase against frequency (data, model), residuals against time.

    **Arguments:**

    - `recording`: the fitted recording.
    - `result`: its `FitResult` (needs `residual_rows`, which every fit fills in).
    - `path`: write the figure there (PNG, PDF or SVG by suffix, atomically:
      `gyrojax.figures.save_figure`) when given.
    - `extra`: further `FitResult`s of the same recording to overlay (e.g. the
      steady-state baseline next to the time-domain fit).

    **Returns:** the matplotlib `Figure`.
    """
    if path is not None:
        use_agg()
    import matplotlib.pyplot as plt

    data = recording_rows(recording)
    freq = np.asarray(recording.freq_hz)
    t = np.asarray(recording.time_s)
    fig, axes = plt.subplots(3, 1, figsize=(8.0, 9.0), constrained_layout=True)
    ax_mag, ax_ph, ax_res = axes
    ax_mag.plot(freq, np.hypot(data[:, 0], data[:, 1]), color="k", lw=2.5, label="data")
    ax_ph.plot(freq, _phase_deg(data), color="k", lw=2.5)
    styles = ("tab:orange", "tab:blue", "tab:green")
    for res, color in zip((result, *extra), styles, strict=False):
        if res.residual_rows is None:
            continue
        model = data + res.residual_rows
        label = f"{res.model} fit"
        ax_mag.plot(freq, np.hypot(model[:, 0], model[:, 1]), color=color, lw=1.0, label=label)
        ax_ph.plot(freq, _phase_deg(model), color=color, lw=1.0)
    ax_mag.set_ylabel("|D| (LSB)")
    ax_mag.legend(loc="upper right")
    ax_mag.set_title(f"{recording.name}\n{result.model}: " + _headline(result))
    ax_ph.set_ylabel("atan2(D_Q, D_I) (deg)")
    ax_ph.set_xlabel("drive frequency (Hz)")
    if result.residual_rows is not None:
        r = -result.residual_rows  # data - model
        ax_res.plot(t, r[:, 0], lw=0.6, label="D_I")
        ax_res.plot(t, r[:, 1], lw=0.6, label="D_Q")
        ax_res.legend(loc="upper right")
    ax_res.set_ylabel(f"data − {result.model} model (LSB)")
    ax_res.set_xlabel("time (s)")
    for ax in axes:
        ax.grid(alpha=0.3)
    if path is not None:
        save_figure(fig, path)
        plt.close(fig)
    return fig


_HEADLINE = (("f_hz", ".6f", False), ("Q", ".2f", False), ("phase_delay_deg", ".4f", True))
"""What the title shows: quantity, format, and whether with its std."""


def _headline(result: FitResult) -> str:
    """`f = … Hz, Q = …, φe = … deg ± …` with symbols and units from the result's space."""
    parts = []
    for name, fmt, with_std in _HEADLINE:
        q = result.space.quantity(name)
        text = f"${q.symbol}$ = {result.value(name):{fmt}}"
        if with_std:
            text += f" ± {result.std(name):.2g}"
        parts.append(text + (f" {q.unit}" if q.unit else ""))
    return ", ".join(parts)


def _phase_deg(rows):
    """Unwrapped atan2(D_Q, D_I) in degrees, taken into (-360, 0] at the peak of |D|."""
    ph = np.unwrap(np.arctan2(rows[:, 1], rows[:, 0]))
    i = int(np.argmax(np.hypot(rows[:, 0], rows[:, 1])))
    ph -= 2.0 * np.pi * np.ceil(ph[i] / (2.0 * np.pi))
    return np.degrees(ph)
