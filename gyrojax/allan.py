r"""Overlapping Allan deviation of a rate record and the figures read off it (IEEE 952).

The deviation is `allantools.oadev`, with χ² intervals at Greenhall's equivalent degrees
of freedom for a stated power-law noise type (frequency-PSD exponent α; white rate noise
α = 0 is the default); ARW is the −½ line read at τ = 1 s, bias instability the Allan
floor / 0.664. `fit_noise_terms` fits the IEEE 952 terms Q, N, B, K, R to the Allan
variance by non-negative least squares with a model of the points' covariance.

Public names: `overlapping_adev`, `AllanDeviation`, `allan_deviation`, `greenhall_edf`,
`chi2_interval`, `octave_taus`, `angle_random_walk`, `bias_instability`,
`noise_figures`, `avar_basis`, `avar_covariance_model`, `fit_noise_terms`,
`NoiseTermsFit`, `NOISE_TERMS`, `BIAS_INSTABILITY_FACTOR`.

docs/design.md §16: the estimator, its intervals, unit conversions and the terms' fit.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import allantools
import numpy as np
from allantools.ci import edf_greenhall_simple

BIAS_INSTABILITY_FACTOR = math.sqrt(2.0 * math.log(2.0) / math.pi)
"""$\\sqrt{2\\ln 2/\\pi} = 0.6643$: the Allan floor of flicker rate noise over its coefficient."""

ONE_SIGMA = math.erf(1.0 / math.sqrt(2.0))
"""0.6827, the coverage of ±1σ of a normal law: the default confidence of the intervals."""

STOP_RATIO = 4
"""Default grid stops at m = N/4 (Stable32's stop ratio for the overlapping ADEV)."""

_DEG_PER_S = {"deg/s": 1.0, "deg/h": 1.0 / 3600.0, "rad/s": 180.0 / math.pi}


def _deg_per_s(rate_unit: str) -> float:
    try:
        return _DEG_PER_S[rate_unit]
    except KeyError:
        raise ValueError(
            f"rate_unit must be one of {sorted(_DEG_PER_S)}, got {rate_unit!r}"
        ) from None


def octave_taus(n_samples: int, sample_period_s: float, per_octave: int = 4) -> np.ndarray:
    """Averaging times $m\\tau_0$, `per_octave` per factor of two, up to N/`STOP_RATIO`."""
    m_max = max(1, n_samples // STOP_RATIO)
    m = np.unique(np.round(2.0 ** np.arange(0.0, np.log2(m_max) + 1e-9, 1.0 / per_octave)))
    return m.astype(np.int64) * sample_period_s


def greenhall_edf(alpha: int | np.integer, m: int | np.integer, n_samples: int) -> float:
    """Greenhall's equivalent degrees of freedom of the overlapping ADEV at factor `m` of a
    rate record of `n_samples` (`n_samples` + 1 phase points), noise type `alpha`.

    `allantools.edf_greenhall` (Greenhall & Riley 2004, as in Stable32), except where it
    takes its case 2.1a (α ≤ 0, 3m ≤ 100): there it models the phase as averaged over
    τ0 (m' = m), which for a rate record, whose integral is sampled exactly, is off by
    +17 % at m = 1 and −11 % at m = 3..5 (white rate noise, checked by Monte Carlo and,
    at m = 1, against the exact 2n²/(3n − 1), n second differences). There the same basic
    sum is taken with m' = ∞ (`allantools.ci.edf_greenhall_simple`, Greenhall's eq. 13,
    over the n = N − 2m second differences), as `edf_greenhall` itself does for m > 33.
    """
    alpha, m = int(alpha), int(m)
    if alpha <= 0 and 3 * m <= 100:
        return float(edf_greenhall_simple(alpha, 2, m, m, math.inf, n_samples))
    return float(
        allantools.edf_greenhall(
            alpha=alpha, d=2, m=m, N=n_samples + 1, overlapping=True, modified=False
        )
    )


def chi2_interval(adev, m, n_samples: int, alpha=0, ci: float = ONE_SIGMA):
    """χ² interval (lo, hi) and edf (`greenhall_edf`) of overlapping ADEVs `adev` at
    factors `m` of a rate record of `n_samples`: NIST SP 1065 eq. (45) through
    `allantools.confidence_interval`. `alpha` the noise type (scalar or one per point),
    `ci` the two-sided confidence.
    """
    adev = np.atleast_1d(np.asarray(adev, dtype=np.float64))
    m = np.broadcast_to(np.asarray(m), adev.shape)
    alpha = np.broadcast_to(np.asarray(alpha), adev.shape)
    if not np.all(np.isin(alpha, (-2, -1, 0, 1, 2))):
        raise ValueError(f"alpha must be an integer in -2..2 (ADEV converges), got {alpha}")
    edf = np.array(
        [greenhall_edf(a, mi, n_samples) for a, mi in zip(alpha, m, strict=True)],
        dtype=np.float64,
    )
    bounds = [
        allantools.confidence_interval(dev=d, edf=e, ci=ci) for d, e in zip(adev, edf, strict=True)
    ]
    lo, hi = (np.array(b, dtype=np.float64) for b in zip(*bounds, strict=True))
    return lo, hi, edf


class AllanDeviation(NamedTuple):
    """`overlapping_adev`'s result: arrays over the averaging times actually used.

    `adev`, `lo`, `hi` are in the rate's unit; `lo`..`hi` is the χ² interval at confidence
    `ci` for noise type `alpha`, with `edf` its equivalent degrees of freedom; `m` the
    averaging factors, `n_terms` the number of second differences at each.
    """

    taus: np.ndarray
    adev: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    edf: np.ndarray
    m: np.ndarray
    n_terms: np.ndarray
    n_samples: int
    sample_rate_hz: float
    alpha: int
    ci: float


def overlapping_adev(
    rate, sample_rate_hz: float, taus=None, *, alpha=0, ci: float = ONE_SIGMA
) -> AllanDeviation:
    """Overlapping Allan deviation of a rate record, with χ² confidence intervals.

    **Arguments:**

    - `rate`: 1-D finite array, one rate sample per $1/f_s$ (any unit; the mean is removed).
    - `sample_rate_hz`: $f_s$.
    - `taus`: averaging times (s), rounded to whole multiples of $1/f_s$; those that leave
      fewer than 2 second differences are dropped. Default `octave_taus` (4 per octave up
      to a quarter of the record).
    - `alpha`: power-law noise type of the intervals: 0 white rate noise (default), −1
      flicker, −2 rate random walk, 1 flicker angle, 2 white angle (`chi2_interval` takes
      one per point, for a curve whose noise type changes along it).
    - `ci`: two-sided confidence of the intervals (default 0.683, "1σ").
    """
    y = np.asarray(rate, dtype=np.float64)
    if y.ndim != 1 or y.size < 3:
        raise ValueError(f"rate must be a 1-D record of at least 3 samples, got {y.shape}")
    if not np.all(np.isfinite(y)):
        raise ValueError("rate contains NaN or inf")
    if not sample_rate_hz > 0:
        raise ValueError(f"sample_rate_hz must be positive, got {sample_rate_hz}")
    if np.ndim(alpha) != 0:
        raise ValueError("alpha must be one noise type here (chi2_interval takes one per point)")
    n = y.size
    fs = float(sample_rate_hz)
    if taus is None:
        taus = octave_taus(n, 1.0 / fs)
    m = np.unique(np.round(np.asarray(taus, dtype=np.float64) * fs).astype(np.int64))
    keep = (m >= 1) & (n + 1 - 2 * m >= 2)
    if not np.any(keep):
        raise ValueError(f"no averaging time fits a record of {n} samples")
    m = m[keep]
    t, dev, _, ns = allantools.oadev(y, rate=fs, data_type="freq", taus=m / fs)
    lo, hi, edf = chi2_interval(dev, m, n, alpha, ci)
    return AllanDeviation(t, dev, lo, hi, edf, m, ns.astype(np.int64), n, fs, int(alpha), ci)


def _local_slopes(taus, adev, half_width: int = 2) -> np.ndarray:
    """d ln σ / d ln τ at each point: least squares over ±`half_width` grid neighbours."""
    x, z = np.log(taus), np.log(adev)
    s = np.empty(x.size)
    for i in range(x.size):
        j = slice(max(0, i - half_width), min(x.size, i + half_width + 1))
        xi = x[j] - x[j].mean()
        s[i] = np.dot(xi, z[j] - z[j].mean()) / np.dot(xi, xi) if xi.size > 1 else np.nan
    return s


def _check_positive(adev: AllanDeviation):
    if adev.taus.size < 2 or not np.all(adev.adev > 0):
        raise ValueError("need at least two averaging times with a nonzero deviation")


class AngleRandomWalk(NamedTuple):
    """`value` (°/√h) with a conservative ±1σ band `lo`..`hi`; `density` the −½ line at
    τ = 1 s in the rate's unit·√s (= rate unit/√Hz); `fit_taus` the points fitted and
    `ln_sd` the bound on the standard deviation of ln `value`."""

    value: float
    lo: float
    hi: float
    density: float
    fit_taus: np.ndarray
    ln_sd: float


def angle_random_walk(
    adev: AllanDeviation,
    *,
    rate_unit: str = "deg/s",
    fit_range: tuple[float, float] | None = None,
    slope_tol: float = 0.1,
) -> AngleRandomWalk:
    """Angle random walk: a line of slope −½ fitted to the white-rate-noise region of the
    log-log Allan curve, read at τ = 1 s (extrapolated if the region ends short of it).

    The region is `fit_range` (s, inclusive) if given, else the contiguous run of points
    at or below the curve's minimum whose local slope is within `slope_tol` of −½,
    the run with the most degrees of freedom. The intercept is the weighted mean of
    $\\ln\\hat\\sigma_i + \\tfrac12\\ln\\tau_i$ with weights $\\nu_i$ (white-FM edf), since
    $\\operatorname{Var}\\ln\\hat\\sigma \\approx 1/(2\\nu)$. The neighbouring overlapping
    estimates are correlated, so its standard deviation is bounded by the weighted mean
    of $1/\\sqrt{2\\nu_i}$ (Minkowski), not the independent-points formula: `ln_sd`.
    """
    _check_positive(adev)
    scale = _deg_per_s(rate_unit) * 60.0  # rate unit·√s → °/√h
    taus = adev.taus
    nu_white = _white_edf(adev)
    if fit_range is not None:
        sel = (taus >= fit_range[0]) & (taus <= fit_range[1])
        if not np.any(sel):
            raise ValueError(f"no averaging time in fit_range {fit_range}")
    else:
        slope = _local_slopes(taus, adev.adev)
        cand = (np.abs(slope + 0.5) <= slope_tol) & (taus <= taus[np.argmin(adev.adev)])
        if not np.any(cand):
            raise ValueError("no region of slope -1/2 (white rate noise) on the Allan curve")
        edges = np.flatnonzero(np.diff(np.concatenate([[0], cand.astype(int), [0]])))
        runs = [np.arange(a, b) for a, b in zip(edges[::2], edges[1::2], strict=True)]
        best = max(runs, key=lambda r: nu_white[r].sum())
        sel = np.zeros(taus.size, dtype=bool)
        sel[best] = True
    nu = nu_white[sel]
    ln_n = np.log(adev.adev[sel]) + 0.5 * np.log(taus[sel])
    ln_density = float(np.sum(nu * ln_n) / nu.sum())
    ln_sd = float(np.sum(nu / np.sqrt(2.0 * nu)) / nu.sum())
    density = math.exp(ln_density)
    value = density * scale
    return AngleRandomWalk(
        value, value * math.exp(-ln_sd), value * math.exp(ln_sd), density, taus[sel], ln_sd
    )


def _white_edf(adev: AllanDeviation) -> np.ndarray:
    if adev.alpha == 0:
        return adev.edf
    return chi2_interval(adev.adev, adev.m, adev.n_samples, 0, adev.ci)[2]


class BiasInstability(NamedTuple):
    """`value` (°/h) = `sigma_min`/0.664 with the χ² band `lo`..`hi` (flicker-FM edf, at
    the result's confidence); `sigma_min` (rate unit) at `tau_s`, where the log-log slope
    is `slope`."""

    value: float
    lo: float
    hi: float
    sigma_min: float
    tau_s: float
    slope: float


def bias_instability(
    adev: AllanDeviation,
    *,
    rate_unit: str = "deg/s",
    min_edf: float | int = 50.0,
    flat_tol: float = 0.25,
) -> BiasInstability:
    """Bias instability: the minimum of the Allan curve over 0.664 (IEEE 952).

    Only points with at least `min_edf` flicker-FM degrees of freedom (±10 % each at 50)
    take part: the minimum of many noisy long-τ points is biased low (on a flat floor
    reached over about a decade, by ≈4 % at 50 and ≈9 % at 20). The minimum must be flat:
    if the log-log slope there (least squares over ±¾ octave) is beyond ±`flat_tol` (the
    record ends while the curve still falls, or the minimum is a kink) none is read.
    """
    _check_positive(adev)
    scale = _deg_per_s(rate_unit) * 3600.0  # rate unit → °/h
    nu = chi2_interval(adev.adev, adev.m, adev.n_samples, -1, adev.ci)[2]
    ok = np.flatnonzero(nu >= min_edf)
    if ok.size == 0:
        raise ValueError(f"no averaging time has {min_edf} degrees of freedom")
    i = int(ok[np.argmin(adev.adev[ok])])
    slope = float(_local_slopes(adev.taus[ok], adev.adev[ok], 3)[np.searchsorted(ok, i)])
    if not abs(slope) <= flat_tol:
        raise ValueError(
            f"the Allan minimum at tau = {adev.taus[i]:g} s is not flat (slope {slope:.2f}): "
            "the record does not reach the bias-instability floor"
        )
    lo, hi, _ = chi2_interval(adev.adev[i], adev.m[i], adev.n_samples, -1, adev.ci)
    sigma = float(adev.adev[i])
    k = scale / BIAS_INSTABILITY_FACTOR
    return BiasInstability(
        sigma * k, float(lo[0]) * k, float(hi[0]) * k, sigma, float(adev.taus[i]), slope
    )


# --- the earlier interface (period in s, unit-free figures), kept for existing callers ---


def allan_deviation(rate, sample_period_s: float, taus=None):
    """`(taus, adev)` of `overlapping_adev(rate, 1/sample_period_s, taus)`."""
    r = overlapping_adev(rate, 1.0 / sample_period_s, taus)
    return r.taus, r.adev


class NoiseFigures(NamedTuple):
    """`arw`: the −½ line at τ = 1 s (rate unit·√s); `bias_instability`: min σ / 0.664
    (rate unit) and `bias_instability_tau_s` where the minimum lies."""

    arw: float
    bias_instability: float
    bias_instability_tau_s: float


def noise_figures(rate, sample_period_s: float) -> NoiseFigures:
    """ARW and bias instability of a rate record in its own unit (°/h → °/h/√Hz and °/h)."""
    r = overlapping_adev(rate, 1.0 / sample_period_s)
    arw = angle_random_walk(r)
    bi = bias_instability(r)
    return NoiseFigures(arw.density, bi.sigma_min / BIAS_INSTABILITY_FACTOR, bi.tau_s)


# --- IEEE 952 noise terms fitted to the Allan variance (docs/design.md §16) ------------

NOISE_TERMS = ("Q", "N", "B", "K", "R")
"""The IEEE 952 terms `fit_noise_terms` knows: quantisation, angle random walk, bias
instability, rate random walk, rate ramp."""

TERM_NAMES = {
    "Q": "quantisation",
    "N": "angle random walk",
    "B": "bias instability",
    "K": "rate random walk",
    "R": "rate ramp",
}

TERM_UNITS = {"Q": "arcsec", "N": "deg/sqrt(h)", "B": "deg/h", "K": "deg/h/sqrt(h)", "R": "deg/h^2"}
"""The unit each coefficient is reported in (the rate in °/s, τ in s underneath)."""

_TO_REPORTED = {"Q": 3600.0, "N": 60.0, "B": 3600.0, "K": 3600.0 * 60.0, "R": 3600.0**2}
"""Coefficient in °, °/√s, °/s, °/s/√s, °/s² → the unit of `TERM_UNITS`."""

_TERM_ALPHA = {"Q": 2, "N": 0, "B": -1, "K": -2, "R": -2}
"""Greenhall noise type of the intervals where a term dominates (the ramp, no noise,
takes rate random walk's, the fewest degrees of freedom)."""

PRESENT_SIGMAS = 2.0
"""A fitted square below this many standard deviations is reported as an upper bound."""

_SECOND_DIFF = np.array([1.0, -2.0, 1.0])


def avar_basis(taus, terms=("N", "B", "K", "R")) -> np.ndarray:
    """The Allan variance of each term per unit squared coefficient (rate in °/s):
    $3/\\tau^2$ (Q), $1/\\tau$ (N), $2\\ln2/\\pi$ (B), $\\tau/3$ (K), $\\tau^2/2$ (R)."""
    t = np.asarray(taus, dtype=np.float64)
    cols = {
        "Q": 3.0 / t**2,
        "N": 1.0 / t,
        "B": np.full_like(t, 2.0 * math.log(2.0) / math.pi),
        "K": t / 3.0,
        "R": t**2 / 2.0,
    }
    return np.stack([cols[k] for k in terms], axis=-1)


def _angle_gencov(term: str, lag_samples: np.ndarray, tau0: float) -> np.ndarray:
    """Generalised covariance of the angle θ for a unit squared coefficient, at lags given
    in samples: second differences of θ see only these (IEEE 952 Annex C's PSDs)."""
    h = np.abs(lag_samples) * tau0
    if term == "Q":
        return (lag_samples == 0).astype(np.float64)
    if term == "N":
        return -0.5 * h
    if term == "B":
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(h > 0, h * h * np.log(np.where(h > 0, h, 1.0)), 0.0) / (2 * math.pi)
    if term == "K":
        return h**3 / 12.0
    return np.zeros_like(h)  # R: a deterministic ramp adds no noise


def _trapezoid_weights(grid: np.ndarray) -> np.ndarray:
    """Weights that sum a function over every integer from grid[0] to grid[-1] from its
    values on the sorted integer `grid` (1 each where the grid is dense)."""
    g = np.concatenate([[grid[0] - 1], grid, [grid[-1] + 1]]).astype(np.float64)
    return 0.5 * (g[2:] - g[:-2])


def _pair_moments(mi, mj, ni, nj, tau0, terms):
    """`M[t, t'] = Σ_lag count(lag)·C_t(lag)·C_t'(lag)`, C_t the cross-covariance of the
    second differences at factors `mi` ≤ `mj` per unit coefficient of term t, count the
    number of (k, l) pairs at that lag in records of `ni`, `nj` second differences."""
    flicker = "B" in terms
    ext = (mi + mj) if flicker else 0
    lo, hi = max(-2 * mj - ext, -(ni - 1)), min(2 * mi + ext, nj - 1)
    if hi < lo:
        return np.zeros((len(terms), len(terms)))
    centres = (np.arange(3)[:, None] * mi - np.arange(3)[None, :] * mj).ravel()
    dense = np.round(centres[:, None] + np.linspace(-2 * mi - 1, 2 * mi + 1, 65)[None, :])
    coarse = np.round(np.linspace(lo, hi, 257))
    grid = np.unique(np.concatenate([dense.ravel(), coarse, [lo, hi]]))
    grid = grid[(grid >= lo) & (grid <= hi)].astype(np.int64)
    weight = _trapezoid_weights(grid)
    count = np.clip(np.minimum(ni, nj - grid) - np.maximum(0, -grid), 0, None)
    offs = (np.arange(3)[None, :] * mj - np.arange(3)[:, None] * mi).ravel()  # b·mj − a·mi
    ww = (_SECOND_DIFF[:, None] * _SECOND_DIFF[None, :]).ravel()
    lags = grid[:, None] + offs[None, :]
    c = np.stack([_angle_gencov(t, lags, tau0) @ ww for t in terms])  # (T, L)
    moments = (c * (weight * count)) @ c.T
    if "Q" in terms:  # white angle noise: spikes at the coincident nodes, summed exactly
        q = terms.index("Q")
        spikes = np.unique(-offs)
        spikes = spikes[(spikes >= lo) & (spikes <= hi)]
        lags = spikes[:, None] + offs[None, :]
        c = np.stack([_angle_gencov(t, lags, tau0) @ ww for t in terms])
        count = np.clip(np.minimum(ni, nj - spikes) - np.maximum(0, -spikes), 0, None)
        moments[q, :] = moments[:, q] = (c * count) @ c[q]
    return moments


def _sum_weights(m: int | np.integer, n: int | np.integer) -> list[tuple[int, int, float]]:
    """Σ_{k<n} of the second differences at factor m as Σ_p u_p θ_p: blocks (start, stop, u)."""
    m, n = int(m), int(n)
    edges = sorted({0, m, 2 * m, n, n + m, n + 2 * m})
    out = []
    for a, b in zip(edges[:-1], edges[1:], strict=True):
        u = float((2 * m <= a < n + 2 * m) - 2 * (m <= a < n + m) + (0 <= a < n))
        if u and b > a:
            out.append((a, b, u))
    return out


def _sum_covariance(mi, mj, ni, nj, tau0, terms) -> np.ndarray:
    """`V[t] = Cov(Σ_k d_i(k), Σ_l d_j(l))` per unit coefficient of term t (the ramp's
    cross term): block pairs of the telescoped sums, each summed over its lags."""
    a = np.array(_sum_weights(mi, ni))
    b = np.array(_sum_weights(mj, nj))
    a0, a1, u = (np.repeat(col, len(b)) for col in a.T)
    b0, b1, v = (np.tile(col, len(a)) for col in b.T)
    lo, hi = a0 - (b1 - 1), (a1 - 1) - b0  # lag p − q over the two blocks
    span, k = (hi - lo)[:, None], np.arange(129)[None, :]
    # every lag of a short span (weight 1 each), 129 of a long one (trapezoid weights)
    grid = lo[:, None] + np.where(span < 128, np.minimum(k, span), np.round(k * span / 128))
    g = np.concatenate([grid[:, :1] - 1, grid, grid[:, -1:] + 1], axis=1)
    step = np.where(span < 128, (k <= span).astype(np.float64), 0.5 * (g[:, 2:] - g[:, :-2]))
    count = np.minimum(a1[:, None], grid + b1[:, None]) - np.maximum(
        a0[:, None], grid + b0[:, None]
    )
    w = (u * v)[:, None] * step * np.clip(count, 0, None)
    overlap = np.clip(np.minimum(a1, b1) - np.maximum(a0, b0), 0, None)  # Q: lag 0 only
    return np.array(
        [
            np.sum(u * v * overlap) if t == "Q" else np.sum(w * _angle_gencov(t, grid, tau0))
            for t in terms
        ]
    )


class AvarCovarianceModel(NamedTuple):
    """The covariance of overlapping Allan-variance estimates as a function of the
    squared coefficients c: `Σ_ij = Σ_tt' c_t c_t' moments[i, j, t, t'] +
    c_R Σ_t c_t ramp[i, j, t]` (`ramp` None when R is not fitted). `covariance(c)`."""

    terms: tuple
    moments: np.ndarray
    ramp: np.ndarray | None

    def covariance(self, c) -> np.ndarray:
        c = np.asarray(c, dtype=np.float64)
        cov = np.einsum("ijst,s,t->ij", self.moments, c, c)
        if self.ramp is not None:
            cov = cov + c[self.terms.index("R")] * (self.ramp @ c)
        return cov


def avar_covariance_model(adev: AllanDeviation, terms=("N", "B", "K", "R")) -> AvarCovarianceModel:
    """The covariance of the Allan-variance estimates of `adev` for a Gaussian rate of the
    IEEE 952 PSDs of `terms` (docs/design.md §16).

    Each estimate is $\\hat\\sigma^2_i = \\sum_k d_i(k)^2/(2\\tau_i^2 n_i)$ over $n_i$
    second differences $d_i$ of the angle; for Gaussian $d$,
    $\\mathrm{Cov}(\\sum d_i^2, \\sum d_j^2) = 2\\sum_{k,l} C_{ij}(l-k)^2$ with $C_{ij}$ their
    cross-covariance, exact for the finite record (counts of pairs per lag) from the
    angle's generalised covariance: $Q^2\\delta(h)$, $-N^2|h|/2$, $B^2h^2\\ln|h|/2\\pi$,
    $K^2|h|^3/12$. The lag sum runs over every lag near the windows' coincident nodes
    and on a 257-point grid elsewhere (trapezoid rule). A ramp $R$ makes $d_i$ have mean
    $R\\tau_i^2$ and adds $4\\mu_i\\mu_j\\mathrm{Cov}(\\sum d_i, \\sum d_j)$.
    """
    terms = tuple(terms)
    tau0 = 1.0 / adev.sample_rate_hz
    m, n = adev.m.astype(np.int64), adev.n_terms.astype(np.int64)
    p, nt = m.size, len(terms)
    moments = np.zeros((p, p, nt, nt))
    ramp = np.zeros((p, p, nt)) if "R" in terms else None
    scale = 1.0 / (2.0 * adev.taus**2 * n)
    for i in range(p):
        for j in range(i, p):
            mom = 2.0 * _pair_moments(m[i], m[j], n[i], n[j], tau0, terms)
            moments[i, j] = moments[j, i] = mom * scale[i] * scale[j]
            if ramp is not None:
                v = _sum_covariance(m[i], m[j], n[i], n[j], tau0, terms) / (n[i] * n[j])
                ramp[i, j] = ramp[j, i] = v
    return AvarCovarianceModel(terms, moments, ramp)


class NoiseTerm(NamedTuple):
    """One fitted IEEE 952 term. `square`/`square_std`: the fitted squared coefficient and
    its standard deviation (°/s-based units); `present`: the square is over
    `PRESENT_SIGMAS` of them from zero; then `value` ± `std` (`TERM_UNITS`), else `value`
    None and `upper_bound`, the root of square + 2 std (0 for a square fitted at 0)."""

    name: str
    present: bool
    value: float | None
    std: float | None
    upper_bound: float | None
    square: float
    square_std: float
    unit: str


class NoiseTermsFit(NamedTuple):
    """`fit_noise_terms`' result: `terms` by name, the fitted Allan deviation `fit_adev`
    and each term's `term_adev` (name → array) at `adev.taus`, the squared coefficients'
    covariance `square_cov` (°/s-based, over `names`), the points' `avar_cov`, their
    edf under the fitted model `model_edf`, per-point noise types `alpha`, and the
    generalized χ² of the residual over its degrees of freedom `chi2_per_dof`."""

    terms: dict
    names: tuple
    fit_adev: np.ndarray
    term_adev: dict
    square_cov: np.ndarray
    avar_cov: np.ndarray
    model_edf: np.ndarray
    alpha: np.ndarray
    chi2_per_dof: float
    iterations: int


def fit_noise_terms(adev: AllanDeviation, terms=("N", "B", "K", "R"), *, iterations: int = 8):
    """IEEE 952 coefficients fitted to the Allan variance by weighted least squares.

    The Allan variance is linear in the squared coefficients, $\\sigma^2(\\tau) =
    \\sum_t c_t\\phi_t(\\tau)$ (`avar_basis`); the fit is non-negative least squares
    (`scipy.optimize.nnls`) with weights $1/\\Sigma_{ii}(c)$, the variance of each point
    under the fitted model itself (`avar_covariance_model`), iterated from the data's own
    white-noise edf. The estimates at neighbouring τ are strongly correlated, so the
    covariance of $\\hat c$ is the sandwich $A\\Sigma(\\hat c)A^T$, $A = (X^TWX)^{-1}X^TW$,
    over the terms fitted above zero; a term fitted at zero gets the std of the fit with
    every term free. Std of a coefficient $\\sqrt c$: $\\mathrm{sd}(c)/(2\\sqrt c)$.
    """
    from scipy.optimize import nnls

    terms = tuple(terms)
    unknown = [t for t in terms if t not in NOISE_TERMS]
    if unknown or not terms or len(set(terms)) != len(terms):
        raise ValueError(f"terms must be distinct names from {NOISE_TERMS}, got {terms}")
    _check_positive(adev)
    if adev.taus.size < len(terms) + 1:
        raise ValueError(
            f"{adev.taus.size} averaging times cannot fit {len(terms)} terms (need at least "
            f"{len(terms) + 1})"
        )
    y = adev.adev**2
    x = avar_basis(adev.taus, terms)
    model = avar_covariance_model(adev, terms)
    var = 2.0 * y**2 / _white_edf(adev)
    c = np.zeros(len(terms))
    floor = 1e-12 * y.max() ** 2
    used = 0
    for iteration in range(1, iterations + 1):
        used = iteration
        sd = np.sqrt(np.maximum(var, floor))
        c_new, _ = nnls(x / sd[:, None], y / sd)
        done = np.allclose(c_new, c, rtol=1e-6, atol=0.0)
        c = c_new
        cov = model.covariance(c)
        var = np.diag(cov)
        if done:
            break
    w = 1.0 / np.maximum(var, floor)
    free = c > 0

    def sandwich(sel):
        xs = x[:, sel]
        a = np.linalg.solve(xs.T @ (w[:, None] * xs), (xs * w[:, None]).T)
        return a @ cov @ a.T

    square_cov = np.zeros((len(terms), len(terms)))
    if np.any(free):
        square_cov[np.ix_(free, free)] = sandwich(free)
    all_sd = np.sqrt(np.clip(np.diag(sandwich(np.ones(len(terms), dtype=bool))), 0, None))
    fitted = x @ c
    out = {}
    for k, name in enumerate(terms):
        s = float(c[k])
        s_sd = float(np.sqrt(square_cov[k, k])) if free[k] else float(all_sd[k])
        scale = _TO_REPORTED[name]
        present = bool(free[k] and s > PRESENT_SIGMAS * s_sd)
        if present:
            value, std, bound = math.sqrt(s) * scale, s_sd / (2 * math.sqrt(s)) * scale, None
        else:
            value, std, bound = None, None, math.sqrt(s + PRESENT_SIGMAS * s_sd) * scale
        out[name] = NoiseTerm(name, present, value, std, bound, s, s_sd, TERM_UNITS[name])
    r = y - fitted
    dof = max(1, y.size - int(free.sum()))
    try:
        chi2 = float(r @ np.linalg.lstsq(cov, r, rcond=1e-12)[0]) / dof
    except np.linalg.LinAlgError:
        chi2 = math.nan
    dominant = np.argmax(x * c, axis=1)
    alpha = np.array([_TERM_ALPHA[terms[d]] for d in dominant])
    return NoiseTermsFit(
        out,
        terms,
        np.sqrt(fitted),
        {name: np.sqrt(x[:, k] * c[k]) for k, name in enumerate(terms)},
        square_cov,
        cov,
        2.0 * fitted**2 / np.maximum(var, floor),
        alpha,
        chi2,
        used,
    )
