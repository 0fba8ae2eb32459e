"""The IEEE Std 952 noise terms of the closed loop: bias instability, rate random walk,
warm-up (`NoiseParams`, `LoopConfig.rate_noise`; docs/design.md §4).

Oracles: the runs without the terms (bit for bit), the closed-form PSD of the
Gauss–Markov sum against 1/f, the discrete random walk's exact Allan variance, the
warm-up's closed form and the same trajectory given as an `Environment` table.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.signal

from gyrojax.allan import greenhall_edf, overlapping_adev
from gyrojax.calibration import PAPER_ZRO_TEMPCO_RAW_DPS_PER_C, paper_params
from gyrojax.errors import ConfigError, RecordingError
from gyrojax.loop import Environment, LoopConfig, NoiseParams, closed_loop_jvp, run_closed_loop
from gyrojax.loop.run import _run, check_noise_terms, rate_noise_normals, run_constants
from gyrojax.noise import (
    DPH_PER_DPS,
    DPH_RTH_PER_DPS_RTS,
    flicker_psd,
    gauss_markov_allan_variance,
    rate_noise_coefficients,
    rate_noise_update,
    warmup_allan_variance,
    warmup_bias_stability,
    warmup_offset_c,
)

KEY = jax.random.PRNGKey(21)


def _noise(**levels) -> NoiseParams:
    """Zero white noise and drift, the given terms: a deterministic loop but for them."""
    return NoiseParams(0.0, 0.0, 0.0, 0.0, 1.0, **levels)


SEED = jax.random.bits(KEY, (), jnp.uint64)


def _generate(noise: NoiseParams, config: LoopConfig, step_s: float, n: int, seed=SEED):
    """The rate-noise generator alone, as the loop runs it per row: $\\Omega_n$ (°/s), n steps
    (`seed`: the stream's uint64 seed, `RunConstants.key_rate`)."""
    coeffs = rate_noise_coefficients(noise, config.flicker_sections, step_s)

    def body(state, i):
        state = rate_noise_update(state, coeffs, rate_noise_normals(config, seed, i), i == 0)
        return state, jnp.sum(state)

    _, out = jax.lax.scan(body, jnp.zeros(config.flicker_sections + 1), jnp.arange(n))
    return np.asarray(out)


# --- (a) the terms at zero change nothing --------------------------------------------


@pytest.mark.slow
def test_terms_at_zero_are_bit_identical_to_the_loop_without_them():
    """Default params (terms 0) without and with the rate-noise state and the warm-up's
    code path (time-varying plant, noise on): every channel bit for bit. The rate noise
    draws from a stream of its own, so the loop's draws are untouched."""
    cfg = LoopConfig(duration_s=0.05, noise=True, time_varying_plant=True, plant_update_rows=5)
    params = paper_params(cfg)
    run = jax.jit(run_closed_loop, static_argnums=1)
    plain = run(params, cfg, KEY)
    with_terms = run(params, cfg.with_(rate_noise=True), KEY)
    for name, a, b in zip(plain._fields, plain, with_terms, strict=True):
        assert np.array_equal(np.asarray(a), np.asarray(b)), name


# --- (b) bias instability: the Gauss–Markov sum is 1/f --------------------------------

LOW_HZ, HIGH_HZ, SECTIONS = 1e-3, 100.0, 11
"""Corners over five decades at two sections per decade; the band tested is the three
decades a decade inside them, 1e-2 .. 10 Hz."""
BAND = (1e-2, 10.0)


def test_gauss_markov_sum_is_one_over_f_over_three_decades():
    """Closed form: $\\sum_i 2\\sigma^2T_i/(1+(2\\pi fT_i)^2)$ against $B^2/(2\\pi f)$.

    The sum is the midpoint rule, cells $\\Delta$ wide in $\\ln f$, of an integral that is
    exactly 1/f; what it lacks are the cells beyond the corners, whose share at $f$ is
    $(2/\\pi)(a/f + f/b)$, $a = f_le^{-\\Delta/2}$, $b = f_he^{\\Delta/2}$ (the tails of
    $\\int du/(1+u^2)$): 3.6 % at the band's ends. Allowed: the level within 0.5 % of
    1 − that share (the midpoint ripple at two sections per decade is ±0.2 %, the share's
    second order 0.1 %), the local slope within 0.01 of its slope (ripple: 2π/Δ × 0.2 %),
    and the fitted slope over the three decades −1 within 2e-3 (the ends tilt it alike).
    """
    f = np.geomspace(*BAND, 601)
    psd = np.asarray(flicker_psd(f, 1.0, LOW_HZ, HIGH_HZ, SECTIONS))
    spacing = np.log(HIGH_HZ / LOW_HZ) / (SECTIONS - 1)
    a, b = LOW_HZ * np.exp(-spacing / 2), HIGH_HZ * np.exp(spacing / 2)
    share = (2.0 / np.pi) * (a / f + f / b)
    ratio = psd * 2.0 * np.pi * f
    assert np.max(np.abs(ratio - (1.0 - share))) < 0.005
    assert ratio.min() > 0.96 and ratio.max() < 1.0
    local = np.gradient(np.log(psd), np.log(f))
    tilt = np.gradient(np.log(1.0 - share), np.log(f))
    assert np.max(np.abs(local + 1.0 - tilt)) < 0.01
    assert np.polyfit(np.log(f), np.log(psd), 1)[0] == pytest.approx(-1.0, abs=2e-3)
    # Outside the corners: flat below (finite variance), f^-2 above.
    lo, hi = np.asarray(flicker_psd(np.array([1e-6, 1e4]), 1.0, LOW_HZ, HIGH_HZ, SECTIONS))
    assert lo == pytest.approx(float(flicker_psd(1e-7, 1.0, LOW_HZ, HIGH_HZ, SECTIONS)), rel=1e-3)
    hi2 = float(flicker_psd(2e4, 1.0, LOW_HZ, HIGH_HZ, SECTIONS))
    assert hi / hi2 == pytest.approx(4.0, rel=1e-3)


def test_generated_flicker_has_the_closed_form_psd():
    """The generator as the loop runs it (1 ms steps, the loop's stream, stationary start):
    its two-sided Welch PSD over 2^22 samples against the closed form, in 1/5-decade
    bins over 1e-2 .. 10 Hz.

    A bin's estimate is a mean over a band $W$ of a T = 4194 s record: about $TW$
    independent values of 2 degrees of freedom each, halved for the Hann window's
    overlap and correlated neighbours (conservative), so sd(ln P) ≈ $\\sqrt{2/(TW)}$.
    Each bin within 4 sd of the closed form; the weighted log-log slope within 4 of its
    standard errors (+0.01 for the closed form's own slope) of −1.
    """
    cfg = LoopConfig(rate_noise=True, flicker_sections=SECTIONS)
    b = 3600.0  # °/h: B = 1 °/s, so the closed form is in (°/s)²/Hz with B = 1
    noise = _noise(
        bias_instability_dph=b, flicker_corner_low_hz=LOW_HZ, flicker_corner_high_hz=HIGH_HZ
    )
    step = 1e-3
    x = _generate(noise, cfg, step, 2**22)
    f, p = scipy.signal.welch(x, fs=1.0 / step, nperseg=2**19, return_onesided=False)
    keep = (f >= BAND[0]) & (f <= BAND[1])
    f, p = f[keep], p[keep]
    model = np.asarray(flicker_psd(f, b / DPH_PER_DPS, LOW_HZ, HIGH_HZ, SECTIONS))
    edges = np.geomspace(*BAND, 16)
    idx = np.digitize(f, edges[1:-1])
    T = x.size * step
    ln_ratio, ln_f, sd = [], [], []
    for k in range(15):
        m = idx == k
        ln_ratio.append(np.log(p[m].mean() / model[m].mean()))
        ln_f.append(np.log(f[m]).mean())
        sd.append(np.sqrt(2.0 / (T * (edges[k + 1] - edges[k]))))
    ln_ratio, ln_f, sd = map(np.asarray, (ln_ratio, ln_f, sd))
    assert np.all(np.abs(ln_ratio) < 4.0 * sd)
    ln_p = ln_ratio + np.log(np.asarray(flicker_psd(np.exp(ln_f), 1.0, LOW_HZ, HIGH_HZ, SECTIONS)))
    w = 1.0 / sd**2
    X = np.stack([ln_f, np.ones_like(ln_f)], axis=1)
    cov = np.linalg.inv(X.T @ (w[:, None] * X))
    slope = (cov @ X.T @ (w * ln_p))[0]
    assert abs(slope + 1.0) < 4.0 * np.sqrt(cov[0, 0]) + 0.01


# --- (c) rate random walk ------------------------------------------------------------


def test_rate_random_walk_has_allan_variance_k2_tau_over_3():
    """The walk alone, 2^18 steps of 1 ms: its overlapping Allan variance against the
    discrete walk's exact $q(2m^2+1)/(6m)$, $q = K^2\\Delta t$ ($\\to K^2\\tau/3$), at each
    octave within the 99.99 % χ² interval of Greenhall's edf (α = −2), and the log-log
    slope +1/2 within the bound those intervals put on it."""
    cfg = LoopConfig(rate_noise=True)
    k = DPH_RTH_PER_DPS_RTS  # 1 °/s/√s
    step = 1e-3
    x = _generate(_noise(rate_random_walk_dph_rth=k), cfg, step, 2**18)
    m = 2 ** np.arange(2, 14)
    ad = overlapping_adev(x, 1.0 / step, m * step, alpha=-2, ci=0.9999)
    exact = np.sqrt(step * (2.0 * ad.m**2 + 1.0) / (6.0 * ad.m))
    assert np.all((ad.lo <= exact) & (exact <= ad.hi))
    fit = (ad.m >= 16) & (ad.m <= 1024)
    t, s = np.log(ad.taus[fit]), np.log(ad.adev[fit])
    slope = np.polyfit(t, s, 1)[0]
    edf = [greenhall_edf(-2, mi, x.size) for mi in ad.m[fit][[0, -1]]]
    bound = 4.0 * sum(1.0 / np.sqrt(2.0 * e) for e in edf) / (t[-1] - t[0])
    assert abs(slope - 0.5) < bound + 0.01  # +0.01: exact/K²τ/3 − 1 ≤ 2e-3 from m = 16


# --- (d) the warm-up, and the rate noise in the loop ----------------------------------

WARM_C, WARM_S = 2.0, 0.05
DURATION_S = 4.5  # the raw ZRO settles to 1e-5 of itself by 4 s (slowest pole)
ROWS = 10  # plant_update_rows: the temperature is read every 10 ms


@pytest.fixture(scope="module")
def batch():
    """One compilation, five runs (vmap over params), noise on with the white terms at 0:
    baseline; the warm-up; the warm-up's closed form at every group start as an
    `Environment` table; constant $T_0 + A$; a flicker of very low corners."""
    cfg = LoopConfig(
        duration_s=DURATION_S,
        noise=True,
        compensation=False,
        time_varying_plant=True,
        plant_update_rows=ROWS,
        rate_noise=True,
        adc_bits=None,  # no rounding: without white noise the sense ADC would be a deadband
    )
    base = paper_params(cfg)
    base = eqx.tree_at(lambda p: p.noise, base, _noise())
    t0_c = float(base.environment.temperature_c[0])
    times = np.arange(cfg.n_groups) * ROWS * cfg.decimation * cfg.sample_period_s
    warm = t0_c + np.asarray(warmup_offset_c(_noise(warmup_c=WARM_C, warmup_time_s=WARM_S), times))

    def env(temps):
        return Environment(base.environment.rate_times_s, base.environment.rate_dps, times, temps)

    flat = np.full_like(times, t0_c)
    members = [
        (env(flat), _noise()),
        (env(flat), _noise(warmup_c=WARM_C, warmup_time_s=WARM_S)),
        (env(warm), _noise()),
        (env(flat + WARM_C), _noise()),
        (
            env(flat),
            _noise(
                bias_instability_dph=4e3, flicker_corner_low_hz=1e-12, flicker_corner_high_hz=1e-11
            ),
        ),
    ]
    ps = [eqx.tree_at(lambda p: (p.environment, p.noise), base, m) for m in members]
    for p in ps:
        check_noise_terms(p, cfg)
    stacked = jax.tree.map(lambda *a: jnp.stack(a), *ps)
    tel = jax.jit(jax.vmap(lambda p: run_closed_loop(p, cfg, KEY)))(stacked)
    return cfg, ps, times, jax.tree.map(np.asarray, tel)


@pytest.mark.slow
def test_warmup_temperature_is_the_closed_form(batch):
    """The telemetry's temperature is $T_0 + A(1-e^{-t/\\tau_w})$ at each group's start
    (the plant is re-discretised per group): to round-off."""
    cfg, ps, times, tel = batch
    t0_c = float(ps[0].environment.temperature_c[0])
    group = np.repeat(times, ROWS)[: cfg.n_rows]
    expect = t0_c + WARM_C * (1.0 - np.exp(-group / WARM_S))
    np.testing.assert_allclose(tel.temperature_c[1], expect, rtol=0, atol=1e-12)
    assert np.all(tel.temperature_c[0] == t0_c)


@pytest.mark.slow
def test_warmup_acts_through_the_thermal_coefficients(batch):
    """The warm-up run is the run whose `Environment` table holds the same temperatures:
    every channel to round-off (the tables' interpolation against the closed form,
    1e-15 K, through the plant). Once warm its bias is the constant-($T_0+A$) run's, the
    model's own, to 1e-5 °/s: what is left of the difference of the two start-up
    transients after 4.2 s (it decays at ≈2.8 rad/s; measured 2e-5 °/s at 4 s for a
    4× slower warm-up). The shift is the calibrated raw ZRO tempco (−0.009 °/s/°C,
    `gyrojax.scenario`) times A within 1 %: the start-up residual of both runs
    (0.7 °/s × e^{-2.3·4.2} = 4e-5 °/s, 0.2 % of the shift) and the tempco's
    linearisation (measured 0.06 % at 4.9 s)."""
    cfg, ps, times, tel = batch
    for c in ("rate_dps", "quad_out", "drive_freq_hz", "true_loop_delay_s"):
        a, b = getattr(tel, c)[1], getattr(tel, c)[2]
        assert np.max(np.abs(a - b)) <= 1e-9 * np.max(np.abs(a)), c
    late = slice(-300, None)
    warm = tel.rate_dps[1, late].mean()
    hot = tel.rate_dps[3, late].mean()
    cold = tel.rate_dps[0, late].mean()
    assert warm == pytest.approx(hot, abs=1e-5)
    assert (warm - cold) / WARM_C == pytest.approx(PAPER_ZRO_TEMPCO_RAW_DPS_PER_C, rel=0.01)


@pytest.mark.slow
def test_rate_noise_reads_as_an_equivalent_input_rate(batch):
    """The flicker enters where the FTR's rate feedback does, so the rate output reads
    $\\Omega + \\Omega_n$: the difference from the baseline (the same key, the same loop)
    is the generator's $\\Omega_n$ once the FTR has settled. Corners 1e-12 .. 1e-11 Hz
    make $\\Omega_n$ a constant (its stationary draw at t = 0, then kicks of 1e-7 of it),
    so the loop has no lag to follow; allowed 1e-4 of it: the residual of the loops'
    start-up transients after 4.2 s and Eq. 17's tiny nonlinearity."""
    cfg, ps, times, tel = batch
    seed = run_constants(ps[4], cfg, KEY).key_rate
    omega_n = _generate(ps[4].noise, cfg, cfg.decimation * cfg.sample_period_s, cfg.n_rows, seed)
    diff = tel.rate_dps[4] - tel.rate_dps[0]
    late = slice(-300, None)
    assert abs(omega_n[-1]) > 0.05  # °/s, far above the noise-free loop's round-off
    np.testing.assert_allclose(diff[late], omega_n[late], rtol=1e-4)


# --- (e) vmap and forward mode with the rate-noise state ------------------------------


@pytest.mark.slow
def test_jvp_lanes_and_vmap_carry_the_rate_noise():
    """With bias instability and rate random walk on: `closed_loop_jvp` (lanes, which
    compute every row's rate offset before the scan) against `vmap(jax.jvp)` of the
    primal scan (which carries the state), along B and $f_x$: round-off as in
    tests/test_loop_tangent.py (1e-8 of each derivative, 1e-9 of the primal). A vmap over
    two keys (the custom batching rule) reproduces the single run (1e-9) and the keys'
    rate noise differs."""
    cfg = LoopConfig(duration_s=0.1, noise=True, rate_noise=True, adc_bits=None)
    terms = {"bias_instability_dph": 2e3, "rate_random_walk_dph_rth": 1e4}
    params = paper_params(cfg)
    params = eqx.tree_at(
        lambda p: tuple(getattr(p.noise, k) for k in terms),
        params,
        tuple(jnp.asarray(v) for v in terms.values()),
    )
    zero = jax.tree.map(jnp.zeros_like, params)
    dirs = [
        eqx.tree_at(lambda p: p.noise.bias_instability_dph, zero, jnp.asarray(1e3)),
        eqx.tree_at(lambda p: p.resonator.fx_hz, zero, jnp.asarray(1.0)),
    ]
    T = jax.tree.map(lambda *a: jnp.stack(a), *dirs)
    tel1, d1 = jax.jit(lambda p, t: closed_loop_jvp(p, cfg, KEY, t))(params, T)

    def plain(p, t):
        run = lambda q: _run(q, cfg, KEY, batched=False)  # noqa: E731
        return jax.vmap(lambda x: jax.jvp(run, (p,), (x,)), out_axes=(None, 0))(t)

    tel0, d0 = jax.jit(plain)(params, T)
    for c in ("rate_out", "quad_out", "drive_freq_hz", "d_i"):
        a, b = np.asarray(getattr(d0, c)), np.asarray(getattr(d1, c))
        size = np.max(np.abs(a), axis=1, keepdims=True)
        assert np.max(np.abs(a - b) / np.where(size > 0, size, 1.0)) < 1e-8, c
        p0, p1 = np.asarray(getattr(tel0, c)), np.asarray(getattr(tel1, c))
        assert np.max(np.abs(p0 - p1)) <= 1e-9 * np.max(np.abs(p0)), c
    assert np.max(np.abs(np.asarray(d0.rate_out[0]))) > 0  # B moves the rate output

    keys = jnp.stack([KEY, jax.random.PRNGKey(22)])
    both = jax.jit(jax.vmap(lambda k: run_closed_loop(params, cfg, k)))(keys)
    a, b = np.asarray(both.rate_out), np.asarray(tel0.rate_out)
    assert np.max(np.abs(a[0] - b)) <= 1e-9 * np.max(np.abs(b))
    assert np.max(np.abs(a[1] - a[0])) > 1e-3 * np.max(np.abs(b))


def test_check_noise_terms_names_the_field():
    """Bad levels and terms the config cannot run are `ConfigError`s naming the field."""
    cfg = LoopConfig(duration_s=0.05, noise=True)
    params = paper_params(cfg)

    def with_(**levels):
        keys = tuple(levels)
        return eqx.tree_at(
            lambda p: tuple(getattr(p.noise, k) for k in keys),
            params,
            tuple(jnp.asarray(v, float) for v in levels.values()),
        )

    check_noise_terms(params, cfg)  # defaults: nothing on
    with pytest.raises(ConfigError, match="bias_instability_dph.*rate_noise"):
        check_noise_terms(with_(bias_instability_dph=0.3), cfg)
    with pytest.raises(ConfigError, match="rate_random_walk_dph_rth must be >= 0"):
        check_noise_terms(with_(rate_random_walk_dph_rth=-1.0), cfg.with_(rate_noise=True))
    with pytest.raises(ConfigError, match="flicker_corner_low_hz"):
        bad = with_(bias_instability_dph=0.3, flicker_corner_high_hz=500.0)
        check_noise_terms(bad, cfg.with_(rate_noise=True))
    with pytest.raises(ConfigError, match="warmup_c.*time_varying_plant"):
        check_noise_terms(with_(warmup_c=2.0), cfg)
    with pytest.raises(ConfigError, match="0 < low < high"):
        bad = with_(bias_instability_dph=0.3, flicker_corner_high_hz=1e-4)
        check_noise_terms(bad, cfg.with_(rate_noise=True))
    check_noise_terms(with_(warmup_c=2.0), cfg.with_(time_varying_plant=True))
    check_noise_terms(with_(bias_instability_dph=0.3), cfg.with_(noise=False))  # unused
    with pytest.raises(ConfigError, match="flicker_sections"):
        LoopConfig(flicker_sections=1)


def test_sidecar_records_the_terms_and_older_sidecars_have_them_off():
    """The telemetry sidecar writes `rate_noise`, `flicker_sections` and every level, and
    rebuilds them; a sidecar written before them reads with the terms off (their
    defaults), which reruns the old recording bit for bit (test (a))."""
    from gyrojax.telemetry import config_from_telemetry_sidecar, telemetry_sidecar

    cfg = LoopConfig(duration_s=0.05, rate_noise=True, flicker_sections=7)
    levels = {"bias_instability_dph": 0.3, "rate_random_walk_dph_rth": 0.02, "warmup_c": 2.5}
    p = paper_params(cfg)
    p = eqx.tree_at(
        lambda q: tuple(getattr(q.noise, k) for k in levels),
        p,
        tuple(jnp.asarray(v) for v in levels.values()),
    )
    meta = telemetry_sidecar(p, cfg, seed=0)
    cfg2, p2 = config_from_telemetry_sidecar(meta)
    assert (cfg2.rate_noise, cfg2.flicker_sections) == (True, 7)
    for k, v in levels.items():
        assert float(getattr(p2.noise, k)) == v
    for k in ("rate_noise", "flicker_sections", *levels, "warmup_time_s"):
        del meta["noise"][k]
    for k in ("flicker_corner_low_hz", "flicker_corner_high_hz"):
        del meta["noise"][k]
    cfg3, p3 = config_from_telemetry_sidecar(meta)
    assert not cfg3.rate_noise and cfg3.flicker_sections == LoopConfig.flicker_sections
    assert float(p3.noise.bias_instability_dph) == 0.0 and float(p3.noise.warmup_c) == 0.0
    del meta["noise"]["thermomechanical"]  # a field without a default is still required
    with pytest.raises(RecordingError, match="noise.thermomechanical"):
        config_from_telemetry_sidecar(meta)


@pytest.mark.slow
@pytest.mark.parametrize("generator", ["splitmix", "threefry"])
def test_rate_noise_stream_is_standard_normal_and_apart_from_the_rows(generator):
    """Both generators' rate-noise draws over 4000 rows × 10: mean 0 and variance 1 within
    5 standard errors (1/√n, √(2/n)), no correlation with the loop's own row draws of the
    same rows beyond 5/√n (the streams are apart)."""
    from gyrojax.loop.run import row_normals

    cfg = LoopConfig(rate_noise=True, noise_generator=generator, decimation=20)
    rc = run_constants(paper_params(LoopConfig(duration_s=0.05)), cfg, KEY)
    rows = jnp.arange(4000)
    z = np.asarray(jax.vmap(lambda n: rate_noise_normals(cfg, rc.key_rate, n))(rows))
    w = np.asarray(jax.vmap(lambda n: row_normals(cfg, rc.key_rows, n))(rows))
    n = z.size
    assert abs(z.mean()) < 5.0 / np.sqrt(n)
    assert abs(z.var() - 1.0) < 5.0 * np.sqrt(2.0 / n)
    c = np.corrcoef(z[:, 0], w[:, 0, 0])[0, 1]
    assert abs(c) < 5.0 / np.sqrt(rows.size)


@pytest.mark.slow
def test_chunked_run_carries_the_rate_noise_state():
    """`simulate_closed_loop` in chunks of 30 ms equals one `run_closed_loop` call with
    bias instability and rate random walk on: the state travels in `LoopState` and row
    $n$'s draws depend on (key, $n$) only. Two compilations may round differently:
    1e-9 of the signal, as `test_loop.py::test_chunked_simulation_is_the_same_run`."""
    from gyrojax.loop import simulate_closed_loop

    cfg = LoopConfig(duration_s=0.1, noise=True, rate_noise=True)
    levels = {"bias_instability_dph": 2e3, "rate_random_walk_dph_rth": 1e4}
    p = paper_params(cfg)
    p = eqx.tree_at(
        lambda q: tuple(getattr(q.noise, k) for k in levels),
        p,
        tuple(jnp.asarray(v) for v in levels.values()),
    )
    whole = jax.jit(run_closed_loop, static_argnums=1)(p, cfg, KEY)
    parts = simulate_closed_loop(p, cfg, KEY, chunk_s=0.03)
    a, b = np.asarray(whole.rate_out), np.asarray(parts.rate_out)
    assert np.max(np.abs(a - b)) <= 1e-9 * np.max(np.abs(a))


# --- the warm-up's and a Gauss–Markov rate's closed forms (host-side, numpy) ----------


def _sampled_warmup(amplitude, tau_w, start, record, dt):
    """The warm-up's rate at the midpoints of a `dt` grid: the brute-force oracle."""
    t = start + dt * (np.arange(int(round(record / dt))) + 0.5)
    return amplitude * (1.0 - np.exp(-t / tau_w))


@pytest.mark.parametrize("tau_w", [300.0, 3600.0, 1e6])
def test_warmup_bias_stability_is_the_sampled_trend_std(tau_w):
    """`warmup_bias_stability` against 1 s means of the trend sampled every 1 ms (the
    midpoint rule's error in a 1 s mean is (1 ms)²/24 · a/τ_w², < 1e-9 of the std) with
    white noise's N²/1 s added to the variance."""
    a, start, record, n = 30.0, 20.0, 3600.0, 0.77
    y = _sampled_warmup(a, tau_w, start, record, 1e-3).reshape(-1, 1000).mean(axis=1)
    expect = np.sqrt(np.var(y, ddof=1) + n**2)
    got = warmup_bias_stability(a, tau_w, start, record, 1.0, n)
    assert got == pytest.approx(expect, rel=1e-8)


@pytest.mark.parametrize("tau_w", [300.0, 3600.0, 1e6])
def test_warmup_allan_variance_is_the_sampled_trend_oadev(tau_w):
    """`warmup_allan_variance` (continuous start times) against the overlapping ADEV of the
    trend sampled every 10 ms: the discrete sum over (T−2τ)/τ₀ start times differs from
    the integral by O(τ₀/(T−2τ)) (the end point), < 1e-5 relative for τ ≤ 900 s, and
    the 10 ms means of the trend are its midpoint values to (10 ms/τ_w)²/24. 1e-4."""
    a, start, record, dt = 30.0, 20.0, 3600.0, 1e-2
    y = _sampled_warmup(a, tau_w, start, record, dt)
    taus = np.array([1.0, 10.0, 100.0, 900.0])
    adev = overlapping_adev(y, 1.0 / dt, taus)
    model = warmup_allan_variance(adev.taus, a, tau_w, start, record)
    np.testing.assert_allclose(adev.adev**2, model, rtol=1e-4)
    # τ_w ≫ T: a ramp R = a/τ_w, Allan variance R²τ²/2
    if tau_w > 1e5:
        np.testing.assert_allclose(model, 0.5 * (a / tau_w * taus) ** 2, rtol=1e-2)


def test_gauss_markov_allan_variance_is_its_psd_integral():
    """IEEE 952's Gauss–Markov Allan variance against $4\\int_0^\\infty S(f)\\sin^4(\\pi f\\tau)/
    (\\pi f\\tau)^2df$ of its two-sided PSD $2\\sigma^2T_c/(1+(2\\pi fT_c)^2)$ (scipy quad to
    1e-9), and its random-walk limit $2\\sigma^2\\tau/3T_c$ for τ ≪ T_c (next term
    −3τ/4T_c relative: 0.75 % at τ/T_c = 0.01)."""
    import scipy.integrate

    sigma, tc = 1.3, 300.0
    for tau in (0.5, 12.0, 300.0, 5000.0):

        def integrand(u, tau=tau):  # u = π f τ
            f = u / (np.pi * tau)
            return 2 * sigma**2 * tc / (1 + (2 * np.pi * f * tc) ** 2) * np.sin(u) ** 4 / u**2

        edges = np.pi * np.arange(0, 400)
        num = sum(
            scipy.integrate.quad(integrand, lo, hi)[0]
            for lo, hi in zip(edges[:-1], edges[1:], strict=True)
        )
        num *= 4.0 / (np.pi * tau)
        assert gauss_markov_allan_variance(tau, sigma, tc) == pytest.approx(num, rel=1e-4)
    tau = 3.0
    rw = 2 * sigma**2 * tau / (3 * tc)
    assert gauss_markov_allan_variance(tau, sigma, tc) == pytest.approx(rw, rel=0.008)


def test_paper_warmup_is_calibrated_to_the_raw_bias_stability_only():
    """`paper_warmup_c`: the raw ZRO follows the warm-up at Fig. 18's −0.009 °/s/°C, so the
    std of its 1 s means over the `zro` record (sampled every 1 ms, as above) with the
    ARW's N²/1 s is Fig. 16's 23.3 °/h. The compensated value is then fixed, not fitted:
    the same trend at −0.003 °/s/°C, a third, with the same white noise (Fig. 16 says 5.2).
    The `zro` scenario carries that warm-up; `paper` (short runs, already warm) none."""
    from fitting.reproduce import zro
    from gyrojax import paper
    from gyrojax.calibration import (
        PAPER_ARW_DPH_RTHZ,
        WARMUP_TIME_S,
        ZRO_RECORD_S,
        ZRO_WARMUP_S,
        paper_warmup_c,
    )
    from gyrojax.scenario import build_scenario

    a = paper_warmup_c() * abs(PAPER_ZRO_TEMPCO_RAW_DPS_PER_C) * DPH_PER_DPS
    y = _sampled_warmup(a, WARMUP_TIME_S, ZRO_WARMUP_S, ZRO_RECORD_S, 1e-3)
    one_s = y.reshape(-1, 1000).mean(axis=1)
    n2 = PAPER_ARW_DPH_RTHZ**2
    assert np.sqrt(np.var(one_s, ddof=1) + n2) == pytest.approx(
        paper.BIAS_STABILITY_RAW_DPH, rel=1e-8
    )
    third = np.sqrt((paper.BIAS_STABILITY_RAW_DPH**2 - n2) / 9.0 + n2)
    assert zro.closed_form(True)["bs_dph"] == pytest.approx(third, rel=1e-8)
    sc = build_scenario("zro", duration_s=1.0)
    assert float(sc.params.noise.warmup_c) == paper_warmup_c()
    assert float(sc.params.noise.warmup_time_s) == WARMUP_TIME_S and sc.config.time_varying_plant
    assert float(build_scenario("paper", duration_s=1.0).params.noise.warmup_c) == 0.0


def test_simulate_flags_set_the_noise_terms_and_switch_what_they_need():
    """`gyrojax simulate closed-loop`'s noise-term flags: each sets its `NoiseParams` field;
    B or K turn on the rate-noise state, a warm-up or delay drift the per-row plant; with
    --no-noise they are refused; none given leaves the scenario as built."""
    from gyrojax.cli import build_parser
    from gyrojax.commands.closed_loop import with_noise_terms
    from gyrojax.commands.options import UsageError
    from gyrojax.scenario import build_scenario

    def parse(*flags):
        return build_parser().parse_args(["simulate", "closed-loop", "--out", "x", *flags])

    sc = build_scenario("scale-factor", duration_s=1.0)
    assert with_noise_terms(sc, parse()) is sc
    args = parse(
        "--bias-instability-dph", "0.3", "--flicker-corners-hz", "1e-3", "2",
        "--rate-random-walk-dph-rth", "0.05", "--warmup-c", "2.5", "--warmup-time-s", "600",
        "--delay-drift-s", "1e-9",
    )  # fmt: skip
    out = with_noise_terms(sc, args)
    nz = out.params.noise
    got = [float(getattr(nz, k)) for k in ("bias_instability_dph", "flicker_corner_low_hz")]
    got += [float(getattr(nz, k)) for k in ("flicker_corner_high_hz", "rate_random_walk_dph_rth")]
    got += [float(getattr(nz, k)) for k in ("warmup_c", "warmup_time_s", "delay_drift_s")]
    assert got == [0.3, 1e-3, 2.0, 0.05, 2.5, 600.0, 1e-9]
    assert out.config.rate_noise and out.config.time_varying_plant
    assert not sc.config.rate_noise and not sc.config.time_varying_plant
    check_noise_terms(out.params, out.config)
    with pytest.raises(UsageError, match="--no-noise"):
        with_noise_terms(
            build_scenario("paper", duration_s=1.0, noise=False), parse("--warmup-c", "1")
        )
    with pytest.raises(SystemExit):
        parse("--bias-instability-dph", "-1")
