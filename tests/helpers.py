"""Shared known-answer problems and an independent (numpy/scipy) sweep reference.

Nothing here imports `gyrojax.plant`, `gyrojax.dsp` or `gyrojax.sweep` internals: the
reference chain is rebuilt from the design (docs/design.md) with scipy, so agreement with the JAX
simulators is evidence, not tautology.

- `paper_device`, `fast_device`: the paper's drive mode and a low-Q one that settles in
  ~0.1 s (for steady-state tests that would otherwise need ~10 s per frequency).
- `short_chirp_config`: a short ±2 Hz paper chirp (2 s = 400 k controller steps).
- `scipy_discretize`: $A_d$, $\\Gamma_0$, $\\Gamma_1$ from `scipy.linalg.expm`.
- `scipy_sweep`: the whole sweep chain with `scipy.signal.lfilter` (plant),
  `scipy.signal.sosfilt` (LPFs) and numpy (DDS, mixers).
- `relative_error`: $\\max|a-b| / \\max|b|$.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg
import scipy.signal

import gyrojax
from gyrojax.stimulus import Chirp, Stepped

PAPER_FS_HZ = 200_000.0


def paper_device(**overrides) -> gyrojax.DriveMode:
    """Table 1 drive mode with $\\varphi_e = -5.56^\\circ$ at 200 kHz ($\\tau$ = 1.994 µs)."""
    dev = gyrojax.DriveMode.paper()
    kw = dict(f_hz=dev.f_hz, Q=dev.Q, loop_delay_s=dev.loop_delay_s, gain=dev.gain)
    kw.update(overrides)
    return gyrojax.DriveMode(**kw)


def fast_device(**overrides) -> gyrojax.DriveMode:
    """The paper's drive mode with $Q = 400$: ring-down $Q/(\\pi f)$ = 37 ms."""
    kw = dict(Q=400.0)
    kw.update(overrides)
    return paper_device(**kw)


def short_chirp_config(duration_s: float = 2.0, span_hz: float = 2.0, **kw):
    """±`span_hz` chirp around $f_x$ lasting `duration_s` (default 400 k steps)."""
    return gyrojax.paper_chirp_config(duration_s=duration_s, span_hz=span_hz, **kw)


def relative_error(a, b) -> float:
    """$\\max|a - b| / \\max|b|$ over all arrays given (pairs of tuples allowed)."""
    if isinstance(a, tuple | list):
        pairs = zip(a, b, strict=True)
        num = max(float(np.max(np.abs(np.asarray(x) - np.asarray(y)))) for x, y in pairs)
        den = max(float(np.max(np.abs(np.asarray(y)))) for y in b)
        return num / den
    a, b = np.asarray(a), np.asarray(b)
    return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))


def drive_matrices_np(f_hz: float, Q: float):
    """Continuous $(A, B)$ of $\\ddot x + (\\omega/Q)\\dot x + \\omega^2x = u$, numpy."""
    w = 2.0 * np.pi * f_hz
    return np.array([[0.0, 1.0], [-(w**2), -w / Q]]), np.array([[0.0], [1.0]])


def van_loan_np(A, B, t):
    """$(e^{At}, \\int_0^te^{A\\sigma}d\\sigma B)$ from one `scipy.linalg.expm` (balanced)."""
    n, m = B.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n] = A * t
    M[:n, n:] = B * t
    E = scipy.linalg.expm(M)
    return E[:n, :n], E[:n, n:]


def scipy_discretize(f_hz: float, Q: float, loop_delay_s: float, sample_rate_hz: float):
    """Delayed-ZOH matrices written from docs/design.md §3 with scipy.

    The code $u_j$ acts over $[jT_s+\\tau, (j+1)T_s+\\tau)$. With $\\tau = (d+\\alpha)T_s$,
    over the step $[kT_s, (k+1)T_s)$ the input is $u_{k-d-1}$ for the first
    $\\alpha T_s$ and $u_{k-d}$ for the remaining $(1-\\alpha)T_s$:
    $\\Gamma_1 = e^{A(1-\\alpha)T_s}\\int_0^{\\alpha T_s}e^{A\\sigma}d\\sigma B$,
    $\\Gamma_0 = \\int_0^{(1-\\alpha)T_s}e^{A\\sigma}d\\sigma B$.

    **Returns:** `(Ad, g0, g1, d)` with `g0`, `g1` of shape (2,).
    """
    ts = 1.0 / sample_rate_hz
    A, B = drive_matrices_np(f_hz, Q)
    t = loop_delay_s * sample_rate_hz
    d = int(np.floor(t))
    alpha = t - d
    Ad = scipy.linalg.expm(A * ts)
    Phi_a, g0 = van_loan_np(A, B, (1.0 - alpha) * ts)
    _, gi = van_loan_np(A, B, alpha * ts)
    return Ad, g0[:, 0], (Phi_a @ gi)[:, 0], d


