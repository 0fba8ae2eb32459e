"""`gyrojax-telemetry/1` recordings and `gyrojax simulate closed-loop`."""

import argparse
import json

import jax
import numpy as np
import pytest

from gyrojax import analytic
from gyrojax.commands import closed_loop
from gyrojax.io import RecordingError, read_sidecar
from gyrojax.loop import TELEMETRY_CHANNELS, LoopConfig, simulate_closed_loop
from gyrojax.params import phase_delay_deg
from gyrojax.scenario import SCENARIOS, build_scenario
from gyrojax.telemetry import (
    TELEMETRY_FORMAT,
    config_from_telemetry_sidecar,
    read_telemetry,
    telemetry_sidecar,
    write_telemetry,
)

SEED = 5


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """A short noisy paper run written to disk (the scenario the CLI runs by default)."""
    sc = build_scenario("paper", duration_s=0.3)
    # The command's default chunking, so that the command test reuses this compilation.
    tel = simulate_closed_loop(sc.params, sc.config, jax.random.PRNGKey(SEED))
    stem = tmp_path_factory.mktemp("tel") / "run"
    files = write_telemetry(stem, tel, sc.params, sc.config, seed=SEED, scenario="paper")
    return sc, tel, files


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
    assert tuple(closed_loop.SCENARIO_HELP) == tuple(SCENARIOS)
    text = _parser().format_help()
    assert "closed-loop" in text


def test_command_writes_a_recording(recording, tmp_path, capsys):
    """`closed-loop --duration 0.3 --seed 5` writes the fixture's recording, byte for byte."""
    out = tmp_path / "cli"
    args = _parser().parse_args(
        ["closed-loop", "--duration", "0.3", "--seed", str(SEED), "--out", str(out)]
    )
    assert args.func(args) == 0
    assert "wrote" in capsys.readouterr().out
    rec = read_telemetry(out)
    assert rec.sidecar["simulation"]["scenario"] == "paper"
    assert rec.config.noise and rec.config.compensation
    assert rec.config.n_rows == 300
    _, _, (csv_file, _) = recording
    assert out.with_suffix(".csv").read_bytes() == csv_file.read_bytes()


def test_command_refuses_bad_input(tmp_path):
    from gyrojax.cli import CommandError

    parser = _parser()
    for argv, words in (
        (["--duration", "-1"], "--duration"),
        (["--duration", "1e-6"], "shorter than one telemetry row"),
        (["--seed", "-3"], "--seed"),
    ):
        args = parser.parse_args(["closed-loop", "--out", str(tmp_path / "x"), *argv])
        with pytest.raises(CommandError, match=words):
            args.func(args)
    with pytest.raises(SystemExit):
        parser.parse_args(["closed-loop", "--out", "x", "--scenario", "nope"])
