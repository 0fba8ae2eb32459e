"""`gyrojax allan`: the IEEE 952 fit on records of known coefficients, its covariance
model against direct sums, the NIST SP 1065 values through the command, and bad input."""

import json

import allantools
import numpy as np
import pytest
from scipy import stats
from test_allan import NBS14_10_FREQ, NBS14_10_OADEV, NBS14_1000_OADEV, nbs14_1000

from gyrojax import allan as A
from gyrojax.allan import fit_noise_terms, greenhall_edf, overlapping_adev
from gyrojax.cli import main

# Reported unit per °/s-based unit (°/√s, °/s, °/s/√s, °/s²).
TO_REPORTED = {"N": 60.0, "B": 3600.0, "K": 216000.0, "R": 3600.0**2}


def synth(n, fs, seed, N=0.0, B=0.0, K=0.0, R=0.0, over=8):
    """A rate record (°/s) of the IEEE 952 PSDs with coefficients in the reported units
    (°/√h, °/h, °/h/√h, °/h²), sampled as a sensor does: generated at `over`×fs and
    averaged over each output sample, so the short-τ Allan variance of flicker and rate
    random walk is the continuous one (for flicker drawn at fs itself it is 1.20× it at
    one sample). White: σ = N/√δ per fine sample δ; flicker: Kasdin & Walter with
    Q_d = B² (two-sided PSD B²/2πf, `test_allan.kasdin_flicker`); rate random walk:
    cumulative sum of K√δ·normal; ramp R·t."""
    n_, b_, k_, r_ = (v / TO_REPORTED[t] for t, v in zip("NBKR", (N, B, K, R), strict=True))
    rng = np.random.default_rng(seed)
    d, nf = 1.0 / (fs * over), n * over
    y = np.zeros(nf)
    if n_:
        y += n_ / np.sqrt(d) * rng.normal(size=nf)
    if b_:
        state = np.random.get_state()  # noqa: NPY002 (allantools uses the legacy RNG)
        try:
            np.random.seed(seed)  # noqa: NPY002
            noise = allantools.Noise(nr=nf, qd=b_**2, b=-1)
            noise.generateNoise()
            y += noise.time_series
        finally:
            np.random.set_state(state)  # noqa: NPY002
    if k_:
        y += np.cumsum(k_ * np.sqrt(d) * rng.normal(size=nf))
    y = y.reshape(n, over).mean(axis=1)
    return y + r_ * np.arange(n) / fs if r_ else y


# --- the covariance model against direct sums -----------------------------------------


@pytest.mark.parametrize("mi, mj, ni, nj", [(3, 5, 40, 36), (2, 30, 200, 150), (50, 120, 600, 400)])
def test_lag_sums_match_the_double_sums(mi, mj, ni, nj):
    """Σ_k Σ_l C_t C_t' over every (k, l) pair, done directly, against the lag grid: equal
    except flicker's h² ln h on the coarse part of the grid (trapezoid, < 0.5 %); and the
    ramp's Cov(Σd_i, Σd_j) against the direct double sum over the telescoped weights."""
    terms = ("Q", "N", "B", "K")
    lag = np.arange(nj)[None, :] - np.arange(ni)[:, None]
    offs = (np.arange(3)[None, :] * mj - np.arange(3)[:, None] * mi).ravel()
    ww = np.outer([1, -2, 1], [1, -2, 1]).ravel()
    c = [A._angle_gencov(t, lag[..., None] + offs, 0.1) @ ww for t in terms]
    direct = np.array([[np.sum(a * b) for b in c] for a in c])
    got = A._pair_moments(mi, mj, ni, nj, 0.1, terms)
    # Every lag is on the grid where the span (with flicker's tail) is under 257 lags:
    # exact but for flicker's tail. Beyond, the trapezoid rule on the piecewise-polynomial
    # C² of the other terms errs by ~ stride²/span² (measured 2.5e-4 here): 1e-3.
    exact = 4 * (mi + mj) + 2 * (mi + mj) < 257
    tol = np.full((4, 4), 1e-9 if exact else 1e-3)
    tol[2, :] = tol[:, 2] = 5e-3
    assert np.all(np.abs(got - direct) <= tol * np.abs(direct).max(axis=1, keepdims=True))

    def weights(m, n):
        p = np.arange(n + 2 * m)
        return 1.0 * ((p >= 2 * m) & (p < n + 2 * m)) - 2.0 * ((p >= m) & (p < n + m)) + (p < n)

    u, v = weights(mi, ni), weights(mj, nj)
    p = np.arange(u.size)[:, None] - np.arange(v.size)[None, :]
    direct = np.array([u @ A._angle_gencov(t, p, 0.1) @ v for t in terms])
    # exact where every lag of each block pair is on its 129-point grid, else the same
    # trapezoid bound as above
    rel = 1e-9 if ni + nj + 2 * (mi + mj) < 128 else 1e-3
    got = A._sum_covariance(mi, mj, ni, nj, 0.1, terms)
    assert np.all(np.abs(got - direct) <= rel * np.abs(direct).max())


