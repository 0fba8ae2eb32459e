"""`gyrojax simulate sweep`, run in-process through `gyrojax.cli.main`."""

import json

import jax
import numpy as np
import pytest
import scipy.signal

from gyrojax.cli import main
from gyrojax.io import read_sweep
from gyrojax.params import DriveMode, loop_delay_from_phase
from gyrojax.stimulus import Chirp
from gyrojax.sweep import SweepModel, adc_noise

# 0.05 s chirp, 100 rows: small enough that each run compiles and simulates in ~1 s.
SHORT = ["--duration-s", "0.05", "--decimation", "100"]


def _run(capsys, *argv):
    code = main(["simulate", "sweep", *argv])
    out = capsys.readouterr()
    return code, out.out, out.err


@pytest.fixture(scope="module")
def short_sweep(tmp_path_factory):
    """A short new sweep with every default but length, seed 3; returns its CSV path."""
    stem = tmp_path_factory.mktemp("cli") / "short"
    assert main(["simulate", "sweep", *SHORT, "--seed", "3", "--out", str(stem)]) == 0
    return stem.with_suffix(".csv")


def _lpf_impulse(config):
    impulse = np.zeros(config.n_steps)
    impulse[0] = 1.0
    return scipy.signal.sosfilt(config.lowpass.sos(), impulse)


def _device(truth):
    return DriveMode(truth["f_hz"], truth["Q"], truth["loop_delay_s"], truth["gain"])


@pytest.mark.parametrize("argv", [[], ["simulate"], ["simulate", "sweep"]])
def test_help(capsys, argv):
    with pytest.raises(SystemExit) as info:
        main([*argv, "--help"])
    assert info.value.code == 0
    out = capsys.readouterr().out
    assert "usage: gyrojax" in out
    expected = {0: "simulate", 1: "sweep", 2: "--like"}[len(argv)]
    assert expected in out


def test_new_sweep_has_the_documented_defaults(short_sweep):
    rec = read_sweep(short_sweep)
    cfg, truth = rec.config, rec.truth
    assert cfg.stimulus == Chirp(3434.88, 3438.88, 0.05, 1.0)
    assert (cfg.sample_rate_hz, cfg.decimation, cfg.adc_bits) == (200_000.0, 100, 20)
    assert (cfg.lpf_order, cfg.lpf_cutoff_hz, cfg.demod_phase_deg) == (2, 20.0, 0.0)
    assert (truth["f_hz"], truth["Q"], truth["gain"]) == (3436.88, 8129.82, 1e10)
    assert truth["loop_delay_s"] == loop_delay_from_phase(-5.56, 3436.88, 200_000.0)
    assert truth["phase_delay_deg"] == pytest.approx(-5.56, abs=1e-12)
    assert truth["noise_lsb"] == 3.0
    assert rec.sidecar["simulation"]["seed"] == 3


@pytest.mark.slow
def test_new_sweep_is_the_chain_plus_noise(short_sweep):
    """The recording is `SweepModel`'s noise-free output plus ADC noise and rounding.

    Both enter the mixer with a reference of modulus at most 1 and then the LPF with
    impulse response h: rounding (|e| <= 1/2 LSB) moves D by at most sum|h|/2, and white
    noise of sigma LSB by sigma sqrt(sum h^2) rms; 5 sigma of it bounds 200 values
    (a Gaussian exceeds 5 sigma with probability 6e-7).
    """
    rec = read_sweep(short_sweep)
    d_i, d_q = SweepModel(rec.config)(_device(rec.truth))
    h = _lpf_impulse(rec.config)
    sigma = rec.truth["noise_lsb"] * np.sqrt(np.sum(h**2))
    bound = 0.5 * np.sum(np.abs(h)) + 5 * sigma
    assert np.max(np.abs(rec.d_i - d_i)) <= bound
    assert np.max(np.abs(rec.d_q - d_q)) <= bound
    # ...and exactly the seeded noise: regenerate it and the difference is the rounding.
    noise = adc_noise(jax.random.PRNGKey(3), rec.config, rec.truth["noise_lsb"])
    n_i, n_q = SweepModel(rec.config).measure(_device(rec.truth), noise)
    np.testing.assert_allclose(rec.d_i, n_i, rtol=0, atol=np.max(np.abs(h)))
    np.testing.assert_allclose(rec.d_q, n_q, rtol=0, atol=np.max(np.abs(h)))
    # The response is far above the bound, so the comparison is not vacuous.
    assert np.max(np.hypot(d_i, d_q)) > 100 * bound


