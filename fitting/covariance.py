r"""The covariance and robust scale every fit shares: one of each.

`normal_inverse(J)` is $(J^\top J)^{-1}$ through the QR factor (rank deficiency: infinite;
non-finite: NaN), `covariance_from_jacobian` the Gauss–Newton covariance
$\hat\sigma^2(J^\top J)^{-1}$, and `robust_sigma` the normal-consistent MAD scale
(`MAD_TO_SIGMA`). docs/design.md §11.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "MAD_TO_SIGMA",
    "RANK_TOLERANCE",
    "covariance_from_jacobian",
    "normal_inverse",
    "robust_sigma",
]

MAD_TO_SIGMA = 1.482602218505602
"""$1/\\Phi^{-1}(3/4)$: the median absolute deviation of a normal sample times this is its σ."""

RANK_TOLERANCE = 1e-13
"""A diagonal of $R$ (of $J = QR$) below this fraction of the largest is rank deficiency:
some combination of the parameters is not identified (an infinite covariance)."""


def robust_sigma(x, axis=None):
    """`MAD_TO_SIGMA` × the median absolute deviation from the median (along `axis`)."""
    x = np.asarray(x, dtype=np.float64)
    med = np.median(x, axis=axis, keepdims=True)
    mad = np.median(np.abs(x - med), axis=axis)
    return MAD_TO_SIGMA * (float(mad) if axis is None else mad)


def normal_inverse(jacobian) -> np.ndarray:
    r"""$(J^\top J)^{-1}$ through the QR factor of $J$ (never forming $J^\top J$, which
    squares the condition number); infinite where $J$ is rank-deficient, NaN where it is
    not finite."""
    J = np.asarray(jacobian, dtype=np.float64)
    p = J.shape[1]
    if not np.all(np.isfinite(J)):
        return np.full((p, p), np.nan)
    _, R = np.linalg.qr(J)
    d = np.abs(np.diag(R))
    if d.min() <= RANK_TOLERANCE * d.max():
        return np.full((p, p), np.inf)
    rinv = np.linalg.solve(R, np.eye(p))
    return rinv @ rinv.T


def covariance_from_jacobian(jacobian, residual, n_params: int | None = None, n_effective=None):
    r"""Gauss–Newton covariance $\hat\sigma^2 (J^\top J)^{-1}$, $\hat\sigma^2 = r^\top r/(N-p)$.

    Exact for a linear Gaussian model whose residuals are independent with a common
    variance, which is what whitening makes of the recording's rows. A rank-deficient
    Jacobian gives an infinite covariance, a non-finite one NaN (the checks refuse both).

    **Arguments:**

    - `jacobian`, `residual`: whitened, at the solution.
    - `n_params`: fitted parameters $p$ (default: the Jacobian's columns).
    - `n_effective`: the expected $r^\top r/\sigma^2$ of pure noise, $N$ (default: the
      number of residual entries). A whitener with a floor
      (`fitting.whitening.RowNoiseWhitener.degrees_of_freedom`) has fewer.

    **Returns:** `(covariance, sigma_hat)`.
    """
    J = np.asarray(jacobian, dtype=np.float64)
    r = np.asarray(residual, dtype=np.float64)
    p = J.shape[1] if n_params is None else n_params
    n = r.size if n_effective is None else float(n_effective)
    sigma2 = float(r @ r) / (n - p)
    if not np.isfinite(sigma2):
        return np.full((J.shape[1], J.shape[1]), np.nan), float("nan")
    return sigma2 * normal_inverse(J), float(np.sqrt(sigma2))
