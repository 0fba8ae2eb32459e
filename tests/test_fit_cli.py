"""`gyrojax fit`: the bundled default, `--json`, `--plot`, `--model`, and loud failures."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from gyrojax.cli import main
from gyrojax.datasets import DEFAULT_SWEEP, bundled_path
from gyrojax.io import read_sweep, write_sweep
from gyrojax.params import DriveMode
from gyrojax.stimulus import Chirp
from gyrojax.sweep import SweepConfig
from gyrojax.synthetic import synthesize_sweep


def test_fit_help():
    proc = subprocess.run(
        [sys.executable, "-m", "gyrojax.cli", "fit", "--help"], capture_output=True, text=True
    )
    assert proc.returncode == 0
    for word in ("--json", "--plot", "--model", "steady-state", "exit codes", "--covariance"):
        assert word in proc.stdout


@pytest.mark.slow
def test_fit_default_recording_json_and_plot(tmp_path, capsys):
    out_json = tmp_path / "fit.json"
    out_png = tmp_path / "fit.png"
    code = main(["fit", "--json", str(out_json), "--plot", str(out_png)])
    text = capsys.readouterr().out
    assert code == 0
    assert DEFAULT_SWEEP in text and "err/std" in text and "phase_delay_deg" in text
    result = json.loads(out_json.read_text())
    assert result["format"] == "gyrojax-fit/1"
    assert result["model"] == "time-domain" and result["converged"] is True
    truth = read_sweep(bundled_path(DEFAULT_SWEEP)).truth
    for name, tol in (("f_hz", 0.5e-3), ("phase_delay_deg", 5e-3)):
        p = result["parameters"][name]
        assert abs(p["value"] - truth[name]) <= min(tol, 4 * p["std"])
    assert out_png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # Atomic writes leave no temporary files behind.
    assert sorted(f.name for f in tmp_path.iterdir()) == ["fit.json", "fit.png"]


@pytest.mark.slow
def test_fit_steady_state_model_shows_its_bias(tmp_path, capsys):
    out_json = tmp_path / "ss.json"
    assert main(["fit", "--model", "steady-state", "--json", str(out_json)]) == 0
    text = capsys.readouterr().out
    result = json.loads(out_json.read_text())
    assert result["model"] == "steady-state"
    truth = read_sweep(bundled_path(DEFAULT_SWEEP)).truth
    bias = result["parameters"]["phase_delay_deg"]["value"] - truth["phase_delay_deg"]
    assert 9.0 <= abs(bias) <= 10.0
    # The same verdict as the time-domain fit's (`fitting.quality.FitQuality`): its
    # residual, ~5e4 times the sidecar's ADC noise, is neither white nor at that noise.
    q = result["quality"]
    assert q is not None and q["whiteness_tested"] and not q["white"]
    assert q["noise"]["exceeds"] and q["noise"]["chi2_dof"] > 1e8
    assert "quality: residual NOT white" in text
    assert "exceeds the stated ADC noise" in text
    # Wanted only as a start, the fit skips the verdict (same values).
    import fitting

    bare = fitting.fit_steady_state(read_sweep(bundled_path(DEFAULT_SWEEP)), quality=False)
    assert bare.quality is None
    assert bare.value("f_hz") == pytest.approx(result["parameters"]["f_hz"]["value"], rel=1e-12)


def _write(tmp_path, stimulus, name):
    rec = synthesize_sweep(DriveMode.paper(), SweepConfig(stimulus, adc_bits=20), 3.0, seed=3)
    csv, _ = write_sweep(tmp_path / name, rec)
    return csv


@pytest.mark.slow
@pytest.mark.parametrize(
    "stimulus, code, kind",
    [
        (Chirp(3440.0, 3444.0, 2.0), 3, "ResonanceNotInSweep"),
        (Chirp(3434.88, 3437.25, 11.85), 4, "RecordingTooShort"),
    ],
    ids=["no-resonance", "too-short"],
)
def test_fit_failures_exit_nonzero(tmp_path, capsys, stimulus, code, kind):
    path = _write(tmp_path, stimulus, "bad")
    assert main(["fit", str(path)]) == code
    err = capsys.readouterr().err
    assert kind in err and str(path) in err


def test_fit_unreadable_recording(tmp_path, capsys):
    missing = tmp_path / "nothing.csv"
    assert main(["fit", str(missing)]) == 2
    assert "nothing" in capsys.readouterr().err


# --- lab frequency-response tables ----------------------------------------------------


@pytest.mark.slow
def test_fit_recognises_a_table_without_sidecar(tmp_path, capsys):
    """The bundled lab table (no sidecar) is fitted as a table: JSON, plot, outlier note."""
    table = bundled_path("lab_table_example.csv")
    out_json, out_png = tmp_path / "t.json", tmp_path / "t.png"
    code = main(["fit", str(table), "--robust", "--json", str(out_json), "--plot", str(out_png)])
    out = capsys.readouterr().out
    assert code == 0 and "frequency-response table" in out and "row 36" in out
    result = json.loads(out_json.read_text())
    assert result["format"] == "gyrojax-fit/1" and result["model"] == "response-table"
    assert 36 in result["outliers"]
    for name in ("f_hz", "Q", "gain", "reference_phase_deg"):
        assert name in result["parameters"]
    assert out_png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_fit_table_options_are_checked(tmp_path, capsys):
    """Table-only options on a sweep, and a malformed --columns, are usage errors (exit 2)."""
    assert main(["fit", "--no-background"]) == 2
    assert "--no-background applies to frequency-response tables" in capsys.readouterr().err
    with pytest.raises(SystemExit) as info:
        main(["fit", "--columns", "freq_hz"])
    assert info.value.code == 2
    assert "ROLE=NAME" in capsys.readouterr().err


@pytest.mark.slow
def test_fit_table_with_mapped_columns(tmp_path, capsys):
    """`--columns` maps an instrument's own header names onto the roles."""
    table = bundled_path("lab_table_example.csv")
    lines = [ln for ln in table.read_text().splitlines() if ln and ln[0] not in "#%"]
    lines[0] = "Freq (Hz),R,Theta"
    renamed = tmp_path / "renamed.csv"
    renamed.write_text("\n".join(lines) + "\n")
    out_json = tmp_path / "r.json"
    argv = ["fit", str(renamed), "--columns", "freq_hz=Freq (Hz),amplitude=R,phase=Theta"]
    assert main([*argv, "--phase-unit", "deg", "--json", str(out_json)]) == 0
    capsys.readouterr()
    mapped = json.loads(out_json.read_text())["parameters"]["f_hz"]
    ref_json = tmp_path / "ref.json"
    assert main(["fit", str(table), "--json", str(ref_json)]) == 0
    capsys.readouterr()
    ref = json.loads(ref_json.read_text())["parameters"]["f_hz"]
    # The same numbers, read through other names: equal to the CSV's printed digits.
    assert mapped["value"] == pytest.approx(ref["value"], abs=1e-9)


