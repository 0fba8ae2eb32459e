r"""Exact discretisation of the resonator with a fractional transport delay.

The DAC holds code $u_k$ from $kT_s+\tau$ to $(k+1)T_s+\tau$; with $\tau = (d+\alpha)T_s$
the modified z-transform gives
$s_{k+1} = A_d s_k + \Gamma_1(\alpha) u_{k-d-1} + \Gamma_0(\alpha) u_{k-d}$, all from Van
Loan's augmented exponential (balanced, then scaling and squaring of a Taylor series),
exact for the held input and smooth in $\alpha$. A rotation rate enters the state matrix, and
`discretize_rate_expansion` returns $A_d(0) + \Omega\,\partial A_d/\partial\Omega$ from the
Fréchet derivative of the exponential, never a held Coriolis input.

Public names: `discretize`, `discretize_rate_expansion`, `discretize_drive_mode`,
`split_delay`, `drive_mode_matrices`, `resonator_matrices`, `DiscretePlant`,
`RateExpansion`.

docs/design.md §2 (the equations), §11 (balancing)."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from . import _x64  # noqa: F401
from .params import DriveMode, Resonator


class DiscretePlant(NamedTuple):
    """$s_{k+1} = A_d s_k + \\Gamma_1 u_{k-d-1} + \\Gamma_0 u_{k-d}$."""

    Ad: Float[Array, "n n"]
    gamma0: Float[Array, "n m"]
    gamma1: Float[Array, "n m"]


class RateExpansion(NamedTuple):
    """Derivatives of a `DiscretePlant` with respect to $\\Omega$ (first-order expansion)."""

    dAd: Float[Array, "n n"]
    dgamma0: Float[Array, "n m"]
    dgamma1: Float[Array, "n m"]


def split_delay(loop_delay_s, sample_rate_hz: float):
    r"""Split $\tau$ into whole samples $d$ (int) and the fraction $\alpha\in[0,1)$.

    $d$ carries no derivative; $\partial\alpha/\partial\tau = f_s$.
    """
    t = jnp.asarray(loop_delay_s) * sample_rate_hz
    d = jnp.floor(t)
    return d.astype(jnp.int32), t - d


def _augmented(A, B, t):
    """Van Loan: expm([[A, B], [0, 0]] t) = [[e^{At}, ∫_0^t e^{Aσ}dσ B], [0, I]]."""
    n, m = B.shape
    M = jnp.zeros((n + m, n + m), A.dtype)
    M = M.at[:n, :n].set(A).at[:n, n:].set(B)
    return M * t


def _blocks(E, n):
    return E[:n, :n], E[:n, n:]


def _balancing_scale(M, sweeps: int = 3):
    r"""Powers of two $s$ with $S^{-1}MS$ balanced, $S = \mathrm{diag}(s)$ (Osborne sweeps).

    The oscillator's $AT_s$ holds $\omega^2T_s \approx 2\times10^3$ next to $T_s$, and an
    unbalanced exponential then loses ~9 digits in $e^{AT_s}[0,1]$; balanced, every entry
    is exact to ~1e-15 relative (`tests/test_plant.py`). Powers of two make the
    similarity exact in floating point; the scale carries no derivative. The sweeps are
    one `fori_loop` over (sweep, index), so the program holds one copy of the update.
    """
    Ma = jnp.abs(jax.lax.stop_gradient(M))
    n = M.shape[0]

    def update(k, s):
        i = k % n
        B = Ma * s[None, :] / s[:, None]
        off = jnp.arange(n) != i
        c = jnp.sum(jnp.where(off, B[:, i], 0.0))
        r = jnp.sum(jnp.where(off, B[i, :], 0.0))
        ok = (c > 0) & (r > 0)
        ratio = jnp.where(ok, r, 1.0) / jnp.where(ok, c, 1.0)
        return s.at[i].multiply(jnp.exp2(jnp.round(0.5 * jnp.log2(ratio))))

    return jax.lax.fori_loop(0, sweeps * n, update, jnp.ones(n, M.dtype))


TAYLOR_DEGREE = 18
r"""Degree $m$ of the truncated Taylor series: at $\|X\|_1 \le 1$ the remainder is below
$e/19! \approx 2\times10^{-17}$, under the unit roundoff $2^{-53} = 1.1\times10^{-16}$."""

MAX_SQUARINGS = 32
r"""Squarings the exponential allows: 1-norms up to $2^{32} \approx 4\times10^9$ (a plant
sampled far below its resonance would need more; it gets NaN, not a wrong number)."""


def _taylor_expm(M):
    r"""$e^M$ by scaling and squaring of the degree-`TAYLOR_DEGREE` Taylor series, one loop.

    $s = \max(0, \lceil\log_2\|M\|_1\rceil)$, $X = M/2^s$, Horner's
    $R \leftarrow I + XR/k$ for $k = m \ldots 1$, then $R \leftarrow R^2$ $s$ times: one
    `scan` whose step is one matrix product (a select picks Horner or squaring), so
    the program holds one product and no solve, whatever the transformations around it.
    `jax.scipy.linalg.expm` compiles five Padé degrees, an LU solve and their selection
    into every program. At $\|X\|_1 \le 1$ Horner's partial sums are bounded by $e$ and
    the terms fall monotonically, so rounding stays a few units of $e^{\|X\|}/\|e^X\|
    \le e^2$ roundoffs per step (`tests/test_plant.py` measures it against extended
    precision).
    """
    n = M.shape[-1]
    m = TAYLOR_DEGREE
    norm = _one_norm(M)
    s = jnp.ceil(jnp.log2(jnp.where(norm > 0, norm, 1.0)))
    s = jnp.clip(s, 0, None).astype(jnp.int32)
    X = M * jnp.exp2(-s.astype(M.dtype))
    eye = jnp.eye(n, dtype=M.dtype)

    def step(R, j):
        horner = j < m
        Y = jnp.where(horner, X, R) @ R
        k = jnp.maximum(m - j, 1).astype(M.dtype)
        return jnp.where(horner, eye + Y / k, jnp.where(j - m < s, Y, R)), None

    R, _ = jax.lax.scan(step, eye, jnp.arange(m + MAX_SQUARINGS))
    return jnp.where(s <= MAX_SQUARINGS, R, jnp.nan)


def _one_norm(M):
    return jnp.max(jnp.sum(jnp.abs(jax.lax.stop_gradient(M)), axis=-2), axis=-1)


@jax.custom_jvp
def _balanced_expm(M):
    s = _balancing_scale(M)
    return _taylor_expm(M * s[None, :] / s[:, None]) * s[:, None] / s[None, :]


@_balanced_expm.defjvp
def _balanced_expm_jvp(primals, tangents):
    r"""Forward mode by the block-triangular identity (Van Loan; Higham 2008, Thm 3.6):
    $\exp\begin{bmatrix}M & E\\ 0 & M\end{bmatrix} = \begin{bmatrix}e^M & L(M, E)\\
    0 & e^M\end{bmatrix}$, one exponential of twice the size instead of the product rule
    through every step of the series. Nested forward modes (the fit's lanes of the rate
    expansion) nest the blocks, so each order is again one exponential. Forward mode
    only: the tangent is not built from linear operations on $E$, so reverse mode through
    it is refused (nothing in gyrojax reverses through the plant)."""
    (M,), (E,) = primals, tangents
    # The primal is not the block's corner: that would depend on E, and `vmap` over the
    # tangents (the lanes) would batch the primal too.
    return _balanced_expm(M), _frechet_block(M, E)[1]


def _frechet_block(M, E):
    """$(e^M, L(M, E))$ from the exponential of the block matrix (`_balanced_expm_jvp`).

    $L$ is linear in $E$: $E$ enters scaled by a power of two to the 1-norm of $M$, so
    the block's norm, and with it the squarings, are those of $M$.
    """
    n = M.shape[-1]
    nm, ne = _one_norm(M), _one_norm(E)
    ok = (nm > 0) & (ne > 0)
    c = jnp.exp2(jnp.round(jnp.log2(jnp.where(ok, nm, 1.0) / jnp.where(ok, ne, 1.0))))
    Z = jnp.block([[M, c * E], [jnp.zeros_like(M), M]])
    X = _balanced_expm(Z)
    return X[:n, :n], X[:n, n:] / c


def _batched(f, ndim):
    for _ in range(ndim - 2):
        f = jax.vmap(f)
    return f


@jax.jit
def _expm(M):
    """`expm` of badly scaled matrices (..., n, n) through a balancing similarity.

    Jitted, so that the fit's programs, which discretise the plant several times over
    under `jvp` and `vmap`, trace it once per shape instead of once per call.
    """
    return _batched(_balanced_expm, M.ndim)(M)


@jax.jit
def _expm_frechet(M, E):
    """$e^M$ and its Fréchet derivative in the direction $E$ (..., n, n), balanced as `_expm`,
    both from one exponential of the block matrix (`_frechet_block`)."""
    return _batched(_frechet_block, M.ndim)(M, E)


def discretize(A, B, sample_period_s: float, alpha) -> DiscretePlant:
    """Exact ZOH discretisation of $\\dot s = As + Bu(t-\\tau)$, fractional part `alpha`."""
    n = A.shape[0]
    t0 = (1.0 - alpha) * sample_period_s
    t1 = alpha * sample_period_s
    # Both exponentials in one batched call: the program holds one exponential.
    E0, E1 = _expm(jnp.stack([_augmented(A, B, t0), _augmented(A, B, t1)]))
    Phi0, G0 = _blocks(E0, n)
    Phi1, G1 = _blocks(E1, n)
    return DiscretePlant(Ad=Phi0 @ Phi1, gamma0=G0, gamma1=Phi0 @ G1)


def discretize_rate_expansion(A0, A_rate, B, sample_period_s: float, alpha):
    r"""`discretize` at $\Omega=0$ and its derivative with respect to $\Omega$.

    Uses the Fréchet derivative of the augmented exponential in the direction of the
    Coriolis matrix, so $A_d(\Omega) = A_d + \Omega\,dA_d$ is exact to first order.
    """
    n = A0.shape[0]
    t0 = (1.0 - alpha) * sample_period_s
    t1 = alpha * sample_period_s
    zeros_B = jnp.zeros_like(B)
    (E0, E1), (dE0, dE1) = _expm_frechet(
        jnp.stack([_augmented(A0, B, t0), _augmented(A0, B, t1)]),
        jnp.stack([_augmented(A_rate, zeros_B, t0), _augmented(A_rate, zeros_B, t1)]),
    )
    Phi0, G0 = _blocks(E0, n)
    Phi1, G1 = _blocks(E1, n)
    dPhi0, dG0 = _blocks(dE0, n)
    dPhi1, dG1 = _blocks(dE1, n)
    plant = DiscretePlant(Ad=Phi0 @ Phi1, gamma0=G0, gamma1=Phi0 @ G1)
    deriv = RateExpansion(
        dAd=dPhi0 @ Phi1 + Phi0 @ dPhi1,
        dgamma0=dG0,
        dgamma1=dPhi0 @ G1 + Phi0 @ dG1,
    )
    return plant, deriv


def drive_mode_matrices(device: DriveMode):
    r"""Continuous $(A, B)$ of the drive mode alone, state $[x, \dot x]$, unit-mass force input."""
    w = 2.0 * jnp.pi * device.f_hz
    A = jnp.array([[0.0, 1.0], [-(w**2), -w / device.Q]])
    B = jnp.array([[0.0], [1.0]])
    return A, B


def resonator_matrices(res: Resonator):
    r"""Continuous $(A_0, A_\Omega, B)$ of the two-mode resonator, state $[x,\dot x,y,\dot y]$.

    $A(\Omega) = A_0 + \Omega A_\Omega$; inputs are forces per unit mass $[f_x, f_y]$.
    """
    wx = 2.0 * jnp.pi * res.fx_hz
    wy = 2.0 * jnp.pi * res.fy_hz
    z = jnp.zeros(())
    one = jnp.ones(())
    A0 = jnp.array(
        [
            [z, one, z, z],
            [-(wx**2), -wx / res.Qx, -res.kxy, -res.dxy],
            [z, z, z, one],
            [-res.kyx, -res.dyx, -(wy**2), -wy / res.Qy],
        ]
    )
    A_rate = jnp.zeros((4, 4)).at[1, 3].set(2.0).at[3, 1].set(-2.0)
    B = jnp.zeros((4, 2)).at[1, 0].set(1.0).at[3, 1].set(1.0)
    return A0, A_rate, B


def discretize_drive_mode(device: DriveMode, sample_rate_hz: float):
    """Exact delayed-ZOH drive-mode plant and its whole-sample delay $d$."""
    A, B = drive_mode_matrices(device)
    d, alpha = split_delay(device.loop_delay_s, sample_rate_hz)
    return discretize(A, B, 1.0 / sample_rate_hz, alpha), d
