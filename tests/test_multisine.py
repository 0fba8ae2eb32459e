"""The Schroeder multisine stimulus (`gyrojax.stimulus.Multisine`), its sidecar and its fit.

Oracles: the closed forms of a sum of orthogonal tones (its rms, its DFT lines, the crest
factor $\\sqrt{2M}$ of zero phases, Schroeder's 2 for four tones), the complex envelope
computed independently, and the recording's truth for `gyrojax fit`. Small, fast chain as in
tests/test_plan.py (f = 1 kHz, Q = 500, 20 kHz controller, 1 kHz rows).
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from gyrojax.cli import main
from gyrojax.io import read_sweep
from gyrojax.stimulus import Multisine

FS = 20_000.0
F_HZ, Q = 1000.0, 500.0
# Tones on whole hertz and a whole-second record: every tone completes whole cycles, so
# the tones are exactly orthogonal over the record (the DFT has one bin per hertz).
TONES = Multisine(997.0, 1003.0, 7, 1.0, amplitude=0.8)


def _drive(st: Multisine, seconds: float) -> np.ndarray:
    return st.drive(np.arange(int(round(seconds * FS))), FS)


def crest_factor(u: np.ndarray) -> float:
    return float(np.max(np.abs(u)) / np.sqrt(np.mean(u * u)))


def test_schroeder_phases_and_the_tone_grid():
    m = np.arange(1, 8)
    np.testing.assert_allclose(TONES.tone_phase_rad, -np.pi * m * (m - 1) / 7, rtol=0, atol=0)
    np.testing.assert_allclose(TONES.tone_hz, 997.0 + (m - 1), rtol=0, atol=1e-12)
    assert TONES.tone_amplitude == pytest.approx(0.8 / math.sqrt(7), rel=1e-15)


def test_drive_is_its_tones_and_nothing_else():
    """The DFT of one second of drive: a line of amplitude $a/\\sqrt M$ and sine phase
    $\\phi_m$ at each tone, nothing elsewhere (rounding: ~1e-12 of a line)."""
    u = _drive(TONES, 1.0)
    # Bin k is k Hz; a sine of amplitude A and phase phi gives A e^{j(phi - pi/2)}.
    spec = np.fft.rfft(u) * 2.0 / u.size
    lines = spec[TONES.tone_hz.astype(int)]
    np.testing.assert_allclose(np.abs(lines), TONES.tone_amplitude, rtol=1e-10)
    np.testing.assert_allclose(
        np.angle(lines * np.exp(0.5j * np.pi) * np.exp(-1j * TONES.tone_phase_rad)), 0.0, atol=1e-10
    )
    rest = np.delete(spec, TONES.tone_hz.astype(int))
    assert np.max(np.abs(rest)) < 1e-10 * TONES.tone_amplitude
    # Its power is that of one sine of amplitude a, whatever the phases (orthogonal tones).
    assert np.mean(u * u) == pytest.approx(0.5 * TONES.amplitude**2, rel=1e-12)


def test_tones_inside_the_half_power_band():
    """A multisine on a device's half-power band $f \\pm f/2Q$ puts all its power there."""
    half = F_HZ / (2.0 * Q)  # 1 Hz
    st = Multisine(F_HZ - half, F_HZ + half, 9, 4.0)  # tones every 0.25 Hz: whole cycles in 4 s
    assert np.all((st.tone_hz >= F_HZ - half) & (st.tone_hz <= F_HZ + half))
    u = _drive(st, 4.0)
    power = np.abs(np.fft.rfft(u)) ** 2
    freq = np.fft.rfftfreq(u.size, 1.0 / FS)
    inside = (freq >= F_HZ - half - 1e-9) & (freq <= F_HZ + half + 1e-9)
    assert np.sum(power[~inside]) < 1e-20 * np.sum(power)


# At 20 samples per carrier cycle the sampled peak of a slowly varying envelope on the
# carrier misses the true one by at most 1 - cos(pi/20) = 1.2 %.
PEAK_SAMPLING = 0.013


