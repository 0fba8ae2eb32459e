"""Instrument files and units of lab tables: each reader against the response it was written from.

Every file is synthetic: a table of `response_model` written in the instrument's layout
(Touchstone through scikit-rf's own writer and by hand, a Nanonis frequency sweep, a
LabOne export with an unmarked preamble, headerless columns), read back and compared
with the complex response it holds (the oracle: the numbers written). Units: a header's
unit (kHz, MHz, dB, dBm, mdeg) must give the same table as the plain-unit file; a phase
whose values contradict its unit is refused. The fit: an e^{+iωt} table is detected and
fitted as its conjugate, and a table at 3 GHz fits as accurately, in linewidths, as one
at 1 kHz.
"""

from __future__ import annotations

import cmath
import math

import numpy as np
import pytest

from fitting.table.fit import circle_sense, fit_response_table, response_model
from gyrojax.errors import ConfigError, RecordingError
from gyrojax.table_io import ResponseTable, read_response_table

F0, Q = 1234.5, 800.0


def synth(n=121, f0=F0, q=Q, noise=0.0, seed=0):
    bw = f0 / q
    f = f0 + bw * np.linspace(-4.0, 4.0, n)
    z = response_model(
        f,
        f_hz=f0,
        Q=q,
        gain=(2 * math.pi * f0) ** 2 / q,
        reference_phase_deg=25.0,
        background=0.1 - 0.05j,
        reference_freq_hz=f0,
    )
    if noise:
        rng = np.random.default_rng(seed)
        z = z + noise * (rng.normal(size=n) + 1j * rng.normal(size=n))
    return f, z


def write(path, text):
    path.write_text(text, encoding="utf-8")
    return path


def test_touchstone_s2p_written_by_scikit_rf(tmp_path):
    skrf = pytest.importorskip("skrf")
    f, z = synth()
    s = np.zeros((f.size, 2, 2), dtype=complex)
    s[:, 1, 0] = z
    s[:, 0, 1] = 0.5 * z
    s[:, 0, 0] = 0.1
    s[:, 1, 1] = 0.2
    net = skrf.Network(frequency=skrf.Frequency.from_f(f, unit="hz"), s=s, z0=50)
    net.write_touchstone(str(tmp_path / "dut"), form="ri")
    path = tmp_path / "dut.s2p"
    table = read_response_table(path)
    # Touchstone RI prints about 12 significant digits: agreement to 1e-9 of the peak.
    np.testing.assert_allclose(table.freq_hz, f, rtol=1e-9)
    np.testing.assert_allclose(table.response, z, atol=1e-9 * np.abs(z).max())
    assert table.columns["s_param"] == "S21"
    assert any("S21 (the default of a two-port)" in n for n in table.notes)
    s12 = read_response_table(path, s_param="S12")
    np.testing.assert_allclose(s12.response, 0.5 * z, atol=1e-9 * np.abs(z).max())
    with pytest.raises(ConfigError, match="S33"):
        read_response_table(path, s_param="S33")
    with pytest.raises(ConfigError, match="names its own columns"):
        read_response_table(path, columns={"x": "a", "y": "b"})


def test_touchstone_s1p_by_hand_db_angle(tmp_path):
    pytest.importorskip("skrf")
    f, z = synth()
    lines = ["! a one-port written by hand", "# MHz S DB R 50"]
    for fi, zi in zip(f.tolist(), z.tolist(), strict=True):
        lines.append(
            f"{fi / 1e6:.12e} {20 * math.log10(abs(zi)):.12e} {math.degrees(cmath.phase(zi)):.12e}"
        )
    path = write(tmp_path / "dut.s1p", "\n".join(lines) + "\n")
    table = read_response_table(path)
    np.testing.assert_allclose(table.freq_hz, f, rtol=1e-11)
    np.testing.assert_allclose(table.response, z, rtol=1e-10)
    assert table.columns["s_param"] == "S11"


