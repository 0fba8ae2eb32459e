r"""Digital signal processing blocks: NCO, mixers, Butterworth SOS filters.

Each block is a small pure step function `step(state, input, params) -> (state, output)`
that a `lax.scan` composes. Filter coefficients are `butterworth_sos`'s, the numbers
`scipy.signal.butter(..., output="sos")` designs (without importing scipy, whose import
is a large part of a command's start), and run by JAX at the controller rate in
transposed direct form II, exactly as `scipy.signal.sosfilt` runs them, from zero state.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from . import _x64  # noqa: F401
from .validation import check_lpf_cutoff_hz, check_lpf_order, check_sample_rate_hz

TWO_PI = 2.0 * np.pi


# --- numerically controlled oscillator ------------------------------------------------


def nco_step(phase_cycles, freq_hz, sample_period_s):
    r"""DDS phase accumulator, in cycles wrapped to [0, 1): $\theta_{k+1}=\theta_k+2\pi f_kT_s$.

    Keeping the phase in wrapped cycles keeps float64 resolution at 1e-16 cycles for any
    run length (an unwrapped radian phase after 30 s at 3.4 kHz would have lost 5 digits).
    """
    nxt = phase_cycles + freq_hz * sample_period_s
    return nxt - jnp.floor(nxt)


def references(phase_cycles, demod_phase_rad):
    r"""References $\sin(\theta+\varphi_0)$, $\cos(\theta+\varphi_0)$ (docs/design.md §3 step 2)."""
    arg = TWO_PI * phase_cycles + demod_phase_rad
    return jnp.sin(arg), jnp.cos(arg)


# --- Butterworth filters in second-order sections ------------------------------------


@dataclass(frozen=True)
class LowPass:
    """Butterworth low-pass design (static): `order`, `cutoff_hz` at `sample_rate_hz`."""

    order: int
    cutoff_hz: float
    sample_rate_hz: float

    def __post_init__(self):
        # The same rules as every config and sidecar (`gyrojax.validation`): ConfigError.
        check_lpf_order(self.order, "LPF order")
        check_sample_rate_hz(self.sample_rate_hz)
        check_lpf_cutoff_hz(self.cutoff_hz, self.sample_rate_hz, "LPF cutoff_hz")

    def sos(self) -> np.ndarray:
        """The second-order sections, shape (n_sections, 6) (`butterworth_sos`)."""
        return butterworth_sos(self.order, self.cutoff_hz, self.sample_rate_hz)


def butterworth_sos(order: int, cutoff_hz: float, sample_rate_hz: float) -> np.ndarray:
    r"""A digital Butterworth low-pass in second-order sections, as scipy designs it.

    The analog prototype's poles $-e^{i\pi m/2N}$, $m = 1-N, 3-N, \dots, N-1$, scaled to
    the prewarped cutoff $4\tan(\pi f_c/f_s)$ (sample rate normalised to 2), map by the
    bilinear transform $z = (4+s)/(4-s)$; the $N$ zeros sit at $z=-1$. Sections are
    formed as `scipy.signal.zpk2sos`'s "nearest" pairing forms them: an odd order gets a
    pole and a zero at the origin; from the last section down, the pole nearest the unit
    circle with its conjugate (a real pole with the worst remaining real one) and the two
    zeros nearest it; the gain in the first section. The arithmetic is scipy's, so the
    coefficients equal `scipy.signal.butter(order, cutoff_hz, fs=sample_rate_hz,
    output="sos")` bit for bit (tests/test_dsp.py).
    """
    n = int(order)
    warped = 4.0 * np.tan(np.pi * (float(cutoff_hz) / (float(sample_rate_hz) / 2.0)) / 2.0)
    s = warped * -np.exp(1j * np.pi * np.arange(1 - n, n, 2, dtype=np.float64) / (2 * n))
    p = (4.0 + s) / (4.0 - s)
    gain = warped**n * np.real(1.0 / np.prod(4.0 - s))
    zeros = [-1.0] * n + [0.0] * (n % 2)
    p = np.concatenate([p, [0.0] * (n % 2)])
    # Conjugate pairs by their upper pole, ordered by real part and, within a run of one
    # real part (to 100 eps), by imaginary part; each averaged with its partner.
    tol = 100 * np.finfo(np.float64).eps
    real = np.abs(p.imag) <= tol * np.abs(p)
    upper = p[~real & (p.imag > 0)]
    upper = upper[np.lexsort((upper.imag, upper.real))]
    run = np.concatenate([[0], np.cumsum(np.diff(upper.real) > tol * np.abs(upper[:-1]))])
    upper = upper[np.lexsort((upper.imag, run[: upper.size]))]
    lower = p[~real & (p.imag < 0)]
    partner = [int(np.argmin(np.abs(lower.conj() - u))) for u in upper]
    poles = [*((upper + lower[partner].conj()) / 2), *sorted(p[real].real)]

    def pop_worst(candidates):  # the pole nearest the unit circle
        return candidates.pop(int(np.argmin([abs(1.0 - abs(c)) for c in candidates])))

    def pop_nearest(target):
        return zeros.pop(int(np.argmin([abs(z - target) for z in zeros])))

    sos = np.zeros(((n + 1) // 2, 6))
    for i in range(len(sos) - 1, -1, -1):
        p1 = pop_worst(poles)
        if np.isreal(p1):
            p2 = pop_worst([c for c in poles if np.isreal(c)])
            poles.remove(p2)
        else:
            p2 = np.conj(p1)
        z1 = pop_nearest(p1)
        sos[i, :3] = np.poly([z1, pop_nearest(p1)]).real
        sos[i, 3:] = np.poly([p1, p2]).real
    sos[0, :3] *= gain
    return sos


def sos_init(sos, batch_shape=()) -> Float[Array, "..."]:
    """Zero state of a cascade of transposed-direct-form-II sections, shape (*batch, n, 2)."""
    return jnp.zeros((*batch_shape, np.shape(sos)[0], 2))


def sos_step(state, x, sos):
    """One sample through the cascade, exactly `scipy.signal.sosfilt`'s recurrence.

    **Arguments:**

    - `state`: shape (..., n_sections, 2) delay registers.
    - `x`: input sample, shape (...).
    - `sos`: (n_sections, 6) coefficients `[b0, b1, b2, 1, a1, a2]`.

    **Returns:** `(new_state, y)`.
    """
    sos = jnp.asarray(sos)
    new = []
    for i in range(sos.shape[0]):
        b0, b1, b2, _, a1, a2 = (sos[i, j] for j in range(6))
        z1 = state[..., i, 0]
        z2 = state[..., i, 1]
        y = b0 * x + z1
        new.append(jnp.stack([b1 * x - a1 * y + z2, b2 * x - a2 * y], axis=-1))
        x = y
    return jnp.stack(new, axis=-2), x


def sos_state_space(sos) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    r"""State-space $(A, B, C, D)$ of the DF2T cascade, state = the stacked delay registers.

    $q_{k+1} = A q_k + B v_k$, $y_k = C q_k + D v_k$, with the same state as `sos_step`.
    """
    sos = np.asarray(sos, dtype=np.float64)
    n = 2 * sos.shape[0]
    A = np.zeros((n, n))
    B = np.zeros(n)
    # Section i sees input  u_i = c_i . q + d_i v  and emits y_i = z1_i + b0_i u_i.
    c_in = np.zeros(n)
    d_in = 1.0
    for i, (b0, b1, b2, _, a1, a2) in enumerate(sos):
        e = np.zeros(n)
        e[2 * i] = 1.0
        c_out = b0 * c_in + e
        d_out = b0 * d_in
        # z1' = b1 u - a1 y + z2 ; z2' = b2 u - a2 y
        A[2 * i] = b1 * c_in - a1 * c_out
        A[2 * i, 2 * i + 1] += 1.0
        B[2 * i] = b1 * d_in - a1 * d_out
        A[2 * i + 1] = b2 * c_in - a2 * c_out
        B[2 * i + 1] = b2 * d_in - a2 * d_out
        c_in, d_in = c_out, d_out
    return A, B, c_in, d_in


class BlockFilter(NamedTuple):
    r"""A filter evaluated only at the last sample of each block of `L` inputs.

    With $q_n$ the state at the start of block $n$ and $v_{n,j}$ its inputs:
    $y_n = c_n\cdot q_n + \sum_j k_j v_{n,j}$ and $q_{n+1} = A^L q_n + \sum_j M_j v_{n,j}$.
    """

    A_L: np.ndarray  # (n, n)
    c_last: np.ndarray  # (n,)
    k: np.ndarray  # (L,)
    M: np.ndarray  # (L, n)


def block_filter(sos, block_length: int) -> BlockFilter:
    """Precompute `BlockFilter` for a DF2T cascade and a decimation `block_length`."""
    A, B, C, D = sos_state_space(sos)
    n = A.shape[0]
    L = int(block_length)
    # powers[j] = A^j for j = 0..L
    powers = np.empty((L + 1, n, n))
    powers[0] = np.eye(n)
    for j in range(1, L + 1):
        powers[j] = A @ powers[j - 1]
    # State at the last sample (index L-1) of the block: A^{L-1} q + sum_{j<L-1} A^{L-2-j} B v_j.
    k = np.empty(L)
    for j in range(L - 1):
        k[j] = C @ powers[L - 2 - j] @ B
    k[L - 1] = D
    M = np.stack([powers[L - 1 - j] @ B for j in range(L)])
    return BlockFilter(A_L=powers[L], c_last=C @ powers[L - 1], k=k, M=M)
