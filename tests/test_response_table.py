"""Lab frequency-response tables: reading every accepted layout, and fitting them honestly.

Truth recovery and coverage on synthetic tables, an independent oracle (scipy's
`curve_fit` on its own model code), robustness to what measured tables carry (outliers,
repeated and unsorted frequencies, drift), every malformed input refused with file, row
and column, the plot, the JSON, and the bundled example.
"""

from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path

import numpy as np
import pytest
import scipy.optimize

from fitting.table.fit import (
    IDENTIFIES,
    OUTLIER_SIGMA,
    fit_response_table,
    response_model,
)
from fitting.table.plots import plot_response_fit
from gyrojax.errors import (
    ConfigError,
    FitNotConverged,
    GyrojaxError,
    NotIdentified,
    RecordingError,
    ResonanceNotInSweep,
)
from gyrojax.io import format_json
from gyrojax.table_io import (
    ResponseTable,
    format_response_table,
    looks_like_response_table,
    read_response_table,
)

DATA = Path(__file__).resolve().parents[1] / "data"

# The paper's drive mode on the bench: 0.25 V peak, 0.1 % noise per component, 1.6 %
# feedthrough, a 12 us delay, across +-3 Hz (+-7 linewidths).
F0, Q0, PEAK = 3436.88, 8129.82, 0.25
W0 = 2.0 * math.pi * F0
PAPER = {
    "f_hz": F0,
    "Q": Q0,
    "gain": PEAK * W0**2 / Q0,
    "delay_slope_s": 12e-6,
    "reference_phase_deg": 35.0,
    "background": 0.004 * np.exp(1j * math.radians(60.0)),
    "reference_freq_hz": F0,
}
NOISE = 2.5e-4
PAPER_FREQ = F0 + np.linspace(-3.0, 3.0, 201)
# A low-Q resonator (in air) measured over a wide band: the delay slope is resolved.
F1, Q1 = 10_000.0, 50.0
LOW_Q = {
    "f_hz": F1,
    "Q": Q1,
    "gain": 1.0 * (2.0 * math.pi * F1) ** 2 / Q1,
    "delay_slope_s": 20e-6,
    "reference_phase_deg": -20.0,
    "background": 0.02 + 0.01j,
    "reference_freq_hz": F1,
}
LOW_Q_FREQ = np.linspace(5_000.0, 15_000.0, 301)


def synth(seed, truth=PAPER, freq=PAPER_FREQ, noise=NOISE):
    rng = np.random.default_rng(seed)
    z = response_model(freq, **truth)
    return freq, z + noise * (rng.standard_normal(freq.size) + 1j * rng.standard_normal(freq.size))


def truth_of(truth):
    out = {k: v for k, v in truth.items() if k not in ("background", "reference_freq_hz")}
    out["background_re"] = truth["background"].real
    out["background_im"] = truth["background"].imag
    out["bandwidth_hz"] = truth["f_hz"] / truth["Q"]
    out["peak_amplitude"] = truth["gain"] * truth["Q"] / (2 * math.pi * truth["f_hz"]) ** 2
    return out


def z_scores(result, truth):
    t = truth_of(truth)
    return {n: (result.value(n) - t[n]) / result.std(n) for n in result.names}


def write(path: Path, text: str) -> Path:
    path.write_text(text, encoding="utf-8")
    return path


# --- truth recovery ------------------------------------------------------------------


@pytest.mark.slow
def test_paper_table_recovers_truth_and_holds_an_unresolved_delay(tmp_path):
    f, z = synth(0)
    path = write(tmp_path / "t.csv", format_response_table(f, z))
    table = read_response_table(path)
    res = fit_response_table(table, reference_freq_hz=F0)
    assert res.converged and res.loss == "linear"
    # Across 7 linewidths a 12 us delay is degenerate with the feedthrough: held at 0.
    assert res.fixed == {"delay_slope_s": 0.0}
    assert any("delay slope is not identified" in n for n in res.notes)
    for name, z_ in z_scores(res, PAPER).items():
        assert abs(z_) <= 4.0, (name, z_)
    # The noise is estimated from the residual (2N - p = 396 dof: 3.6 % std).
    assert res.noise == pytest.approx(NOISE, rel=0.15)
    assert res.outlier_rows == ()
    assert not any("correlated" in n for n in res.notes)
    assert res.std("f_hz") < 2e-4  # 1/2000 of a linewidth: the table is informative


