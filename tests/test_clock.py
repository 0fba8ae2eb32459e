"""The frequency reference: a recording made by a clock that is off, fitted as nominal.

Oracle: the chain itself at a sample rate, chirp band and LPF cutoff all scaled by
(1 + ε) (what a controller whose crystal runs fast by ε does in true time) is the
recording the nominal sidecar describes of another device: `fitting.clock`'s
exponents say which one. The fit of it must land there, within its std.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import fitting
from fitting.clock import CLOCK_EXPONENT, with_clock_uncertainty
from gyrojax.cli import main
from gyrojax.io import write_sweep
from gyrojax.params import DriveMode
from gyrojax.stimulus import Chirp
from gyrojax.sweep import SweepConfig
from gyrojax.synthetic import synthesize_sweep

# A 2 s chirp across a Q = 2000 resonator (ring-down 0.19 s): ~0.5 s a fit.
CONFIG = SweepConfig(Chirp(3435.0, 3439.0, 2.0), adc_bits=20)
DEVICE = DriveMode(3437.0, 2000.0, 2e-6, 1e10)
EPS = 2e-4  # 200 ppm: f moves 0.69 Hz (thousands of std), τ 0.4 ns, g 4e-4
NOISE_LSB = 3.0


def _fast_clock_recording(eps: float, seed: int = 0):
    """`DEVICE` recorded by a controller whose clock runs at (1 + eps), labelled nominal."""
    st = CONFIG.stimulus
    true = dataclasses.replace(
        CONFIG,
        sample_rate_hz=CONFIG.sample_rate_hz * (1 + eps),
        stimulus=Chirp(st.start_hz * (1 + eps), st.stop_hz * (1 + eps), st.duration_s / (1 + eps)),
        lpf_cutoff_hz=CONFIG.lpf_cutoff_hz * (1 + eps),
    )
    assert true.n_steps == CONFIG.n_steps and true.decimation == CONFIG.decimation
    rec = synthesize_sweep(DEVICE, true, NOISE_LSB, seed=seed)
    # The same samples, read with the sidecar the controller believes in.
    return dataclasses.replace(rec, config=CONFIG, time_s=CONFIG.time_s, freq_hz=CONFIG.freq_hz)


@pytest.fixture(scope="module")
def fast_clock_fit():
    return fitting.fit_sweep(_fast_clock_recording(EPS))


@pytest.mark.slow
def test_fit_of_a_fast_clock_lands_where_the_exponents_say(fast_clock_fit):
    r = fast_clock_fit
    truth = {"f_hz": DEVICE.f_hz, "Q": DEVICE.Q, "loop_delay_s": DEVICE.loop_delay_s}
    truth["gain"] = DEVICE.gain
    for name, t in truth.items():
        expected = t * (1 + EPS) ** -CLOCK_EXPONENT.get(name, 0)
        # Within 4σ of the fit (the noise): the mapping is exact in ε (the same samples,
        # another reading of the time axis), and `expected` takes the exact powers.
        assert abs(r.value(name) - expected) < 4 * r.std(name), (name, r.value(name), expected)
    # The shift of f is real (the test is not vacuous): ~0.69 Hz, thousands of std.
    assert abs(r.value("f_hz") - DEVICE.f_hz) > 1000 * r.std("f_hz")
    # φe is a phase at the resonance: the fit (nominal f, τ, Ts) reads the true one (true
    # f, τ and the true Ts/2 of the zero-order hold), to its std; the nominal Ts would be
    # 6e-4° (26 std) off.
    from gyrojax.params import phase_delay_deg

    true_fs = CONFIG.sample_rate_hz * (1 + EPS)
    phi = float(phase_delay_deg(DEVICE.f_hz, DEVICE.loop_delay_s, true_fs))
    assert abs(r.value("phase_delay_deg") - phi) < 4 * r.std("phase_delay_deg")


@pytest.mark.slow
def test_clock_uncertainty_covers_the_clock_error(fast_clock_fit):
    """With the clock's uncertainty stated (200 ppm), f's std covers the error it makes;
    Q's and φe's std are untouched."""
    r = fast_clock_fit
    w = with_clock_uncertainty(r, 1e6 * EPS)
    err = r.value("f_hz") - DEVICE.f_hz
    assert abs(err) < 1.1 * w.std("f_hz")  # |err| = f·ε/(1+ε): 1σ of a 1σ statement
    assert abs(r.value("gain") - DEVICE.gain) < 1.1 * w.std("gain")  # |err| = g(1-(1+ε)^-2)
    for name in ("Q", "phase_delay_deg"):
        assert w.std(name) == pytest.approx(r.std(name), rel=1e-12)
    assert any("ppm" in n for n in w.notes)
    assert with_clock_uncertainty(r, 0.0) is r
    with pytest.raises(ValueError, match="ppm"):
        with_clock_uncertainty(r, -1.0)


@pytest.mark.slow
def test_cli_clock_ppm(tmp_path, capsys):
    """`gyrojax fit --clock-ppm`: the JSON's f std includes f·ppm; without it, it does not."""
    import json

    rec = synthesize_sweep(DEVICE, CONFIG, NOISE_LSB, seed=3)
    stem = tmp_path / "rec"
    write_sweep(stem, rec)
    outs = {}
    for ppm in (None, "2"):
        out = tmp_path / f"fit_{ppm}.json"
        args = ["fit", f"{stem}.csv", "--json", str(out)]
        assert main(args + (["--clock-ppm", ppm] if ppm else [])) == 0
        outs[ppm] = json.loads(out.read_text())["parameters"]
    s0, s2 = outs[None]["f_hz"]["std"], outs["2"]["f_hz"]["std"]
    assert s2 == pytest.approx(np.hypot(s0, 2e-6 * DEVICE.f_hz), rel=1e-6)
    assert outs["2"]["Q"]["std"] == pytest.approx(outs[None]["Q"]["std"], rel=1e-12)
    assert "ppm" in capsys.readouterr().out
    with pytest.raises(SystemExit) as info:
        main(["fit", f"{stem}.csv", "--clock-ppm", "-1"])
    assert info.value.code == 2


def test_clock_uncertainty_reaches_every_mode():
    """A two-mode table's second f, bandwidth and gain widen like the first's (same
    exponents); its Q and phase do not. Oracle: var + (1e-6·ppm·exponent·value)²."""
    import dataclasses

    import numpy as np

    @dataclasses.dataclass(frozen=True)
    class TwoModes:
        names: tuple
        values: np.ndarray
        covariance: np.ndarray
        notes: tuple = ()

    names = ("f_hz", "Q", "gain", "f_hz_2", "Q_2", "gain_2", "reference_phase_deg_2")
    values = np.array([1000.0, 700.0, 3.0, 1002.0, 650.0, 0.5, 12.0])
    var = np.full(len(names), 1e-6)
    fit = TwoModes(names, values, np.diag(var))
    ppm = 50.0
    w = with_clock_uncertainty(fit, ppm)
    exponent = {"f_hz": 1, "gain": 2, "f_hz_2": 1, "gain_2": 2}
    for i, name in enumerate(names):
        expected = var[i] + (1e-6 * ppm * exponent.get(name, 0) * values[i]) ** 2
        assert w.covariance[i, i] == pytest.approx(expected, rel=1e-12), name
