"""Corner plot of a sweep posterior (matplotlib and corner imported on use)."""

from __future__ import annotations

import numpy as np

from gyrojax.figures import save_figure, use_agg

_SYMBOLS = {
    "f_hz": (r"f", "Hz"),
    "Q": (r"Q", ""),
    "loop_delay_s": (r"\tau", "s"),
    "phase_delay_deg": (r"\varphi_e", "°"),
}
_PREFIXES = ((1.0, ""), (1e3, "m"), (1e6, "µ"), (1e9, "n"), (1e12, "p"), (1e15, "f"))


def _offset_axis(name: str, std: float):
    """Scale and label for `name` shown as an offset from its mean, std of order 1."""
    scale, prefix = _PREFIXES[-1]
    for s, p in _PREFIXES:
        if std * s >= 0.1:
            scale, prefix = s, p
            break
    sym, unit = _SYMBOLS[name]
    if not unit:
        return scale, rf"${sym} - \bar{{{sym}}}$" + (f" [×1/{scale:g}]" if scale != 1 else "")
    return scale, rf"${sym} - \bar{{{sym}}}$ [{prefix}{unit}]"


def plot_corner(post, path=None):
    """Corner plot of f, Q, τ, gain, φe and σ, each shown as its offset from the mean.

    The offsets keep the axes readable: the posterior widths are ~1e-8 of the values.
    The truth, when the recording has one, is drawn in the same offsets.

    **Returns:** the matplotlib `Figure`.
    """
    if path is not None:
        use_agg()
    import corner

    names = [n for n in post.names if n in _SYMBOLS or n in ("gain", "noise_lsb")]
    cols = [post.names.index(n) for n in names]
    x = post.samples[:, cols].astype(float)
    mean = x.mean(axis=0)
    truth = post.truth or {}
    shifted = np.empty_like(x)
    labels, truths = [], []
    for j, n in enumerate(names):
        t = truth.get(n)
        if n == "noise_lsb":
            # The truth is the noise before rounding to LSB; not comparable, not drawn.
            scale, ref, lab, t = 1.0, 0.0, r"$\sigma$ [LSB]", None
        elif n == "gain":
            scale, ref, lab = 1e6 / mean[j], mean[j], r"$g/\bar g - 1$ [ppm]"
        else:
            scale, lab = _offset_axis(n, float(np.std(x[:, j])))
            ref = mean[j]
        shifted[:, j] = (x[:, j] - ref) * scale
        labels.append(lab)
        truths.append(None if t is None else (float(t) - ref) * scale)
    fig = corner.corner(
        shifted,
        labels=labels,
        truths=truths,
        quantiles=[0.05, 0.5, 0.95],
        show_titles=True,
        title_fmt=".2g",
        title_kwargs={"fontsize": 8},
        label_kwargs={"fontsize": 9},
    )
    phi = post.summary.get("phase_delay_deg")
    if phi is not None:
        fig.suptitle(
            f"{post.input}\nphase delay {phi['mean']:.6f}° ± {phi['std']:.2g}° "
            f"(90 %: {phi['q05']:.6f}° … {phi['q95']:.6f}°)",
            fontsize=10,
        )
    if path is not None:
        save_figure(fig, path)
    return fig