# --- many recordings in one process -----------------------------------------------------


@pytest.mark.slow
def test_fit_batch_summary(tmp_path, capsys):
    """A glob of sweeps and tables: one row per file, a failure in its row, exit 10."""
    import csv

    from gyrojax.commands.fit_batch import SUMMARY_COLUMNS

    good = _write(tmp_path, Chirp(3434.88, 3438.88, 20.0), "good")
    for suffix in (".csv", ".json"):  # a second recording of the same configuration
        (tmp_path / f"copy{suffix}").write_bytes(good.with_suffix(suffix).read_bytes())
    (tmp_path / "table.csv").write_bytes(bundled_path("lab_table_example.csv").read_bytes())
    (tmp_path / "broken.csv").write_text("time_s,freq_hz,d_i,d_q\n")  # no sidecar
    summary = tmp_path / "summary.csv"
    code = main(["fit", str(tmp_path / "*.csv"), "--summary", str(summary)])
    out = capsys.readouterr()
    assert code == 10 and "BatchIncomplete" in out.err
    rows = list(csv.DictReader(summary.open()))
    assert tuple(rows[0]) == SUMMARY_COLUMNS
    by_file = {Path(r["file"]).name: r for r in rows}
    assert set(by_file) == {"broken.csv", "copy.csv", "good.csv", "table.csv"}
    assert by_file["broken.csv"]["status"] == "RecordingError"
    assert "broken" in by_file["broken.csv"]["error"]
    for name in ("good.csv", "copy.csv"):
        r = by_file[name]
        assert r["status"] == "ok" and r["model"] == "time-domain"
        assert abs(float(r["f_hz"]) - 3436.88) <= 4 * float(r["f_hz_std"])
        assert r["phase_delay_deg"] != ""
        # The two sweeps of one configuration went through one vmapped `fit_many`.
        assert "batched solve of 2 recordings" in r["notes"]
    assert by_file["good.csv"]["f_hz"] == by_file["copy.csv"]["f_hz"]  # same data, same fit
    t = by_file["table.csv"]
    assert t["model"] == "response-table" and t["phase_delay_deg"] == ""


def test_fit_batch_refuses_json_for_many(tmp_path, capsys):
    rec = bundled_path(DEFAULT_SWEEP)
    assert main(["fit", str(rec), str(rec), "--json", str(tmp_path / "x.json")]) == 2
    assert "--summary" in capsys.readouterr().err
    assert not (tmp_path / "x.json").exists()


@pytest.mark.slow
def test_one_fit_designs_the_lpf_once_and_parses_the_sidecar_once(tmp_path, monkeypatch):
    """`gyrojax fit REC.csv`: the LPF's design (`LowPass.sos`) and its block kernels
    (`block_filter`) are made once for the simulator's chain, the whitener, the envelope
    start and the checks; the sidecar is parsed once to recognise and to read it."""
    import gyrojax.dsp
    import gyrojax.sweep

    path = _write(tmp_path, Chirp(3434.88, 3438.88, 2.0), "once")
    calls = {"design": 0, "blocks": 0, "sidecar": 0}
    design, blocks, loads = gyrojax.dsp.LowPass.sos, gyrojax.sweep.block_filter, json.loads

    def counting_design(self):
        calls["design"] += 1
        return design(self)

    def counting_blocks(*a, **kw):
        calls["blocks"] += 1
        return blocks(*a, **kw)

    def counting_loads(text, *a, **kw):
        if isinstance(text, str) and '"gyrojax-sweep/1"' in text:
            calls["sidecar"] += 1
        return loads(text, *a, **kw)

    monkeypatch.setattr(gyrojax.dsp.LowPass, "sos", counting_design)
    monkeypatch.setattr(gyrojax.sweep, "block_filter", counting_blocks)
    monkeypatch.setattr(json, "loads", counting_loads)
    assert main(["fit", str(path)]) == 0
    assert calls == {"design": 1, "blocks": 1, "sidecar": 1}