def test_broadband_table_resolves_the_delay_slope():
    f, z = synth(1, LOW_Q, LOW_Q_FREQ, noise=1e-3)
    res = fit_response_table(ResponseTable.from_arrays(f, z), reference_freq_hz=F1)
    assert "delay_slope_s" in res.names and not res.fixed
    for name, z_ in z_scores(res, LOW_Q).items():
        assert abs(z_) <= 4.0, (name, z_)
    assert res.std("delay_slope_s") < 0.05 * LOW_Q["delay_slope_s"]
    # The default reference is the table frequency with the largest response; the same
    # fit's phase there follows by the delay: phi' = phi + 360 (f' - f) tau.
    res2 = fit_response_table(ResponseTable.from_arrays(f, z))
    fr = res2.reference_freq_hz
    assert fr in f
    tau = res.value("delay_slope_s")
    moved = res.value("reference_phase_deg") + 360.0 * (fr - F1) * tau
    assert res2.value("reference_phase_deg") == pytest.approx(moved, abs=1e-6)
    assert res2.value("f_hz") == pytest.approx(res.value("f_hz"), abs=1e-7)


# Coverage. Over n = 40 seeds the number of |error| <= 2 std of one parameter is
# Binomial(40, 0.9545) when the std is honest: mean 38.2, sd 1.32. The exact lower tail
# P(X <= 31) = 6.3e-5 (scipy.stats.binom.cdf(31, 40, 0.9545)), so >= 32 of 40 is required:
# over the 19 parameter checks below a family false-alarm rate below 1.2e-3 (the seeds
# are fixed, so the test is deterministic; the bound says how unlucky they would have
# to be). Too-large stds would pass that count, so the mean of z^2 is also checked: for
# 40 independent N(0, 1) it is chi2_40/40, inside [0.37, 2.05] with probability
# 1 - 2e-4 (chi2.ppf(1e-4, 40)/40, chi2.ppf(1 - 1e-4, 40)/40).
N_SEEDS = 40
MIN_WITHIN_2SIGMA = 32


@pytest.mark.slow
@pytest.mark.parametrize(
    "case",
    ["least-squares", "huber", "broadband-delay"],
)
def test_stds_are_honest_over_seeds(case):
    if case == "broadband-delay":
        truth, freq, noise, kw = LOW_Q, LOW_Q_FREQ, 1e-3, {}
    else:
        truth = dict(PAPER, delay_slope_s=0.0)
        freq, noise = PAPER_FREQ, NOISE
        kw = {"fit_delay": False, "robust": case == "huber"}
    zs = []
    for seed in range(100, 100 + N_SEEDS):
        f, z = synth(seed, truth, freq, noise)
        res = fit_response_table(
            ResponseTable.from_arrays(f, z), reference_freq_hz=truth["reference_freq_hz"], **kw
        )
        zs.append(z_scores(res, truth))
    for name in zs[0]:
        if name in ("bandwidth_hz", "peak_amplitude"):
            continue  # derived from f, Q, gain
        e = np.array([z_[name] for z_ in zs])
        within = int(np.sum(np.abs(e) <= 2.0))
        assert within >= MIN_WITHIN_2SIGMA, (case, name, within, e)
        assert 0.37 <= float(np.mean(e**2)) <= 2.05, (case, name, np.mean(e**2))


def test_curve_fit_oracle_agrees_on_values_and_stds():
    """scipy's curve_fit, with its own model code, on the same stacked data."""
    truth = dict(PAPER, delay_slope_s=0.0)
    f, z = synth(7, truth)
    res = fit_response_table(ResponseTable.from_arrays(f, z), fit_delay=False, reference_freq_hz=F0)

    def model(ff, f0, q, g, phi_deg, b_re, b_im):
        n = ff.size // 2
        w, w0 = 2 * np.pi * ff[:n], 2 * np.pi * f0
        den = (w0**2 - w**2) ** 2 + (w * w0 / q) ** 2
        h_re, h_im = (w0**2 - w**2) / den, -(w * w0 / q) / den
        c, s = np.cos(np.radians(phi_deg)), -np.sin(np.radians(phi_deg))
        return np.r_[g * (h_re * c - h_im * s) + b_re, g * (h_re * s + h_im * c) + b_im]

    p0 = [F0 + 0.01, Q0 * 1.02, truth["gain"] * 0.98, 34.0, 0.0, 0.0]
    popt, pcov = scipy.optimize.curve_fit(
        model, np.r_[f, f], np.r_[z.real, z.imag], p0=p0, xtol=1e-14, ftol=1e-14, maxfev=20000
    )
    names = ("f_hz", "Q", "gain", "reference_phase_deg", "background_re", "background_im")
    for k, name in enumerate(names):
        std = math.sqrt(pcov[k, k])
        assert res.value(name) == pytest.approx(popt[k], abs=1e-4 * std), name
        assert res.std(name) == pytest.approx(std, rel=1e-3), name
    # ... and both are near the analytic truth.
    assert abs(popt[0] - F0) < 4 * math.sqrt(pcov[0, 0])
    assert abs(popt[1] - Q0) < 4 * math.sqrt(pcov[1, 1])


