"""Allan deviation (allantools underneath): NIST SP 1065 reference values, the definition,
and ARW / bias instability / confidence intervals recovered from noise of known level."""

import allantools
import numpy as np
import pytest
from scipy import stats

from gyrojax import paper
from gyrojax.allan import (
    BIAS_INSTABILITY_FACTOR,
    ONE_SIGMA,
    allan_deviation,
    angle_random_walk,
    bias_instability,
    chi2_interval,
    noise_figures,
    octave_taus,
    overlapping_adev,
)

# --- (a) NIST SP 1065 reference values -------------------------------------------------
# W. J. Riley, "Handbook of Frequency Stability Analysis", NIST SP 1065 (2008), the NBS14
# test suite (pp. 107-108; first published in Riley, "The Calculation of Time Domain
# Frequency Stability", Tables I and III). The same numbers back allantools'
# tests/nbs14. Frequency data at tau0 = 1 s; published to 7 significant digits.
NBS14_10_FREQ = [892.0, 809.0, 823.0, 798.0, 671.0, 644.0, 883.0, 903.0, 677.0]
NBS14_10_OADEV = {1: "9.122945e+01", 2: "8.595287e+01"}
NBS14_1000_OADEV = {1: "2.922319e-01", 10: "9.159953e-02", 100: "3.241343e-02"}


def nbs14_1000():
    """SP 1065's 1000-point set: the Park-Miller minimal-standard generator
    n_{i+1} = 16807 n_i mod (2^31 - 1) from n_0 = 1234567890, divided by 2^31 - 1."""
    n = [1234567890]
    for _ in range(999):
        n.append(16807 * n[-1] % 2147483647)
    assert n[1:4] == [395529916, 1209410747, 633705974]  # the values SP 1065 prints
    return np.array(n, dtype=np.float64) / 2147483647


@pytest.mark.parametrize(
    "data, reference",
    [(NBS14_10_FREQ, NBS14_10_OADEV), (None, NBS14_1000_OADEV)],
    ids=["nbs14-10", "nbs14-1000"],
)
def test_nist_sp1065_oadev(data, reference):
    """Reproduced to every published digit (the result rounded to 7 significant figures)."""
    y = nbs14_1000() if data is None else np.array(data)
    r = overlapping_adev(y, 1.0, taus=list(reference))
    assert [f"{v:.6e}" for v in r.adev] == list(reference.values())
    assert list(r.taus) == list(reference)


def direct_adev(y, tau0, m):
    """The definition, one cluster average at a time: σ²(mτ0) = ½⟨(ȳ_{k+m} − ȳ_k)²⟩ over
    all overlapping pairs of m-sample averages."""
    avg = np.array([y[k : k + m].mean() for k in range(len(y) - m + 1)])
    d = avg[m:] - avg[:-m]
    return np.sqrt(0.5 * np.mean(d**2))


def test_matches_definition_and_the_edf(rng):
    """τ0 ≠ 1 s and a mean and trend, so rate/period/unit slips show. The χ² interval is
    SP 1065 eq. (45) with Greenhall's edf: at m = 1 the n = N − 2 second differences of
    white rate noise are MA(1) with ρ = −½, so Var Σd² = 2σ⁴(4n + 2(n − 1)) and
    edf = 2(E Σd²)²/Var = 2n²/(3n − 1) exactly; beyond 3m > 100 it is allantools'
    `edf_greenhall` unchanged."""
    y = rng.normal(size=500) + np.linspace(0, 1, 500) + 3.0
    r = overlapping_adev(y, 100.0, taus=[0.01, 0.03, 0.1, 0.5])
    assert list(r.m) == [1, 3, 10, 50]
    for t, a in zip(r.taus, r.adev, strict=True):
        assert a == pytest.approx(direct_adev(y, 0.01, int(round(t * 100))), rel=1e-10)
    n = 500 + 1 - 2  # 501 phase points
    assert r.edf[0] == pytest.approx(2 * n**2 / (3 * n - 1), rel=1e-9)
    edf = allantools.edf_greenhall(alpha=0, d=2, m=50, N=501, overlapping=True, modified=False)
    assert r.edf[3] == pytest.approx(edf, rel=1e-12)
    lo, hi = allantools.confidence_interval(r.adev[3], edf, ci=ONE_SIGMA)
    assert (r.lo[3], r.hi[3]) == pytest.approx((lo, hi), rel=1e-12)
    assert np.all(r.lo < r.adev) and np.all(r.adev < r.hi)
    assert allan_deviation(y, 0.01, taus=[0.1])[1] == pytest.approx(r.adev[2], rel=1e-12)


