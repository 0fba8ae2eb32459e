"""`gyrojax-sweep/1` recordings: validation messages, exact round trip, atomic writes,
and the recordings shipped in `data/`."""

import dataclasses
import importlib.util
import json
import os
from pathlib import Path

import numpy as np
import pytest

from gyrojax import io, validation
from gyrojax.errors import ConfigError
from gyrojax.io import RecordingError, SweepRecording, read_sweep, write_sweep
from gyrojax.stimulus import Chirp, Stepped
from gyrojax.sweep import SweepConfig

DATA = Path(__file__).resolve().parents[1] / "data"

# A tiny chirp: 0.05 s at 200 kHz is 10 000 controller samples, 100 rows at decimation 100.
TINY = SweepConfig(
    Chirp(3434.88, 3438.88, 0.05, 1.0), decimation=100, lpf_cutoff_hz=20.0, adc_bits=20
)
TRUTH = {
    "f_hz": 3436.88,
    "Q": 8129.82,
    "loop_delay_s": 1.9937398001805248e-06,
    "gain": 1e10,
    "phase_delay_deg": -5.56,
    "noise_lsb": 3.0,
}


def _recording(rng, config=TINY, truth=TRUTH, sidecar=None) -> SweepRecording:
    # Values over 600 decades with both signs and subnormals stress repr round-tripping.
    n = config.n_rows
    values = rng.standard_normal((2, n)) * 10.0 ** rng.uniform(-300, 300, (2, n))
    values[0, :3] = (5e-324, -0.0, 1.7976931348623157e308)
    return SweepRecording(
        config=config,
        time_s=config.time_s,
        freq_hz=config.freq_hz,
        d_i=values[0],
        d_q=values[1],
        truth=dict(truth) if truth is not None else None,
        sidecar=dict(sidecar or {}),
    )


@pytest.fixture
def tiny(tmp_path, rng):
    """A valid tiny recording on disk; returns its CSV path."""
    csv_file, _ = write_sweep(tmp_path / "tiny", _recording(rng))
    return csv_file


def _edit_json(csv_file, edit):
    side = csv_file.with_suffix(".json")
    meta = json.loads(side.read_text())
    edit(meta)
    side.write_text(json.dumps(meta))


def _edit_csv(csv_file, edit):
    lines = csv_file.read_text().splitlines()
    lines = edit(lines)
    csv_file.write_text("\n".join(lines) + "\n")


def _set_cell(row: int, column: str, text: str):
    """CSV edit: put `text` in `column` of file row `row` (the header is row 1)."""

    def edit(lines):
        header = lines[0].split(",")
        cells = lines[row - 1].split(",")
        cells[header.index(column)] = text
        lines[row - 1] = ",".join(cells)
        return lines

    return edit


def _expect(csv_file, *fragments, file=None):
    with pytest.raises(RecordingError) as info:
        read_sweep(csv_file)
    message = str(info.value)
    named = file if file is not None else csv_file
    assert str(named) in message, message
    for fragment in fragments:
        assert fragment in message, message
    return message


# --- one clear message per malformed input ---------------------------------------


def test_missing_sidecar(tiny):
    tiny.with_suffix(".json").unlink()
    _expect(tiny, "missing sidecar", file=tiny.with_suffix(".json"))


def test_missing_csv(tiny):
    tiny.unlink()
    _expect(tiny, "file not found")


def test_sidecar_not_json(tiny):
    tiny.with_suffix(".json").write_text("{format: gyrojax")
    _expect(tiny, "not valid JSON", file=tiny.with_suffix(".json"))


