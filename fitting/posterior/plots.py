"""Corner plot of a sweep posterior (matplotlib and corner imported on use)."""

from __future__ import annotations

import numpy as np

from gyrojax.figures import save_figure, use_agg

from .sampling import format_at_spread, format_spread

_PREFIXES = ((1.0, ""), (1e3, "m"), (1e6, "µ"), (1e9, "n"), (1e12, "p"), (1e15, "f"))
_UNIT_SIGNS = {"deg": "°"}
"""Units drawn as a sign on the axes."""
RELATIVE_AXES = ("gain",)
"""Quantities shown as relative deviations from the mean (ppm) rather than offsets."""


def _offset_axis(q, std: float):
    """Scale and label for quantity `q` shown as an offset from its mean, std of order 1."""
    scale, prefix = _PREFIXES[-1]
    for s, p in _PREFIXES:
        if std * s >= 0.1:
            scale, prefix = s, p
            break
    sym = q.symbol
    unit = _UNIT_SIGNS.get(q.unit, q.unit)
    if not unit:
        return scale, rf"${sym} - \bar{{{sym}}}$" + (f" [×1/{scale:g}]" if scale != 1 else "")
    return scale, rf"${sym} - \bar{{{sym}}}$ [{prefix}{unit}]"


def plot_corner(post, path=None):
    """Corner plot of f, Q, τ, gain, φe and σ, each shown as its offset from the mean.

    The offsets keep the axes readable: the posterior widths are ~1e-8 of the values.
    The truth, when the recording has one, is drawn in the same offsets. Symbols and
    units come from the posterior's `ParameterSpace`; DC offsets are not drawn.

    **Arguments:**

    - `post`: a `PosteriorResult`.
    - `path`: write the figure there (`gyrojax.figures.save_figure`) when given.

    **Returns:** the matplotlib `Figure`.
    """
    if path is not None:
        use_agg()
    import corner

    names = [n for n in post.names if post.space.quantity(n).role != "offset"]
    cols = [post.names.index(n) for n in names]
    x = post.samples[:, cols].astype(float)
    mean = x.mean(axis=0)
    truth = post.truth or {}
    shifted = np.empty_like(x)
    labels, truths = [], []
    for j, n in enumerate(names):
        t = truth.get(n)
        q = post.space.quantity(n)
        if q.role == "noise":
            # The truth is the noise before rounding to LSB; not comparable, not drawn.
            scale, ref, lab, t = 1.0, 0.0, q.label, None
        elif n in RELATIVE_AXES:
            scale, ref = 1e6 / mean[j], mean[j]
            lab = rf"${q.symbol}/\bar {q.symbol} - 1$ [ppm]"
        else:
            scale, lab = _offset_axis(q, float(np.std(x[:, j])))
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
        # Digits from the spread, as in the posterior's table (1σ and the 90 % interval).
        def at(v):
            return format_at_spread(v, phi["std"])

        fig.suptitle(
            f"{post.input}\nphase delay {at(phi['mean'])}° ± {format_spread(phi['std'])}° (1σ) "
            f"(90 %: {at(phi['q05'])}° … {at(phi['q95'])}°)",
            fontsize=10,
        )
    if path is not None:
        save_figure(fig, path)
    return fig