# --- (b) angle random walk from white rate noise ---------------------------------------


def test_white_rate_noise_gives_arw(rng):
    """The paper's 0.77 °/h/√Hz as white rate noise in °/s: N = 0.77/3600 °/√s, i.e.
    ARW = 0.77/60 °/√h. Per-sample σ = N·√fs, so σ(τ) = N/√τ.

    Tolerance: the fitted ln N is a weighted mean of ln σ̂_i + ½ ln τ_i; each has
    Var ≈ 1/(2ν_i) (σ̂²ν/σ² ~ χ²_ν), and however they correlate, the sd of a weighted
    mean is at most the weighted mean of the sds (Minkowski) — `ln_sd`. 4 of those.
    """
    fs, n = 100.0, 2**18
    density = paper.ARW_DPH_RTHZ / 3600.0  # °/s/√Hz = °/√s
    y = density * np.sqrt(fs) * rng.normal(size=n) + 0.2  # plus a ZRO-like bias
    r = overlapping_adev(y, fs)
    arw = angle_random_walk(r, rate_unit="deg/s")
    expected = paper.ARW_DPH_RTHZ / 60.0
    assert abs(np.log(arw.value / expected)) < 4 * arw.ln_sd
    assert arw.lo < arw.value < arw.hi and arw.ln_sd < 0.005
    assert arw.density * 3600 == pytest.approx(arw.value * 60, rel=1e-12)  # °/h/√Hz
    # the same record in °/h and in rad/s gives the same °/√h
    for factor, unit in [(3600.0, "deg/h"), (np.pi / 180, "rad/s")]:
        other = angle_random_walk(overlapping_adev(y * factor, fs), rate_unit=unit)
        assert other.value == pytest.approx(arw.value, rel=1e-9)
    # pure white noise has no floor: no bias instability is read off it (at 200 edf the
    # slope at the minimum is −½ ± 0.05; at the default 50 a flat-looking end fools the
    # check for about 1 record in 60)
    with pytest.raises(ValueError, match="not flat"):
        bias_instability(r, min_edf=200)


# --- (c) ARW and bias instability from white + flicker ---------------------------------


def kasdin_flicker(n, b_coeff, seed):
    """Flicker rate noise by Kasdin & Walter (1992), `allantools.Noise(b=-1)`: its PSD is
    the one-sided S(f) = 2 Q_d τ0 / (2π f τ0) = (Q_d/π)/f (Kasdin eq. 39, allantools'
    `phase_psd_from_qd`), which is IEEE 952's two-sided (B²/2π)/f for Q_d = B². Its Allan
    floor is then 0.664 B (2 ln 2 h₋₁ with h₋₁ = B²/π); checked by Monte Carlo to ~1 %
    for m ≥ 8 (m = 1 is 1.20× above it, m = 2 1.07×). allantools draws from NumPy's
    global generator: seeded here and restored."""
    state = np.random.get_state()  # noqa: NPY002 (allantools.Noise uses the legacy RNG)
    try:
        np.random.seed(seed)  # noqa: NPY002
        noise = allantools.Noise(nr=n, qd=b_coeff**2, b=-1)
        noise.generateNoise()
        return noise.time_series
    finally:
        np.random.set_state(state)  # noqa: NPY002