@pytest.mark.parametrize(
    "edit, fragments",
    [
        (lambda m: m.update(format="gyrojax-sweep/2"), ("'format'", "gyrojax-sweep/2")),
        (lambda m: m.pop("format"), ("missing key 'format'", "gyrojax-sweep/1")),
        (lambda m: m.pop("controller"), ("missing key 'controller'",)),
        (lambda m: m["stimulus"].update(kind="sine"), ("'stimulus.kind'", "'sine'", "chirp")),
        (lambda m: m["stimulus"].pop("kind"), ("missing key 'stimulus.kind'",)),
        (lambda m: m["stimulus"].pop("duration_s"), ("missing key 'stimulus.duration_s'",)),
        (lambda m: m["stimulus"].update(start_hz="3 kHz"), ("'stimulus.start_hz'", "number")),
        (lambda m: m["controller"].update(sample_rate_hz=0), ("controller.sample_rate_hz", "> 0")),
        (lambda m: m["controller"].update(sample_rate_hz=-2e5), ("controller.sample_rate_hz",)),
        (lambda m: m["controller"].update(demod_phase_deg="x"), ("controller.demod_phase_deg",)),
        (lambda m: m["controller"].update(adc_bits=20.5), ("controller.adc_bits", "integer")),
        (lambda m: m["lpf"].update(cutoff_hz=1e5), ("'lpf.cutoff_hz'", "Nyquist")),
        (lambda m: m["lpf"].update(cutoff_hz=2e5), ("'lpf.cutoff_hz'", "Nyquist")),
        (lambda m: m["lpf"].update(order=0), ("'lpf.order'",)),
        (lambda m: m["lpf"].update(order=13), ("'lpf.order'", "1..12", "got 13")),
        (lambda m: m["lpf"].update(kind="bessel"), ("'lpf.kind'", "'bessel'", "butterworth")),
        (lambda m: m.update(lpf=[]), ("'lpf'", "JSON object")),
        (lambda m: m["controller"].update(adc_bits=0), ("'controller.adc_bits'", "2..32")),
        (lambda m: m["controller"].update(adc_bits=40), ("'controller.adc_bits'", "null")),
        (lambda m: m["stimulus"].update(start_hz=-1.0), ("'stimulus.start_hz'", "stop_hz")),
        (lambda m: m["stimulus"].update(duration_s=0), ("'stimulus.duration_s'", "> 0")),
        (lambda m: m["stimulus"].update(amplitude=-1.0), ("'stimulus.amplitude'", "> 0")),
        (lambda m: m["output"].update(decimation=0), ("'output.decimation'",)),
        (lambda m: m["output"].update(decimation=20000), ("'output.decimation'", "no rows")),
    ],
)
def test_bad_sidecar(tiny, edit, fragments):
    _edit_json(tiny, edit)
    _expect(tiny, *fragments, file=tiny.with_suffix(".json"))


def test_sidecar_nan_number(tiny):
    # Python's json reads the non-standard NaN literal; it must still be refused.
    side = tiny.with_suffix(".json")
    side.write_text(side.read_text().replace('"cutoff_hz": 20.0', '"cutoff_hz": NaN'))
    _expect(tiny, "'lpf.cutoff_hz'", "finite", file=side)


def test_missing_column(tiny):
    _edit_csv(tiny, lambda lines: [",".join(line.split(",")[:3]) for line in lines])
    _expect(tiny, "missing column 'd_q'")


def test_duplicate_column(tiny):
    _edit_csv(tiny, lambda lines: [line + "," + line.split(",")[2] for line in lines])
    _expect(tiny, "row 1", "'d_i'", "more than once")


@pytest.mark.parametrize("text", ["abc", "", "1.0.0"])
def test_non_numeric_cell(tiny, text):
    _edit_csv(tiny, _set_cell(7, "d_i", text))
    _expect(tiny, "row 7", "column 'd_i'", "not a number")


@pytest.mark.parametrize("text", ["nan", "inf", "-inf", "NaN"])
def test_non_finite_cell(tiny, text):
    _edit_csv(tiny, _set_cell(12, "d_q", text))
    _expect(tiny, "row 12", "column 'd_q'", "not finite")


def test_wrong_field_count(tiny):
    _edit_csv(tiny, lambda lines: lines[:4] + [lines[4] + ",1.0"] + lines[5:])
    _expect(tiny, "row 5", "5 fields", "expected 4")