# --- every layout reads to the same numbers -------------------------------------------


def _labone(f, z, *, with_xy=True):
    """A LabOne-sweeper-like export: `;`, many extra columns, NaN in unused stddevs."""
    cols = ["chunk", "timestamp", "grid", "bandwidth", "tc", "settling", "count", "frequency"]
    if with_xy:
        cols += ["x", "xstddev", "y", "ystddev"]
    cols += ["r", "rstddev", "phase", "phasestddev", "auxin0"]
    lines = ["% LabOne-like export (synthetic); r in V rms, phase in rad", ";".join(cols)]
    for k, (fk, zk) in enumerate(zip(f, z, strict=True)):
        vals = {
            "chunk": "0",
            "timestamp": str(1000 + k),
            "grid": repr(float(fk)),
            "bandwidth": "6.8",
            "tc": "0.01",
            "settling": "0.05",
            "count": "1",
            "frequency": repr(float(fk)),
            "x": repr(float(zk.real)),
            "y": repr(float(zk.imag)),
            "r": repr(float(abs(zk))),
            "phase": repr(float(np.angle(zk))),
            "xstddev": "nan",
            "ystddev": "nan",
            "rstddev": "nan",
            "phasestddev": "nan",
            "auxin0": "not-a-number",
        }
        lines.append(";".join(vals[c] for c in cols))
    return "\n".join(lines) + "\n"


def _polar(f, z, header, phase, sep=","):
    lines = [sep.join(header)]
    for fk, zk, pk in zip(f, z, phase, strict=True):
        lines.append(sep.join(repr(float(v)) for v in (fk, abs(zk), pk)))
    return "\n".join(lines) + "\n"


@pytest.mark.slow
def test_every_layout_reads_to_the_same_numbers(tmp_path):
    f, z = synth(3, freq=PAPER_FREQ[::5])
    rad = np.angle(z)
    texts = {
        "xy": format_response_table(f, z),
        "amp_deg": format_response_table(f, z, style="amplitude_phase_deg"),
        "amp_rad": _polar(f, z, ["freq_hz", "amplitude", "phase"], rad),
        "semicolon": format_response_table(f, z, delimiter=";"),
        "tab_upper": format_response_table(f, z, delimiter="\t").replace(
            "freq_hz\tx\ty", "Frequency_Hz\tX\tY"
        ),
        "mapped": _polar(f, z, ["Freq (Hz)", "R", "Theta"], np.degrees(rad)),
        "labone": _labone(f, z),
        "labone_polar": _labone(f, z, with_xy=False),
        "comments": "# bench 3, 2026-07-04\n% operator: me\n\n"
        + format_response_table(f, z, comments=["inner comment"]),
    }
    kwargs = {"mapped": {"columns": {"freq_hz": "Freq (Hz)", "amplitude": "R", "phase": "Theta"}}}
    kwargs["mapped"]["phase_unit"] = "deg"
    tables = {
        k: read_response_table(write(tmp_path / f"{k}.csv", t), **kwargs.get(k, {}))
        for k, t in texts.items()
    }
    atol = 1e-12 * np.max(np.abs(z))
    for k, t in tables.items():
        np.testing.assert_array_equal(t.freq_hz, f, err_msg=k)
        np.testing.assert_allclose(t.response, z, rtol=0, atol=atol, err_msg=k)
    assert tables["labone"].columns == {"freq_hz": "frequency", "x": "x", "y": "y"}
    assert tables["labone"].delimiter == ";"
    assert tables["labone_polar"].phase_unit == "rad"
    assert tables["amp_deg"].phase_unit == "deg"
    assert tables["mapped"].columns["phase"] == "Theta"
    # Row numbers are file lines: 3 preamble lines, a comment, then the header at line 5.
    assert tables["comments"].rows[0] == 6
    fits = {k: fit_response_table(tables[k], fit_delay=False) for k in ("xy", "labone_polar")}
    assert fits["xy"].value("Q") == pytest.approx(fits["labone_polar"].value("Q"), rel=1e-9)


