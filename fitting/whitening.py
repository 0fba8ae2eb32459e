r"""Exact whitening of the row noise of a demodulated, low-pass filtered, decimated sweep.

The mixed, filtered, decimated ADC noise of each channel is a linear Gaussian state-space
process; a Kalman filter run once per configuration (in square-root form) gives
innovations that are independent, so whitening a residual is a linear recurrence over
rows and the sum of squared innovations is the exact log-likelihood up to $\sigma$.

Public names: `RowNoiseWhitener` (`from_config(config, floor=κ)`, `degrees_of_freedom`,
`estimate_sigma`), `FIT_FLOOR`, `whiten_rows`, `row_noise_covariance` (the dense oracle).

docs/design.md §11 ("Whitening", "Conditioning of the whitener"): the derivation, its
accuracy, and why a fit uses a noise floor.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from gyrojax.sweep import SweepConfig

__all__ = ["FIT_FLOOR", "RowNoiseWhitener", "row_noise_covariance", "whiten_rows"]

FIT_FLOOR = 1e-5
"""White row noise (in units of the ADC sigma) a fit should model: caps the whitener's gain
so that round-off and perturbations far below the noise stay far below it after whitening
(module docstring). `RowNoiseWhitener.from_config` defaults to 0, the exact likelihood."""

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
    bf = config.lpf_blocks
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


def _noise_factor(k, M, floor: float) -> np.ndarray:
    r"""A factor $N$, $NN^\top$ = covariance of [measurement noise; process noise] per unit σ².

    $\tfrac12[k\ M]^\top[k\ M]$ from the R factor of $\sqrt{1/2}\,[k\ M]$ (never formed
    as a product), plus the floor's variance on the measurement.
    """
    R = np.linalg.qr(np.sqrt(0.5) * np.column_stack([k, M]), mode="r")
    factor = R.T
    if floor > 0:
        extra = np.zeros((factor.shape[0], 1))
        extra[0, 0] = floor
        factor = np.column_stack([factor, extra])
    return factor


def _kalman_gains(A, c, k, M, rows: int, floor: float = 0.0):
    r"""Predictor gains $K_n$ and innovation variances $s_n$ for unit ADC variance.

    Correlated process and measurement noise (both come from the same block of
    samples): $K_n = (A P_n c + S)/s_n$, $s_n = cP_nc^\top + R$,
    $P_{n+1} = AP_nA^\top + Q - s_nK_nK_n^\top$, from $P_0 = 0$ (the LPF starts at
    rest), propagated in square-root (array) form: with $P_n = S_nS_n^\top$ and $NN^\top$
    the joint noise covariance, the LQ factor of
    $\begin{bmatrix} cS_n & N_u\\ AS_n & N_w\end{bmatrix}$ is
    $\begin{bmatrix}\sqrt{s_n} & 0\\ \sqrt{s_n}K_n & S_{n+1}\end{bmatrix}$. The covariance
    form subtracts $s_nK_nK_n^\top$ (~1) from ~1 to leave $P$ of order $s_n$, which for a
    narrow high-order LPF is below float64's resolution (order 6 at cutoff/row rate 0.005:
    $s_n$ ~ 3e-26 of the state variance, the covariance form returns negative
    variances); the array form resolves $\sqrt{s_n}$ (~2e-13) to ~1e-16 of the state
    scale, so the variances stay positive (the gains keep a relative error of order
    1e-16/2e-13 there, which the module docstring's floor makes harmless). The recursion
    becomes stationary within 14 (2nd order, cutoff/row rate 0.02) to a few thousand rows
    (6th order, 0.005, with the floor); from there the last gain is repeated.
    """
    nq = A.shape[0]
    noise = _noise_factor(k, M, floor)
    gains = np.empty((rows, nq))
    var = np.empty(rows)
    S = np.zeros((nq, nq))
    n = 0
    while n < rows:
        pre = np.block([[(c @ S)[None, :], noise[:1]], [A @ S, noise[1:]]])
        L = np.linalg.qr(pre.T, mode="r").T  # lower triangular, L L^T = pre pre^T
        L = L * np.where(np.diag(L) < 0, -1.0, 1.0)[None, :]
        root = L[0, 0]
        K = L[1:, 0] / root
        s = root**2
        gains[n] = K
        var[n] = s
        S = L[1:, 1:]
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


def _whitening_energy(A, c, gains, var) -> float:
    r"""$\lVert W\rVert_F^2 = \mathrm{tr}\,C^{-1}$ of the whitening matrix $W$ the gains define.

    Row $n$ of $W$: $w_n = (r_n - c\hat q_n)/\sqrt{s_n}$ with
    $\hat q_{n+1} = F_n\hat q_n + K_nr_n$, $F_n = A - K_nc$, so
    $\lVert W_{n,:}\rVert^2 = (1 + cG_nc^\top)/s_n$, $G_{n+1} = F_nG_nF_n^\top + K_nK_n^\top$,
    $G_0 = 0$. Once gains and $G$ are stationary the remaining rows are equal.
    """
    rows, nq = gains.shape
    G = np.zeros((nq, nq))
    total = 0.0
    prev = None
    for n in range(rows):
        e = (1.0 + float(c @ G @ c)) / var[n]
        total += e
        if (
            prev is not None
            and n > 1
            and np.array_equal(gains[n], gains[n - 1])
            and abs(e - prev) <= _CONVERGED_RTOL * e
        ):
            return total + e * (rows - n - 1)
        prev = e
        F = A - np.outer(gains[n], c)
        G = F @ G @ F.T + np.outer(gains[n], gains[n])
    return total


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
    - `variances`: innovation variance $s_n$ per row, per unit $\sigma^2$.
    - `floor`: the white row noise of the model, in units of $\sigma$ (module
      docstring); 0 for the exact LPF noise.
    - `effective_rows`: $N_\mathrm{eff} = \mathrm{tr}(C_\kappa^{-1}C)$ per channel (the
      expected $\sum w^2/\sigma^2$ of one channel's pure LPF noise); `None` for the
      number of rows (exact when `floor` is 0).
    """

    A: Float[Array, "q q"]
    c: Float[Array, " q"]
    gains: Float[Array, "rows q"]
    inv_std: Float[Array, " rows"]
    # Numbers as data, not static fields: the exact and a floored whitener of one
    # configuration then share a fit's compiled programs.
    log_var_sum: Float[Array, ""]
    floor: Float[Array, ""]
    effective_rows: Float[Array, ""]

    def __init__(self, A, c, gains, variances, floor: float = 0.0, effective_rows=None):
        variances = np.asarray(variances, dtype=np.float64)
        if not np.all(variances > 0):
            raise ValueError("RowNoiseWhitener: innovation variances must be positive")
        self.A = jnp.asarray(A)
        self.c = jnp.asarray(c)
        self.gains = jnp.asarray(gains)
        self.inv_std = jnp.asarray(1.0 / np.sqrt(variances))
        self.log_var_sum = jnp.asarray(np.sum(np.log(variances)))
        self.floor = jnp.asarray(float(floor))
        rows = variances.shape[0]
        self.effective_rows = jnp.asarray(float(rows if effective_rows is None else effective_rows))

    @classmethod
    def from_config(cls, config: SweepConfig, floor: float = 0.0) -> RowNoiseWhitener:
        r"""The whitener of the rows `config` records (LPF, decimation, row count).

        **Arguments:**

        - `config`: the sweep configuration.
        - `floor`: standard deviation of white noise added to every row of the model, in
          units of the ADC $\sigma$ (default 0: the exact LPF noise, whose likelihood
          is exact; `FIT_FLOOR` bounds the amplification of round-off and of
          sub-noise perturbations, see the module docstring).
        """
        if not (math.isfinite(floor) and floor >= 0):
            raise ValueError(f"floor must be finite and >= 0, got {floor}")
        A, c, k, M = _state_space(config)
        gains, var = _kalman_gains(A, c, k, M, config.n_rows, floor)
        n_eff = None
        if floor > 0:
            n_eff = config.n_rows - floor**2 * _whitening_energy(A, c, gains, var)
        return cls(A, c, gains, var, floor, n_eff)

    def rms_gain(self) -> float:
        r"""Root-mean-square gain of the whitening, $\sqrt{\mathrm{tr}\,C^{-1}/N}$ per unit
        $\sigma$: how much it amplifies a perturbation spread over all frequencies (e.g.
        the model's round-off). Infinite where the recursion is not stable."""
        variances = 1.0 / np.asarray(self.inv_std) ** 2
        with np.errstate(over="ignore", invalid="ignore"):  # an unstable recursion: inf
            energy = _whitening_energy(
                np.asarray(self.A), np.asarray(self.c), np.asarray(self.gains), variances
            )
        return math.sqrt(energy / self.n_rows) if math.isfinite(energy) else math.inf

    def degrees_of_freedom(self, n_channels: int = 2, n_params: int = 0) -> Float[Array, ""]:
        r"""Expected $\sum w^2/\sigma^2$ of a fit's whitened residual: $N_\mathrm{eff}$ per
        channel, less the fitted parameters. Equal to the entry count less `n_params`
        without a floor."""
        return n_channels * self.effective_rows - n_params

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
        r"""Inverse of `whiten` (returned as numpy): residual rows whose innovations are
        `white_rows`.

        $r_n = \sqrt{s_n}\,w_n + c\cdot\hat q_n$, $\hat q_{n+1} = A\hat q_n + K_n\sqrt{s_n}\,w_n$.
        Recovers the raw residual from a whitened one without evaluating the model again.
        A jitted `lax.scan` like `whiten` (a Python loop over the rows cost 0.2–0.5 s on
        the bundled chirp's 20 000 rows).
        """
        w = np.asarray(white_rows, dtype=np.float64)
        return np.asarray(_color_rows(self, jnp.asarray(w)))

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

        $\hat\sigma^2 = \sum w^2/(N_\mathrm{eff} - p)$ over all channels, with
        $N_\mathrm{eff}$ the effective entry count (`degrees_of_freedom`; the number of
        entries without a floor) and `n_params` fitted.
        """
        w = self.whiten(residual_rows)
        n_channels = w.size // self.n_rows
        return jnp.sqrt(jnp.sum(w**2) / self.degrees_of_freedom(n_channels, n_params))


def row_noise_covariance(config: SweepConfig, rows: int, floor: float = 0.0) -> np.ndarray:
    r"""Dense covariance of the first `rows` noise rows of one channel, per unit ADC σ².

    The independent oracle for `RowNoiseWhitener`: built directly from the block filter,
    $\mathrm{Cov}(y_m, y_n)$ with the noise of every block written out, $O(\text{rows}^2)$,
    plus `floor`² on the diagonal (the white row noise of `RowNoiseWhitener.from_config`).
    """
    bf = config.lpf_blocks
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
    return 0.5 * flat @ flat.T + floor**2 * np.eye(rows)


@eqx.filter_jit
def whiten_rows(whitener: RowNoiseWhitener, rows):
    """`whitener.whiten(rows)`, compiled once per whitener structure and row shape."""
    return whitener.whiten(rows)


@eqx.filter_jit
def _color_rows(whitener: RowNoiseWhitener, white):
    """`RowNoiseWhitener.color` as a scan over rows, any trailing shape."""
    flat = white.reshape(white.shape[0], -1)
    std = 1.0 / whitener.inv_std

    def step(q, xs):
        w_n, K_n, s_n = xs
        e = s_n * w_n
        out = e + whitener.c @ q
        return whitener.A @ q + K_n[:, None] * e[None, :], out

    q0 = jnp.zeros((whitener.A.shape[0], flat.shape[1]), flat.dtype)
    _, out = jax.lax.scan(step, q0, (flat, whitener.gains, std))
    return out.reshape(white.shape)