@pytest.mark.parametrize("seed", [0, 1])
def test_white_plus_flicker_gives_arw_and_bias_instability(seed):
    """The paper's levels in °/h: ARW 0.77 °/h/√Hz and bias instability 0.236 °/h,
    10 Hz for 2^20 samples (29 h); white and flicker cross at τ_c = (N/0.664B)² = 24 s.

    ARW: the −½ line is fitted up to where flicker is ~20 % of the variance, so besides
    4·`ln_sd` the fit carries a known bias, Σν_i·½ln(1 + 1.44 τ_i/τ_c)/Σν_i over the
    fitted points (1.44 = 1.2², the flicker excess at m = 1; ≈ +1.4 % here).

    BI: ln(σ̂_i/σ_i) for each of the K candidate points lies, with probability ≥ 1 − 1e-3
    jointly (union bound), within ½ln(χ²_ν(q)/ν)..½ln(χ²_ν(1−q)/ν), q = 1e-3/(2K), ν the
    flicker edf; and the true σ_i lies between 0.664 B and 0.664 B·√(1 + τ_c/τ_i). So the
    reading at τ̂ is within those χ² bounds at τ̂, plus the white excess on the high side.
    """
    fs, n = 10.0, 2**20
    n_arw, b_coeff = paper.ARW_DPH_RTHZ, 0.236
    white = n_arw * np.sqrt(fs) * np.random.default_rng(seed).normal(size=n)
    r = overlapping_adev(white + kasdin_flicker(n, b_coeff, seed), fs)
    tau_c = (n_arw / (BIAS_INSTABILITY_FACTOR * b_coeff)) ** 2

    arw = angle_random_walk(r, rate_unit="deg/h")
    nu = r.edf[np.isin(r.taus, arw.fit_taus)]
    bias = np.sum(nu * 0.5 * np.log1p(1.44 * arw.fit_taus / tau_c)) / nu.sum()
    err = np.log(arw.density / n_arw)
    assert -4 * arw.ln_sd < err < 4 * arw.ln_sd + bias
    assert arw.fit_taus[0] == pytest.approx(0.1) and arw.fit_taus[-1] < tau_c

    for min_edf in (50.0, 200.0):  # the default and a stricter floor
        bi = bias_instability(r, rate_unit="deg/h", min_edf=min_edf)
        nu_f = chi2_interval(r.adev, r.m, n, alpha=-1)[2]
        k = np.count_nonzero(nu_f >= min_edf)
        q = 1e-3 / (2 * k)
        nu_hat = nu_f[np.flatnonzero(r.taus == bi.tau_s)[0]]
        lo = 0.5 * np.log(stats.chi2.ppf(q, nu_hat) / nu_hat)
        hi = 0.5 * np.log(stats.chi2.isf(q, nu_hat) / nu_hat) + 0.5 * np.log1p(tau_c / bi.tau_s)
        assert lo < np.log(bi.value / b_coeff) < hi
        assert bi.lo < bi.value < bi.hi and abs(bi.slope) < 0.25
        assert bi.value == pytest.approx(bi.sigma_min / 0.6643, rel=1e-4)  # already °/h
        assert bi.tau_s > 4 * tau_c


# --- (d) the confidence intervals cover at their nominal rate --------------------------


def test_confidence_interval_coverage_white():
    """400 independent white records (σ = 1, 1000 samples): the true σ(mτ0) = 1/√m lies in
    the 68.3 % interval a Binomial(400, 0.683) number of times — checked at m = 1, 10, 50
    against the binomial's 1e-4 two-sided quantiles (273 ± 37). allantools'
    `edf_greenhall` alone (17 % high at m = 1) covers 63.6 % there (241 of these 400)."""
    ms = np.array([1, 10, 50])
    hits = np.zeros(ms.size, dtype=int)
    trials = 400
    for seed in range(trials):
        y = np.random.default_rng(1000 + seed).normal(size=1000)
        r = overlapping_adev(y, 1.0, taus=ms)
        truth = 1.0 / np.sqrt(ms)
        hits += (r.lo <= truth) & (truth <= r.hi)
    lo, hi = stats.binom.ppf(5e-5, trials, ONE_SIGMA), stats.binom.isf(5e-5, trials, ONE_SIGMA)
    assert np.all((lo <= hits) & (hits <= hi)), hits


# --- grid, the earlier interface, errors ------------------------------------------------


def test_octave_grid_compat_and_errors(rng):
    t = octave_taus(1000, 0.001)
    assert t[0] == 0.001 and t[-1] <= 1000 * 0.001 / 4 and np.all(np.diff(t) > 0)
    y = rng.normal(size=20_000) + kasdin_flicker(20_000, 0.3, 3)
    fig = noise_figures(y, 0.01)
    r = overlapping_adev(y, 100.0)
    assert fig.arw == pytest.approx(angle_random_walk(r).density, rel=1e-12)
    assert fig.bias_instability == pytest.approx(bias_instability(r).sigma_min / 0.6643, 1e-4)
    with pytest.raises(ValueError, match="1-D"):
        overlapping_adev(np.zeros((2, 3)), 1.0)
    with pytest.raises(ValueError, match="NaN"):
        overlapping_adev(np.array([1.0, np.nan, 2.0, 3.0]), 1.0)
    with pytest.raises(ValueError, match="fits"):
        overlapping_adev(np.ones(10), 1.0, taus=[100.0])
    with pytest.raises(ValueError, match="alpha"):
        overlapping_adev(np.ones(10), 1.0, alpha=-3)
    with pytest.raises(ValueError, match="rate_unit"):
        angle_random_walk(r, rate_unit="rpm")
    with pytest.raises(ValueError, match="nonzero"):
        angle_random_walk(overlapping_adev(np.ones(100), 1.0))


