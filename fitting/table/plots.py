"""A table's data against its fitted model: amplitude, phase and residuals against frequency.

matplotlib is imported inside the function, so importing `fitting` stays free of it.
"""

from __future__ import annotations

import numpy as np

from gyrojax.table_io import ResponseTable

from .fit import OUTLIER_SIGMA, ResponseFit

__all__ = ["plot_response_fit"]


def plot_response_fit(table: ResponseTable, result: ResponseFit, path=None):
    """Three panels against frequency, $|z|$ (log), phase and standardised residuals, and
    the complex plane (the resonance circle) beside them.

    Data are points, the model a line over the band; outlier rows are circled and named.
    The data's phase is drawn on the model's branch (within ±180° of it), so a table
    that wraps, or that an instrument wrote in $(-\\pi, \\pi]$, reads as one curve.
    Residuals are data − model per real component in units of the fit's noise σ, with
    the ±`OUTLIER_SIGMA` lines.

    **Arguments:**

    - `table`: the fitted `ResponseTable`.
    - `result`: its `ResponseFit`.
    - `path`: write the figure there (PNG, PDF or SVG by suffix, atomically) when given.

    **Returns:** the matplotlib `Figure` (closed when written to `path`).
    """
    from gyrojax.figures import save_figure, use_agg

    if path is not None:
        use_agg()
    import matplotlib.pyplot as plt

    order = np.argsort(table.freq_hz, kind="stable")
    f = np.asarray(table.freq_hz)[order]
    z = np.asarray(table.response)[order]
    rows = np.asarray(table.rows)[order]
    dense = np.union1d(np.linspace(f[0], f[-1], 2000), f)
    model_dense = result.response(dense)
    model_data = result.response(f)
    phase_model = np.degrees(np.unwrap(np.angle(model_dense)))
    phase_model_at_data = np.interp(f, dense, phase_model)
    wrapped = np.degrees(np.angle(z * np.conj(model_data)))  # data - model, in (-180, 180]
    phase_data = phase_model_at_data + wrapped
    sigma = result.noise if result.noise > 0 else 1.0
    res = (z - model_data) / sigma
    is_out = np.isin(rows, np.asarray(result.outlier_rows, dtype=np.int64))

    fig = plt.figure(figsize=(13.0, 9.0), constrained_layout=True)
    grid = fig.add_gridspec(3, 2, width_ratios=(1.6, 1.0))
    ax_a = fig.add_subplot(grid[0, 0])
    ax_p = fig.add_subplot(grid[1, 0], sharex=ax_a)
    ax_r = fig.add_subplot(grid[2, 0], sharex=ax_a)
    ax_c = fig.add_subplot(grid[:, 1])
    # The complex plane: a resonance is a circle, the background its offset from 0.
    ax_c.plot(z.real, z.imag, ".", color="k", ms=4)
    ax_c.plot(model_dense.real, model_dense.imag, color="tab:orange", lw=1.2)
    ax_c.plot([0.0], [0.0], "+", color="0.4")
    ax_c.set_aspect("equal", adjustable="datalim")
    ax_c.set_xlabel("Re z (table unit)")
    ax_c.set_ylabel("Im z (table unit)")
    ax_c.set_title("complex plane")
    ax_c.grid(alpha=0.3)
    amp = np.abs(z)
    pos = amp > 0
    ax_a.semilogy(f[pos], amp[pos], ".", color="k", ms=4, label="data")
    ax_a.semilogy(dense, np.abs(model_dense), color="tab:orange", lw=1.2, label="model")
    ax_p.plot(f, phase_data, ".", color="k", ms=4)
    ax_p.plot(dense, phase_model, color="tab:orange", lw=1.2)
    ax_r.plot(f, res.real, ".", ms=4, color="tab:blue", label="Re (x)")
    ax_r.plot(f, res.imag, ".", ms=4, color="tab:green", label="Im (y)")
    for k in (-OUTLIER_SIGMA, OUTLIER_SIGMA):
        ax_r.axhline(k, color="0.5", lw=0.8, ls="--")
    lim = max(2.0 * OUTLIER_SIGMA, float(np.percentile(np.abs(np.r_[res.real, res.imag]), 99)))
    lim *= 1.1
    ax_r.set_ylim(-lim, lim)
    if np.any(is_out):
        ring = dict(ms=10, mfc="none", mec="tab:red", mew=1.2, ls="none")
        ax_a.plot(f[is_out & pos], amp[is_out & pos], "o", label="outlier", **ring)
        ax_p.plot(f[is_out], phase_data[is_out], "o", **ring)
        ax_c.plot(z.real[is_out], z.imag[is_out], "o", **ring)
        # Outliers beyond the axis are drawn at its edge (triangles) and labelled.
        edge = 0.93 * lim
        for fx, row, r in zip(f[is_out], rows[is_out], res[is_out], strict=True):
            big = r.real if abs(r.real) >= abs(r.imag) else r.imag
            ax_r.plot([fx], [np.clip(big, -edge, edge)], "^" if big > 0 else "v", color="tab:red")
            ax_r.annotate(
                f" row {row}: {abs(r):.0f}σ",
                (fx, np.clip(big, -edge, edge)),
                fontsize=8,
                color="tab:red",
                va="top" if big > 0 else "bottom",
            )

    fv, fs = result.value("f_hz"), result.std("f_hz")
    qv, qs = result.value("Q"), result.std("Q")
    how = "least squares" if result.loss == "linear" else f"robust ({result.loss})"
    ax_a.set_title(
        f"{result.input}\n{how}: f = {fv:.6f} ± {fs:.2g} Hz, Q = {qv:.2f} ± {qs:.2g}, "
        f"noise σ = {result.noise:.3g}"
    )
    ax_a.set_ylabel("|z| (table unit)")
    ax_a.legend(loc="upper right")
    ax_p.set_ylabel("phase (deg)")
    ax_r.set_ylabel("(data − model)/σ")
    ax_r.set_xlabel("frequency (Hz)")
    ax_r.legend(loc="upper right")
    for ax in (ax_a, ax_p, ax_r):
        ax.grid(alpha=0.3)
    if path is not None:
        save_figure(fig, path)
        plt.close(fig)
    return fig