def test_white_variance_is_greenhalls():
    """For white rate noise the model's Var σ̂² = 2σ⁴/ν with ν Greenhall's edf
    (`greenhall_edf`, exact 2n²/(3n − 1) at m = 1): an independent computation."""
    r = overlapping_adev(np.random.default_rng(0).normal(size=4096), 10.0)
    cov = A.avar_covariance_model(r, ("N",)).covariance([0.1])
    nu = np.array([greenhall_edf(0, m, r.n_samples) for m in r.m])
    assert np.diag(cov) == pytest.approx(2 * (0.1 / r.taus) ** 2 / nu, rel=2e-3)
    rho = cov[0, 1] / np.sqrt(cov[0, 0] * cov[1, 1])
    assert 0 < rho < 1  # overlapping neighbours are correlated


# --- known coefficients, each term alone and together ----------------------------------

CASES = {
    # name: (coefficients, present terms). Levels set so that each present term
    # dominates over at least a decade of τ at fs = 10 Hz, 2^14 samples (27 min).
    "N": (dict(N=0.2), "N"),
    "B": (dict(B=2.0, N=0.005), "B"),
    "K": (dict(K=100.0, N=0.01), "K"),
    "R": (dict(R=500.0, N=0.05), "NR"),
    "NBK": (dict(N=0.1, B=1.0, K=100.0), "NBK"),
}


@pytest.fixture(scope="module")
def fits():
    out = {}
    for name, (coeffs, _) in CASES.items():
        y = synth(2**14, 10.0, seed=7, **coeffs)
        out[name] = fit_noise_terms(overlapping_adev(y, 10.0))
    return out


@pytest.mark.parametrize("case", list(CASES))
def test_known_coefficients(fits, case):
    """Each present term within 4 reported σ of its truth (the coverage test below shows
    the σ honest for N and K); terms absent from the record not reported present (their
    upper bound, √(ĉ + 2 sd), is what is printed instead). A weak white floor (N) may go
    either way and is not checked where it is a nuisance."""
    coeffs, present = CASES[case]
    fit = fits[case]
    for name, term in fit.terms.items():
        truth = coeffs.get(name, 0.0)
        if name in present:
            assert term.present, (name, term)
            assert abs(term.value - truth) < 4 * term.std, (name, term, truth)
        elif truth == 0.0:
            assert not term.present or term.value < 4 * term.std, (name, term)
            if not term.present:
                assert term.value is None and term.upper_bound >= 0
    assert np.all(fit.fit_adev > 0)


def _z_scores(seeds, n=2**14):
    z = []
    for seed in seeds:
        y = synth(n, 10.0, seed, N=0.2, K=100.0)
        t = fit_noise_terms(overlapping_adev(y, 10.0)).terms
        z.append([(t["N"].value - 0.2) / t["N"].std, (t["K"].value - 100.0) / t["K"].std])
    return np.array(z)


def test_coverage_quick():
    """Two records of N + K: every fitted value within 4 of its reported σ."""
    assert np.all(np.abs(_z_scores(range(100, 102))) < 4)


@pytest.mark.slow
def test_coverage_of_the_reported_std():
    """24 seeded records of N = 0.2 °/√h and K = 100 °/h/√h (crossing at 12 s): the count
    of |N̂ − N| ≤ σ̂_N (and of K) is within the 1e-3 two-sided quantiles of a
    Binomial(24, 0.683), 9..22, and the rms z-score within 0.6..1.6 (χ²_24 at 1e-3:
    rms 0.53..1.53 for independent normal z, widened a little for the delta method).
    Measured while building it: 13/24 and 18/24 within 1σ, rms 1.18 and 1.05 (the
    non-negative fit of B pulls N low by about half a σ)."""
    z = _z_scores(range(24))
    lo, hi = stats.binom.ppf(5e-4, 24, A.ONE_SIGMA), stats.binom.isf(5e-4, 24, A.ONE_SIGMA)
    inside = np.sum(np.abs(z) <= 1, axis=0)
    assert np.all((lo <= inside) & (inside <= hi)), (inside, lo, hi)
    rms = np.sqrt(np.mean(z**2, axis=0))
    assert np.all((0.6 < rms) & (rms < 1.6)), rms


