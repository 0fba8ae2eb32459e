r"""The data-driven starting point of a table fit, and the layout of the fitted parameters.

**Start** (from the data alone): duplicated frequencies are averaged and a 3-point
running median of $|z|$ is taken (a single spike cannot become the peak); its peak gives
$f_0$, its half-power width $Q$; a grid over $(f_0, Q)$ around them, each point solved
exactly for the linear $(g e^{-i\varphi}, b)$ (variable projection), picks the best; the
weighted slope of the phase left after dividing out that resonator gives $\tau$.
A further mode starts from `mode_candidate`, the resonator that best describes a fit's
residual (docs/design.md §5, "Lab tables: several modes").
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from gyrojax.errors import ResonanceNotInSweep

from ..parameters import wrap_degrees

__all__ = ["Layout", "ModeCandidate", "Start", "mode_candidate", "starting_point"]

MODE_PARAMETERS = ("f_hz", "Q", "gain", "reference_phase_deg")
"""What each mode after the first adds, named with its number: `f_hz_2`, `Q_2`, ..."""


class Layout:
    """Which parameters are fitted, and where each sits in $\\theta$: the first mode's
    f, Q, gain, [delay slope], reference phase, [background], then four per further mode
    (`MODE_PARAMETERS`, from index `i_extra`)."""

    def __init__(self, fit_delay: bool, fit_background: bool, n_modes: int = 1):
        self.fit_delay = bool(fit_delay)
        self.fit_background = bool(fit_background)
        self.n_modes = int(n_modes)
        names = ["f_hz", "Q", "gain"]
        if self.fit_delay:
            names.append("delay_slope_s")
        names.append("reference_phase_deg")
        if self.fit_background:
            names += ["background_re", "background_im"]
        self.i_extra = len(names)
        for k in range(2, self.n_modes + 1):
            names += [f"{n}_{k}" for n in MODE_PARAMETERS]
        self.names = tuple(names)
        self.p = len(names)
        self.i_tau = names.index("delay_slope_s") if self.fit_delay else None
        self.i_phi = names.index("reference_phase_deg")
        self.i_b = names.index("background_re") if self.fit_background else None

    def theta0(self, st) -> np.ndarray:
        theta = np.zeros(self.p)
        if self.fit_delay:
            theta[self.i_tau] = st.tau_s * 1e6
        if self.fit_background:
            theta[self.i_b] = st.background.real / st.scale
            theta[self.i_b + 1] = st.background.imag / st.scale
        return theta


@dataclass(frozen=True)
class Start:
    """The starting values of a fit, the peak response `scale` and $f_\\mathrm{ref}$."""

    f_hz: float
    Q: float
    gain: float
    tau_s: float
    phase_deg: float
    background: complex
    scale: float
    reference_freq_hz: float
    extra: tuple = ()
    """`(f_hz, Q, gain, phase_deg)` of each mode after the first."""


def _median3(a: np.ndarray) -> np.ndarray:
    if a.size < 3:
        return a.copy()
    out = a.copy()
    out[1:-1] = np.median(np.stack([a[:-2], a[1:-1], a[2:]]), axis=0)
    return out


def _crossing(freq, mag, i_in, i_out, level):
    a, b = mag[i_in], mag[i_out]
    w = (a - level) / (a - b) if a != b else 0.5
    return float(freq[i_in] + w * (freq[i_out] - freq[i_in]))


def starting_point(f, z, rows, name, lay: Layout, reference_freq_hz) -> Start:
    """The start from the data alone: peak and half-power width, a grid, the phase slope."""
    fu, inv, counts = np.unique(f, return_inverse=True, return_counts=True)
    zu = np.zeros(fu.size, dtype=np.complex128)
    np.add.at(zu, inv, z)
    zu /= counts
    magf = _median3(np.abs(zu))
    i_pk = int(np.argmax(magf))
    peak = float(magf[i_pk])
    if not peak > 0:
        raise ResonanceNotInSweep(f"{name}: no response: |z| is zero across the table")
    if i_pk == 0 or i_pk == fu.size - 1:
        end = "lowest" if i_pk == 0 else "highest"
        row = int(rows[np.searchsorted(f, fu[i_pk])])
        raise ResonanceNotInSweep(
            f"{name}: the largest response ({peak:.4g}) is at the table's {end} frequency "
            f"({fu[i_pk]:.6f} Hz, row {row}): the resonance is not inside the band "
            f"{fu[0]:.6f}–{fu[-1]:.6f} Hz"
        )
    half = peak / math.sqrt(2.0)
    below_before = np.nonzero(magf[:i_pk] < half)[0]
    below_after = np.nonzero(magf[i_pk:] < half)[0]
    f_pk = float(fu[i_pk])
    sides = []
    if below_before.size:
        i_lo = int(below_before[-1])
        sides.append(f_pk - _crossing(fu, magf, i_lo + 1, i_lo, half))
    if below_after.size:
        i_hi = i_pk + int(below_after[0])
        sides.append(_crossing(fu, magf, i_hi - 1, i_hi, half) - f_pk)
    if sides:
        bw = 2.0 * float(np.mean(sides))
    else:
        bw = 0.25 * float(fu[-1] - fu[0])
    steps = np.diff(fu)
    bw = max(bw, float(np.min(steps)), 1e-9 * f_pk)
    q_hp = f_pk / bw
    fr = f_pk if reference_freq_hz is None else float(reference_freq_hz)

    # Rows far above the (spike-free) peak cannot be the resonance: leave them out here.
    keep = np.abs(zu) <= 3.0 * peak
    fk, zk = fu[keep], zu[keep]
    wk = 2.0 * math.pi * fk
    best = None
    for f0 in f_pk + bw * np.linspace(-1.0, 1.0, 21):
        w0 = 2.0 * math.pi * f0
        for q in q_hp * np.exp(np.linspace(-1.5, 1.5, 13)):
            h = 1.0 / ((w0 - wk) * (w0 + wk) + 1j * wk * w0 / q)
            # In units of its peak: |h| ~ Q/w0^2 is below lstsq's rank cutoff at MHz-GHz.
            h_unit = float(np.max(np.abs(h)))
            hn = h / h_unit
            a = np.stack([hn, np.ones_like(hn)], axis=-1) if lay.fit_background else hn[:, None]
            coef, *_ = np.linalg.lstsq(a, zk, rcond=None)
            cost = float(np.sum(np.abs(a @ coef - zk) ** 2))
            if best is None or cost < best[0]:
                best = (cost, f0, q, coef, h, h_unit)
    _, f0, q, coef, h, h_unit = best
    c = complex(coef[0]) / h_unit
    b = complex(coef[1]) if lay.fit_background else 0j
    if c == 0:
        raise ResonanceNotInSweep(f"{name}: no resonant response found in the table")
    gain = abs(c)
    phase_deg = -math.degrees(np.angle(c))
    tau = 0.0
    if lay.fit_delay and fk.size >= 3:
        ratio = (zk - b) / (c * h)
        ang = np.unwrap(np.angle(ratio))
        weight = np.abs(c * h)
        if np.ptp(fk) > 0 and np.all(np.isfinite(ang)):
            beta, alpha = np.polyfit(fk - fr, ang, 1, w=weight)
            # The phase left is -(2 pi (f - fr) tau + delta phi) (zero if c already fits).
            tau = -float(beta) / (2.0 * math.pi)
            phase_deg -= math.degrees(float(alpha))
    phase_deg = wrap_degrees(phase_deg)
    return Start(
        f_hz=float(f0),
        Q=float(q),
        gain=float(gain),
        tau_s=tau,
        phase_deg=float(phase_deg),
        background=b,
        scale=peak,
        reference_freq_hz=fr,
    )


@dataclass(frozen=True)
class ModeCandidate:
    """The resonator that best describes a residual: its `f_hz`, `Q`, complex amplitude
    `c` ($c\\,H(f)$, table unit), and `delta_rss`, the residual's squared norm it removes."""

    f_hz: float
    Q: float
    c: complex
    delta_rss: float

    def start(self, tau_s: float, reference_freq_hz: float) -> tuple:
        """`(f_hz, Q, gain, phase_deg)` for `Start.extra`, under the common delay."""
        c = self.c * np.exp(2j * math.pi * (self.f_hz - reference_freq_hz) * tau_s)
        return (self.f_hz, self.Q, abs(c), wrap_degrees(-math.degrees(np.angle(c))))


