"""The comparison plot: online φ0 trace, posterior band, predicted bias, predictive band."""

from __future__ import annotations

import numpy as np

from gyrojax.figures import save_figure, use_agg


def plot_compare(report: dict, telemetry, posterior, traces=None, path=None):
    """Two panels: the whole φ0 trace, and its settled window against the predictions.

    **Arguments:**

    - `report`: the `gyrojax-compare/1` dict (`fitting.compare.online.compare_online`).
    - `telemetry`: the `TelemetryRecording` that was compared.
    - `posterior`: the sweep `PosteriorResult` (for the title).
    - `traces`: optional (K, rows) predictive φ0 traces to draw behind the observed one.

    **Returns:** the matplotlib `Figure`.
    """
    if path is not None:
        use_agg()
    import matplotlib.pyplot as plt

    t = np.asarray(telemetry["time_s"])
    phi = np.asarray(telemetry["comp_phase_deg"])
    on = report["online"]
    post = report["posterior_phase_delay_at_drive_deg"]
    bias = report["predicted_bias_deg"]
    pp = report.get("posterior_predictive")
    fig, (a, b) = plt.subplots(2, 1, figsize=(9, 7.5), constrained_layout=True)
    for ax in (a, b):
        if traces is not None:
            for tr in traces:
                ax.plot(t, tr, color="0.75", lw=0.5)
        ax.plot(t, phi, color="C0", lw=0.8, label="online φ0 (telemetry)")
        ax.axhline(post["mean"], color="C3", lw=1.2, label="posterior φe(f_d) from the sweep")
        ax.axhline(
            post["mean"] + bias["mean"],
            color="C2",
            ls="--",
            lw=1.2,
            label=f"posterior + predicted P-F bias ({bias['mean']:+.4f}°)",
        )
        if pp:
            ax.axhspan(
                pp["q05"], pp["q95"], color="C1", alpha=0.25, label="closed-loop predictive 90 %"
            )
        ax.axvline(on["switch_on_s"], color="k", lw=0.6, ls=":")
        ax.axvspan(on["settled_from_s"], t[-1], color="C0", alpha=0.05)
        ax.axvspan(on["window_from_s"], t[-1], color="C0", alpha=0.08)
        ax.set_ylabel("phase (deg)")
    a.set_title(
        f"online compensator vs sweep posterior\n{report.get('telemetry', '')} | {posterior.input}",
        fontsize=9,
    )
    a.set_xlabel("time (s)")
    a.legend(fontsize=8, loc="best")
    window = t >= on["settled_from_s"]
    b.set_xlim(on["settled_from_s"], t[-1])
    lo = min(np.min(phi[window]), post["mean"]) - 0.02
    hi = max(np.max(phi[window]), post["mean"] + bias["mean"]) + 0.02
    b.set_ylim(lo, hi)
    b.set_xlabel("time (s), settled window")
    b.text(
        0.01,
        0.02,
        f"online {on['mean_deg']:+.4f}° ± {on['std_deg']:.3f}°, posterior {post['mean']:+.5f}° "
        f"± {post['std']:.1g}°\ndifference {report['difference_deg']:+.4f}° "
        f"(z {report['z_score']:+.1f}); bias-corrected {report['corrected_difference_deg']:+.4f}° "
        f"(z {report['corrected_z_score']:+.1f})",
        transform=b.transAxes,
        fontsize=8,
        va="bottom",
    )
    if path is not None:
        save_figure(fig, path)
    return fig