def test_units_in_header_names(tmp_path):
    f, z = synth(6, freq=PAPER_FREQ[::10])
    lines = ["Frequency (kHz),Amplitude [V],Phase (deg)"]
    for fk, zk in zip(f, z, strict=True):
        values = (fk / 1e3, abs(zk), np.degrees(np.angle(zk)))
        lines.append(",".join(repr(float(v)) for v in values))
    table = read_response_table(write(tmp_path / "k.csv", "\n".join(lines) + "\n"))
    np.testing.assert_allclose(table.freq_hz, f, rtol=1e-15)
    np.testing.assert_allclose(table.response, z, rtol=0, atol=1e-12 * np.max(np.abs(z)))
    assert table.phase_unit == "deg" and any("kHz" in n or "1000" in n for n in table.notes)
    bad = write(tmp_path / "w.csv", "Freq [rad/s],x,y\n1,2,3\n2,3,4\n")
    with pytest.raises(RecordingError, match=r"row 1, column 'Freq \[rad/s\]'.*not understood"):
        read_response_table(bad)


def test_decimal_commas_with_semicolons(tmp_path):
    text = format_response_table(*synth(4, freq=PAPER_FREQ[::10]), delimiter=";")
    head, *rows = text.splitlines()
    comma = "\n".join([head, *(r.replace(".", ",") for r in rows)]) + "\n"
    a = read_response_table(write(tmp_path / "dot.csv", text))
    b = read_response_table(write(tmp_path / "comma.csv", comma))
    np.testing.assert_array_equal(a.response, b.response)
    assert any("decimal comma" in n for n in b.notes)


def test_looks_like_response_table(tmp_path):
    assert looks_like_response_table(write(tmp_path / "t.csv", _labone(*synth(5))))
    assert not looks_like_response_table(DATA / "chirp_20s.csv")
    assert not looks_like_response_table(tmp_path / "absent.csv")
    assert not looks_like_response_table(write(tmp_path / "n.csv", "freq_hz,foo\n1,2\n"))


# --- robustness -------------------------------------------------------------------


@pytest.mark.parametrize("loss", ["huber", "soft_l1"])
def test_a_50_sigma_outlier_is_flagged_and_the_robust_fit_ignores_it(tmp_path, loss):
    f, z = synth(11)
    k = 60  # off resonance, where one bad point pulls a least-squares fit most
    z[k] += 50.0 * NOISE * np.exp(1j * 0.7)
    table = read_response_table(write(tmp_path / "t.csv", format_response_table(f, z)))
    row = k + 2  # the header is row 1
    plain = fit_response_table(table, fit_delay=False, reference_freq_hz=F0)
    assert plain.outlier_rows == (row,)
    assert any(f"row {row} lies more than" in n and "robust=True" in n for n in plain.notes)
    robust = fit_response_table(
        table, fit_delay=False, robust=True, loss=loss, reference_freq_hz=F0
    )
    assert robust.outlier_rows == (row,) and robust.loss == loss
    truth = dict(PAPER, delay_slope_s=0.0)
    for name, z_ in z_scores(robust, truth).items():
        assert abs(z_) <= 4.0, (name, z_)
    # The robust noise is the clean table's; the least-squares one is inflated.
    assert robust.noise == pytest.approx(NOISE, rel=0.15)
    assert plain.noise > 1.5 * NOISE


@pytest.mark.slow
def test_absurd_but_finite_values_do_not_break_the_fit(tmp_path):
    f, z = synth(12)
    z[50] = 1e90
    table = read_response_table(write(tmp_path / "t.csv", format_response_table(f, z)))
    with pytest.raises(RecordingError) as e:
        fit_response_table(table)
    msg = str(e.value)
    assert str(tmp_path / "t.csv") in msg and "row 52" in msg and "column" in msg
    res = fit_response_table(table, robust=True, reference_freq_hz=F0)
    assert res.outlier_rows == (52,) and res.diagnostics["points_fitted"] == 200
    assert abs(z_scores(res, PAPER)["f_hz"]) < 4
    json.loads(format_json(res.to_json()))  # finite throughout


