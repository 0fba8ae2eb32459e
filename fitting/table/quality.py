r"""The quality verdict of a table fit, and the std widened when the residual is not white.

`assess(f, J, r, cov, n_params)` returns the widened covariance and a `TableQuality`
(an `AbstractQuality`; docs/design.md, "Lab tables: quality"). The noise reference is the spread of
repeated frequencies where the table has them, else the residual's point-to-point
scatter (second differences in frequency order, which a smooth misfit does not reach);
`chi2_dof` is the residual's variance over it. The std are widened by a Newey–West
(HAC) covariance in frequency order, Bartlett kernel, bandwidth by Andrews' AR(1) rule,
$L = 1.1447\,(\alpha N)^{1/3}$, $\alpha = 4\rho^2/(1-\rho)^4$, whenever the lag-1
correlation exceeds $4/\sqrt{2N}$ or `chi2_dof` exceeds its 0.1 % point; each std is the
larger of the iid and the HAC one, without a cap.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import scipy.stats

from ..interfaces import AbstractQuality

__all__ = ["TableQuality", "assess", "point_noise"]

CHI2_ALPHA = 1e-3
"""A `chi2_dof` above its upper `CHI2_ALPHA` point says the residual exceeds the noise."""


@dataclass(frozen=True)
class TableQuality(AbstractQuality):
    """The verdict of a table fit: the noise reference, the residual's correlation, flags.

    **Arguments:**

    - `flags`: `"correlated-residual"`, `"residual-exceeds-noise"` (empty: not widened).
    - `sigma_residual`: the residual's σ per real component; `sigma_reference`,
      `reference` (how it was found), `reference_dof`: the noise reference.
    - `chi2_dof`, `chi2_limit`: their variance ratio and its 0.1 % point.
    - `lag1_correlation`, `lag1_limit`: the residual's lag-1 correlation in frequency order.
    - `bandwidth`: the Newey–West bandwidth (0 when not widened).
    - `std_inflation`: the largest widening of f, Q and gain; `std_inflation_by_parameter`
      each reported quantity's.
    - `modes_test`: the record of the test for one more mode, when one was run.
    """

    flags: tuple[str, ...]
    sigma_residual: float
    sigma_reference: float
    reference: str
    reference_dof: int
    chi2_dof: float
    chi2_limit: float
    lag1_correlation: float
    lag1_limit: float
    bandwidth: int
    std_inflation: float = 1.0
    std_inflation_by_parameter: dict = field(default_factory=dict)
    modes_test: dict | None = None

    @property
    def widened(self) -> bool:
        return bool(self.flags)

    @property
    def widening_reason(self) -> str:
        return ", ".join(self.flags)

    def summary(self) -> str:
        verdict = (
            f"std widened ×{self.std_inflation:.3g} ({self.widening_reason})"
            if self.widened
            else "std not widened"
        )
        return (
            f"quality: χ²/dof = {self.chi2_dof:.4g} against the noise of the {self.reference} "
            f"(limit {self.chi2_limit:.3g}); lag-1 correlation {self.lag1_correlation:.3f} in "
            f"frequency order (limit {self.lag1_limit:.3f}); {verdict}"
        )

    def notes(self) -> tuple[str, ...]:
        # The table fit writes its remarks on drift and widening into the result's notes.
        return ()

    def to_json(self) -> dict:
        """The `quality` block of a table's `gyrojax-fit/1`."""
        flags = list(self.flags)
        out = {
            "verdict": "widened" if flags else "ok",
            "flags": flags,
            "noise": {
                "sigma_residual": self.sigma_residual,
                "sigma_reference": self.sigma_reference,
                "reference": self.reference,
                "reference_dof": self.reference_dof,
                "chi2_dof": self.chi2_dof,
                "chi2_limit": self.chi2_limit,
            },
            "lag1_correlation": self.lag1_correlation,
            "lag1_limit": self.lag1_limit,
            "widening": {
                "method": "Newey-West (HAC) in frequency order, Bartlett kernel, Andrews AR(1) "
                "bandwidth; each std the larger of the iid and the HAC one"
                if flags
                else "none",
                "bandwidth": self.bandwidth if flags else 0,
            },
            "std_inflation": self.std_inflation,
            "std_inflation_by_parameter": dict(self.std_inflation_by_parameter),
        }
        if self.modes_test is not None:
            out["modes_test"] = self.modes_test
        return out