@pytest.mark.parametrize("n_tones", [4, 12, 48])
def test_crest_factor(n_tones):
    r"""Zero phases peak at $\sqrt{2M}$ times the rms (all tones in phase: $a\sqrt M$ over
    $a/\sqrt2$). Schroeder's phases: the drive's crest factor is $\sqrt2$ times its complex
    envelope's (computed independently from the tone sum); for M = 4 the envelope's tone
    coefficients are $1, -j, j, -1$, which add to $2 + 2j$ at half the tone spacing's
    period, so its peak is $2\sqrt2$ over an rms of 2 and the crest factor is exactly 2."""
    st = Multisine(997.0, 997.0 + (n_tones - 1) * 0.25, n_tones, 4.0)  # 0.25 Hz apart
    u = _drive(st, 4.0)
    k = np.arange(u.size)
    zero = st.tone_amplitude * sum(np.sin(2 * np.pi * f * k / FS) for f in st.tone_hz)
    assert crest_factor(zero) == pytest.approx(math.sqrt(2 * n_tones), rel=PEAK_SAMPLING)
    t = k / FS
    env = np.exp(1j * (2 * np.pi * np.outer(t, st.tone_hz - st.centre_hz) + st.tone_phase_rad))
    env = env.sum(axis=1)
    env_cf = float(np.max(np.abs(env)) / np.sqrt(np.mean(np.abs(env) ** 2)))
    cf = crest_factor(u)
    assert cf == pytest.approx(math.sqrt(2.0) * env_cf, rel=PEAK_SAMPLING)
    if n_tones == 4:
        assert env_cf == pytest.approx(math.sqrt(2.0), rel=1e-12)  # the envelope sampled at x = pi
        assert cf == pytest.approx(2.0, rel=PEAK_SAMPLING)
    # Never above the M = 4 value (measured 1.96 for 12 tones, 1.91 for 48), far below the
    # zero-phase peak.
    assert cf <= 2.0 < math.sqrt(2 * n_tones)


NEW = [
    "--kind", "multisine", "--start-hz", "997", "--stop-hz", "1003", "--n-tones", "7",
    "--duration-s", "1.5", "--sample-rate-hz", "20000", "--decimation", "20",
    "--f-hz", "1000", "--q", "500", "--gain", "1e7", "--loop-delay-s", "2e-5",
    "--noise-lsb", "2", "--seed", "5",
]  # fmt: skip


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    stem = tmp_path_factory.mktemp("multisine") / "ms"
    assert main(["simulate", "sweep", *NEW, "--out", str(stem)]) == 0
    return stem


@pytest.mark.slow
def test_simulate_writes_the_multisine_sidecar(recording, tmp_path, capsys):
    capsys.readouterr()
    rec = read_sweep(recording.with_suffix(".csv"))
    assert rec.config.stimulus == Multisine(997.0, 1003.0, 7, 1.5, 1.0)
    meta = json.loads(recording.with_suffix(".json").read_text())
    assert meta["stimulus"]["kind"] == "multisine" and meta["stimulus"]["n_tones"] == 7
    np.testing.assert_allclose(rec.freq_hz, 1000.0, rtol=0, atol=0)  # demodulated at f_c
    # The sidecar round trip: --like re-simulates the same recording byte for byte.
    again = tmp_path / "again"
    assert main(["simulate", "sweep", "--like", str(recording.with_suffix(".json")),
                 "--out", str(again)]) == 0  # fmt: skip
    assert again.with_suffix(".csv").read_bytes() == recording.with_suffix(".csv").read_bytes()


@pytest.mark.slow
def test_fit_of_a_multisine_recording_lands_within_4_sigma(recording, tmp_path, capsys):
    out = tmp_path / "fit.json"
    assert main(["fit", str(recording.with_suffix(".csv")), "--json", str(out)]) == 0
    capsys.readouterr()
    result = json.loads(out.read_text())
    assert result["converged"] is True
    truth = read_sweep(recording.with_suffix(".csv")).truth
    # Five parameters at 4 sigma: a 3e-4 family-wise rate for Gaussian errors.
    for name in ("f_hz", "Q", "loop_delay_s", "gain", "phase_delay_deg"):
        p = result["parameters"][name]
        assert p["std"] > 0
        assert abs(p["value"] - truth[name]) < 4.0 * p["std"], (name, p, truth[name])