# --- the command ----------------------------------------------------------------------


def write_csv(path, columns):
    names = list(columns)
    rows = zip(*(columns[k] for k in names), strict=True)
    path.write_text(
        ",".join(names) + "\n" + "".join(",".join(repr(float(v)) for v in r) + "\n" for r in rows)
    )
    return path


@pytest.mark.parametrize(
    "data, reference", [(NBS14_10_FREQ, NBS14_10_OADEV), (None, NBS14_1000_OADEV)]
)
def test_nist_sp1065_through_the_command(tmp_path, data, reference, capsys):
    """The NBS14 sets of NIST SP 1065 (allantools' wheel ships no test data; the sets are
    rebuilt in `test_allan`): the command's curve equals `allantools.oadev` and the
    published 7-digit values, with a time column and with --sample-rate-hz."""
    y = np.array(data, dtype=float) if data is not None else nbs14_1000()
    taus = ",".join(str(t) for t in reference)
    csv = write_csv(tmp_path / "nbs.csv", {"time_s": np.arange(y.size) * 1.0, "rate_dps": y})
    for extra in ([], ["--sample-rate-hz", "1"]):
        out = tmp_path / "nbs.json"
        argv = ["allan", str(csv), "--taus", taus, "--terms", "N", "--json", str(out)]
        assert main(argv + extra) == 0
        curve = json.loads(out.read_text())["curve"]
        _, oadev, _, _ = allantools.oadev(y, rate=1.0, data_type="freq", taus=list(reference))
        assert curve["adev_dps"] == pytest.approx(list(oadev), rel=1e-12)
        assert [f"{v:.6e}" for v in curve["adev_dps"]] == list(reference.values())
    capsys.readouterr()


def test_outputs_units_and_scale_factor(tmp_path, capsys):
    """JSON coefficients in the stated units equal the library's; a record in LSB with
    --scale-factor gives the same; a table with ±1σ and units, and a figure."""
    y = synth(4096, 10.0, 3, N=0.2, K=100.0)
    t = np.arange(y.size) / 10.0
    csv = write_csv(tmp_path / "r.csv", {"time_s": t, "rate_dps": y})
    lsb = write_csv(tmp_path / "lsb.csv", {"t": t, "raw": y * 250.0})
    assert main(["allan", str(csv), "--json", str(tmp_path / "a.json")]) == 0
    text = capsys.readouterr().out
    assert "deg/sqrt(h)" in text and "±" in text and "deg/h/sqrt(h)" in text
    argv = ["allan", str(lsb), "--time-column", "t", "--rate-column", "raw"]
    argv += ["--scale-factor", "250", "--json", str(tmp_path / "b.json")]
    assert main(argv + ["--plot", str(tmp_path / "b.png")]) == 0
    a, b = (json.loads((tmp_path / f).read_text()) for f in ("a.json", "b.json"))
    fit = fit_noise_terms(overlapping_adev(y, 10.0))
    for name in "NBKR":
        ca, cb, term = a["coefficients"][name], b["coefficients"][name], fit.terms[name]
        assert ca["unit"] == A.TERM_UNITS[name]
        if term.present:
            assert ca["value"] == pytest.approx(term.value, rel=1e-9)
            assert ca["std"] == pytest.approx(term.std, rel=1e-9)
            assert cb["value"] == pytest.approx(ca["value"], rel=1e-9)
        else:
            assert ca["value"] is None and ca["upper_bound"] == pytest.approx(term.upper_bound)
    assert a["curve"]["adev_dps"] == pytest.approx(list(overlapping_adev(y, 10.0).adev), rel=1e-12)
    assert a["curve"]["fit_adev_dps"] == pytest.approx(list(fit.fit_adev), rel=1e-9)
    assert (tmp_path / "b.png").read_bytes()[:4] == b"\x89PNG"
    capsys.readouterr()