# --- (e) why no stationary drift fits Figs. 16 and 17 together (fitting/reproduce/zro.py) --


def _one_second_std(y, fs):
    return float(np.std(y[: y.size // int(fs) * int(fs)].reshape(-1, int(fs)).mean(axis=1)))


def test_random_walk_sized_to_fig16_spoils_fig17_but_a_trend_does_not():
    """The numbers of the reproduction's ARW note, in °/h on an hour at 10 Hz.

    A rate random walk (diffusion K) has σ²(τ) = K²τ/3 and an expected variance about its
    mean over T of K²T/6, so with the 23.3 °/h bias stability of Fig. 16 expected over an
    hour it has σ(1 s) = 23.3·√(2/T) = 0.55 °/h before any white noise, and its curve
    rises past 1 s (no floor near the paper's 0.22 °/h).
    A linear trend of the same bias stability (slope R = 23.3·√12/T) on Fig. 17's 0.766
    °/h/√Hz of white noise N keeps σ(1 s) at 0.766 (the trend adds R·1 s/√2 = 0.016 in
    quadrature) and puts the minimum of σ² = N²/τ + R²τ²/2 at τ* = (N/R)^(2/3) ≈ 11 s,
    σ* = √1.5·N^(2/3)R^(1/3) ≈ 0.29 °/h. Tolerances: σ(1 s) of the white part has ~7000
    edf (1 % sd: 5 %); at the flat bottom the grid (10 per decade) and the ~250 edf of the
    white half (≤ 4.5 % sd) put the argmin within a factor 2 and the value within 15 %.
    """
    rng = np.random.default_rng(16)
    fs, T, bs = 10.0, 3600.0, 23.3
    n = int(fs * T)
    # The random walk whose expected bias stability over the hour is 23.3 °/h.
    K = bs * np.sqrt(6.0 / T)  # °/h per √s
    bs2, one_s = [], []
    for _ in range(40):
        rw = np.cumsum(K / np.sqrt(fs) * rng.normal(size=n))
        bs2.append(_one_second_std(rw, fs) ** 2)
        r = overlapping_adev(rw, fs, taus=[1.0, 10.0, 100.0])
        one_s.append(r.adev[0])
        assert r.adev[0] < r.adev[1] < r.adev[2]  # rising: no floor
    # Its bias stability is Fig. 16's (a mean of 40 draws within 4 of its standard errors)
    # and σ(1 s) = K/√3 = 23.3·√(2/T) = 0.55 °/h, sharp (3.6e5 samples: < 1 % sd).
    assert abs(np.mean(bs2) - bs**2) < 4 * np.std(bs2, ddof=1) / np.sqrt(len(bs2))
    assert np.median(one_s) == pytest.approx(bs * np.sqrt(2.0 / T), rel=0.05)
    white = paper.ARW_DPH_RTHZ * np.sqrt(fs) * rng.normal(size=n)
    trend = np.linspace(-1.0, 1.0, n)
    trend *= bs / _one_second_std(trend, fs)
    y = white + trend
    assert _one_second_std(y, fs) == pytest.approx(bs, rel=0.01)
    r = overlapping_adev(y, fs, taus=np.logspace(0, 3, 31))
    assert r.adev[0] == pytest.approx(paper.ARW_DPH_RTHZ, rel=0.05)
    slope = bs * np.sqrt(12.0) / T  # °/h per s of the trend
    N = paper.ARW_DPH_RTHZ
    tau_star = (N / slope) ** (2.0 / 3.0)
    i = int(np.argmin(r.adev))
    assert tau_star / 2.0 < r.taus[i] < tau_star * 2.0, (r.taus[i], tau_star)
    floor = np.sqrt(1.5) * N ** (2.0 / 3.0) * slope ** (1.0 / 3.0)
    assert r.adev[i] == pytest.approx(floor, rel=0.15), (r.adev[i], floor)