@pytest.mark.slow
def test_unsorted_and_repeated_frequencies(tmp_path):
    f, z = synth(13)
    perm = np.random.default_rng(0).permutation(f.size)
    k = 17
    z_bad = z.copy()
    z_bad[perm[k]] += 40 * NOISE  # the point written at file row k + 2
    sorted_fit = fit_response_table(ResponseTable.from_arrays(f, z_bad), fit_delay=False)
    shuffled = read_response_table(
        write(tmp_path / "s.csv", format_response_table(f[perm], z_bad[perm]))
    )
    shuffled_fit = fit_response_table(shuffled, fit_delay=False)
    for name in sorted_fit.names:
        a, b = sorted_fit.value(name), shuffled_fit.value(name)
        assert b == pytest.approx(a, abs=1e-6 * sorted_fit.std(name)), name
    assert shuffled_fit.outlier_rows == (k + 2,)
    np.testing.assert_allclose(shuffled_fit.residual, sorted_fit.residual[perm], atol=1e-12)

    # An up sweep then a down sweep over the same frequencies, independent noise.
    f2, z2 = synth(14)
    both = ResponseTable.from_arrays(np.r_[f, f2[::-1]], np.r_[z, z2[::-1]])
    once = fit_response_table(ResponseTable.from_arrays(f, z), fit_delay=False)
    twice = fit_response_table(both, fit_delay=False, reference_freq_hz=F0)
    assert twice.diagnostics["distinct_frequencies"] == f.size
    assert twice.diagnostics["points"] == 2 * f.size
    for name, z_ in z_scores(twice, dict(PAPER, delay_slope_s=0.0)).items():
        assert abs(z_) <= 4.0, (name, z_)
    assert twice.std("Q") / once.std("Q") == pytest.approx(1 / math.sqrt(2), rel=0.15)


def test_drift_between_points_is_reported():
    """An up sweep then a down sweep while f drifts by 5 mHz (1 % of a linewidth, ~50 std).

    The two passes disagree, so the residuals are correlated in acquisition order and
    anti-correlated in frequency order (neighbours there come from opposite passes).
    (One monotone sweep cannot show a drift: it looks like a change of Q.)
    """
    f = np.r_[PAPER_FREQ, PAPER_FREQ[::-1]]
    t = np.linspace(-0.5, 0.5, f.size)
    z = response_model(f, **dict(PAPER, f_hz=F0 + 0.005 * t))
    z = z + NOISE * (np.array([1, 1j]) @ np.random.default_rng(15).standard_normal((2, f.size)))
    res = fit_response_table(ResponseTable.from_arrays(f, z), fit_delay=False)
    d = res.diagnostics
    assert d["lag1_correlation_rows"] > d["lag1_limit"] > d["lag1_correlation_freq"]
    assert any("correlated in acquisition order" in n and "drift" in n for n in res.notes)
    assert abs(res.value("f_hz") - F0) < 0.0025  # inside the drift's range


# --- refusals ------------------------------------------------------------------------


@pytest.mark.slow
def test_refusals():
    f, z = synth(16)
    table = ResponseTable.from_arrays(f, z)
    with pytest.raises(ResonanceNotInSweep, match="highest frequency"):
        g = f - 5.0
        fit_response_table(ResponseTable.from_arrays(g, response_model(g, **PAPER)))
    narrow = F0 + np.linspace(-0.1, 0.1, 41)
    with pytest.raises(ResonanceNotInSweep, match="half-power"):
        fit_response_table(ResponseTable.from_arrays(narrow, synth(17, freq=narrow)[1]))
    with pytest.raises(FitNotConverged, match="1 evaluations"):
        fit_response_table(table, max_evaluations=1)
    with pytest.raises(NotIdentified, match="delay_slope_s") as e:
        fit_response_table(table, fit_delay=True)
    assert "fit_delay=False" in str(e.value)
    with pytest.raises(RecordingError, match="fewer than the 6 parameters"):
        fit_response_table(ResponseTable.from_arrays(f[::50], z[::50]))
    for bad in ({"loss": "cauchy"}, {"max_evaluations": 0}, {"reference_freq_hz": -1.0}):
        with pytest.raises(ConfigError):
            fit_response_table(table, **bad)


