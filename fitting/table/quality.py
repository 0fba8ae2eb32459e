r"""The quality verdict of a table fit, and the std widened when the residual is not white.

`assess(f, J, r, cov, n_params)` returns the iid and widened covariances and a
`TableQuality` (an `AbstractQuality`; docs/design.md, "Lab tables: quality"). Repeated
frequencies are repeated measurements: their spread is the noise reference (else the
residual's second differences in frequency order, which a smooth misfit does not reach),
the residual of their means the fit's. Widened, when the lag-1 correlation (over the
means, frequency order) exceeds $4/\sqrt{2M}$ or `chi2_dof` its 0.1 % point: a Newey–West
(HAC) covariance, Bartlett kernel, Andrews' AR(1) bandwidth, and for a residual above the
noise (a deterministic misfit) the bias bound $\sqrt{1 + pE/\hat\sigma^2}$ of
`fitting.quality.discrepancy_inflation` on the iid std; each std the largest, no cap.
Also the fit's residual diagnostics: departures from the neighbours' median (spikes),
lag-1 correlation, and the notes that report them.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field

import numpy as np
import scipy.stats

from ..covariance import robust_sigma
from ..interfaces import AbstractQuality

__all__ = ["TableQuality", "assess", "point_noise"]

CHI2_ALPHA = 1e-3
"""A `chi2_dof` above its upper `CHI2_ALPHA` point says the residual exceeds the noise."""


@dataclass(frozen=True)
class TableQuality(AbstractQuality):
    """The verdict of a table fit: the noise reference, the residual's correlation, flags.

    **Arguments:**

    - `flags`: `"correlated-residual"`, `"residual-exceeds-noise"` (empty: not widened).
    - `sigma_residual`: the residual's σ per real component (the table's unit); `sigma_reference`,
      `reference` (how it was found), `reference_dof`: the noise reference.
    - `chi2_dof`, `chi2_limit`: their variance ratio and its 0.1 % point.
    - `lag1_correlation`, `lag1_limit`: the residual's lag-1 correlation in frequency order.
    - `bandwidth`: the Newey–West bandwidth (0 when not widened).
    - `std_inflation`: the largest widening of f, Q and gain; `std_inflation_by_parameter`
      each reported quantity's.
    - `modes_test`: the record of the test for one more mode, when one was run.
    - `bias_bound`: the factor $\\sqrt{1 + pE/\\hat\\sigma^2}$ on the iid std of a residual
      above the noise (1 when not applied).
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
    bias_bound: float = 1.0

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
                "bandwidth; above the noise also the bias bound sqrt(1 + p E / sigma^2) on the "
                "iid std (E the residual's lag-1 autocovariance sum); each std the largest"
                if flags
                else "none",
                "bandwidth": self.bandwidth if flags else 0,
                "bias_bound": self.bias_bound,
            },
            "std_inflation": self.std_inflation,
            "std_inflation_by_parameter": dict(self.std_inflation_by_parameter),
        }
        if self.modes_test is not None:
            out["modes_test"] = self.modes_test
        return out


def _groups(f: np.ndarray):
    """`(inv, counts)` of the distinct frequencies of `f` (sorted: groups are contiguous)."""
    _, inv, counts = np.unique(f, return_inverse=True, return_counts=True)
    return inv, counts


def _has_repeats(counts: np.ndarray) -> bool:
    return int(np.sum(counts - 1)) >= 3


def point_noise(f: np.ndarray, res: np.ndarray):
    """`(sigma, dof, how)`: the per-component noise from repeated frequencies (their
    pooled spread, the pure error) or, without repeats, from second differences of the
    residual in frequency order ($\\mathrm{Var}\\,\\Delta^2 r = 6\\sigma^2$ for white noise)."""
    inv, counts = _groups(f)
    if _has_repeats(counts):
        mean = _group_mean(res, inv, counts)
        dev = res - mean[inv]
        dof = 2 * int(np.sum(counts - 1))
        return math.sqrt(float(np.sum(np.abs(dev) ** 2)) / dof), dof, "repeated frequencies"
    if res.size < 5:
        return float("nan"), 0, "none"
    d2 = res[2:] - 2.0 * res[1:-1] + res[:-2]
    dof = 2 * int(d2.size)
    return math.sqrt(float(np.sum(np.abs(d2) ** 2)) / (6.0 * dof)), dof, "second differences"


def _group_mean(res: np.ndarray, inv: np.ndarray, counts: np.ndarray) -> np.ndarray:
    mean = np.zeros(counts.size, dtype=np.complex128)
    np.add.at(mean, inv, res)
    return mean / counts


def _lag1(r: np.ndarray) -> float:
    den = float(np.sum(np.abs(r) ** 2))
    if r.size < 2 or not den > 0:
        return 0.0
    return float(np.sum((np.conj(r[:-1]) * r[1:]).real)) / den


