"""A table fit's std under what lab tables carry: repeats, copies, spikes, smooth misfits.

A table given twice keeps the single table's std (copies are counted once); independent
repeats give the noise from their spread and the std of their means (the oracle: the fit
of the means table); a spike is flagged, a smooth systematic residual (a Duffing-bent
peak, a background ripple) is not; over seeds of drifting, rippled, two-mode and bent
tables the widened std cover the truth at least at the nominal rate.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.stats

from fitting.table.fit import fit_response_table, response_model
from gyrojax.table_io import ResponseTable

F0, Q0 = 1000.0, 1000.0
BW = F0 / Q0
GAIN = (2.0 * math.pi * F0) ** 2 / Q0  # peak response 1
NOISE = 1e-3  # per real component
BACKGROUND = 0.01 - 0.02j
N = 201
FREQ = F0 + np.linspace(-6.0, 6.0, N) * BW  # one length: one compilation for every table
TRUTH = {"f_hz": F0, "Q": Q0, "gain": GAIN}


def noise(rng, n=N):
    return NOISE * (rng.standard_normal(n) + 1j * rng.standard_normal(n))


def resonance(f, f0=F0):
    w, w0 = 2.0 * np.pi * f, 2.0 * np.pi * np.asarray(f0)
    return GAIN / (w0**2 - w**2 + 1j * w * w0 / Q0) * np.exp(-1j * math.radians(20.0))


def clean(seed):
    return resonance(FREQ) + BACKGROUND + noise(np.random.default_rng(seed))


def duffing(seed, bend):
    r"""A Duffing resonator's settled response by harmonic balance, its peak bent by `bend`
    linewidths (`tests/test_table_modes.duffing_table`, on this grid)."""
    rng = np.random.default_rng(seed)
    w, w0 = 2.0 * np.pi * FREQ, 2.0 * np.pi * F0
    k = 2.0 * w0 * bend * 2.0 * np.pi * BW
    a = np.ones_like(w)
    for _ in range(400):
        a = 0.5 * a + 0.5 * GAIN * np.abs(1.0 / (w0**2 + k * a**2 - w**2 + 1j * w * w0 / Q0))
    h = 1.0 / (w0**2 + k * a**2 - w**2 + 1j * w * w0 / Q0)
    return GAIN * h * np.exp(-1j * math.radians(20.0)) + BACKGROUND + noise(rng)


def ripple(seed, amplitude=0.005):
    """A background rippling with a period of 3 linewidths (a standing wave in the cables),
    5 times the noise, its phase random."""
    rng = np.random.default_rng(seed)
    phase = rng.uniform(0.0, 2.0 * np.pi)
    wave = amplitude * np.exp(1j * (2.0 * np.pi * (FREQ - F0) / (3.0 * BW) + phase))
    return resonance(FREQ) + BACKGROUND + wave + noise(rng)


def drift(seed, amplitude=0.01):
    """f0 wandering between points (AR(1), correlation 0.9 from one point to the next), by
    1 % of a linewidth rms: 10 times the noise on the resonance's flanks."""
    rng = np.random.default_rng(seed)
    e = np.empty(N)
    x = rng.standard_normal()
    for i in range(N):
        x = 0.9 * x + math.sqrt(1.0 - 0.81) * rng.standard_normal()
        e[i] = x
    return resonance(FREQ, F0 + amplitude * BW * e) + BACKGROUND + noise(rng)


def weak_mode(seed, peak=0.0015):
    """A second resonance 2–5 linewidths to either side, its peak 1.5 times the noise (at
    the peak test's threshold: found in some tables, not in others)."""
    rng = np.random.default_rng(seed)
    f2 = F0 + rng.uniform(2.0, 5.0) * BW * rng.choice([-1.0, 1.0])
    z2 = response_model(
        FREQ,
        f_hz=f2,
        Q=Q0,
        gain=peak * (2.0 * np.pi * f2) ** 2 / Q0,
        reference_phase_deg=rng.uniform(-180.0, 180.0),
        reference_freq_hz=F0,
    )
    return resonance(FREQ) + BACKGROUND + z2 + noise(rng)


def fit(z, freq=FREQ, **kw):
    return fit_response_table(ResponseTable.from_arrays(freq, z), fit_delay=False, **kw)


# --- repeated frequencies -------------------------------------------------------------


def test_a_table_given_twice_keeps_the_single_tables_std():
    z = clean(0)
    once = fit(z)
    twice = fit(np.r_[z, z], np.r_[FREQ, FREQ])
    # The copies are counted once: the same rows, the same fit, to the solver's rounding
    # (its stopping rule moves a value by < 1e-3 std; the std by far less).
    for n in once.names:
        assert twice.value(n) == pytest.approx(once.value(n), abs=1e-6 * once.std(n)), n
        assert twice.std(n) == pytest.approx(once.std(n), rel=1e-9), n
    assert twice.diagnostics["points"] == N
    assert any("repeat an earlier row exactly" in s and "counted once" in s for s in twice.notes)
    assert not any("second mode" in s for s in twice.notes)
    assert twice.quality.flags == once.quality.flags == ()
    # In another order (a down sweep after the up sweep): the same rows once more.
    back = fit(np.r_[z, z[::-1]], np.r_[FREQ, FREQ[::-1]])
    assert back.diagnostics["points"] == N
    assert back.std("Q") == pytest.approx(once.std("Q"), rel=1e-9)


def test_independent_repeats_give_the_noise_from_their_spread():
    """Three passes over the same frequencies, independent noise of known σ."""
    passes = [clean(s) for s in (1, 2, 3)]
    table = (np.tile(FREQ, 3), np.concatenate(passes))
    res = fit(table[1], table[0])
    q = res.quality
    assert q.reference == "repeated frequencies"
    # The pure error has 2 (3 - 1) N = 804 dof: s^2 / sigma^2 ~ chi2_804 / 804, inside
    # [0.825, 1.196] with probability 1 - 2e-4 (scipy.stats.chi2.ppf(1e-4, 804) / 804 and
    # chi2.ppf(1 - 1e-4, 804) / 804).
    dof = 2 * 2 * N
    assert q.reference_dof == dof
    lo, hi = scipy.stats.chi2.ppf([1e-4, 1 - 1e-4], dof) / dof
    assert lo <= (q.sigma_reference / NOISE) ** 2 <= hi
    assert q.flags == ()
    # The oracle: least squares on every row is least squares on the means weighted by
    # their counts, and the std are those of the means' own fit (residual variance of
    # the means, M - p dof), not of 3N independent points.
    means = fit(np.mean(passes, axis=0))
    for n in ("f_hz", "Q", "gain", "reference_phase_deg"):
        assert res.value(n) == pytest.approx(means.value(n), abs=2e-3 * means.std(n)), n
        assert res.std(n) == pytest.approx(means.std(n), rel=1e-3), n


def test_repeats_that_share_a_misfit_are_a_lack_of_fit():
    """Three passes over a bent peak: the repeats agree to their noise, their means miss
    the Lorentzian by far more, so the verdict is a lack of fit and every std is widened
    beyond the means' own iid std."""
    passes = [duffing(s, 0.1) for s in (4, 5, 6)]
    res = fit(np.concatenate(passes), np.tile(FREQ, 3), modes=1)
    q = res.quality
    assert q.reference == "repeated frequencies" and "residual-exceeds-noise" in q.flags
    dof = 2 * 2 * N  # the repeats' spread is still the noise (chi2 bounds as above)
    lo, hi = scipy.stats.chi2.ppf([1e-4, 1 - 1e-4], dof) / dof
    assert lo <= (q.sigma_reference / NOISE) ** 2 <= hi
    assert any("means of the repeated frequencies scatter" in s for s in res.notes)
    means = fit(np.mean(passes, axis=0), modes=1)
    for n in ("f_hz", "Q", "gain"):
        assert res.std_unwidened(n) == pytest.approx(means.std_unwidened(n), rel=1e-3), n
        assert res.std(n) > 2.0 * res.std_unwidened(n), n
    assert res.outlier_rows == ()


# --- outliers -------------------------------------------------------------------------


@pytest.mark.parametrize(
    "table",
    [
        pytest.param(lambda: duffing(0, 0.1), id="bent-0.1"),
        pytest.param(lambda: duffing(0, 0.3), id="bent-0.3"),
        pytest.param(lambda: ripple(0, 0.03), id="ripple-30x-noise"),
    ],
)
def test_a_smooth_systematic_residual_flags_no_outlier(table):
    res = fit(table(), modes=1)
    assert res.quality.widened  # the misfit is seen, and widens the std ...
    assert res.outlier_rows == ()  # ... but no point of it is an outlier
    assert not any("robust σ from the model" in s for s in res.notes)


@pytest.mark.parametrize("index", [40, 150])
def test_a_spike_on_a_bent_peak_is_still_flagged(index):
    # 30 σ at one point, off the peak and on its flank; the bent peak's own residual is
    # 300 σ at the top.
    z = duffing(0, 0.1)
    z[index] += 30.0 * NOISE * np.exp(0.7j)
    res = fit(z, modes=1)
    assert res.outlier_rows == (index + 2,)


# --- coverage -------------------------------------------------------------------------

# Over 20 seeds the count of |error| <= 2 std is Binomial(20, 0.9545) when the std are
# honest; P(X <= 14) = 2.0e-4 (scipy.stats.binom.cdf(14, 20, 0.9545)), so >= 15 of 20 is
# required: over the 12 checks below a family false-alarm rate below 2.4e-3 (the seeds
# are fixed, the test deterministic). The widening of a misfit above the noise is a bound
# (conservative): no upper limit on the coverage.
SEEDS = range(20)
MIN_WITHIN_2SIGMA = 15
CASES = {
    "drift": (drift, {"modes": 1}),
    "ripple": (ripple, {"modes": 1}),
    "weak-second-mode": (weak_mode, {}),
    "duffing-bent": (lambda seed: duffing(seed, 0.01), {"modes": 1}),
}


def nearest_mode(res):
    """The names of the fitted mode nearest F0 (the truth's)."""
    k = min(range(1, res.n_modes + 1), key=lambda j: abs(res.value(res.mode_names(j)["f_hz"]) - F0))
    return res.mode_names(k)


@pytest.mark.slow
@pytest.mark.parametrize("case", list(CASES))
def test_widened_std_cover_the_truth(case):
    make, kw = CASES[case]
    widened, unwidened = [], []
    for seed in SEEDS:
        res = fit(make(seed), **kw)
        names = nearest_mode(res)
        widened.append([(res.value(names[q]) - t) / res.std(names[q]) for q, t in TRUTH.items()])
        unwidened.append(
            [(res.value(names[q]) - t) / res.std_unwidened(names[q]) for q, t in TRUTH.items()]
        )
    within = np.sum(np.abs(np.array(widened)) <= 2.0, axis=0)
    assert np.all(within >= MIN_WITHIN_2SIGMA), (case, dict(zip(TRUTH, within, strict=True)))
    if case in ("drift", "duffing-bent"):
        # Not vacuous: the iid std of f do not cover these tables; the widening does.
        bare = np.sum(np.abs(np.array(unwidened)[:, 0]) <= 2.0)
        assert bare < MIN_WITHIN_2SIGMA, (case, bare)