MALFORMED = [
    # (file text, read_response_table kwargs, substrings the message must hold)
    ("a,b\n1,2\n", {}, ["row 1", "freq_hz/frequency/frequency_hz/freq", "'a', 'b'"]),
    ("freq_hz,foo\n1,2\n3,4\n", {}, ["row 1", "x and y", "amplitude", "phase_deg"]),
    ("freq_hz,x\n1,2\n3,4\n", {}, ["row 1", "'x' but no 'y'"]),
    ("freq_hz,amplitude\n1,2\n3,4\n", {}, ["row 1", "no phase column", "phase_deg"]),
    ("freq_hz,phase_deg\n1,2\n3,4\n", {}, ["row 1", "no amplitude column"]),
    ("freq_hz,frequency,x,y\n1,1,2,3\n", {}, ["row 1", "'freq_hz' and 'frequency'"]),
    ("freq_hz,x,x,y\n1,2,2,3\n", {}, ["row 1", "'x' appears more than once"]),
    ("freq_hz,x,y\n1,2,3\n2,abc,3\n", {}, ["row 3, column 'x'", "'abc' is not a number"]),
    ("freq_hz,x,y\n1,2,3\n2,2,nan\n", {}, ["row 3, column 'y'", "not finite"]),
    ("freq_hz,x,y\n1,2,3\n2,-inf,3\n", {}, ["row 3, column 'x'", "not finite"]),
    ("freq_hz,x,y\n1,2,3\n2,1e300,3\n", {}, ["row 3, column 'x'", "absurd"]),
    ("freq_hz,x,y\n1e300,2,3\n2,1,3\n", {}, ["row 2, column 'freq_hz'", "absurd"]),
    ("freq_hz,x,y\n0,2,3\n2,1,3\n", {}, ["row 2, column 'freq_hz'", "must be > 0"]),
    ("freq_hz,amplitude,phase_deg\n1,2,3\n2,-1,3\n", {}, ["row 3, column 'amplitude'", "negative"]),
    ("freq_hz,amplitude_db,phase_deg\n1,2,3\n2,1e5,3\n", {}, ["row 3, column 'amplitude_db'"]),
    ("freq_hz,amplitude,phase_deg\n1,2,3\n2,1,1e300\n", {}, ["row 3, column 'phase_deg'"]),
    ("freq_hz,amplitude,phase\n1,2,3\n2,1,120\n", {}, ["row 3, column 'phase'", "degrees"]),
    ("freq_hz,x,y\n1,2,3\n2,1\n", {}, ["row 3 has 2 fields", "header (row 1) has 3"]),
    ("freq_hz,x,y\n5,2,3\n5,1,3\n5,1,2\n", {}, ["all 3 rows", "5.0 Hz"]),
    ("freq_hz,x,y\n5,2,3\n", {}, ["1 data row"]),
    ("freq_hz,x,y\n5,0,0\n6,0,0\n", {}, ["zero in every row"]),
    ("", {}, ["no header row"]),
    ("# only\n% comments\n\n", {}, ["no header row"]),
    ("# c\n% c\nfreq_hz;x;y\n1;2;3\n2;zz;3\n", {}, ["row 5, column 'x'", "'zz'"]),
    ("f,Level,Theta\n1,2,3\n", {"columns": {"freq_hz": "f", "phase": "Theta"}}, ["no amplitude"]),
    ("f,R,T\n1,2,3\n", {"columns": {"freq_hz": "f", "amplitude": "R", "phase": "P"}}, ["'P'"]),
]


@pytest.mark.parametrize("text, kwargs, expected", MALFORMED)
def test_malformed_tables_name_file_row_and_column(tmp_path, text, kwargs, expected):
    path = write(tmp_path / "bad.csv", text)
    with pytest.raises(RecordingError) as e:
        read_response_table(path, **kwargs)
    msg = str(e.value)
    assert msg.startswith(f"{path}: "), msg
    for s in expected:
        assert s in msg, (s, msg)