def test_blank_line_inside_data(tiny):
    _edit_csv(tiny, lambda lines: lines[:9] + [""] + lines[9:])
    _expect(tiny, "row 10 is blank", "row 11")


def test_trailing_blank_lines_are_fine(tiny):
    tiny.write_text(tiny.read_text() + "\n\n")
    assert read_sweep(tiny).time_s.shape == (TINY.n_rows,)


def test_utf8_byte_order_marks_are_not_data(tiny):
    # Excel and Windows tools start a UTF-8 file with U+FEFF; the CSV and the sidecar read
    # with one give exactly what they give without.
    plain = read_sweep(tiny)
    side = tiny.with_suffix(".json")
    for path in (tiny, side):
        path.write_bytes(b"\xef\xbb\xbf" + path.read_bytes())
    marked = read_sweep(tiny)
    for name in ("time_s", "freq_hz", "d_i", "d_q"):
        np.testing.assert_array_equal(getattr(marked, name), getattr(plain, name))
    assert marked.config == plain.config and marked.sidecar == plain.sidecar


def test_time_not_increasing(tiny):
    previous = tiny.read_text().splitlines()[8].split(",")[0]
    _edit_csv(tiny, _set_cell(10, "time_s", previous))
    _expect(tiny, "row 10", "column 'time_s'", "does not increase")


def test_time_off_its_sample(tiny):
    # One whole sample late: the row no longer is sample k = 20*100 - 1 of the sidecar.
    late = repr(float(TINY.time_s[19] + TINY.sample_period_s))
    _edit_csv(tiny, _set_cell(21, "time_s", late))
    _expect(tiny, "row 21", "column 'time_s'", "k = 1999")


def test_freq_off_the_stimulus(tiny):
    _edit_csv(tiny, _set_cell(30, "freq_hz", "3436.0"))
    _expect(tiny, "row 30", "column 'freq_hz'", "stimulus")


@pytest.mark.parametrize("rows", [99, 101])
def test_row_count_contradicts_sidecar(tiny, rows):
    def edit(lines):
        if rows < len(lines) - 1:
            return lines[: rows + 1]
        last = lines[-1].split(",")
        last[0] = repr(float(last[0]) + 100 * TINY.sample_period_s)
        return lines + [",".join(last)]

    _edit_csv(tiny, edit)
    _expect(tiny, f"{rows} data rows", "decimation 100", "give 100")


def test_row_time_tolerance_is_the_shared_constant(tiny):
    # Within ROW_TIME_TOLERANCE_SAMPLES of its sample a row time is accepted, beyond not.
    tol = validation.ROW_TIME_TOLERANCE_SAMPLES
    t = TINY.time_s[19]
    _edit_csv(tiny, _set_cell(21, "time_s", repr(float(t + 0.8 * tol * TINY.sample_period_s))))
    read_sweep(tiny)
    _edit_csv(tiny, _set_cell(21, "time_s", repr(float(t + 1.2 * tol * TINY.sample_period_s))))
    _expect(tiny, "row 21", "column 'time_s'", "k = 1999")


def test_stepped_dwell_shorter_than_a_sample(tiny):
    def edit(meta):
        meta["stimulus"] = Stepped(3436.78, 3436.98, 0.1, 1e-6).to_json()

    _edit_json(tiny, edit)
    _expect(
        tiny,
        "'stimulus.dwell_s'",
        "shorter than one controller sample",
        file=tiny.with_suffix(".json"),
    )


def test_stepped_duration_must_agree(tmp_path, rng):
    config = SweepConfig(Stepped(3436.78, 3436.98, 0.1, 0.01, 1.0), decimation=100)
    csv_file, json_file = write_sweep(tmp_path / "st", _recording(rng, config))
    assert read_sweep(csv_file).config == config
    _edit_json(csv_file, lambda m: m["stimulus"].update(duration_s=1.0))
    _expect(csv_file, "'stimulus.duration_s'", "3 steps", file=json_file)


# --- truth ----------------------------------------------------------------------