def mode_candidate(f, res, *, n_freq: int = 400, n_q: int = 40):
    r"""The resonator $c\,H(f; f_1, Q_1)$ closest to the complex residual `res` at the
    sorted frequencies `f`: a grid of $f_1$ over the band and $Q_1$ from a linewidth of
    the band's span down to one of two frequency steps (both half-power points inside
    the band), $c$ solved exactly (projection). None when no grid point fits the band."""
    f = np.asarray(f, dtype=np.float64)
    res = np.asarray(res, dtype=np.complex128)
    lo, hi = float(f[0]), float(f[-1])
    span = hi - lo
    steps = np.diff(np.unique(f))
    if not span > 0 or steps.size == 0:
        return None
    step = max(float(np.median(steps)), 1e-12 * hi)
    f1 = np.linspace(lo, hi, n_freq)
    bw = np.exp(np.linspace(math.log(span), math.log(2.0 * step), n_q))
    F1, BW = np.meshgrid(f1, bw, indexing="ij")
    inside = (F1 - 0.5 * BW >= lo) & (F1 + 0.5 * BW <= hi)
    F1, BW = F1[inside], BW[inside]
    if F1.size == 0:
        return None
    best = None
    w = 2.0 * math.pi * f
    for chunk in np.array_split(np.arange(F1.size), max(1, F1.size * f.size // 2_000_000)):
        w0 = 2.0 * math.pi * F1[chunk]
        q = F1[chunk] / BW[chunk]
        h = 1.0 / (
            (w0[None, :] - w[:, None]) * (w0[None, :] + w[:, None])
            + 1j * w[:, None] * (w0 / q)[None, :]
        )
        norm2 = np.sum(np.abs(h) ** 2, axis=0)
        proj = np.conj(h).T @ res
        gain = np.abs(proj) ** 2 / norm2
        k = int(np.argmax(gain))
        if best is None or gain[k] > best[0]:
            best = (float(gain[k]), float(F1[chunk][k]), float(q[k]), complex(proj[k] / norm2[k]))
    d, f_best, q_best, c = best
    return ModeCandidate(f_hz=f_best, Q=q_best, c=c, delta_rss=d)
