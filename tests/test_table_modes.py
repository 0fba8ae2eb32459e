"""Several modes in one lab table: found, fitted each with honest std, or refused by name.

Synthetic tables of two resonances 0.5 to 20 linewidths apart with amplitude ratios 1 to
0.05 (the truth is the simulation's); a single mode under a background five times its
peak is never given a second; a peak bent by a Duffing stiffness is not taken for two
modes; the CLI's `--modes` and the JSON's `modes`.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from fitting.table.fit import MODES_ALPHA, fit_response_table, response_model
from gyrojax.errors import NotIdentified
from gyrojax.table_io import ResponseTable, format_response_table

F0, Q0 = 1000.0, 1000.0
BW = F0 / Q0
GAIN = (2.0 * math.pi * F0) ** 2 / Q0  # peak response 1
NOISE = 1e-3
Z_LIMIT = 5.0
"""|error|/std of a single fit: exceeded with probability 6e-7 per quantity by Gaussian
errors, so a failure is a biased value or a std too small, never bad luck."""


def two_modes(sep, ratio, seed=0, noise=NOISE, n=401, background=0.01 - 0.02j, q2=Q0):
    """Mode 1 at F0 (peak 1), mode 2 `sep` linewidths above with peak `ratio`, a band from
    8 linewidths below mode 1 to 8 above mode 2; the truth of each mode."""
    rng = np.random.default_rng(seed)
    f = F0 + np.linspace(-8.0, 8.0 + sep, n) * BW
    f2 = F0 + sep * BW
    truth = [
        {"f_hz": F0, "Q": Q0, "gain": GAIN, "reference_phase_deg": 20.0},
        {
            "f_hz": f2,
            "Q": q2,
            "gain": ratio * (2.0 * math.pi * f2) ** 2 / q2,
            "reference_phase_deg": 80.0,
        },
    ]
    z = background + sum(response_model(f, reference_freq_hz=F0, **m) for m in truth)
    z = z + noise * (rng.standard_normal(n) + 1j * rng.standard_normal(n))
    return ResponseTable.from_arrays(f, z), truth


def fitted_modes(result):
    """Each fitted mode as `{quantity: (value, std)}`, in frequency order."""
    out = [
        {q: (result.value(n), result.std(n)) for q, n in result.mode_names(k).items()}
        for k in range(1, result.n_modes + 1)
    ]
    return sorted(out, key=lambda m: m["f_hz"][0])


def assert_modes_match(result, truth):
    assert result.n_modes == len(truth)
    for got, want in zip(fitted_modes(result), truth, strict=True):
        for q in ("f_hz", "Q", "gain"):
            v, s = got[q]
            assert s > 0
            assert abs(v - want[q]) < Z_LIMIT * s, (q, v, s, want[q])


QUICK = [(0.5, 1.0), (2.0, 0.05), (20.0, 0.3)]
GRID = [(s, r) for s in (0.5, 1.0, 2.0, 5.0, 20.0) for r in (1.0, 0.3, 0.05)]


@pytest.mark.slow
@pytest.mark.parametrize(("sep", "ratio"), QUICK)
def test_two_modes_are_found_and_fitted(sep, ratio):
    table, truth = two_modes(sep, ratio)
    result = fit_response_table(table)
    assert_modes_match(result, truth)
    assert any("2 modes are fitted" in n for n in result.notes)
    assert result.quality.modes_test["accepted"]


@pytest.mark.slow
@pytest.mark.parametrize(("sep", "ratio"), [c for c in GRID if c not in QUICK])
def test_two_modes_across_separations_and_ratios(sep, ratio):
    table, truth = two_modes(sep, ratio, seed=1)
    assert_modes_match(fit_response_table(table), truth)


@pytest.mark.slow
def test_a_second_mode_is_fitted_or_undetected_never_blended_silently():
    # Half a linewidth apart with a fifth of the peak, from the noise where the residual's
    # peak test misses it to where it finds it: either two modes each within its std, or
    # one mode because the test did not fire (the residual then holds nothing detectable).
    for noise in (3e-2, 1.5e-2, 7e-3):
        table, truth = two_modes(0.5, 0.2, seed=3, noise=noise)
        result = fit_response_table(table)
        if result.n_modes == 2:
            assert_modes_match(result, truth)
        else:
            assert result.quality.modes_test is None
    assert result.n_modes == 2  # at 7e-3 the second mode is found


def test_a_second_mode_the_fit_cannot_identify_is_refused_by_name(monkeypatch):
    import fitting.table.fit as tf

    table, truth = two_modes(1.0, 0.3)
    real = tf._fit_once

    def no_second(table, **kw):
        if kw.get("candidate") is not None:
            raise NotIdentified(f"{table.name}: Q_2 = 3 ± 9 is not identified by this table")
        return real(table, **kw)

    monkeypatch.setattr(tf, "_fit_once", no_second)
    with pytest.raises(NotIdentified, match="another resonance near") as e:
        tf.fit_response_table(table)
    near = float(str(e.value).split("near ", 1)[1].split(" Hz", 1)[0])
    # The candidate comes from the residual of the blended one-mode fit, whose peak sits
    # between the two: within a few linewidths of the second mode, not at it.
    assert abs(near - truth[1]["f_hz"]) < 3.0 * BW
    assert "--modes 1" in str(e.value) and "Q_2" in str(e.value)


@pytest.mark.slow
def test_three_modes():
    table, truth = two_modes(6.0, 0.5)
    f = table.freq_hz
    third = {
        "f_hz": F0 + 3.0 * BW,
        "Q": 2.0 * Q0,
        "gain": 0.3 * GAIN * 2.0,
        "reference_phase_deg": -40.0,
    }
    z = table.response + response_model(f, reference_freq_hz=F0, **third)
    result = fit_response_table(ResponseTable.from_arrays(f, z))
    assert_modes_match(result, sorted([*truth, third], key=lambda m: m["f_hz"]))


@pytest.mark.parametrize("seed", range(3))
def test_a_strong_background_is_never_a_second_mode(seed):
    table, truth = two_modes(0.0, 0.0, seed=seed, background=3.0 + 4.0j)
    result = fit_response_table(table)
    assert result.n_modes == 1
    assert result.quality.modes_test is None
    assert abs(result.value("f_hz") - F0) < Z_LIMIT * result.std("f_hz")


@pytest.mark.slow
def test_false_second_modes_are_rare():
    # 60 single-mode tables: the test's false-alarm probability is MODES_ALPHA (Bonferroni,
    # an upper bound), so more than one false second mode has probability < 2e-3.
    false = 0
    for seed in range(60):
        table, _ = two_modes(0.0, 0.0, seed=100 + seed, background=3.0 + 4.0j)
        false += fit_response_table(table).n_modes > 1
    assert MODES_ALPHA <= 1e-3
    assert false <= 1


def duffing_table(bend, seed=0, n=401, noise=NOISE):
    r"""A Duffing resonator's settled response by harmonic balance: the amplitude $a$ solves
    $a = F\,|H(\omega; \omega_0^2 + \tfrac34\beta a^2)|$ (a fixed point, damped), the
    peak bent by `bend` linewidths at the top."""
    rng = np.random.default_rng(seed)
    f = F0 + np.linspace(-8.0, 8.0, n) * BW  # the grid of two_modes(0, ...)
    w, w0 = 2.0 * math.pi * f, 2.0 * math.pi * F0
    # (3/4) beta a^2 at a = 1 (the peak) shifts w0^2 by 2 w0 (bend * BW * 2 pi).
    k = 2.0 * w0 * bend * 2.0 * math.pi * BW
    a = np.ones_like(w)
    for _ in range(400):
        h = 1.0 / (w0**2 + k * a**2 - w**2 + 1j * w * w0 / Q0)
        a = 0.5 * a + 0.5 * GAIN * np.abs(h)
    h = 1.0 / (w0**2 + k * a**2 - w**2 + 1j * w * w0 / Q0)
    z = GAIN * h + noise * (rng.standard_normal(n) + 1j * rng.standard_normal(n))
    return ResponseTable.from_arrays(f, z)


def test_a_bent_peak_is_not_two_modes():
    # Bent by a tenth of a linewidth (below the jump at about 0.77), 300x the noise at the peak.
    result = fit_response_table(duffing_table(0.1))
    assert result.n_modes == 1
    assert "correlated-residual" in result.quality.flags or result.quality.flags


def test_modes_given_fits_that_many_and_notes_one_left(tmp_path):
    table, truth = two_modes(3.0, 0.3)
    two = fit_response_table(table, modes=2)
    assert_modes_match(two, truth)
    one = fit_response_table(table, modes=1)
    assert one.n_modes == 1
    assert any("holds another resonance near" in n for n in one.notes)
    data = two.to_json()
    assert len(data["modes"]) == 2
    assert {m["f_hz"]["name"] for m in data["modes"]} == {"f_hz", "f_hz_2"}
    for m in data["modes"]:
        assert m["f_hz"]["std"] > 0 and m["Q"]["std_unwidened"] > 0
    assert "modes" not in one.to_json()
    assert "f_hz_2" in two.table() and "bandwidth_hz_2" in two.table()
    # The model sums the modes: at the data it is the data less the residual.
    np.testing.assert_allclose(
        two.response(table.freq_hz) + two.residual, table.response, atol=1e-12
    )


@pytest.mark.slow
def test_cli_modes(tmp_path, capsys):
    # The fit runs in this process (`main`, as the other CLI tests do), reusing the table
    # solves this file compiled; the refusal (an argument error, before any JAX import)
    # runs as `python -m gyrojax.cli`.
    from gyrojax.cli import main

    table, truth = two_modes(4.0, 0.5)
    path = tmp_path / "two.csv"
    path.write_text(format_response_table(table.freq_hz, table.response))
    out = tmp_path / "two.json"
    argv = ["fit", str(path), "--json", str(out)]
    assert main([*argv, "--modes", "2"]) == 0, capsys.readouterr().err
    assert "f_hz_2" in capsys.readouterr().out
    modes = json.loads(out.read_text())["modes"]
    got = sorted(m["f_hz"]["value"] for m in modes)
    assert abs(got[1] - truth[1]["f_hz"]) < Z_LIMIT * max(m["f_hz"]["std"] for m in modes)
    cmd = [sys.executable, "-m", "gyrojax.cli", *argv]
    bad = subprocess.run([*cmd, "--modes", "0"], capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "--modes" in bad.stderr