def test_truth_validation(tiny):
    meta, side = io.read_sidecar(tiny)
    assert io.truth_from_sidecar(meta, side) == {k: TRUTH[k] for k in io.TRUTH_KEYS}
    meta["truth"].pop("Q")
    with pytest.raises(RecordingError, match=r"tiny\.json: missing key 'truth\.Q'"):
        io.truth_from_sidecar(meta, side)
    meta.pop("truth")
    with pytest.raises(RecordingError, match=r"tiny\.json: missing key 'truth'"):
        io.truth_from_sidecar(meta, side)


def test_truth_that_is_not_an_object_is_refused(tiny):
    # Found by the fuzzer once jaxtyping checked `SweepRecording`: `"truth": [null]` went
    # through to the recording. A measured recording has no truth; a present one is an
    # object.
    _edit_json(tiny, lambda m: m.__setitem__("truth", [None]))
    with pytest.raises(RecordingError, match=r"tiny\.json: 'truth' must be a JSON object"):
        read_sweep(tiny)


# --- exact round trip, extra keys --------------------------------------------------


def _bits(a):
    return np.asarray(a, dtype=np.float64).view(np.uint64)


def test_round_trip_is_bit_exact(tmp_path, rng):
    rec = _recording(rng, sidecar={"operator": {"bench": 3, "note": "µ"}})
    csv_file, json_file = write_sweep(tmp_path / "a", rec)
    back = read_sweep(csv_file)
    for name in ("time_s", "freq_hz", "d_i", "d_q"):
        np.testing.assert_array_equal(_bits(getattr(back, name)), _bits(getattr(rec, name)))
    assert back.config == rec.config
    assert back.truth == rec.truth
    assert back.sidecar == json.loads(json_file.read_text())
    assert back.sidecar["operator"] == {"bench": 3, "note": "µ"}
    assert list(back.sidecar) == [*io.SWEEP_KEYS, "operator"]
    # Writing what was read gives the same bytes again.
    csv2, json2 = write_sweep(tmp_path / "b", back)
    assert csv2.read_bytes() == csv_file.read_bytes()
    assert json2.read_bytes() == json_file.read_bytes()


def test_unknown_keys_are_kept_and_ignored(tiny):
    def edit(meta):
        meta["lab"] = {"temperature_c": 21.5}
        meta["controller"]["firmware"] = "v2"

    before = read_sweep(tiny).config
    _edit_json(tiny, edit)
    rec = read_sweep(tiny)
    assert rec.config == before
    assert rec.sidecar["lab"] == {"temperature_c": 21.5}
    assert rec.sidecar["controller"]["firmware"] == "v2"


def test_stem_with_dots_and_suffixes(tmp_path, rng):
    rec = _recording(rng)
    for stem, expected in (("run.v2", "run.v2"), ("x.csv", "x"), ("y.json", "y")):
        csv_file, json_file = write_sweep(tmp_path / stem, rec)
        assert (csv_file.name, json_file.name) == (expected + ".csv", expected + ".json")


@pytest.mark.parametrize("given", ["run.v2", "run.v2.csv", "run.v2.json"])
def test_dotted_stem_reads_back_what_was_written(tmp_path, rng, given):
    # One stem rule for writing and reading: a final .csv/.json is the only suffix.
    csv_file, json_file = write_sweep(tmp_path / "run.v2", _recording(rng))
    assert validation.stem_files(tmp_path / given) == (csv_file, json_file)
    assert read_sweep(tmp_path / given).path == csv_file


def test_write_refuses_wrong_length(tmp_path, rng):
    rec = _recording(rng)
    rec.d_q = rec.d_q[:-1]
    with pytest.raises(ValueError, match="'d_q' has shape"):
        write_sweep(tmp_path / "short", rec)
    assert list(tmp_path.iterdir()) == []


# --- configs validate themselves ----------------------------------------------------

CHIRP = Chirp(3434.88, 3438.88, 0.05)


