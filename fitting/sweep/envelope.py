r"""A fast transient-aware approximation of the sweep: the complex envelope at the row rate.

The coarse stage of the time-domain fit: the resonator's ring-up and ring-down and the
LPF's lag at the row rate (a first-order complex recursion per output row, the LPF's
exact row-rate impulse response by FFT convolution), without the counter-rotating term,
the within-row frequency change or the $2f$ ripple. For fixed $(f_0, Q)$ the complex
factor $g\,e^{-j\omega_0(\tau + T_s/2)}$ is solved in closed form (variable projection).

Public names: `fit_envelope`, `EnvelopeModel`, `EnvelopeFit`, `row_impulse_response`.

docs/design.md §11 ("The time-domain fit", *The envelope start*) has the equations and
why the LPF is applied as an impulse response rather than through its poles.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import scipy.fft
import scipy.signal
from jaxtyping import Array, Complex, Float

from gyrojax.io import SweepRecording
from gyrojax.params import DriveMode, loop_delay_from_phase
from gyrojax.sweep import SweepConfig

from ..parameters import wrap_degrees
from ..solver import ResidualProblem, solve
from .steady_state import StartEstimate

__all__ = ["EnvelopeFit", "EnvelopeModel", "fit_envelope", "row_impulse_response"]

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
        bf = config.lpf_blocks
        # LPF response to an input held over each block: an LTI system at the row rate.
        h = row_impulse_response(bf.A_L, bf.M.sum(axis=0), bf.c_last, bf.k.sum(), rows)
        self.lpf_fft_len = scipy.fft.next_fast_len(rows + h.size - 1)
        self.lpf_fft = np.fft.fft(h, self.lpf_fft_len)
        # Parameter-independent factors of `basis`, computed once.
        self.rot_start = np.exp(1j * self.theta_start)
        self.rot_end = np.exp(-1j * self.theta_end)
        self.rot_block = np.exp(1j * self.omega * self.h)
        self.zoh = np.sinc(self.omega / (2.0 * np.pi) * self.sample_period_s)

    def lowpass(self, d: np.ndarray) -> np.ndarray:
        """The row-rate LPF of a complex row sequence (from rest), by FFT convolution."""
        n = d.shape[0]
        return np.fft.ifft(np.fft.fft(d, self.lpf_fft_len) * self.lpf_fft)[:n]

    def basis(self, f0_hz: float, Q: float) -> np.ndarray:
        """Complex output per row for $C = 1$ (so that the model is $D = C\\cdot$ basis)."""
        w0 = 2.0 * math.pi * f0_hz
        wd = w0 * math.sqrt(max(1.0 - 0.25 / Q**2, 1e-12))
        p = complex(-0.5 * w0 / Q, wd)
        alpha = np.exp(p * self.h)
        beta = self.rot_start * ((self.rot_block - alpha) / (1j * self.omega - p))
        y = scipy.signal.lfilter([1.0], [1.0, -alpha], beta)
        b = -self.amplitude * self.zoh / (4.0 * wd)
        d = 1j * self.demod_rot * b * y * self.rot_end
        return self.lowpass(d)


IMPULSE_RESPONSE_DECAY = 1e-17
"""`row_impulse_response` stops where the state has decayed below this fraction of its
largest norm (the rest of the response is below float64's resolution of the filtered
basis)."""


def row_impulse_response(A, B, c, d: float, rows: int) -> np.ndarray:
    r"""Impulse response $h_0 = d$, $h_n = c\,A^{n-1}B$ of a row-rate state-space filter.

    Iterated as the chain iterates its LPF state (stable wherever the chain is, whatever
    the conditioning of $A$'s eigenvectors), at most `rows` long, shorter once the state
    has decayed below `IMPULSE_RESPONSE_DECAY` of its largest norm.
    """
    A = np.asarray(A, dtype=np.float64)
    q = np.asarray(B, dtype=np.float64)
    c = np.asarray(c, dtype=np.float64)
    h = np.empty(rows)
    h[0] = d
    peak = 0.0
    n = 1
    while n < rows:
        h[n] = c @ q
        size = float(np.max(np.abs(q)))
        if not math.isfinite(size):
            raise ValueError("row-rate LPF is not stable (its impulse response diverges)")
        peak = max(peak, size)
        n += 1
        if size <= IMPULSE_RESPONSE_DECAY * peak:
            break
        q = A @ q
    return h[:n]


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


class _EnvelopeProblem(ResidualProblem):
    r"""The profiled envelope residual over $(\Delta f_0/w, \Delta\log Q)$, relative to $|D|$.

    `EnvelopeModel.basis` in jax.numpy (the row recursion as a scan, the LPF by FFT) with
    its parameter-independent factors as arrays, so recordings of one configuration
    share the compiled solve; $C$ is solved in closed form at each point (variable
    projection).
    """

    theta0: Float[Array, " 2"]
    scale: Float[Array, " 2"]
    data: Complex[Array, " rows"]
    start: Float[Array, " 4"]  # |D|'s norm, the grid's best f0 and Q, the f0 unit w
    rot_start: Complex[Array, " rows"]
    rot_end: Complex[Array, " rows"]
    rot_block: Complex[Array, " rows"]
    omega: Float[Array, " rows"]
    zoh: Float[Array, " rows"]
    lpf_fft: Complex[Array, " n"]
    h: float = eqx.field(static=True)
    amplitude: float = eqx.field(static=True)
    demod_rot: complex = eqx.field(static=True)

    @classmethod
    def of(cls, model: EnvelopeModel, data, norm, f_best, q_best, width):
        return cls(
            theta0=jnp.zeros(2),
            scale=jnp.ones(2),
            data=jnp.asarray(data),
            start=jnp.array([norm, f_best, q_best, width], dtype=float),
            rot_start=jnp.asarray(model.rot_start),
            rot_end=jnp.asarray(model.rot_end),
            rot_block=jnp.asarray(model.rot_block),
            omega=jnp.asarray(model.omega),
            zoh=jnp.asarray(model.zoh),
            lpf_fft=jnp.asarray(model.lpf_fft),
            h=float(model.h),
            amplitude=float(model.amplitude),
            demod_rot=complex(model.demod_rot),
        )

    def basis(self, f0_hz, Q):
        w0 = 2.0 * jnp.pi * f0_hz
        wd = w0 * jnp.sqrt(jnp.maximum(1.0 - 0.25 / Q**2, 1e-12))
        p = -0.5 * w0 / Q + 1j * wd
        alpha = jnp.exp(p * self.h)
        beta = self.rot_start * ((self.rot_block - alpha) / (1j * self.omega - p))

        def step(y, b):
            y = alpha * y + b
            return y, y

        _, y = jax.lax.scan(step, jnp.zeros((), beta.dtype), beta)
        b = -self.amplitude * self.zoh / (4.0 * wd)
        d = 1j * self.demod_rot * b * y * self.rot_end
        n = d.shape[0]
        return jnp.fft.ifft(jnp.fft.fft(d, self.lpf_fft.shape[0]) * self.lpf_fft)[:n]

    def residual_theta(self, x):
        norm, f_best, q_best, width = self.start
        w = self.basis(f_best + x[0] * width, q_best * jnp.exp(x[1]))
        c = jnp.vdot(w, self.data) / jnp.vdot(w, w).real
        r = self.data - c * w
        return jnp.concatenate([r.real, r.imag]) / norm


ENVELOPE_ATOL = 1e-3
"""The envelope refinement stops at a Gauss–Newton step of 1e-3 σ of its own residual (its
σ is the envelope model's misfit, not noise, so 0.1 σ would leave the start loose)."""


@eqx.filter_jit
def _solve_envelope(problem: _EnvelopeProblem):
    return solve(problem, max_steps=100, atol=ENVELOPE_ATOL)


def fit_envelope(recording: SweepRecording, start: StartEstimate) -> EnvelopeFit:
    """Fit the envelope model to a recording, starting from the data-derived estimate.

    A grid over $f_0$ (the sweep range up to the peak of $|D|$, where an up-sweep meets
    the resonance) and $\\log Q$ (from a third of the half-power estimate to 30 times it,
    since a fast sweep broadens the apparent peak) picks the start of a
    Levenberg–Marquardt refinement of the profiled residual.
    """
    cfg = recording.config
    if not cfg.stimulus.swept:  # a multisine's start already models the transient
        return EnvelopeFit(device=start.device, relative_residual=float("nan"), evaluations=0)
    model = EnvelopeModel(cfg)
    data = np.asarray(recording.d_i) + 1j * np.asarray(recording.d_q)
    norm = float(np.linalg.norm(data))
    f_pk = float(start.device.f_hz)
    q_pk = float(start.device.Q)
    lo, hi = start.half_power_hz
    width = max(hi - lo, f_pk / q_pk)
    st = cfg.stimulus
    # The sweep's lag moves the apparent peak the way it runs: the true f lies behind it.
    if st.stop_hz >= st.start_hz:
        f_grid = np.linspace(max(st.band_hz[0], lo - width), f_pk + 0.25 * width, N_GRID_F)
    else:
        f_grid = np.linspace(f_pk - 0.25 * width, min(st.band_hz[1], hi + width), N_GRID_F)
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

    problem = _EnvelopeProblem.of(model, data, norm, f_best, q_best, width)
    out = jax.device_get(_solve_envelope(problem))
    n_eval += int(out.num_steps)
    x = np.asarray(out.theta) if bool(out.successful) else np.zeros(2)
    f0 = f_best + float(x[0]) * width
    q = q_best * math.exp(float(x[1]))
    r, c = _profile(model, data, f0, q)
    fs = cfg.sample_rate_hz
    gain = abs(c)
    # arg C = -omega0 (tau + Ts/2); the branch phi_e in (-360, 0] as in `estimate_start`.
    phi_e = wrap_degrees(math.degrees(math.atan2(c.imag, c.real)), 0.0)
    tau = loop_delay_from_phase(phi_e, f0, fs)
    return EnvelopeFit(
        device=DriveMode(f0, q, tau, gain),
        relative_residual=float(np.linalg.norm(r) / norm),
        evaluations=n_eval,
    )