def test_telemetry_recording(capsys):
    """The bundled gyrojax-telemetry/1 recording: its rate_dps channel at the output rate."""
    from gyrojax.datasets import bundled_path
    from gyrojax.telemetry import read_telemetry

    path = bundled_path("online_paper.csv")
    rec = read_telemetry(path)
    assert main(["allan", str(path), "--terms", "N,B"]) == 0
    out = capsys.readouterr().out
    assert f"{rec.columns['rate_dps'].size} samples at {rec.config.output_rate_hz:g} Hz" in out


def test_tau_min_fits_a_filtered_record_above_its_filter(tmp_path, capsys):
    """White rate noise (N = 0.5 °/√h) through a first-order low-pass of unit DC gain and
    time constant T = 0.05 s, as a rate output's filter leaves it: its Allan variance
    falls short of N²/τ by ≈ 3T/2τ. Fitted from one sample the terms cannot follow the
    filtered start: χ²/dof far above `CHI2_WARNING`, a warning, the JSON says so. From
    `--tau-min` 100T = 5 s the shortfall is ≤ 1.5 % of the variance (≤ 0.75 % of N, at
    the first point; less after weighting), so N is the truth within 3σ + 0.0075 N."""
    import scipy.signal

    from gyrojax.commands.allan import CHI2_WARNING

    fs, T, truth = 100.0, 0.05, 0.5
    rng = np.random.default_rng(4)
    white = truth / TO_REPORTED["N"] * np.sqrt(fs) * rng.normal(size=2**17)
    a = np.exp(-1.0 / (fs * T))
    y = scipy.signal.lfilter([1.0 - a], [1.0, -a], white)
    csv = write_csv(tmp_path / "lp.csv", {"time_s": np.arange(y.size) / fs, "rate_dps": y})
    runs = {}
    for name, extra in (("all", []), ("above", ["--tau-min", "5"])):
        out = tmp_path / f"{name}.json"
        assert main(["allan", str(csv), "--json", str(out), *extra]) == 0
        runs[name] = (json.loads(out.read_text()), capsys.readouterr().err)
    doc, err = runs["all"]
    assert doc["fit"]["chi2_per_dof"] > CHI2_WARNING and not doc["fit"]["describes_curve"]
    assert "--tau-min" in err
    doc, err = runs["above"]
    assert doc["fit"]["describes_curve"] and "warning" not in err
    assert doc["input"]["tau_min_s"] == 5.0 and min(doc["curve"]["tau_s"]) >= 5.0
    n = doc["coefficients"]["N"]
    assert n["present"] and abs(n["value"] - truth) <= 3 * n["std"] + 0.0075 * truth, n


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--tau-min", "1e6"], "--tau-min 1e\\+06 leaves no averaging time"),
        (["--tau-min", "1", "--taus", "1,2"], "give --taus or --tau-min"),
    ],
    ids=["beyond-the-grid", "with-taus"],
)
def test_tau_min_usage_errors(tmp_path, capsys, extra, message):
    import re

    y = synth(4096, 10.0, 5, N=0.2)
    csv = write_csv(tmp_path / "r.csv", {"time_s": np.arange(y.size) / 10.0, "rate_dps": y})
    assert main(["allan", str(csv), *extra]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and re.search(message, err), err


@pytest.mark.parametrize(
    "columns, extra, message",
    [
        (None, [], "does not exist"),
        ({"time_s": [0.0, 0.1, 0.2, 0.3], "w": [1.0] * 4}, [], "missing column 'rate_dps'"),
        ({"time_s": [0.0, 0.1, 0.1, 0.3], "rate_dps": [1.0] * 4}, [], "row 4.*does not increase"),
        ({"time_s": [0.0, 0.1, 0.2, 0.4, 0.5], "rate_dps": [1.0] * 5}, [], "row 5.*time step"),
        ({"time_s": [0.0, 0.1], "rate_dps": [1.0, 2.0]}, [], "2 rate samples"),
        ({"rate_dps": [1.0, 2.0, 3.0, 4.0]}, [], "missing column 'time_s'"),
    ],
    ids=["missing-file", "missing-column", "not-increasing", "not-uniform", "short", "no-time"],
)
def test_bad_input_is_one_line_exit_2(tmp_path, capsys, columns, extra, message):
    import re

    path = tmp_path / "bad.csv"
    if columns is not None:
        write_csv(path, columns)
    assert main(["allan", str(path), *extra]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and re.search(message, err), err
    assert "bad.csv" in err
