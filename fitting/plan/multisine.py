r"""Where a fit of a multisine recording starts: the tones' steady-state responses.

A `gyrojax.stimulus.Multisine` is demodulated at its band centre $f_c$, so the complex
rows $z_n = D_I + jD_Q$ are, after the ring-up, a sum of tones at the offsets
$\Delta_m = f_m - f_c$: $z_n = \sum_m c_m e^{j2\pi\Delta_m t_n} + B e^{(p - j\omega_c)t_n}$,
the last term the resonator's free transient (pole $p$). With the single-tone response
of `fitting.sweep.model.steady_state_response`, a tone of phase $\phi_m$ and amplitude $a_m$ gives
$c_m = \tfrac12 a_m e^{j\phi_m} L(\Delta_m)\,\mathrm{sinc}(f_mT_s)e^{-j\varphi_0}\,
g\,H(f_m)e^{-j\omega_m(\tau + T_s/2)}$, $L$ the LPF's response at $\Delta_m$. The $c_m$ (and
$B$) are solved by linear least squares; $(f_0, Q)$ by a grid and a refinement of the
profiled Lorentzian fit to them, with $C = g e^{-j\omega_0(\tau+T_s/2)}$ in closed form;
then the transient's pole is updated and the tones solved again. `multisine_start` is
what `fitting.sweep.steady_state.estimate_start` returns for a multisine (docs/design.md §5).
"""

from __future__ import annotations

import math

import numpy as np
import scipy.optimize
import scipy.signal

from gyrojax.io import SweepRecording
from gyrojax.params import DriveMode, loop_delay_from_phase

from ..errors import RecordingTooShort, ResonanceNotInSweep
from ..parameters import wrap_degrees

__all__ = ["multisine_start", "tone_responses"]

PASSES = 3
"""Solves of the tones with the transient's pole from the previous estimate."""


def _lorentzian(f_hz, f0, q):
    w, w0 = 2.0 * np.pi * f_hz, 2.0 * np.pi * f0
    return 1.0 / (w0 * w0 - w * w + 1j * w * w0 / q)


def tone_responses(recording: SweepRecording, pole=None, settle_s: float = 0.0):
    """$y_m = g H(f_m) e^{-j\\omega_m(\\tau + T_s/2)}$ per tone, from the rows after `settle_s`.

    **Arguments:**

    - `recording`: a multisine recording.
    - `pole`: the resonator's pole $p$ (rad/s, complex) whose free response is solved
      for beside the tones; None: no transient term.
    - `settle_s`: rows before this time are left out.

    **Returns:** `(tone_hz, y)`.
    """
    cfg = recording.config
    st = cfg.stimulus
    fs = cfg.sample_rate_hz
    t = np.asarray(cfg.time_s)
    z = np.asarray(recording.d_i, np.float64) + 1j * np.asarray(recording.d_q, np.float64)
    keep = t >= settle_s
    tones = st.tone_hz
    offsets = tones - st.centre_hz
    cols = [np.exp(2j * np.pi * d * t[keep]) for d in offsets]
    if pole is not None:
        cols.append(np.exp((pole - 2j * np.pi * st.centre_hz) * t[keep]))
    basis = np.stack(cols, axis=1)
    coef = np.linalg.lstsq(basis, z[keep], rcond=None)[0][: tones.size]
    _, lpf = scipy.signal.sosfreqz(cfg.lpf_sos, worN=offsets, fs=fs)
    known = (
        0.5
        * st.tone_amplitude
        * np.exp(1j * st.tone_phase_rad)
        * lpf
        * np.sinc(tones / fs)
        * np.exp(-1j * math.radians(cfg.demod_phase_deg))
    )
    return tones, coef / known


def _lorentz_fit(tones, y, band):
    """`(f0, Q, C)` of $y_m \\approx C H(f_m)$ by a grid and a refinement over $(f_0, \\log Q)$."""

    def profile(f0, q):
        h = _lorentzian(tones, f0, q)
        c = np.vdot(h, y) / np.vdot(h, h).real
        return y - c * h, c

    def loss(x):
        r, _ = profile(x[0], math.exp(x[1]))
        return np.concatenate([r.real, r.imag]) / np.linalg.norm(y)

    fc = float(np.mean(tones))
    best = (np.inf, fc, fc / band)
    for f0 in np.linspace(tones[0] - band, tones[-1] + band, 61):
        for width in band * np.logspace(-2, 1, 16):
            r, _ = profile(f0, f0 / width)
            v = float(np.vdot(r, r).real)
            if v < best[0]:
                best = (v, f0, f0 / width)
    sol = scipy.optimize.least_squares(
        loss, [best[1], math.log(best[2])], x_scale=[band / 10, 0.1], method="lm"
    )
    f0, q = float(sol.x[0]), math.exp(float(sol.x[1]))
    return f0, q, profile(f0, q)[1]


def multisine_start(recording: SweepRecording):
    """The `fitting.sweep.steady_state.StartEstimate` of a multisine recording (module docstring).

    **Raises:** `RecordingTooShort` (fewer rows than twice the tones),
    `ResonanceNotInSweep` (the fitted resonance lies outside the band).
    """
    from ..sweep.steady_state import StartEstimate

    cfg = recording.config
    st = cfg.stimulus
    name = recording.name
    n = len(recording.d_i)
    if n < 2 * st.n_tones + 4:
        raise RecordingTooShort(
            f"{name}: only {n} rows for {st.n_tones} tones; a multisine fit needs at least "
            f"{2 * st.n_tones + 4}"
        )
    t = np.asarray(cfg.time_s)
    band = st.stop_hz - st.start_hz
    lpf_settle = 5.0 / cfg.lpf_cutoff_hz
    tones, y = tone_responses(recording, None, max(0.5 * t[-1], lpf_settle))
    f0, q, c = _lorentz_fit(tones, y, band)
    for _ in range(PASSES):
        w0 = 2.0 * math.pi * f0
        pole = complex(-0.5 * w0 / q, w0 * math.sqrt(max(1.0 - 0.25 / q**2, 1e-12)))
        tones, y = tone_responses(recording, pole, min(lpf_settle, 0.25 * t[-1]))
        f0, q, c = _lorentz_fit(tones, y, band)
    if not st.start_hz - band < f0 < st.stop_hz + band:
        raise ResonanceNotInSweep(
            f"{name}: the tones' responses put the resonance at {f0:.6f} Hz, outside the "
            f"multisine's band {st.start_hz:g}–{st.stop_hz:g} Hz"
        )
    fs = cfg.sample_rate_hz
    # arg C = -omega0 (tau + Ts/2); the branch phi_e in (-360, 0] as in `estimate_start`.
    phi_e = wrap_degrees(math.degrees(math.atan2(c.imag, c.real)), 0.0)
    tau = loop_delay_from_phase(phi_e, f0, fs)
    mag = np.hypot(recording.d_i, recording.d_q)
    i_pk = int(np.argmax(mag))
    half = 0.5 * f0 / q
    return StartEstimate(
        device=DriveMode(f0, q, tau, abs(c)),
        peak_row=i_pk,
        peak_lsb=float(mag[i_pk]),
        half_power_hz=(f0 - half, f0 + half),
        phase_at_peak_deg=phi_e - 90.0 - cfg.demod_phase_deg,
    )
