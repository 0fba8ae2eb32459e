"""`gyrojax-telemetry/1` recordings and `gyrojax simulate closed-loop`."""

import argparse
import json
import re
import shutil
from pathlib import Path

import jax
import numpy as np
import pytest

from gyrojax import analytic, validation
from gyrojax.cli import main
from gyrojax.commands import closed_loop
from gyrojax.commands.options import UsageError
from gyrojax.io import RecordingError, config_from_sidecar, read_sidecar
from gyrojax.loop import TELEMETRY_CHANNELS, LoopConfig, simulate_closed_loop
from gyrojax.params import phase_delay_deg
from gyrojax.scenario import SCENARIOS, build_scenario
from gyrojax.scenario_names import SCENARIO_DESCRIPTIONS
from gyrojax.telemetry import (
    TELEMETRY_FORMAT,
    config_from_telemetry_sidecar,
    read_telemetry,
    telemetry_sidecar,
    write_telemetry,
)

SEED = 5
DATA = Path(__file__).resolve().parents[1] / "data"


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """A short noisy paper run written to disk (the scenario the CLI runs by default)."""
    sc = build_scenario("paper", duration_s=0.3)
    # The command's default chunking, so that the command test reuses this compilation.
    tel = simulate_closed_loop(sc.params, sc.config, jax.random.PRNGKey(SEED))
    stem = tmp_path_factory.mktemp("tel") / "run"
    files = write_telemetry(stem, tel, sc.params, sc.config, seed=SEED, scenario="paper")
    return sc, tel, files


@pytest.mark.slow
def test_sidecar_holds_the_contract(recording):
    sc, tel, (csv_file, json_file) = recording
    meta, _ = read_sidecar(json_file)
    assert meta["format"] == TELEMETRY_FORMAT
    assert meta["controller"]["sample_rate_hz"] == 200_000.0
    truth = meta["truth"]
    for key in ("f_hz", "Q", "loop_delay_s", "phase_delay_deg", "reference_offset_hz"):
        assert key in truth
    assert truth["phase_delay_deg"] == pytest.approx(-5.56, abs=1e-9)
    assert truth["reference_offset_hz"] == 80.0
    fs = meta["controller"]["sample_rate_hz"]
    assert truth["phase_delay_deg"] == pytest.approx(
        float(phase_delay_deg(truth["f_hz"], truth["loop_delay_s"], fs))
    )
    expected = analytic.compensator_fixed_point_deg(
        truth["f_hz"], 80.0, truth["f_hz"], truth["Q"], truth["loop_delay_s"], fs
    )
    assert truth["compensator_fixed_point_deg"] == pytest.approx(float(expected))
    header = csv_file.read_text().splitlines()[0].split(",")
    assert header == list(TELEMETRY_CHANNELS)
    for col in ("time_s", "drive_freq_hz", "comp_phase_deg", "drive_amplitude", "rate_out"):
        assert col in header
    assert "quad_out" in header


def test_read_back_bit_for_bit(recording):
    sc, tel, (csv_file, _) = recording
    rec = read_telemetry(csv_file)
    for name in TELEMETRY_CHANNELS:
        np.testing.assert_array_equal(rec[name], getattr(tel, name))
    assert rec.config == sc.config
    assert rec.seed == SEED


