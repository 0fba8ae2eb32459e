r"""A study's figures: heatmaps over two axes and the Pareto front (matplotlib on use).

`heatmap_figure`: |bias| against the true $\varphi_e$, settling time, rate ripple at
$\Delta f_r$ (and the ARW penalty when measured) over two study axes, each cell the
worst case over the devices (`per_setting`), the other axes held at the recommended
setting; cells whose devices did not all lock and settle are blank. `pareto_figure`:
settling time against |bias| for every setting, coloured by ripple (the third axis of
the front), the front's settings ringed and the recommendation starred.
"""

from __future__ import annotations

import numpy as np

from .recommend import PARETO_AXES, per_setting
from .study import Study

PANELS = (
    ("abs_bias_true_deg", "|bias| vs true φe (deg)"),
    ("settling_time_s", "φ0 settling to band (s)"),
    ("ripple_dps", "rate ripple at Δfr (°/s)"),
    ("arw_penalty", "ARW penalty (injection on/off)"),
)


def heatmap_axes(study: Study) -> tuple[str, ...]:
    """The two axes of the heatmaps: the study's choice, else the first two that vary."""
    if study.heatmap_axes is not None:
        return tuple(study.heatmap_axes)
    varying = [a.name for a in study.axes if len(a.values) > 1]
    return tuple(varying[:2])


def heatmap_figure(ds, study: Study, recommendation: dict):
    """The heatmap figure, or None when no axis varies."""
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm

    axes = heatmap_axes(study)
    if not axes:
        return None
    agg = per_setting(ds)
    best = recommendation["setting"]
    sel = {k: v for k, v in best.items() if k not in axes}
    agg = agg.sel(sel) if sel else agg
    panels = [(k, t) for k, t in PANELS if k in agg and np.isfinite(agg[k].values).any()] or list(
        PANELS[:3]
    )
    fig, grid = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.6), squeeze=False)
    ya = axes[0]
    xa = axes[1] if len(axes) > 1 else None
    for ax, (name, title) in zip(grid[0], panels, strict=True):
        da = agg[name]
        if xa is None:
            z = np.asarray(da.transpose(ya).values, float)[:, None]
            xs = [""]
        else:
            z = np.asarray(da.transpose(ya, xa).values, float)
            xs = [f"{v:g}" for v in agg[xa].values]
        ys = [f"{v:g}" for v in agg[ya].values]
        zm = np.ma.masked_invalid(z)
        norm = None
        if name == "ripple_dps" and np.all(zm.compressed() > 0) and zm.count():
            norm = LogNorm()  # the ripple spans decades over Δf_r
        im = ax.imshow(zm, origin="lower", aspect="auto", cmap="viridis", norm=norm)
        fig.colorbar(im, ax=ax, shrink=0.85)
        ax.set_xticks(range(len(xs)), xs)
        ax.set_yticks(range(len(ys)), ys)
        ax.set_xlabel(xa or "")
        ax.set_ylabel(ya)
        ax.set_title(title, fontsize=9)
        for (i, j), v in np.ndenumerate(z):
            if np.isfinite(v):
                ax.text(j, i, f"{v:.3g}", ha="center", va="center", fontsize=7, color="w")
        if ya in best and (xa is None or xa in best):
            i = list(agg[ya].values).index(best[ya])
            j = 0 if xa is None else list(agg[xa].values).index(best[xa])
            ax.plot(j, i, marker="*", ms=14, mfc="none", mec="r", mew=1.5)
    held = ", ".join(f"{k}={v:g}" for k, v in sel.items())
    what = "worst case over devices" if study.devices else "nominal device"
    fig.suptitle(f"{study.name}: {what}" + (f" (held: {held})" if held else ""), fontsize=10)
    fig.tight_layout()
    return fig


def pareto_figure(recommendation: dict, study: Study):
    """Settling time vs |bias| of every setting, coloured by ripple; front and choice marked."""
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm

    rows = recommendation["settings"]
    b, s, r = (np.array([np.nan if x[k] is None else x[k] for x in rows]) for k in PARETO_AXES)
    fig, ax = plt.subplots(figsize=(5.6, 4.2))
    ok = np.isfinite(b) & np.isfinite(s)
    log = bool(ok.any() and np.all(r[ok] > 0))
    sc = ax.scatter(
        b[ok],
        s[ok],
        c=r[ok],
        cmap="viridis",
        s=36,
        edgecolors="k",
        linewidths=0.4,
        norm=LogNorm() if log else None,
    )
    fig.colorbar(sc, ax=ax, label="ripple at Δfr (°/s)")
    front = recommendation["pareto_front"]
    if front:
        fb = np.array([p["abs_bias_true_deg"] for p in front])
        fs = np.array([p["settling_time_s"] for p in front])
        ax.scatter(
            fb, fs, s=110, facecolors="none", edgecolors="r", label=f"Pareto front ({len(front)})"
        )
    m = recommendation["metrics"]
    if m["abs_bias_true_deg"] is not None and m["settling_time_s"] is not None:
        ax.plot(m["abs_bias_true_deg"], m["settling_time_s"], "r*", ms=14, label="recommended")
    lim = study.objective.bias_limit_deg
    if lim is not None:
        ax.axvline(lim, color="0.5", lw=0.8, ls=":", label=f"|bias| limit {lim:g}°")
    ax.set_xlabel("|bias| vs true φe(f_d), worst device (deg)")
    ax.set_ylabel("φ0 settling time, worst device (s)")
    ax.set_title(f"{study.name}: bias, settling and ripple", fontsize=10)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig
