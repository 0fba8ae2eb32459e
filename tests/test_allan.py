"""Overlapping Allan deviation against its definition and against noise with known laws."""

import numpy as np
import pytest

from gyrojax.allan import allan_deviation, noise_figures, octave_taus


def direct_adev(y, tau0, m):
    """The definition, one cluster average at a time (no cumulative sums): σ²(mτ0) =
    ½⟨(ȳ_{k+m} - ȳ_k)²⟩ over all overlapping pairs of m-sample averages."""
    n = len(y)
    avg = np.array([y[k : k + m].mean() for k in range(n - m + 1)])
    d = avg[m:] - avg[:-m]
    return np.sqrt(0.5 * np.mean(d**2))


def test_matches_definition(rng):
    y = rng.normal(size=500) + np.linspace(0, 1, 500)
    taus, adev = allan_deviation(y, 0.01, taus=[0.01, 0.03, 0.1, 0.5])
    for t, a in zip(taus, adev, strict=True):
        m = int(round(t / 0.01))
        assert a == pytest.approx(direct_adev(y, 0.01, m), rel=1e-10)


def test_white_rate_noise_gives_arw(rng):
    """White rate noise of per-sample σ at τ0: σ(τ) = σ√(τ0/τ), so ARW = σ√τ0.

    40 000 samples: the overlapping estimate at m = 100 has ~3 % relative spread
    (≈ 0.75/√(N/m)); 4 standard errors allowed.
    """
    tau0, sigma = 1e-3, 2.0
    y = sigma * rng.normal(size=40_000)
    taus, adev = allan_deviation(y, tau0, taus=[1e-3, 1e-2, 0.1])
    expected = sigma * np.sqrt(tau0 / taus)
    np.testing.assert_allclose(adev, expected, rtol=0.12)
    assert adev[0] == pytest.approx(expected[0], rel=0.01)
    # 1 s needs a record of at least 3 s: 4000 samples at 1 ms.
    fig = noise_figures(y[:8000], tau0)
    assert fig.arw == pytest.approx(sigma * np.sqrt(tau0), rel=0.3)


def test_rate_random_walk_slope(rng):
    """A random walk of the rate has σ(τ) = K√(τ/3) (IEEE 952, rate random walk)."""
    tau0, k = 1e-2, 0.5
    y = np.cumsum(k * np.sqrt(tau0) * rng.normal(size=200_000))
    taus, adev = allan_deviation(y, tau0, taus=[1.0, 4.0])
    np.testing.assert_allclose(adev, k * np.sqrt(taus / 3.0), rtol=0.25)


def test_octave_grid_and_errors():
    t = octave_taus(1000, 0.001)
    assert t[0] == 0.001 and t[-1] <= 1000 * 0.001 / 3 and np.all(np.diff(t) > 0)
    with pytest.raises(ValueError, match="1-D"):
        allan_deviation(np.zeros((2, 3)), 1.0)
    with pytest.raises(ValueError, match="does not include 1 s"):
        noise_figures(np.ones(100), 1e-3)