def test_nanonis_frequency_sweep(tmp_path):
    f, z = synth()
    centre = 1234.0
    pre = ["Experiment\tFrequency Sweep\t", "f_res (Hz)\t1234.5\t", "Q\t800\t", "", "[DATA]"]
    rows = ["Frequency Shift (Hz)\tCenter Frequency (Hz)\tAmplitude (m)\tPhase (deg)"]
    for fi, zi in zip(f.tolist(), z.tolist(), strict=True):
        rows.append(f"{fi - centre!r}\t{centre!r}\t{abs(zi)!r}\t{math.degrees(cmath.phase(zi))!r}")
    table = read_response_table(write(tmp_path / "sweep.dat", "\n".join(pre + rows) + "\n"))
    np.testing.assert_allclose(table.freq_hz, f, rtol=1e-14)
    np.testing.assert_allclose(table.response, z, rtol=1e-12)
    assert any("preamble" in n for n in table.notes)
    assert any("Nanonis" in n for n in table.notes)


def test_labone_export_with_unmarked_preamble(tmp_path):
    f, z = synth()
    pre = ["sweep 0", "device dev1234", "created 2024-01-01 12:00:00"]
    rows = ["chunk;timestamp;grid;frequency;x;y;r;phase;bandwidth"]
    for k, (fi, zi) in enumerate(zip(f.tolist(), z.tolist(), strict=True)):
        rows.append(
            f"0;{k};{fi!r};{fi!r};{zi.real!r};{zi.imag!r};{abs(zi)!r};{cmath.phase(zi)!r};10"
        )
    table = read_response_table(write(tmp_path / "l.csv", "\n".join(pre + rows) + "\n"))
    np.testing.assert_allclose(table.response, z, rtol=1e-15)
    assert table.columns == {"freq_hz": "frequency", "x": "x", "y": "y"}
    assert int(table.rows[0]) == 5  # line 5 of the file: 3 preamble lines, the header


def test_headerless_whitespace_columns(tmp_path):
    f, z = synth()
    text = "".join(
        f"{1.5e9 + k:.3f} {fi!r}   {zi.real!r} {zi.imag!r}\n"
        for k, (fi, zi) in enumerate(zip(f.tolist(), z.tolist(), strict=True))
    )
    path = write(tmp_path / "w.dat", text)
    with pytest.raises(RecordingError, match="--columns freq_hz=N") as e:
        read_response_table(path)
    assert "supported:" in str(e.value)
    table = read_response_table(path, columns={"freq_hz": "2", "x": "3", "y": "4"})
    np.testing.assert_allclose(table.response, z, rtol=1e-15)
    np.testing.assert_allclose(table.freq_hz, f, rtol=1e-15)


@pytest.mark.parametrize(
    ("freq_name", "scale"),
    [("freq_khz", 1e3), ("Frequency (kHz)", 1e3), ("Frequency (MHz)", 1e6), ("freq_ghz", 1e9)],
)
def test_frequency_units_in_names(tmp_path, freq_name, scale):
    f, z = synth()
    text = f"{freq_name},x,y\n" + "".join(
        f"{fi / scale!r},{zi.real!r},{zi.imag!r}\n"
        for fi, zi in zip(f.tolist(), z.tolist(), strict=True)
    )
    table = read_response_table(write(tmp_path / "t.csv", text))
    np.testing.assert_allclose(table.freq_hz, f, rtol=1e-15)


@pytest.mark.slow
@pytest.mark.parametrize(
    ("amp_name", "ref_db"), [("Amplitude (dB)", 0.0), ("mag_dbm", 13.0), ("Amp (dB re 1 V)", -7.0)]
)
def test_amplitude_in_db(tmp_path, amp_name, ref_db):
    # A dB reference multiplies the response by a constant: f and Q do not change.
    f, z = synth(noise=1e-3)
    text = f"freq_hz,{amp_name},phase_deg\n" + "".join(
        f"{fi!r},{20 * math.log10(abs(zi)) + ref_db!r},{math.degrees(cmath.phase(zi))!r}\n"
        for fi, zi in zip(f.tolist(), z.tolist(), strict=True)
    )
    table = read_response_table(write(tmp_path / "t.csv", text))
    np.testing.assert_allclose(table.response, z * 10 ** (ref_db / 20), rtol=1e-12)
    plain = fit_response_table(ResponseTable.from_arrays(f, z))
    fit = fit_response_table(table)
    for name in ("f_hz", "Q"):
        assert fit.value(name) == pytest.approx(plain.value(name), rel=1e-9)