def plant_transfer_function(Ad, g0, g1, d):
    """$x = H(z)u$ as `lfilter` coefficients $(b, a)$ in $z^{-1}$.

    $H(z) = e_1^T(zI-A_d)^{-1}(\\Gamma_0z^{-d}+\\Gamma_1z^{-d-1})$ with
    $e_1^T\\mathrm{adj}(zI-A_d) = [z - a_{11},\\ a_{01}]$ and
    $\\det(zI-A_d) = z^2 - \\mathrm{tr}A_d\\,z + \\det A_d$.
    """
    b = np.zeros(d + 4)
    for g, shift in ((g0, d), (g1, d + 1)):
        b[shift + 1] += g[0]
        b[shift + 2] += Ad[0, 1] * g[1] - Ad[1, 1] * g[0]
    a = np.array([1.0, -np.trace(Ad), np.linalg.det(Ad)])
    return b, a


def dds_phase_cycles(freq_hz: np.ndarray, sample_rate_hz: float) -> np.ndarray:
    """$\\theta_k/2\\pi = T_s\\sum_{j<k}f_j$ wrapped to [0, 1), summed in extended precision."""
    inc = np.asarray(freq_hz, dtype=np.longdouble) / np.longdouble(sample_rate_hz)
    cyc = np.concatenate([[np.longdouble(0)], np.cumsum(inc)[:-1]])
    return (cyc - np.floor(cyc)).astype(np.float64)


def stimulus_frequency(stimulus, n_steps: int, sample_rate_hz: float) -> np.ndarray:
    """$f_k$ of docs/design.md §5 for $k = 0..n-1$, written out again here."""
    k = np.arange(n_steps)
    if isinstance(stimulus, Chirp):
        n = int(round(stimulus.duration_s * sample_rate_hz))
        return stimulus.start_hz + (stimulus.stop_hz - stimulus.start_hz) * k / n
    if isinstance(stimulus, Stepped):
        m = int(round(stimulus.dwell_s * sample_rate_hz))
        levels = int(round((stimulus.stop_hz - stimulus.start_hz) / stimulus.step_hz)) + 1
        return stimulus.start_hz + stimulus.step_hz * np.minimum(k // m, levels - 1)
    raise TypeError(stimulus)


def scipy_sweep(device, config, return_displacement: bool = False):
    """The sweep chain of docs/design.md §§3 and 5, independently, with scipy and numpy.

    Plant: `lfilter` on `plant_transfer_function` of `scipy_discretize`. DDS: extended
    precision phase sum. Mixers: numpy. LPFs: `sosfilt` of `scipy.signal.butter`.
    Rows at $k = (n+1)D - 1$. No ADC noise or quantisation.

    **Returns:** `(d_i, d_q)` (and $x_k$ if `return_displacement`).
    """
    fs = config.sample_rate_hz
    n_steps = config.n_steps
    freq = stimulus_frequency(config.stimulus, n_steps, fs)
    theta = 2.0 * np.pi * dds_phase_cycles(freq, fs)
    u = config.stimulus.amplitude * np.sin(theta)
    Ad, g0, g1, d = scipy_discretize(
        float(device.f_hz), float(device.Q), float(device.loop_delay_s), fs
    )
    b, a = plant_transfer_function(Ad, g0, g1, d)
    x = scipy.signal.lfilter(b, a, u)
    xm = float(device.gain) * x
    phi0 = np.deg2rad(config.demod_phase_deg)
    sos = scipy.signal.butter(config.lpf_order, config.lpf_cutoff_hz, fs=fs, output="sos")
    yi = scipy.signal.sosfilt(sos, xm * np.sin(theta + phi0))
    yq = scipy.signal.sosfilt(sos, xm * np.cos(theta + phi0))
    rows = (np.arange(n_steps // config.decimation) + 1) * config.decimation - 1
    out = (yi[rows], yq[rows])
    return (*out, x) if return_displacement else out