def point_noise(f: np.ndarray, res: np.ndarray):
    """`(sigma, dof, how)`: the per-component noise from repeated frequencies (their
    pooled spread) or, without repeats, from second differences of the residual in
    frequency order ($\\mathrm{Var}\\,\\Delta^2 r = 6\\sigma^2$ for white noise)."""
    fu, inv, counts = np.unique(f, return_inverse=True, return_counts=True)
    if np.sum(counts - 1) >= 3:
        mean = np.zeros(fu.size, dtype=np.complex128)
        np.add.at(mean, inv, res)
        mean /= counts
        dev = res - mean[inv]
        dof = 2 * int(np.sum(counts - 1))
        return math.sqrt(float(np.sum(np.abs(dev) ** 2)) / dof), dof, "repeated frequencies"
    if res.size < 5:
        return float("nan"), 0, "none"
    d2 = res[2:] - 2.0 * res[1:-1] + res[:-2]
    dof = 2 * int(d2.size)
    return math.sqrt(float(np.sum(np.abs(d2) ** 2)) / (6.0 * dof)), dof, "second differences"


def _lag1(r: np.ndarray) -> float:
    den = float(np.sum(np.abs(r) ** 2))
    if r.size < 2 or not den > 0:
        return 0.0
    return float(np.sum((np.conj(r[:-1]) * r[1:]).real)) / den


def hac_covariance(J: np.ndarray, r: np.ndarray, n_points: int, bandwidth: int) -> np.ndarray:
    """Newey–West $(J^\\top J)^{-1} S (J^\\top J)^{-1}$, scores per frequency point
    (real and imaginary rows together), Bartlett weights $1 - l/(L+1)$."""
    g = J[:n_points] * r[:n_points, None] + J[n_points:] * r[n_points:, None]
    S = g.T @ g
    for lag in range(1, bandwidth + 1):
        w = 1.0 - lag / (bandwidth + 1.0)
        G = g[lag:].T @ g[:-lag]
        S += w * (G + G.T)
    inv = np.linalg.pinv(J.T @ J)
    return inv @ S @ inv * (J.shape[0] / (J.shape[0] - J.shape[1]))


def assess(f, J, r, cov_theta, n_params: int, clip: float = float("inf")):
    """`(cov_widened_theta, quality, inflation)` for the fit in frequency order (`f` sorted, `r` the
    $2N$ real residuals, `J` their Jacobian, `cov_theta` the iid covariance; residuals
    beyond `clip` are shortened to it for the correlation, as outliers)."""
    n = f.size
    res = r[:n] + 1j * r[n:]
    sigma = math.sqrt(float(r @ r) / max(2 * n - n_params, 1))
    noise, noise_dof, how = point_noise(f, res)
    chi2 = (sigma / noise) ** 2 if noise > 0 else float("nan")
    chi2_limit = (
        float(scipy.stats.f.ppf(1.0 - CHI2_ALPHA, max(2 * n - n_params, 1), noise_dof))
        if noise_dof > 0
        else float("inf")
    )
    mag = np.abs(res)
    with np.errstate(invalid="ignore", divide="ignore"):
        rho = _lag1(res * np.where(mag > clip, clip / mag, 1.0))
    rho_limit = 4.0 / math.sqrt(2 * n)
    flags = []
    if rho > rho_limit:
        flags.append("correlated-residual")
    if math.isfinite(chi2) and chi2 > chi2_limit:
        flags.append("residual-exceeds-noise")
    rho_c = min(max(rho, 0.0), 0.97)
    alpha = 4.0 * rho_c**2 / (1.0 - rho_c) ** 4
    bandwidth = int(min(max(math.ceil(1.1447 * (alpha * n) ** (1.0 / 3.0)), 1), n // 2))
    inflation = {}
    cov_w = cov_theta
    if flags:
        hac = hac_covariance(J, r, n, bandwidth)
        d_iid = np.sqrt(np.clip(np.diag(cov_theta), 0.0, None))
        d_hac = np.sqrt(np.clip(np.diag(hac), 0.0, None))
        with np.errstate(invalid="ignore", divide="ignore"):
            k = np.where(d_hac > d_iid, d_hac / d_iid, 1.0)
        k = np.where(np.isfinite(k), k, 1.0)
        # Correlations from the HAC covariance, each std the larger of the two.
        with np.errstate(invalid="ignore", divide="ignore"):
            corr = hac / np.outer(d_hac, d_hac)
        s = d_iid * k
        cov_w = corr * np.outer(s, s)
        cov_w = np.where(np.isfinite(cov_w), cov_w, cov_theta)
        inflation = k
    quality = TableQuality(
        flags=tuple(flags),
        sigma_residual=sigma,
        sigma_reference=noise,
        reference=how,
        reference_dof=noise_dof,
        chi2_dof=chi2,
        chi2_limit=chi2_limit,
        lag1_correlation=rho,
        lag1_limit=rho_limit,
        bandwidth=bandwidth,
    )
    return cov_w, quality, inflation
