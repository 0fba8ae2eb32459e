r"""Exact whitening of the row noise of a demodulated, low-pass filtered, decimated sweep.

White ADC noise $n_k$ (variance $\sigma^2$ per controller sample, quantisation's
$1/12$ LSB² included) is mixed with $\sin(\theta_k+\varphi_0)$ and $\cos(\theta_k+\varphi_0)$,
filtered by the LPF from zero state and read at the end of each block of $D$ samples
(DESIGN Sec. 3). Averaged over a carrier period each mixer output is white with variance
$\sigma^2/2$ and the two are uncorrelated (their cross term $\tfrac12\sigma^2\sin 2\theta$
oscillates at twice the drive frequency, far above the LPF). With the decimated filter of
`gyrojax.dsp.block_filter`, $y_n = c\cdot q_n + \sum_j k_j v_{n,j}$,
$q_{n+1} = A_L q_n + \sum_j M_j v_{n,j}$, $q_0 = 0$, the noise of each channel is therefore
a linear Gaussian state-space process with process noise covariance
$\tfrac{\sigma^2}{2}M^\top M$, measurement variance $\tfrac{\sigma^2}{2}k^\top k$ and
cross-covariance $\tfrac{\sigma^2}{2}M^\top k$. A Kalman filter run once (it does not
depend on the fitted parameters, nor, up to the scale $\sigma^2$, on the data) gives
one-step predictors whose innovations are independent; applying it to a residual vector
is a linear recurrence that maps strongly correlated rows to white innovations. Their
sum of squares is the exact Gaussian log-likelihood up to $\sigma$.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from gyrojax.dsp import block_filter
from gyrojax.sweep import SweepConfig

__all__ = ["RowNoiseWhitener", "row_noise_covariance"]

_CONVERGED_RTOL = 1e-14
"""Gain change (relative) below which the Kalman recursion is treated as stationary."""


def _stationary_covariance(A, Q):
    """$P = \\sum_k A^k Q A^{k\\top}$ by doubling (Smith), robust for ill-conditioned $A$."""
    P = Q.copy()
    Ak = A.copy()
    for _ in range(64):
        P_next = P + Ak @ P @ Ak.T
        Ak = Ak @ Ak
        if np.max(np.abs(P_next - P)) <= 1e-17 * np.max(np.abs(P_next)):
            return P_next
        P = P_next
    raise ValueError("LPF block filter is not stable (stationary covariance diverges)")


def _state_space(config: SweepConfig):
    """Block filter of `config` in a balanced basis, and its noise covariances per unit σ²."""
    bf = block_filter(config.lowpass.sos(), config.decimation)
    A, c, k, M = bf.A_L, bf.c_last, bf.k, bf.M
    # The transposed-direct-form registers are badly scaled (entries ~1e2 that cancel);
    # express the state in the basis that makes its stationary covariance the identity.
    P = _stationary_covariance(A, 0.5 * M.T @ M)
    L = np.linalg.cholesky(0.5 * (P + P.T))
    Linv = np.linalg.inv(L)
    A = Linv @ A @ L
    c = c @ L
    M = M @ Linv.T
    return A, c, k, M


def _kalman_gains(A, c, k, M, rows: int):
    """Predictor gains $K_n$ and innovation variances $s_n$ for unit ADC variance.

    Correlated process and measurement noise (both come from the same block of
    samples): $K_n = (A P_n c + S)/s_n$, $s_n = cP_nc^\\top + R$,
    $P_{n+1} = AP_nA^\\top + Q - s_nK_nK_n^\\top$, from $P_0 = 0$ (the LPF starts at
    rest). The recursion becomes stationary within tens of rows; from there the last gain
    is repeated.
    """
    Q = 0.5 * M.T @ M
    R = 0.5 * float(k @ k)
    S = 0.5 * M.T @ k
    nq = A.shape[0]
    gains = np.empty((rows, nq))
    var = np.empty(rows)
    P = np.zeros((nq, nq))
    n = 0
    while n < rows:
        s = float(c @ P @ c) + R
        K = (A @ P @ c + S) / s
        gains[n] = K
        var[n] = s
        P = A @ P @ A.T + Q - s * np.outer(K, K)
        P = 0.5 * (P + P.T)
        n += 1
        if (
            n > 1
            and np.max(np.abs(gains[n - 1] - gains[n - 2])) <= _CONVERGED_RTOL * np.max(np.abs(K))
            and abs(var[n - 1] - var[n - 2]) <= _CONVERGED_RTOL * s
        ):
            gains[n:] = K
            var[n:] = s
            break
    return gains, var


class RowNoiseWhitener(eqx.Module):
    r"""Maps residual rows of a sweep recording to independent, unit-variance innovations.

    Built once per `SweepConfig` (`RowNoiseWhitener.from_config`); the whitening is a
    linear recurrence over rows (a `lax.scan`), so it is cheap, jit-compatible and
    forward-differentiable, and it acts on any trailing shape (both channels at once,
    Jacobian columns, a batch).

    For ADC noise of standard deviation $\sigma$ LSB per controller sample, `whiten` of
    the noise in $D_I$ (or $D_Q$) is white with variance $\sigma^2$: the whitener is
    normalised to $\sigma = 1$.

    **Arguments:**

    - `A`, `c`: decimated filter dynamics and read-out in a balanced basis.
    - `gains`: Kalman predictor gain $K_n$ per row, shape (rows, q).
    - `inv_std`: $1/\sqrt{s_n}$, the innovation standard deviation per unit $\sigma$.
    """

    A: Float[Array, "q q"]
    c: Float[Array, " q"]
    gains: Float[Array, "rows q"]
    inv_std: Float[Array, " rows"]
    log_var_sum: float = eqx.field(static=True)

    def __init__(self, A, c, gains, variances):
        self.A = jnp.asarray(A)
        self.c = jnp.asarray(c)
        self.gains = jnp.asarray(gains)
        self.inv_std = jnp.asarray(1.0 / np.sqrt(variances))
        self.log_var_sum = float(np.sum(np.log(variances)))

    @classmethod
    def from_config(cls, config: SweepConfig) -> RowNoiseWhitener:
        """The whitener of the rows `config` records (LPF, decimation, row count)."""
        A, c, k, M = _state_space(config)
        gains, var = _kalman_gains(A, c, k, M, config.n_rows)
        return cls(A, c, gains, var)

    @property
    def n_rows(self) -> int:
        return self.gains.shape[0]

    def whiten(self, residual_rows: Float[Array, "rows ..."]) -> Float[Array, "rows ..."]:
        r"""Innovations $(r_n - c\cdot\hat q_n)/\sqrt{s_n}$ of residual rows.

        **Arguments:**

        - `residual_rows`: shape (rows, ...), the row axis first; every trailing index is
          an independent channel.

        **Returns:** the same shape; unit variance per unit ADC $\sigma$.
        """
        r = jnp.asarray(residual_rows)
        if r.shape[0] != self.n_rows:
            raise ValueError(f"whiten: expected {self.n_rows} rows, got shape {r.shape}")
        tail = r.shape[1:]
        flat = r.reshape(r.shape[0], -1)

        def step(q, xs):
            r_n, K_n, w_n = xs
            e = r_n - self.c @ q
            q = self.A @ q + K_n[:, None] * e[None, :]
            return q, e * w_n

        q0 = jnp.zeros((self.A.shape[0], flat.shape[1]), flat.dtype)
        _, out = jax.lax.scan(step, q0, (flat, self.gains, self.inv_std))
        return out.reshape(r.shape[0], *tail)

    def color(self, white_rows) -> np.ndarray:
        r"""Inverse of `whiten` (numpy): residual rows whose innovations are `white_rows`.

        $r_n = \sqrt{s_n}\,w_n + c\cdot\hat q_n$, $\hat q_{n+1} = A\hat q_n + K_n\sqrt{s_n}\,w_n$.
        Recovers the raw residual from a whitened one without evaluating the model again.
        """
        w = np.asarray(white_rows, dtype=np.float64)
        flat = w.reshape(w.shape[0], -1)
        A = np.asarray(self.A)
        c = np.asarray(self.c)
        K = np.asarray(self.gains)
        std = 1.0 / np.asarray(self.inv_std)
        q = np.zeros((A.shape[0], flat.shape[1]))
        out = np.empty_like(flat)
        for n in range(flat.shape[0]):
            e = std[n] * flat[n]
            out[n] = e + c @ q
            q = A @ q + np.outer(K[n], e)
        return out.reshape(w.shape)

    def log_likelihood(
        self, residual_rows: Float[Array, "rows ..."], sigma_lsb
    ) -> Float[Array, ""]:
        r"""Exact Gaussian log-likelihood of residual rows for ADC noise `sigma_lsb`.

        $\log p = -\tfrac12\sum_{n,c}\left[w_{n,c}^2/\sigma^2 + \log(2\pi\sigma^2 s_n)\right]$,
        $w$ = `whiten(residual_rows)`.
        """
        w = self.whiten(residual_rows)
        n_channels = w.size // self.n_rows
        sigma2 = jnp.asarray(sigma_lsb) ** 2
        return -0.5 * (
            jnp.sum(w**2) / sigma2
            + n_channels * (self.log_var_sum + self.n_rows * jnp.log(2.0 * math.pi * sigma2))
        )

    def estimate_sigma(self, residual_rows, n_params: int = 0) -> Float[Array, ""]:
        r"""ADC noise $\hat\sigma$ (LSB per sample) from the whitened residual RMS.

        $\hat\sigma^2 = \sum w^2/(N - p)$ with $N$ residual entries and `n_params` fitted.
        """
        w = self.whiten(residual_rows)
        return jnp.sqrt(jnp.sum(w**2) / (w.size - n_params))


def row_noise_covariance(config: SweepConfig, rows: int) -> np.ndarray:
    r"""Dense covariance of the first `rows` noise rows of one channel, per unit ADC σ².

    The independent oracle for `RowNoiseWhitener`: built directly from the block filter,
    $\mathrm{Cov}(y_m, y_n)$ with the noise of every block written out, $O(\text{rows}^2)$.
    """
    bf = block_filter(config.lowpass.sos(), config.decimation)
    A, c, k, M = bf.A_L, bf.c_last, bf.k, bf.M
    # y_n = sum_{m<n} c A^{n-1-m} M^T v_m + k^T v_m (m = n): coefficient vectors per block.
    coeffs = np.zeros((rows, rows, k.size))
    for n in range(rows):
        coeffs[n, n] = k
        g = c.copy()
        for m in range(n - 1, -1, -1):
            coeffs[n, m] = M @ g
            g = A.T @ g
    flat = coeffs.reshape(rows, -1)
    return 0.5 * flat @ flat.T