def test_unreadable_files_and_bad_arguments(tmp_path):
    with pytest.raises(RecordingError, match="absent.csv: does not exist"):
        read_response_table(tmp_path / "absent.csv")
    (tmp_path / "bin.csv").write_bytes(b"freq_hz,x,y\n1,\xff,2\n")
    with pytest.raises(RecordingError, match="not UTF-8"):
        read_response_table(tmp_path / "bin.csv")
    path = write(tmp_path / "t.csv", "f,R,Theta\n1,2,3\n2,3,4\n")
    cols = {"freq_hz": "f", "amplitude": "R", "phase": "Theta"}
    with pytest.raises(ConfigError, match="does not say its unit"):
        read_response_table(path, columns=cols)
    assert read_response_table(path, columns=cols, phase_unit="rad").phase_unit == "rad"
    with pytest.raises(ConfigError, match="unknown role 'theta'"):
        read_response_table(path, columns={"theta": "Theta"})
    with pytest.raises(ConfigError, match="phase_unit"):
        read_response_table(path, phase_unit="grad")
    deg = write(tmp_path / "d.csv", "freq_hz,amplitude,phase_deg\n1,2,3\n2,3,4\n")
    with pytest.raises(ConfigError, match="contradicts"):
        read_response_table(deg, phase_unit="rad")
    with pytest.raises(RecordingError, match=r"<memory>: row 3, column 'y'"):
        ResponseTable.from_arrays([1.0, 2.0], [1.0, complex(1.0, math.nan)])


# --- outputs -------------------------------------------------------------------------


@pytest.mark.slow
def test_json_shape(tmp_path):
    f, z = synth(18)
    z[40] += 30 * NOISE
    res = fit_response_table(ResponseTable.from_arrays(f, z), robust=True)
    obj = json.loads(format_json(res.to_json()))  # refuses NaN and inf
    assert obj["format"] == "gyrojax-fit/1" and obj["model"] == "response-table"
    assert obj["converged"] is True and obj["loss"] == "huber"
    params = obj["parameters"]
    for name in ("f_hz", "Q", "gain", "reference_phase_deg", "background_re", "background_im"):
        assert set(params[name]) == {"value", "std", "std_unwidened"} and params[name]["std"] > 0
    assert obj["fixed"] == {"delay_slope_s": 0.0} and "delay_slope_s" not in params
    assert obj["units"]["delay_slope_s"] == "s" and obj["units"]["f_hz"] == "Hz"
    assert obj["identifies"] == IDENTIFIES and "phi_e" in IDENTIFIES
    assert obj["outliers"] == [42] and obj["outlier_threshold_sigma"] == OUTLIER_SIGMA
    assert obj["covariance"]["names"] == list(params)
    assert obj["residual_rms"] > 0 and obj["noise"] > 0
    # One mode asked for: the background left unfitted would pass the peak test for a
    # second mode (which the refit then cannot hold: a refusal naming it).
    off = fit_response_table(ResponseTable.from_arrays(f, z), fit_background=False, modes=1)
    assert "background_re" not in off.to_json()["parameters"]
    assert off.value("background_im") == 0.0 and off.std("background_im") == 0.0
    assert "(fixed)" in off.table()


@pytest.mark.slow
def test_plot_writes_a_png(tmp_path):
    f, z = synth(19)
    z[30] += 60 * NOISE
    table = ResponseTable.from_arrays(f, z)
    res = fit_response_table(table, robust=True)
    out = tmp_path / "fit.png"
    plot_response_fit(table, res, out)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fit.png"]


# --- the bundled example -------------------------------------------------------------


def _maker():
    spec = importlib.util.spec_from_file_location("make_lab_table", DATA / "make_lab_table.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.slow
def test_bundled_example_is_what_the_script_writes_and_fits_to_its_truth():
    mod = _maker()
    shipped = DATA / "lab_table_example.csv"
    assert shipped.read_text(encoding="utf-8") == mod.make_table(), (
        "data/lab_table_example.csv is not what `python data/make_lab_table.py` writes now"
    )
    table = read_response_table(shipped)
    assert table.phase_unit == "deg" and table.n_points == 136
    for robust in (False, True):
        res = fit_response_table(table, robust=robust, reference_freq_hz=mod.F0_HZ)
        assert res.outlier_rows == (mod.OUTLIER_ROW,)
        for name in ("f_hz", "Q", "peak_amplitude", "reference_phase_deg"):
            err = res.value(name) - mod.TRUTH[name]
            # the drift moves f by at most DRIFT_F_HZ / 2 from its mid-acquisition truth
            slack = mod.DRIFT_F_HZ / 2 if name == "f_hz" else 0.0
            assert abs(err) <= 4 * res.std(name) + slack, (robust, name, err, res.std(name))
    assert res.noise == pytest.approx(mod.NOISE_V, rel=0.2)


def test_errors_are_gyrojax_errors():
    assert issubclass(RecordingError, GyrojaxError) and issubclass(NotIdentified, GyrojaxError)