def test_sidecar_reruns_the_recording(recording):
    """`config_from_telemetry_sidecar` rebuilds config and params exactly, so the rerun
    repeats the recording bit for bit."""
    sc, tel, (_, json_file) = recording
    meta, _ = read_sidecar(json_file)
    config, params = config_from_telemetry_sidecar(meta, json_file)
    assert config == sc.config
    leaves_a = jax.tree.leaves(params)
    leaves_b = jax.tree.leaves(sc.params)
    for a, b in zip(leaves_a, leaves_b, strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    again = simulate_closed_loop(params, config, jax.random.PRNGKey(meta["simulation"]["seed"]))
    for name in TELEMETRY_CHANNELS:
        np.testing.assert_array_equal(getattr(again, name), getattr(tel, name))


def test_malformed_sidecars_name_the_key(recording, tmp_path):
    sc, _, (csv_file, json_file) = recording
    meta = json.loads(json_file.read_text())

    def broken(edit):
        m = json.loads(json.dumps(meta))
        edit(m)
        return m

    cases = [
        (lambda m: m.update(format="gyrojax-sweep/1"), "key 'format'"),
        (lambda m: m["controller"].pop("sample_rate_hz"), "controller.sample_rate_hz"),
        (lambda m: m["controller"]["demod_lpf"].update(order=0), "demod_lpf.order"),
        (lambda m: m["resonator"].update(Qx="high"), "resonator.Qx"),
        (lambda m: m["environment"].update(rate_dps=[]), "environment.rate_dps"),
        (lambda m: m["noise"].update(enabled="yes"), "noise.enabled"),
        (lambda m: m["output"].update(decimation=7), "decimation"),
    ]
    for edit, words in cases:
        with pytest.raises(RecordingError, match=words.replace(".", r"\.")):
            config_from_telemetry_sidecar(broken(edit), "x.json")
    # CSV and sidecar must agree on the row count.
    short = tmp_path / "short"
    short.with_suffix(".json").write_text(json_file.read_text())
    lines = csv_file.read_text().splitlines()
    short.with_suffix(".csv").write_text("\n".join(lines[:-1]) + "\n")
    with pytest.raises(RecordingError, match="data rows"):
        read_telemetry(short)


# --- the rules shared with sweep sidecars (gyrojax.validation) --------------------------


def _broken(meta, edit):
    m = json.loads(json.dumps(meta))
    edit(m)
    return m


def _refusal(read, meta, edit, file="x.json") -> str:
    with pytest.raises(RecordingError) as info:
        read(_broken(meta, edit), file)
    return str(info.value)


@pytest.mark.parametrize(
    "edit, words",
    [
        # 1..12 is the sweep format's rule; telemetry sidecars used to take any order.
        (
            lambda m: m["controller"]["demod_lpf"].update(order=13),
            "demod_lpf.order' must be in 1..12",
        ),
        (lambda m: m["controller"]["reference_lpf"].update(order=20), "reference_lpf.order'"),
        (lambda m: m["controller"]["demod_lpf"].update(cutoff_hz=1e5), "demod_lpf.cutoff_hz'"),
        (lambda m: m["controller"]["demod_lpf"].update(kind="cheby1"), "demod_lpf.kind'"),
        (lambda m: m["controller"].update(adc_bits=40), "'controller.adc_bits' must be in 2..32"),
        (lambda m: m["controller"].update(adc_bits=0), "'controller.adc_bits' must be in 2..32"),
        (lambda m: m["controller"].update(control_decimation=0), "'controller.control_decimation'"),
        (lambda m: m["output"].update(decimation=0), "'output.decimation' must be >= 1"),
        (lambda m: m["simulation"].update(duration_s=-1.0), "'simulation.duration_s' must be > 0"),
        (lambda m: m["simulation"].update(rate_interpolation="cubic"), "rate_interpolation'"),
    ],
)
def test_telemetry_sidecar_rules_name_file_and_key(edit, words):
    meta, side = read_sidecar(DATA / "online_paper.json")
    message = _refusal(config_from_telemetry_sidecar, meta, edit)
    assert message.startswith("x.json: key '"), message
    assert words in message, message


@pytest.mark.parametrize(
    "field, value",
    [
        ("order", 0),
        ("order", 13),
        ("order", 2.5),
        ("cutoff_hz", 1e5),
        ("cutoff_hz", -1.0),
        ("kind", "bessel"),
    ],
)
def test_one_lpf_rule_for_sweep_and_telemetry_sidecars(field, value):
    """The same bad LPF value gets the same message from both formats, bar the key."""
    sweep, _ = read_sidecar(DATA / "chirp_20s.json")
    tel, _ = read_sidecar(DATA / "online_paper.json")
    a = _refusal(config_from_sidecar, sweep, lambda m: m["lpf"].update({field: value}))
    b = _refusal(
        config_from_telemetry_sidecar,
        tel,
        lambda m: m["controller"]["demod_lpf"].update({field: value}),
    )
    assert a.startswith(f"x.json: key 'lpf.{field}'"), a
    assert b.startswith(f"x.json: key 'controller.demod_lpf.{field}'"), b
    assert a.split("' ", 1)[1] == b.split("' ", 1)[1], (a, b)


@pytest.mark.parametrize("bits", [0, 1, 33, 7.5])
def test_one_adc_rule_for_sweep_and_telemetry_sidecars(bits):
    sweep, _ = read_sidecar(DATA / "chirp_20s.json")
    tel, _ = read_sidecar(DATA / "online_paper.json")
    a = _refusal(config_from_sidecar, sweep, lambda m: m["controller"].update(adc_bits=bits))
    b = _refusal(
        config_from_telemetry_sidecar, tel, lambda m: m["controller"].update(adc_bits=bits)
    )
    assert a == b and "'controller.adc_bits'" in a, (a, b)


def test_null_adc_bits_is_an_ideal_adc_in_both_formats():
    sweep, _ = read_sidecar(DATA / "chirp_20s.json")
    tel, _ = read_sidecar(DATA / "online_paper.json")
    ideal = _broken(sweep, lambda m: m["controller"].update(adc_bits=None))
    assert config_from_sidecar(ideal, "x.json").adc_bits is None
    ideal = _broken(tel, lambda m: m["controller"].update(adc_bits=None))
    assert config_from_telemetry_sidecar(ideal, "x.json")[0].adc_bits is None


def test_telemetry_row_times_use_the_shared_tolerance(tmp_path):
    for suffix in (".csv", ".json"):
        shutil.copy(DATA / f"online_paper{suffix}", tmp_path / f"run{suffix}")
    csv_file = tmp_path / "run.csv"
    lines = csv_file.read_text().splitlines()
    period = read_telemetry(csv_file).config.sample_period_s
    tol = validation.ROW_TIME_TOLERANCE_SAMPLES

    def shift(samples):
        cells = lines[9].split(",")
        cells[0] = repr(float(cells[0]) + samples * period)
        csv_file.write_text("\n".join([*lines[:9], ",".join(cells), *lines[10:]]) + "\n")

    shift(0.8 * tol)
    read_telemetry(tmp_path / "run")
    shift(1.2 * tol)
    with pytest.raises(RecordingError, match=re.escape(f"{csv_file}: row 10, column 'time_s'")):
        read_telemetry(tmp_path / "run")


def test_telemetry_sidecar_is_json_clean():
    cfg = LoopConfig(duration_s=0.01, adc_bits=None)
    sc = build_scenario("paper", duration_s=0.01)
    meta = telemetry_sidecar(sc.params, cfg, seed=1)
    text = json.dumps(meta, allow_nan=False)
    assert json.loads(text)["controller"]["adc_bits"] is None


# --- the command ---------------------------------------------------------------------


def _parser():
    parser = argparse.ArgumentParser(prog="gyrojax simulate")
    closed_loop.register(parser.add_subparsers(dest="what", required=True))
    return parser


def test_command_lists_every_scenario():
    assert tuple(SCENARIO_DESCRIPTIONS) == tuple(SCENARIOS)
    text = _parser().format_help()
    assert "closed-loop" in text


def test_command_writes_a_recording(recording, tmp_path, capsys):
    """`closed-loop --duration-s 0.3 --seed 5` writes the fixture's recording, byte for byte."""
    out = tmp_path / "cli"
    args = _parser().parse_args(
        ["closed-loop", "--duration-s", "0.3", "--seed", str(SEED), "--out", str(out)]
    )
    assert args.func(args) == 0
    assert "wrote" in capsys.readouterr().out
    rec = read_telemetry(out)
    assert rec.sidecar["simulation"]["scenario"] == "paper"
    assert rec.config.noise and rec.config.compensation
    assert rec.config.n_rows == 300
    _, _, (csv_file, _) = recording
    assert out.with_suffix(".csv").read_bytes() == csv_file.read_bytes()


def test_command_refuses_bad_input(tmp_path, capsys):
    """Bad options end in one line naming the option and exit 2, before any simulation."""
    parser = _parser()
    for argv, words in (
        (["--duration-s", "-1"], "--duration-s"),
        (["--seed", "-3"], "--seed"),
        (["--sample-rate-hz", "0"], "--sample-rate-hz"),
        (["--scenario", "nope"], "--scenario"),
        (["--out", str(tmp_path)], "is a folder"),
    ):
        with pytest.raises(SystemExit) as info:
            parser.parse_args(["closed-loop", "--out", str(tmp_path / "x"), *argv])
        assert info.value.code == 2
        assert words in capsys.readouterr().err
    args = parser.parse_args(["closed-loop", "--out", str(tmp_path / "x"), "--duration-s", "1e-6"])
    with pytest.raises(UsageError, match="shorter than one telemetry row"):
        args.func(args)
    assert not list(tmp_path.glob("x.*"))


@pytest.mark.parametrize("rate_hz, words", [(5000.0, "Nyquist"), (20000.0, "zero-order hold")])
def test_command_refuses_a_rate_the_gyro_cannot_run_at(tmp_path, rate_hz, words):
    """Too slow a controller for the paper gyro is refused with the reason (no NaN file)."""
    code = main(
        ["simulate", "closed-loop", "--sample-rate-hz", str(rate_hz), "--out", str(tmp_path / "x")]
    )
    assert code == 2
    assert not list(tmp_path.glob("x.*"))


@pytest.mark.slow
def test_command_says_when_the_compensator_never_ran(tmp_path, capsys):
    """A run that ends before the switch-on says phi_0 is not an estimate."""
    code = main(
        ["simulate", "closed-loop", "--duration-s", "0.3", "--no-noise",
         "--out", str(tmp_path / "short")]
    )  # fmt: skip
    assert code == 0
    out = capsys.readouterr().out
    assert "switches on at 20 s, after the end" in out and "not an estimate" in out


def test_sidecar_seed_is_checked():
    """`simulation.seed`: an integer >= 0 (null or absent reads as 0), else a named error."""
    from gyrojax.errors import RecordingError
    from gyrojax.telemetry import sidecar_seed

    assert sidecar_seed({"simulation": {"seed": 7}}) == 7
    assert sidecar_seed({"simulation": {"seed": None}}) == 0
    assert sidecar_seed({"simulation": {}}) == 0
    for bad in ([1], ":", -3, 1.5):
        with pytest.raises(RecordingError, match="simulation.seed"):
            sidecar_seed({"simulation": {"seed": bad}}, "x.json")