@pytest.mark.parametrize(
    "options, fragments",
    [
        (dict(adc_bits=0), ("adc_bits", "2..32", "got 0")),
        (dict(adc_bits=1), ("adc_bits", "2..32")),
        (dict(adc_bits=33), ("adc_bits", "2..32")),
        (dict(adc_bits=16.0), ("adc_bits", "integer")),
        (dict(adc_bits=True), ("adc_bits", "integer")),
        (dict(lpf_order=0), ("lpf_order", "1..12")),
        (dict(lpf_order=13), ("lpf_order", "1..12", "got 13")),
        (dict(lpf_order=2.0), ("lpf_order", "integer")),
        (dict(lpf_cutoff_hz=0.0), ("lpf_cutoff_hz", "Nyquist")),
        (dict(lpf_cutoff_hz=1e5), ("lpf_cutoff_hz", "Nyquist", "100000 Hz")),
        (dict(sample_rate_hz=0.0), ("sample_rate_hz", "> 0")),
        (dict(sample_rate_hz=float("nan")), ("sample_rate_hz", "> 0")),
        (dict(demod_phase_deg=float("inf")), ("demod_phase_deg", "finite")),
        (dict(decimation=0), ("decimation", ">= 1")),
        (dict(decimation=20000), ("decimation", "no rows")),
    ],
)
def test_sweep_config_refuses_bad_values(options, fragments):
    with pytest.raises(ConfigError) as info:
        SweepConfig(CHIRP, **options)
    for fragment in fragments:
        assert fragment in str(info.value), str(info.value)


@pytest.mark.parametrize(
    "make, fragment",
    [
        (lambda: Chirp(0.0, 10.0, 1.0), "start_hz"),
        (lambda: Stepped(20.0, 10.0, 1.0, 0.1), "start_hz"),  # a chirp may run down
        (lambda: Chirp(10.0, float("inf"), 1.0), "start_hz"),
        (lambda: Chirp(10.0, 20.0, -1.0), "duration_s"),
        (lambda: Chirp(10.0, 20.0, 1.0, 0.0), "amplitude"),
        (lambda: Stepped(10.0, 20.0, 0.0, 1.0), "step_hz"),
        (lambda: Stepped(10.0, 20.0, 1.0, 0.0), "dwell_s"),
        (lambda: SweepConfig(Stepped(3436.0, 3437.0, 0.5, 1e-6)), "stimulus.dwell_s"),
        (lambda: SweepConfig("chirp"), "stimulus"),
    ],
)
def test_stimuli_refuse_bad_values(make, fragment):
    with pytest.raises(ConfigError, match=fragment):
        make()


def test_a_constant_tone_is_a_sweep():
    # start_hz == stop_hz: a one-level stepped sweep (tests/test_sweep.py uses one).
    assert Stepped(3436.0, 3436.0, 1.0, 0.1).n_levels == 1


def test_stimulus_kind_is_fixed_by_the_class():
    assert (Chirp.kind, Stepped.kind) == ("chirp", "stepped")
    assert "kind" not in {f.name for f in dataclasses.fields(Chirp)}
    assert "kind" not in {f.name for f in dataclasses.fields(Stepped)}
    with pytest.raises(TypeError):
        Chirp(1.0, 2.0, 1.0, 1.0, "stepped")
    with pytest.raises(dataclasses.FrozenInstanceError):
        CHIRP.kind = "stepped"
    assert CHIRP.to_json()["kind"] == "chirp"
    assert Stepped(1.0, 2.0, 0.5, 1.0).to_json()["kind"] == "stepped"
    assert "extra" not in {f.name for f in dataclasses.fields(SweepConfig)}


# --- atomic writes ---------------------------------------------------------------


