r"""A fast transient-aware approximation of the sweep: the complex envelope at the row rate.

This is the coarse stage of the time-domain fit. It keeps what the steady-state model
throws away (the resonator's ring-up and ring-down during the sweep, the LPF's lag) and
drops what only matters at the last digits (the counter-rotating term, $O(1/Q)$; the
variation of the drive frequency inside one output row; the $2f$ mixer ripple).

**Model.** The resonator's positive-frequency response $y$ to the delayed, held drive
obeys $\dot y = p\,y + b\,e^{j\theta(t)}$ with the pole $p = -\omega_0/2Q + j\omega_d$,
$\omega_d = \omega_0\sqrt{1 - 1/4Q^2}$, and $b = -a\,\mathrm{sinc}(fT_s)
e^{-j\omega(\tau + T_s/2)}/(4\omega_d)$; $x \approx 2\,\mathrm{Re}\,y$. Over one output
block of $D$ samples, with the DDS frequency $\omega_n$ held at the block's mean,

$y_{n+1} = e^{ph}y_n + b\,e^{j\theta_n}\,(e^{j\omega_n h} - e^{ph})/(j\omega_n - p)$,
$h = DT_s$,

an LTI first-order recursion (`scipy.signal.lfilter`). The demodulated output is
$D_I + jD_Q = j\,g\,e^{-j\varphi_0}\,y\,e^{-j\theta}$ (Eqs. 18–21), low-pass filtered by
the LPF's exact block response to an input held over each block.

**Fit.** For fixed $(f_0, Q)$ the output is linear in the complex factor
$C = g\,e^{-j\omega_0(\tau + T_s/2)}$, which is solved in closed form (variable
projection); the profiled residual is minimised over $(f_0, \log Q)$ from the best point
of a coarse grid, then $g = |C|$ and $\tau$ from $\arg C$ on the branch of
`fitting.steady_state`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.optimize
import scipy.signal

from gyrojax.dsp import block_filter
from gyrojax.io import SweepRecording
from gyrojax.params import DriveMode, loop_delay_from_phase
from gyrojax.sweep import SweepConfig

from .steady_state import StartEstimate

__all__ = ["EnvelopeFit", "EnvelopeModel", "fit_envelope"]

N_GRID_F = 13
N_GRID_Q = 7
"""Coarse grid of the envelope fit: 13 frequencies × 7 Q values (91 evaluations, ~2 ms
each on a 20 000-row recording) pick the start of the Levenberg–Marquardt refinement."""


class EnvelopeModel:
    """Row-rate envelope of one sweep configuration (numpy; built once per recording).

    **Arguments:**

    - `config`: the sweep description.
    """

    def __init__(self, config: SweepConfig):
        self.config = config
        dec, rows = config.decimation, config.n_rows
        fs = config.sample_rate_hz
        st = config.stimulus
        k_start = np.arange(rows, dtype=np.int64) * dec
        self.h = dec / fs
        self.theta_start = 2.0 * np.pi * st.phase_cycles(k_start, fs)
        self.theta_end = 2.0 * np.pi * st.phase_cycles(k_start + dec, fs)
        # Mean DDS frequency over each block.
        self.omega = 2.0 * np.pi * st.freq_hz(k_start + 0.5 * (dec - 1), fs)
        self.amplitude = st.amplitude
        self.sample_period_s = 1.0 / fs
        self.demod_rot = np.exp(-1j * math.radians(config.demod_phase_deg))
        bf = block_filter(config.lowpass.sos(), dec)
        # LPF response to an input held over each block: an LTI system at the row rate.
        A, B, C, Dd = bf.A_L, bf.M.sum(axis=0), bf.c_last, bf.k.sum()
        z, p, k = scipy.signal.ss2zpk(A, B[:, None], C[None, :], np.array([[Dd]]))
        self.lpf_sos = scipy.signal.zpk2sos(z, p, k)

    def basis(self, f0_hz: float, Q: float) -> np.ndarray:
        """Complex output per row for $C = 1$ (so that the model is $D = C\\cdot$ basis)."""
        w0 = 2.0 * math.pi * f0_hz
        wd = w0 * math.sqrt(max(1.0 - 0.25 / Q**2, 1e-12))
        p = complex(-0.5 * w0 / Q, wd)
        alpha = np.exp(p * self.h)
        beta = np.exp(1j * self.theta_start) * (
            (np.exp(1j * self.omega * self.h) - alpha) / (1j * self.omega - p)
        )
        y = scipy.signal.lfilter([1.0], [1.0, -alpha], beta)
        zoh = np.sinc(self.omega / (2.0 * math.pi) * self.sample_period_s)
        b = -self.amplitude * zoh / (4.0 * wd)
        d = 1j * self.demod_rot * b * y * np.exp(-1j * self.theta_end)
        return scipy.signal.sosfilt(self.lpf_sos, d)


@dataclass(frozen=True)
class EnvelopeFit:
    """Result of the envelope fit: the `device` and the relative residual it left."""

    device: DriveMode
    relative_residual: float
    evaluations: int


def _profile(model: EnvelopeModel, data: np.ndarray, f0: float, Q: float):
    w = model.basis(f0, Q)
    ww = float(np.vdot(w, w).real)
    c = np.vdot(w, data) / ww if ww > 0 else 0.0
    return data - c * w, c


def fit_envelope(recording: SweepRecording, start: StartEstimate) -> EnvelopeFit:
    """Fit the envelope model to a recording, starting from the data-derived estimate.

    A grid over $f_0$ (the sweep range up to the peak of $|D|$, where an up-sweep meets
    the resonance) and $\\log Q$ (from a third of the half-power estimate to 30 times it,
    since a fast sweep broadens the apparent peak) picks the start of a
    Levenberg–Marquardt refinement of the profiled residual.
    """
    cfg = recording.config
    model = EnvelopeModel(cfg)
    data = np.asarray(recording.d_i) + 1j * np.asarray(recording.d_q)
    norm = float(np.linalg.norm(data))
    f_pk = float(start.device.f_hz)
    q_pk = float(start.device.Q)
    lo, hi = start.half_power_hz
    width = max(hi - lo, f_pk / q_pk)
    st = cfg.stimulus
    f_grid = np.linspace(max(st.start_hz, lo - width), f_pk + 0.25 * width, N_GRID_F)
    q_grid = q_pk * np.logspace(math.log10(1 / 3), math.log10(30.0), N_GRID_Q)
    best = (np.inf, f_pk, q_pk)
    n_eval = 0
    for f0 in f_grid:
        for q in q_grid:
            r, _ = _profile(model, data, f0, q)
            n_eval += 1
            loss = float(np.vdot(r, r).real)
            if loss < best[0]:
                best = (loss, f0, q)
    _, f_best, q_best = best

    def resid(x):
        r, _ = _profile(model, data, f_best + x[0] * width, q_best * math.exp(x[1]))
        return np.concatenate([r.real, r.imag]) / norm

    sol = scipy.optimize.least_squares(resid, np.zeros(2), method="lm", xtol=1e-10, ftol=1e-12)
    n_eval += sol.nfev
    f0 = f_best + sol.x[0] * width
    q = q_best * math.exp(sol.x[1])
    r, c = _profile(model, data, f0, q)
    fs = cfg.sample_rate_hz
    gain = abs(c)
    # arg C = -omega0 (tau + Ts/2); the branch phi_e in (-360, 0] as in `estimate_start`.
    phi_e = math.degrees(math.atan2(c.imag, c.real)) % 360.0 - 360.0
    if phi_e <= -360.0 + 1e-12:
        phi_e += 360.0
    tau = loop_delay_from_phase(phi_e, f0, fs)
    return EnvelopeFit(
        device=DriveMode(f0, q, tau, gain),
        relative_residual=float(np.linalg.norm(r) / norm),
        evaluations=n_eval,
    )
