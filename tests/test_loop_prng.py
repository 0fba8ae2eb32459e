"""The closed loop's noise generator (`LoopConfig.noise_generator`, `gyrojax.loop.run`).

The default "splitmix" generator replaced threefry float64 normals for speed
(benchmarks/results/closed_loop.md). These tests check that it is the published SplitMix64,
that its normals are standard normal to the precision a long draw can see, that a
noisy closed loop's noise floor is the threefry one within its statistical
uncertainty, and that "threefry" still reproduces the earlier runs bit for bit.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.signal
import scipy.special
import scipy.stats

from gyrojax.calibration import paper_params
from gyrojax.errors import ConfigError
from gyrojax.loop import LoopConfig, run_closed_loop
from gyrojax.loop.run import normals_from_bits, row_normals, run_constants, splitmix64
from gyrojax.telemetry import config_from_telemetry_sidecar, telemetry_sidecar


def test_splitmix64_is_the_published_sequence():
    """The first words of seed 0 in the reference C code (Vigna, splitmix64.c)."""
    z = splitmix64(jnp.uint64(0), jnp.arange(3, dtype=jnp.uint64))
    assert [int(v) for v in z] == [0xE220A8397B1DCDAF, 0x6E789E6AA1B965F4, 0x06C45D188009454F]


def test_row_normals_are_words_of_one_stream():
    """Entry [k, c] of row n is word 4(Dn + k) + c, its high half: chunking cannot matter."""
    cfg = LoopConfig(decimation=20, control_decimation=20)
    seed = jnp.uint64(0x1234_5678_9ABC_DEF0)
    n = 12345
    words = splitmix64(seed, np.uint64(4 * 20 * n) + jnp.arange(80, dtype=jnp.uint64))
    expected = normals_from_bits((words >> np.uint64(32)).astype(jnp.uint32))
    got = row_normals(cfg, seed, n)
    assert got.dtype == jnp.float64
    np.testing.assert_array_equal(got, np.asarray(expected, np.float64).reshape(20, 4))
    # Rows drawn together (as a vmap over rows) are the rows drawn one at a time.
    together = jax.vmap(lambda r: row_normals(cfg, seed, r))(jnp.arange(n, n + 3))
    np.testing.assert_array_equal(together[0], got)


def test_normals_from_bits_is_the_normal_quantile_on_a_symmetric_grid():
    """u = m/2^24 (m odd) maps to Φ⁻¹((1+u)/2) to float32 accuracy, antisymmetrically.

    Tolerance: XLA's float32 erf⁻¹ forms 1 - u² in float32, so towards the tails its
    error grows to ~1e-5 (measured 2.1e-5 at |z| ≈ 3.8, 6e-6 relative); 1e-4 absolute
    leaves margin, and moves probabilities by at most φ(z)·1e-4 < 4e-5 near the centre
    and < 1e-7 where the error is largest, far below what the moment tests resolve.
    The extremes are ±5.42 (2^-25 in each tail).
    """
    rng = np.random.default_rng(0)
    top = np.concatenate([rng.integers(0, 1 << 25, 200_000), [0, 1, (1 << 25) - 1, 1 << 24]])
    bits = (top.astype(np.uint64) << np.uint64(7)).astype(np.uint32)
    z = np.asarray(normals_from_bits(jnp.asarray(bits)), np.float64)
    m = (top | 1) - (1 << 24)
    ref = scipy.special.ndtri(0.5 + m / 2.0**25)
    np.testing.assert_allclose(z, ref, rtol=0, atol=1e-4)
    # The low 7 bits are ignored; bit patterns m and -m give exactly opposite values.
    low = np.asarray(normals_from_bits(jnp.asarray(bits | np.uint32(0x7F))), np.float64)
    np.testing.assert_array_equal(low, z)
    mirror = (((1 << 25) - 1 - top).astype(np.uint64) << np.uint64(7)).astype(np.uint32)
    np.testing.assert_array_equal(np.asarray(normals_from_bits(jnp.asarray(mirror))), -z)
    assert z.max() == pytest.approx(5.420, abs=1e-3) and z.min() == -z.max()


@pytest.fixture(scope="module")
def long_draw():
    """2^24 normals of the default generator: 20 972 rows of a 1 kHz telemetry run."""
    cfg = LoopConfig()
    rc = run_constants(paper_params(LoopConfig(duration_s=1.0)), cfg, jax.random.PRNGKey(5))
    rows = jnp.arange(-(-(1 << 24) // (4 * cfg.decimation)))
    z = jax.jit(jax.vmap(lambda n: row_normals(cfg, rc.key_rows, n)))(rows)
    return np.asarray(z).reshape(-1, 4)[: (1 << 24) // 4]


@pytest.mark.slow
def test_long_draw_moments_and_correlations(long_draw):
    """Mean, variance, skewness, excess kurtosis, lag-1 and cross-channel correlation.

    For N iid standard normals the estimators' standard deviations are 1/√N (mean),
    √(2/N) (variance), √(6/N) (skewness), √(24/N) (excess kurtosis), 1/√N (a
    correlation). Every bound is 5 of those σ per channel (the draw is fixed, so this is
    a property of the generator, not a flaky test; 5σ of 4·6 statistics would fail a
    true normal once in ~10^5). The grid's truncation at ±5.42 lowers the variance by
    4e-7 and the kurtosis by ~1e-4, far below the bounds (1.4e-3, 5.1e-3 per channel at
    N = 2^22).
    """
    z = long_draw
    n = z.shape[0]
    assert n == 1 << 22
    flat = z.reshape(-1)
    for c in range(4):
        x = z[:, c]
        assert abs(x.mean()) < 5 / np.sqrt(n)
        assert abs(x.var() - 1.0) < 5 * np.sqrt(2 / n)
        assert abs(scipy.stats.skew(x)) < 5 * np.sqrt(6 / n)
        assert abs(scipy.stats.kurtosis(x)) < 5 * np.sqrt(24 / n)
        assert abs(np.corrcoef(x[:-1], x[1:])[0, 1]) < 5 / np.sqrt(n)
        assert abs(np.corrcoef(x, z[:, (c + 1) % 4])[0, 1]) < 5 / np.sqrt(n)
    # Consecutive words of the stream (across channels and row boundaries).
    assert abs(np.corrcoef(flat[:-1], flat[1:])[0, 1]) < 5 / np.sqrt(flat.size)


@pytest.mark.slow
def test_long_draw_distribution(long_draw):
    """χ² of 64 equiprobable bins and the tail frequencies beyond 3 and 4σ.

    χ² with 63 degrees of freedom: mean 63, σ = √126 = 11.2; accepted below 63 + 5σ.
    Tails: counts beyond ±3σ (p = 2.7e-3) and ±4σ (p = 6.3e-5) of 2^24 values are
    Poisson-like; within 5√(Np) of Np.
    """
    flat = long_draw.reshape(-1)
    n = flat.size
    edges = scipy.special.ndtri(np.arange(1, 64) / 64)
    counts = np.bincount(np.searchsorted(edges, flat), minlength=64)
    chi2 = ((counts - n / 64) ** 2 / (n / 64)).sum()
    assert chi2 < 63 + 5 * np.sqrt(126)
    for k in (3.0, 4.0):
        expected = n * 2 * scipy.special.ndtr(-k)
        assert abs(np.sum(np.abs(flat) > k) - expected) < 5 * np.sqrt(expected)


@pytest.mark.slow
def test_threefry_generator_reproduces_the_earlier_runs():
    """`noise_generator="threefry"` is the generator before 2026-12-15, bit for bit.

    The numbers were printed by the code at commit 8c9bcec (before the switch) for the
    same run; the default generator gives another run of the same statistics.
    """
    p = paper_params(LoopConfig(duration_s=0.05))
    run = jax.jit(run_closed_loop, static_argnums=1)
    old = LoopConfig(duration_s=0.05, noise=True, noise_generator="threefry")
    tel = run(p, old, jax.random.PRNGKey(3))
    assert float(tel.d_i[-1]) == -65.03558488321596
    assert float(tel.d_q[-1]) == -1619.360665833627
    assert float(tel.quad_out[-1]) == -368.7456194616322
    assert float(np.asarray(tel.amplitude).sum()) == 24786.80562661229
    new = run(p, old.with_(noise_generator="splitmix"), jax.random.PRNGKey(3))
    assert float(new.d_i[-1]) != float(tel.d_i[-1])
    again = run(p, old.with_(noise_generator="splitmix"), jax.random.PRNGKey(3))
    np.testing.assert_array_equal(np.asarray(again.d_i), np.asarray(new.d_i))


def test_generator_is_in_the_sidecar_and_old_sidecars_mean_threefry():
    cfg = LoopConfig(duration_s=0.05)
    assert cfg.noise_generator == "splitmix"
    p = paper_params(cfg)
    for gen in ("splitmix", "threefry"):
        meta = telemetry_sidecar(p, cfg.with_(noise_generator=gen), seed=0)
        assert meta["noise"]["generator"] == gen
        assert config_from_telemetry_sidecar(meta)[0].noise_generator == gen
    del meta["noise"]["generator"]  # a sidecar written before the field existed
    assert config_from_telemetry_sidecar(meta)[0].noise_generator == "threefry"
    with pytest.raises(ConfigError, match="noise_generator"):
        LoopConfig(noise_generator="rbg")


@pytest.mark.slow
def test_closed_loop_noise_floor_matches_threefry():
    """The rate output's noise density, 2-100 Hz, is the threefry one within its spread.

    Same run (paper gyro, compensator off, 10 s, the first 2 s dropped), once per
    generator with different keys. Welch with 1024-sample segments (~0.98 Hz bins, 50 %
    overlap, Hann): ~100 bins × 15 segments, roughly 1000 independent χ²₂ values per
    band mean, i.e. 3.2 % rms on each mean PSD and 4.5 % on the ratio of two; the
    amplitude channel likewise. Accepted within 4σ: 18 %.
    """
    cfg = LoopConfig(duration_s=10.0, noise=True, compensation=False)
    params = paper_params(cfg)
    run = jax.jit(run_closed_loop, static_argnums=1)
    levels = {}
    for gen, seed in (("threefry", 11), ("splitmix", 12)):
        tel = run(params, cfg.with_(noise_generator=gen), jax.random.PRNGKey(seed))
        for ch in ("rate_dps", "amplitude"):
            x = np.asarray(getattr(tel, ch))[2000:]
            f, psd = scipy.signal.welch(x, fs=cfg.output_rate_hz, nperseg=1024)
            band = (f >= 2.0) & (f < 100.0)
            levels[gen, ch] = psd[band].mean()
    for ch in ("rate_dps", "amplitude"):
        assert levels["splitmix", ch] == pytest.approx(levels["threefry", ch], rel=0.18), ch