def hac_covariance(
    J: np.ndarray, r: np.ndarray, n_points: int, bandwidth: int, groups=None
) -> np.ndarray:
    """Newey–West $(J^\\top J)^{-1} S (J^\\top J)^{-1}$, scores per frequency (real and
    imaginary rows together, repeats of a frequency summed: one cluster), Bartlett weights
    $1 - l/(L+1)$; `groups` is `np.unique(f, return_inverse=True)[1]` (None: no repeats)."""
    g = J[:n_points] * r[:n_points, None] + J[n_points:] * r[n_points:, None]
    if groups is not None:
        gc = np.zeros((int(groups.max()) + 1, g.shape[1]))
        np.add.at(gc, groups, g)
        g = gc
    S = g.T @ g
    for lag in range(1, bandwidth + 1):
        w = 1.0 - lag / (bandwidth + 1.0)
        G = g[lag:].T @ g[:-lag]
        S += w * (G + G.T)
    inv = np.linalg.pinv(J.T @ J)
    m = 2 * g.shape[0]  # entries: two per cluster
    return inv @ S @ inv * (m / max(m - J.shape[1], 1))


def assess(f, J, r, cov_theta, n_params: int, clip: float = float("inf")):
    """`(cov_widened_theta, quality, inflation)` for the fit in frequency order (`f` sorted, `r` the
    $2N$ real residuals, `J` their Jacobian, `cov_theta` the iid covariance; residuals
    beyond `clip` are shortened to it for the correlation, as outliers).

    Repeated frequencies are repeated measurements, not new points: their spread is the
    noise (pure error), the fit's residual variance is that of the frequency means
    (lack of fit, $\\sum_i n_i |\\bar r_i|^2/(2M - p)$ over the $M$ distinct frequencies;
    it sets the iid std), and the correlation and HAC run over the means in frequency order."""
    n = f.size
    res = r[:n] + 1j * r[n:]
    sigma = math.sqrt(float(r @ r) / max(2 * n - n_params, 1))
    noise, noise_dof, how = point_noise(f, res)
    inv, counts = _groups(f)
    repeats = _has_repeats(counts)
    m = counts.size
    mag = np.abs(res)
    with np.errstate(invalid="ignore", divide="ignore"):
        clipped = res * np.where(mag > clip, clip / mag, 1.0)
    if repeats:
        lof_dof = max(2 * m - n_params, 1)
        sigma_means = math.sqrt(
            float(np.sum(counts * np.abs(_group_mean(res, inv, counts)) ** 2)) / lof_dof
        )
        # The iid covariance with the variance of the means (unbiased for independent
        # repeats; for repeats that share an error, the one that error leaves).
        if sigma > 0:
            cov_theta = cov_theta * (sigma_means / sigma) ** 2
        chi2 = (sigma_means / noise) ** 2 if noise > 0 else float("inf")
        ordered = np.sqrt(counts) * _group_mean(clipped, inv, counts)
        sigma_fit = sigma_means
    else:
        lof_dof = max(2 * n - n_params, 1)
        chi2 = (sigma / noise) ** 2 if noise > 0 else float("nan")
        ordered = clipped
        sigma_fit = sigma
    rho = _lag1(ordered)
    # The misfit's energy left in the residual: its lag-1 autocovariance sum (white noise
    # gives 0 on average), as `fitting.quality.coloured_energy` reads a sweep's.
    energy = max(0.0, float(np.sum((np.conj(ordered[:-1]) * ordered[1:]).real)))
    chi2_limit = (
        float(scipy.stats.f.ppf(1.0 - CHI2_ALPHA, lof_dof, noise_dof))
        if noise_dof > 0
        else float("inf")
    )
    rho_limit = 4.0 / math.sqrt(2 * m)
    flags = []
    if rho > rho_limit:
        flags.append("correlated-residual")
    if (math.isfinite(chi2) or repeats) and chi2 > chi2_limit:
        flags.append("residual-exceeds-noise")
    rho_c = min(max(rho, 0.0), 0.97)
    alpha = 4.0 * rho_c**2 / (1.0 - rho_c) ** 4
    bandwidth = int(min(max(math.ceil(1.1447 * (alpha * m) ** (1.0 / 3.0)), 1), m // 2))
    inflation = {}
    cov_w = cov_theta
    bound = 1.0
    if flags:
        hac = hac_covariance(J, r, n, bandwidth, inv if repeats else None)
        d_iid = np.sqrt(np.clip(np.diag(cov_theta), 0.0, None))
        # Above the noise, the misfit is deterministic: the bias bound of
        # `fitting.quality.discrepancy_inflation` (kappa = p) on the iid std, or the HAC
        # std (correlated noise of short memory): the larger.
        if "residual-exceeds-noise" in flags and sigma_fit > 0:
            bound = math.sqrt(1.0 + n_params * energy / sigma_fit**2)
        d_sandwich = np.sqrt(np.clip(np.diag(hac), 0.0, None))
        d_hac = np.maximum(d_sandwich, bound * d_iid)
        with np.errstate(invalid="ignore", divide="ignore"):
            k = np.where(d_hac > d_iid, d_hac / d_iid, 1.0)
        k = np.where(np.isfinite(k), k, 1.0)
        # Correlations from the HAC covariance, each std the larger of the two.
        with np.errstate(invalid="ignore", divide="ignore"):
            corr = hac / np.outer(d_sandwich, d_sandwich)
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
        bias_bound=bound,
    )
    return cov_theta, cov_w, quality, inflation


# --- the residual's diagnostics in the fit's notes (`fitting.table.fit`) -----------


def _local_departure(res: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """Each residual (in frequency order) less the median of its four neighbours, per
    real component, mirrored at the ends, the points `out` left out of the medians: near 0
    where the residual is smooth (a line or a gentle curve across five points), the spike
    itself at an isolated spike."""
    n = res.size
    if n < 5:
        return res
    j = np.abs(np.arange(n)[:, None] + np.array([-2, -1, 1, 2]))
    j = np.where(j > n - 1, 2 * (n - 1) - j, j)
    re, im = res.real.copy(), res.imag.copy()
    if out is not None:
        re[out], im[out] = np.nan, np.nan
    with warnings.catch_warnings():  # all four neighbours out: no median, no flag
        warnings.simplefilter("ignore", RuntimeWarning)
        d = (res.real - np.nanmedian(re[j], axis=1)) + 1j * (res.imag - np.nanmedian(im[j], axis=1))
    return np.where(np.isfinite(d), d, 0.0)


LOCAL_WINDOW = 8
"""The departures from the neighbours' median are read against their robust scale over
this many points either side (as well as the whole table's): a steep smooth residual
leaves departures of its own curvature all along it, a spike stands out of them."""


def _local_scale(d: np.ndarray) -> np.ndarray:
    """`robust_sigma` of the real components of `d` within `LOCAL_WINDOW` points of each."""
    n, w = d.size, LOCAL_WINDOW
    if n < 2 * w + 1:
        return np.full(n, robust_sigma(np.r_[d.real, d.imag]))
    j = np.abs(np.arange(n)[:, None] + np.arange(-w, w + 1))
    j = np.where(j > n - 1, 2 * (n - 1) - j, j)
    return robust_sigma(np.concatenate([d.real[j], d.imag[j]], axis=1), axis=1)


def _clip(r: np.ndarray, limit: float) -> np.ndarray:
    if not limit > 0:
        return r
    mag = np.abs(r)
    with np.errstate(invalid="ignore", divide="ignore"):
        factor = np.where(mag > limit, limit / mag, 1.0)
    return r * factor


def _drift_notes(rho_rows, rho_freq, limit, monotone, quality) -> list[str]:
    widened = _widened(quality) if quality.widened else "the std are not widened"

    def stat(rho, order):
        return f"lag-1 correlation {rho:.2f} in {order} order, above the {limit:.2f} of iid noise"

    rows_hi, freq_hi = rho_rows > limit, rho_freq > limit
    if monotone and rows_hi:
        return [
            f"the residuals are correlated from one row to the next ({stat(rho_rows, 'row')}): "
            f"drift between points or a model that does not describe the table; {widened}"
        ]
    notes = []
    if rows_hi:
        notes.append(
            f"the residuals are correlated in acquisition order ({stat(rho_rows, 'row')}): "
            f"drift between points; {widened}"
        )
    if freq_hi:
        notes.append(
            f"the residuals are correlated in frequency order ({stat(rho_freq, 'frequency')})"
            f": the model does not describe the table (a second mode nearby, a background "
            f"that is not constant, a peak bent by a nonlinearity?); {widened}"
        )
    return notes


def _level_notes(quality) -> list[str]:
    """The note of a residual above its noise reference (`residual-exceeds-noise`)."""
    if "residual-exceeds-noise" not in quality.flags:
        return []
    q = quality
    what = (
        "the means of the repeated frequencies scatter about the model by more than the "
        "repeats scatter about their means (lack of fit)"
        if q.reference == "repeated frequencies"
        else "the residual exceeds the point-to-point scatter of the table (second "
        "differences in frequency order, which a smooth misfit does not reach)"
    )
    return [
        f"{what}: chi2/dof = {q.chi2_dof:.4g} above its {100 * (1 - CHI2_ALPHA):g} % point "
        f"{q.chi2_limit:.3g}; {_widened(q)}"
    ]


def _widened(quality) -> str:
    return (
        f"every std is widened ×{quality.std_inflation:.3g} (f, Q, gain: the largest; "
        f"{_widening_method(quality)}, the unwidened std kept as std_unwidened)"
    )


def _widening_method(quality) -> str:
    if quality.bias_bound > 1.0:
        return (
            f"the larger of Newey–West in frequency order and the bias bound of a misfit above "
            f"the noise, ×{quality.bias_bound:.3g} on the iid std"
        )
    return "Newey–West in frequency order"