class _DiskFull:
    """A file object that writes half of what it is given, then fails."""

    def __init__(self, fh):
        self.fh = fh

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.fh.close()
        return False

    def write(self, data):
        self.fh.write(data[: len(data) // 2])
        self.fh.flush()
        raise OSError(28, "No space left on device")


def _fail_write_number(monkeypatch, n):
    real = os.fdopen
    calls = []

    def fdopen(fd, *args, **kwargs):
        fh = real(fd, *args, **kwargs)
        calls.append(fd)
        return _DiskFull(fh) if len(calls) == n else fh

    monkeypatch.setattr(io.os, "fdopen", fdopen)


@pytest.mark.parametrize("failing", [1, 2], ids=["csv", "json"])
def test_failed_write_leaves_nothing(tmp_path, rng, monkeypatch, failing):
    _fail_write_number(monkeypatch, failing)
    with pytest.raises(OSError, match="No space"):
        write_sweep(tmp_path / "rec", _recording(rng))
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("failing", [1, 2], ids=["csv", "json"])
def test_failed_overwrite_keeps_old_recording(tmp_path, rng, monkeypatch, failing):
    csv_file, json_file = write_sweep(tmp_path / "rec", _recording(rng))
    old = (csv_file.read_bytes(), json_file.read_bytes())
    _fail_write_number(monkeypatch, failing)
    with pytest.raises(OSError, match="No space"):
        write_sweep(tmp_path / "rec", _recording(rng, truth={**TRUTH, "Q": 1.0}))
    assert (csv_file.read_bytes(), json_file.read_bytes()) == old
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rec.csv", "rec.json"]


def test_unwritable_sidecar_writes_nothing(tmp_path, rng):
    with pytest.raises(ValueError):
        write_sweep(tmp_path / "nan", _recording(rng, truth={**TRUTH, "Q": float("nan")}))
    assert list(tmp_path.iterdir()) == []


def test_written_files_get_the_umask_mode(tmp_path, rng):
    umask = os.umask(0o022)
    try:
        csv_file, json_file = write_sweep(tmp_path / "m", _recording(rng))
    finally:
        os.umask(umask)
    assert csv_file.stat().st_mode & 0o777 == 0o644
    assert json_file.stat().st_mode & 0o777 == 0o644


# --- the shipped recordings ----------------------------------------------------------


def _make_data():
    spec = importlib.util.spec_from_file_location("make_data", DATA / "make_data.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("name", ["chirp_20s", "stepped"])
def test_shipped_recordings_conform(name):
    rec = read_sweep(DATA / f"{name}.csv")
    cfg = rec.config
    assert (cfg.sample_rate_hz, cfg.decimation, cfg.adc_bits) == (200_000.0, 200, 20)
    assert (cfg.lpf_order, cfg.lpf_cutoff_hz, cfg.demod_phase_deg) == (2, 20.0, 0.0)
    assert rec.truth["f_hz"] == 3436.88 and rec.truth["Q"] == 8129.82
    assert rec.truth["gain"] == 1e10 and rec.truth["noise_lsb"] == 3.0
    assert rec.truth["phase_delay_deg"] == pytest.approx(-5.56, abs=1e-12)
    # Quantised to whole LSB and filtered: the demodulated values are not integers, but
    # a 20-bit ADC bounds |D| by half its full scale 2**19.
    assert np.max(np.abs(rec.d_i) + np.abs(rec.d_q)) < 2.0**19
    if name == "chirp_20s":
        assert cfg.stimulus == Chirp(3434.88, 3438.88, 20.0, 1.0)
    else:
        assert cfg.stimulus == Stepped(3435.88, 3437.88, 0.1, 2.0, 1.0)
    sizes = sum(p.stat().st_size for p in DATA.glob("*.csv"))
    assert sizes < 6e6


def test_shipped_stepped_sweep_obeys_the_resonator():
    """At the end of each dwell the response is the steady state plus decayed transients.

    Steady state of docs/design.md §5 at drive frequency $\\Omega$, with the ZOH and delay
    of Sec. 3: $H = a g\\,\\mathrm{sinc}(f/f_s)\\,e^{-j\\Omega(\\tau+T_s/2)}/(\\omega^2-
    \\Omega^2+j\\omega\\Omega/Q)$, and $2(D_I + jD_Q) = H$ (Eqs. 18-21). Each frequency step
    starts a free transient of envelope $|H_{n-1}-H_n|$ that rings down with
    $e^{-\\pi f t/Q}$, so the error after dwell $T$ obeys
    $|E_n| \\le e^{-\\pi f T/Q}(|E_{n-1}| + |H_{n-1}-H_n|)$, $H_{-1} = 0$. The LPF reports
    the envelope its group delay $\\sqrt2/(2\\pi f_c)$ earlier, when the transient was
    larger by $e^{\\pi f \\cdot \\mathrm{delay}/Q}$ (1.5%); 2% more covers the bound's
    neglected $O(\\Delta f/f)$ terms, and 0.2 LSB the noise (5 sigma of 0.03 LSB).
    """
    rec = read_sweep(DATA / "stepped.csv")
    cfg, st, t = rec.config, rec.config.stimulus, rec.truth
    fs = cfg.sample_rate_hz
    rows_per_dwell = st.dwell_steps(fs) // cfg.decimation
    ends = np.arange(st.n_levels) * rows_per_dwell + rows_per_dwell - 1
    f = rec.freq_hz[ends]
    measured = 2.0 * (rec.d_i + 1j * rec.d_q)[ends]
    w, drive = 2 * np.pi * t["f_hz"], 2 * np.pi * f
    steady = (
        st.amplitude
        * t["gain"]
        * np.sinc(f / fs)
        * np.exp(-1j * drive * (t["loop_delay_s"] + 0.5 / fs))
        / (w**2 - drive**2 + 1j * w * drive / t["Q"])
    )
    ring = np.pi * t["f_hz"] / t["Q"]
    lpf_delay = np.sqrt(2.0) / (2 * np.pi * cfg.lpf_cutoff_hz)
    bound, previous = 0.0, 0.0
    for n in range(st.n_levels):
        bound = np.exp(-ring * st.dwell_s) * (bound + abs(previous - steady[n]))
        previous = steady[n]
        limit = bound * np.exp(ring * lpf_delay) * 1.02 + 0.2
        assert abs(measured[n] - steady[n]) <= limit, (f[n], abs(measured[n] - steady[n]), limit)
    # The bound is not vacuous: at resonance it is 3% of the response.
    at_resonance = np.argmin(abs(f - t["f_hz"]))
    assert abs(measured[at_resonance]) == pytest.approx(abs(steady[at_resonance]), rel=0.04)


def _one_code_flip_peak(config) -> float:
    """Largest |Delta D_I + j Delta D_Q| one ADC code flip of 1 LSB can cause.

    A flip at sample n enters both mixers as 1 LSB x (sin, cos) of the reference, so the
    complex output moves by h[m - n] with |sin + j cos| = 1: the peak of the LPF's impulse
    response, here from scipy's own Butterworth design (independent of `gyrojax.dsp`).
    """
    from scipy import signal

    sos = signal.butter(
        config.lpf_order, config.lpf_cutoff_hz, fs=config.sample_rate_hz, output="sos"
    )
    n = int(20 * config.sample_rate_hz / config.lpf_cutoff_hz)  # 20 cutoff periods
    impulse = np.zeros(n)
    impulse[0] = 1.0
    return float(np.max(np.abs(signal.sosfilt(sos, impulse))))


@pytest.mark.slow
def test_make_data_regenerates_the_chirp(tmp_path, capsys):
    """`data/make_data.py` rewrites the shipped chirp: byte for byte on the CPU that made it,
    and elsewhere up to ADC code flips.

    Another x86-64 CPU (or XLA's code for it) may round the displacement differently in its
    last bit; the 20-bit ADC's rounding then flips a code wherever x + noise lies within that
    bit of a half-LSB boundary. Up to the first flip the rows are identical (the codes are);
    after it the difference is the flip's impulse response plus the narrow IIR's amplified
    round-off (measured 1e-6 LSB). The test allows three flips, none larger than two
    overlapping; a stale file (a change to the chain beyond its last bits) differs from the
    first rows, in many places, or by other amounts.
    """
    make_data = _make_data()
    assert make_data.main(["--out-dir", str(tmp_path), "--only", "chirp_20s"]) == 0
    assert "simulate sweep" in capsys.readouterr().out
    new, shipped = tmp_path / "chirp_20s.json", DATA / "chirp_20s.json"
    assert new.read_bytes() == shipped.read_bytes(), "the sidecar is exact on every CPU"
    new, shipped = tmp_path / "chirp_20s.csv", DATA / "chirp_20s.csv"
    if new.read_bytes() == shipped.read_bytes():
        return
    a, b = read_sweep(new), read_sweep(shipped)
    np.testing.assert_array_equal(a.time_s, b.time_s)
    np.testing.assert_array_equal(a.freq_hz, b.freq_hz)
    diff = np.abs((a.d_i - b.d_i) + 1j * (a.d_q - b.d_q))
    peak = _one_code_flip_peak(b.config)
    # Where the rows differ by more than a tenth of a flip (round-off, amplified by the
    # narrow IIR, is ~1e-6 LSB, 1/300 of one; the LPF's undershoot after a flip 6 % of
    # it), each stretch must be a flip's burst: its largest difference the flip's
    # response (at least a quarter of the peak: a row lands within 0.8-1 of it) and no
    # more than two overlapping. A change below a tenth of a flip (3e-5 LSB, 1e-3 of the
    # noise) is not seen.
    off = diff > 0.1 * peak
    edges = np.flatnonzero(np.diff(np.concatenate([[0], off.astype(int), [0]])))
    stretches = list(zip(edges[::2], edges[1::2], strict=True))
    stale = f"{shipped} is not what `python data/make_data.py` writes now: stale data"
    assert stretches, f"{stale}? Its values differ only by {diff.max():.3g} LSB"
    assert stretches[0][0] > 100, f"{stale} (differs from row {stretches[0][0]})"
    # Three flips at most (a CPU that rounds x + noise differently in its last bit flips a
    # code where that lands within the bit of a half-LSB: one in 4 M samples was seen).
    assert len(stretches) <= 3, f"{stale} ({len(stretches)} stretches of differences)"
    for lo, hi in stretches:
        worst = diff[lo:hi].max()
        assert 0.25 * peak <= worst <= 2 * peak, (
            f"{stale}: rows {lo}-{hi} differ by up to {worst:.3g} LSB, not one or two ADC "
            f"code flips ({peak:.3g} LSB each)"
        )


def test_make_data_help(capsys):
    with pytest.raises(SystemExit) as info:
        _make_data().main(["--help"])
    assert info.value.code == 0
    assert "bit for bit" in capsys.readouterr().out


def test_row_messages_show_plain_numbers(tiny):
    # numpy 2's repr of a scalar is `np.float64(…)`: a message shows the number itself.
    _edit_csv(tiny, lambda lines: [*lines[:2], "0.5," + lines[2].split(",", 1)[1], *lines[3:]])
    with pytest.raises(RecordingError) as err:
        read_sweep(tiny)
    assert "np.float64" not in str(err.value) and "column 'time_s'" in str(err.value)


def test_cells_read_as_python_floats(tmp_path):
    # The column-at-once conversion against Python's `float` of each cell (the oracle):
    # spaces, signs, underscores, exponents, subnormals and the largest double.
    cells = [" 2", "+1.5 ", "-0.0", "1_000", "1e-310", "1.7976931348623157e308", "7", ".5"]
    path = tmp_path / "cells.csv"
    path.write_text("a,b\n" + "".join(f"{c},{c}\n" for c in cells))
    cols = io.read_csv_columns(path, ["a", "b"])
    expected = np.array([float(c) for c in cells])
    for name in ("a", "b"):
        np.testing.assert_array_equal(cols[name], expected)
        assert np.array_equal(np.signbit(cols[name]), np.signbit(expected))


def test_header_only_csv_reads_empty_columns(tmp_path):
    path = tmp_path / "empty.csv"
    path.write_text("a,b\n")
    cols = io.read_csv_columns(path, ["a"])
    assert [len(v) for v in cols.values()] == [0, 0]