def test_phase_units_and_contradictions(tmp_path):
    f, z = synth()
    ph = np.degrees(np.unwrap(np.angle(z)))

    def table_with(name, values):
        text = f"freq_hz,amplitude,{name}\n" + "".join(
            f"{fi!r},{abs(zi)!r},{float(v)!r}\n"
            for fi, zi, v in zip(f.tolist(), z.tolist(), list(values), strict=True)
        )
        return write(tmp_path / "t.csv", text)

    mdeg = read_response_table(table_with("phase_mdeg", ph * 1e3))
    np.testing.assert_allclose(mdeg.response, z, rtol=1e-12)
    # Radians under a degrees name: within ±π, spanning ~π.
    with pytest.raises(RecordingError, match="radians"):
        read_response_table(table_with("phase_deg", np.radians(ph - ph.mean())))
    # ... read as the user says when the column is mapped with its unit.
    ok = read_response_table(
        table_with("phase_deg", np.radians(ph)), columns={"phase": "phase_deg"}, phase_unit="rad"
    )
    np.testing.assert_allclose(ok.response, z, rtol=1e-12)
    # Degrees under a radians name.
    with pytest.raises(RecordingError, match="degrees"):
        read_response_table(table_with("phase_rad", ph - ph.mean()))
    # Millidegrees under a degrees name.
    with pytest.raises(RecordingError, match="millidegrees"):
        read_response_table(table_with("phase_deg", ph * 1e3))


@pytest.mark.slow
def test_conjugate_convention_detected_and_forced():
    f, z = synth(noise=1e-3)
    assert circle_sense(f, z) < 0 < circle_sense(f, np.conj(z))
    plain = fit_response_table(ResponseTable.from_arrays(f, z))
    auto = fit_response_table(ResponseTable.from_arrays(f, np.conj(z)))
    assert any("e^{+i omega t}" in n for n in auto.notes)
    assert not any("conjugate" in n for n in plain.notes)
    for name in ("f_hz", "Q", "gain"):
        assert auto.value(name) == pytest.approx(plain.value(name), rel=1e-12)
    forced = fit_response_table(ResponseTable.from_arrays(f, np.conj(z)), conjugate=True)
    assert forced.value("Q") == pytest.approx(plain.value("Q"), rel=1e-12)


@pytest.mark.parametrize("f0", [1e3, 30e6, 3e9])
def test_high_frequency_tables_fit_like_low(f0):
    # The same table in linewidth units at every f0: the same f error and std in
    # linewidths (to the solver's precision, 1e-6 of the std), the same Q.
    f_ref, z = synth(f0=1e3, q=1000.0, noise=3e-3)
    bw_ref = 1e3 / 1000.0
    ref = fit_response_table(ResponseTable.from_arrays(f_ref, z))
    f = f0 + (f_ref - 1e3) * (f0 / 1e3)
    fit = fit_response_table(ResponseTable.from_arrays(f, z))
    bw = f0 / 1000.0
    err_ref = (ref.value("f_hz") - 1e3) / bw_ref
    # The model is not exactly scale-free (H has w + w0, not 2 w0): 1e-4 linewidths.
    assert (fit.value("f_hz") - f0) / bw == pytest.approx(err_ref, abs=1e-4)
    assert fit.std("f_hz") / bw == pytest.approx(ref.std("f_hz") / bw_ref, rel=1e-3)
    assert fit.value("Q") == pytest.approx(ref.value("Q"), rel=1e-5)


def test_bom_and_missing_files(tmp_path):
    f, z = synth()
    text = "freq_hz,x,y\n" + "".join(
        f"{a!r},{b.real!r},{b.imag!r}\n" for a, b in zip(f.tolist(), z.tolist(), strict=True)
    )
    (tmp_path / "bom.csv").write_bytes(b"\xef\xbb\xbf" + text.encode())
    np.testing.assert_allclose(read_response_table(tmp_path / "bom.csv").response, z)
    with pytest.raises(RecordingError, match="does not exist"):
        read_response_table(tmp_path / "none.csv")
    with pytest.raises(RecordingError, match="is a folder"):
        read_response_table(tmp_path)
