"""One matplotlib figure per experiment, drawn from its saved `series` (no simulation)."""

from __future__ import annotations

import numpy as np

from .results import ExperimentResult


def _sweeps(r: ExperimentResult, plt):
    s = r.series
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 3.8))
    f = s["step_freq_hz"] - s["step_freq_hz"][len(s["step_freq_hz"]) // 2]
    for k, style in (("before", "o-"), ("after", "s--")):
        a1.plot(f, s[f"step_amp_{k}"], style, ms=3, label=f"{k} compensation")
        a2.plot(f, s[f"step_di_{k}"], style, ms=3, label=f"{k} compensation")
    a1.set(xlabel="f − f_x (Hz)", ylabel="amplitude |D| (LSB)", title="Fig. 5/14: amplitude")
    a2.axhline(0.0, color="0.6", lw=0.8)
    a2.set(xlabel="f − f_x (Hz)", ylabel="in-phase D_I (LSB)", title="Fig. 14: in-phase D_I")
    a1.legend(fontsize=8)
    a2.legend(fontsize=8)
    return fig


def _compensation(r, plt):
    s = r.series
    fig, ax = plt.subplots(figsize=(7, 3.8))
    i = 0
    while f"phi0_deg_{i}" in s:
        ax.plot(s["time_s"], s[f"phi0_deg_{i}"], lw=1, label=f"run {i + 1}")
        i += 1
    ax.axvline(r.settings["switch_on_s"], color="0.6", ls=":", lw=1)
    ax.set(
        xlabel="time (s)",
        ylabel="compensation phase φ0 (deg)",
        title="Fig. 13: compensation phase, five runs",
    )
    ax.legend(fontsize=8)
    return fig


def _zro(r, plt):
    s = r.series
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 3.8))
    for k, label in (("raw", "without"), ("comp", "with")):
        y = s[f"{k}_one_s_dph"] / 3600.0
        a1.plot(np.arange(y.size), y, lw=0.8, label=f"{label} compensation")
        line = a2.loglog(s[f"{k}_taus"], s[f"{k}_adev"], "o-", ms=3, label=f"{label} compensation")
        if f"{k}_adev_lo" in s:  # 1σ χ² intervals (white-noise edf)
            a2.fill_between(
                s[f"{k}_taus"],
                s[f"{k}_adev_lo"],
                s[f"{k}_adev_hi"],
                color=line[0].get_color(),
                alpha=0.25,
                lw=0,
            )
    a1.set(xlabel="time (s)", ylabel="ZRO, 1 s means (deg/s)", title="Fig. 16: ZRO")
    a2.set(
        xlabel="τ (s)",
        ylabel="Allan deviation (deg/h), 1σ χ² bands",
        title="Fig. 17: Allan deviation",
    )
    a1.legend(fontsize=8)
    a2.legend(fontsize=8)
    return fig


def _scale_factor(r, plt):
    s = r.series
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 3.8))
    order = np.argsort(s["rates_dps"])
    for k, label in (("raw", "without"), ("comp", "with")):
        a1.plot(s["rates_dps"][order], s[f"{k}_out"][order], "o-", ms=3, label=label)
        a2.plot(s["rates_dps"][order], s[f"{k}_resid_ppm"][order], "o-", ms=3, label=label)
    a1.set(xlabel="input rate (deg/s)", ylabel="output (LSB)", title="Fig. 15a: output")
    a2.set(
        xlabel="input rate (deg/s)",
        ylabel="residual (ppm of ±200 °/s FS)",
        title="Fig. 15b: residual",
    )
    a1.legend(fontsize=8)
    a2.legend(fontsize=8)
    return fig


def _temperature(r, plt):
    s = r.series
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    axes[0].plot(s["comp_temperature_c"], s["comp_drive_freq_hz"], lw=1)
    axes[0].set(xlabel="temperature (°C)", ylabel="drive frequency (Hz)", title="Fig. 18a")
    axes[1].plot(s["comp_temperature_c"], s["comp_phi0_deg"], lw=1)
    axes[1].set(xlabel="temperature (°C)", ylabel="φ0 (deg)", title="Fig. 18b")
    for k, label in (("raw", "without"), ("comp", "with")):
        axes[2].plot(s[f"{k}_temperature_c"], s[f"{k}_rate_dps"], lw=1, label=label)
    axes[2].set(xlabel="temperature (°C)", ylabel="ZRO (deg/s)", title="Fig. 18c")
    axes[2].legend(fontsize=8)
    return fig


DRAW = {
    "sweeps": _sweeps,
    "compensation": _compensation,
    "zro": _zro,
    "scale-factor": _scale_factor,
    "temperature": _temperature,
}

PNG_NAMES = {
    "sweeps": "fig05_14_sweeps.png",
    "compensation": "fig13_compensation.png",
    "zro": "fig16_17_zro_allan.png",
    "scale-factor": "fig15_scale_factor.png",
    "temperature": "fig18_temperature.png",
}


def experiment_figure(result: ExperimentResult):
    """The matplotlib figure of one experiment."""
    import matplotlib.pyplot as plt

    fig = DRAW[result.name](result, plt)
    fig.tight_layout()
    return fig