@pytest.mark.slow
def test_like_without_noise_is_the_noise_free_chain(short_sweep, tmp_path, capsys):
    code, out, _ = _run(capsys, "--like", str(short_sweep.with_suffix(".json")), "--no-noise",
                        "--out", str(tmp_path / "clean"))  # fmt: skip
    assert code == 0
    assert "clean.csv" in out and "no ADC noise" in out
    rec = read_sweep(tmp_path / "clean.csv")
    original = read_sweep(short_sweep)
    assert rec.config == original.config
    assert rec.truth == {**original.truth, "noise_lsb": 0.0}
    d_i, d_q = SweepModel(rec.config)(_device(rec.truth))
    # Only the ADC's rounding separates it from the unquantised chain (see above).
    bound = 0.5 * np.sum(np.abs(_lpf_impulse(rec.config)))
    assert np.max(np.abs(rec.d_i - d_i)) <= bound
    assert np.max(np.abs(rec.d_q - d_q)) <= bound
    # Without noise the rounding error is far below the noisy recording's deviation.
    assert np.max(np.abs(rec.d_i - d_i)) < np.max(np.abs(original.d_i - d_i))


def test_seeds(short_sweep, tmp_path, capsys):
    args = [*SHORT, "--out"]
    assert _run(capsys, *args, str(tmp_path / "a"), "--seed", "3")[0] == 0
    assert _run(capsys, *args, str(tmp_path / "b"), "--seed", "4")[0] == 0
    like = ["--like", str(short_sweep.with_suffix(".json")), "--out", str(tmp_path / "c")]
    assert _run(capsys, *like)[0] == 0
    same = short_sweep.read_bytes()
    assert (tmp_path / "a.csv").read_bytes() == same
    assert (tmp_path / "a.json").read_bytes() == short_sweep.with_suffix(".json").read_bytes()
    # --like without --seed uses the seed the sidecar records: the same recording.
    assert (tmp_path / "c.csv").read_bytes() == same
    other = read_sweep(tmp_path / "b.csv")
    assert other.sidecar["simulation"]["seed"] == 4
    assert not np.array_equal(other.d_i, read_sweep(short_sweep).d_i)


@pytest.mark.slow
def test_stepped_sweep(tmp_path, capsys):
    code, out, _ = _run(capsys, "--kind", "stepped", "--start-hz", "3436.78",
                        "--stop-hz", "3436.98", "--step-hz", "0.1", "--dwell-s", "0.02",
                        "--decimation", "100", "--out", str(tmp_path / "st"))  # fmt: skip
    assert code == 0 and "stepped" in out
    rec = read_sweep(tmp_path / "st.csv")
    levels = np.unique(rec.freq_hz)
    np.testing.assert_allclose(levels, [3436.78, 3436.88, 3436.98], rtol=0, atol=1e-9)
    assert rec.config.n_rows == 3 * 40


def test_like_without_truth_simulates_the_default_device(short_sweep, tmp_path, capsys):
    """A sidecar without `truth` or `assumed` (a measured recording's): the sweep from it,
    the device from the documented defaults, the noise from its controller.adc_noise_lsb,
    and a printed line that says so."""
    meta = json.loads(short_sweep.with_suffix(".json").read_text())
    del meta["truth"]
    (tmp_path / "measured.json").write_text(json.dumps(meta))
    code, out, _ = _run(capsys, "--like", str(tmp_path / "measured.json"),
                        "--out", str(tmp_path / "x"))  # fmt: skip
    assert code == 0
    assert "measured.json has no 'truth'" in out and "f_hz from default" in out, out
    rec = read_sweep(tmp_path / "x.csv")
    want = read_sweep(short_sweep)
    assert rec.config == want.config
    for k in ("f_hz", "Q", "loop_delay_s", "gain", "noise_lsb"):
        assert rec.truth[k] == pytest.approx(want.truth[k], rel=1e-12), k


@pytest.mark.parametrize(
    "argv, fragment",
    [
        (["--like", "{sidecar}", "--kind", "stepped"], "--kind cannot be combined"),
        (["--like", "{missing}"], "missing sidecar"),
        (["--kind", "stepped", "--duration-s", "3"], "--duration-s applies to --kind chirp"),
        (["--step-hz", "0.1"], "--step-hz applies to --kind stepped"),
        (["--no-noise", "--noise-lsb", "3"], "--no-noise contradicts"),
        (["--phase-delay-deg", "-1"], "loop delay"),
        (["--q", "-5"], "--q must be > 0"),
        (["--lpf-cutoff-hz", "1e5"], "Nyquist"),
        (["--adc-bits", "40"], "--adc-bits"),
        (["--decimation", "20000", "--duration-s", "0.05"], "no rows"),
    ],
)
def test_clear_errors(short_sweep, tmp_path, capsys, argv, fragment):
    subst = {"sidecar": short_sweep.with_suffix(".json"), "missing": tmp_path / "nope.json"}
    argv = [a.format(**subst) for a in argv]
    code, _, err = _run(capsys, *argv, "--out", str(tmp_path / "x"))
    assert code == 2
    assert err.startswith("gyrojax simulate: error: ") and fragment in err, err
    assert not list(tmp_path.glob("x.*"))
