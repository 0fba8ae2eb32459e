"""`gyrojax.stimulus.AbstractStimulus`: a new stimulus is one class and one registry entry.

A `Tone` written here (never in the library) runs through the sweep simulators, the
planner's bound and the sidecar reader and writer with no other module changed. It is
mathematically a one-level `Stepped`, whose arithmetic it repeats operation for
operation, so the simulators' outputs must agree bit for bit.
"""

import re
from pathlib import Path
from typing import ClassVar

import jax
import numpy as np
import pytest
from helpers import fast_device

import gyrojax
from gyrojax import stimulus as stim
from gyrojax.errors import RecordingError
from gyrojax.io import SweepRecording, read_sweep, write_sweep
from gyrojax.stimulus import STIMULUS_KINDS, AbstractStimulus, AbstractSweptSine, Stepped
from gyrojax.sweep import SweepConfig

ROOT = Path(__file__).resolve().parents[1]
FS_HZ = 20_000.0
F_HZ = 3436.0


class Tone(AbstractSweptSine):
    """A constant tone at `start_hz` (= `stop_hz`) for `duration_s`."""

    start_hz: float
    stop_hz: float
    duration_s: float
    amplitude: float = 1.0
    kind: ClassVar[str] = "tone"
    sidecar_keys: ClassVar[tuple[str, ...]] = ("duration_s",)
    integer_keys: ClassVar[tuple[str, ...]] = ()

    def __post_init__(self):
        assert self.start_hz == self.stop_hz

    def n_steps(self, sample_rate_hz):
        return int(round(self.duration_s * sample_rate_hz))

    def freq_hz(self, k, sample_rate_hz):
        return np.full(np.shape(k), self.start_hz)

    def freq_fn(self, sample_rate_hz):
        f0 = self.start_hz
        return lambda k: f0 + 0.0 * k

    def phase_cycles(self, k, sample_rate_hz):
        cyc = self.start_hz * (1.0 / sample_rate_hz) * np.asarray(k, np.int64).astype(float)
        return cyc - np.floor(cyc)

    def check_sample_rate(self, sample_rate_hz):
        pass

    def describe(self):
        return f"a tone at {self.start_hz:g} Hz"

    def to_json(self):
        return {"kind": self.kind, "start_hz": self.start_hz, "stop_hz": self.stop_hz} | {
            "duration_s": self.duration_s,
            "amplitude": self.amplitude,
        }


def _configs():
    kw = dict(sample_rate_hz=FS_HZ, decimation=100, lpf_cutoff_hz=200.0)
    tone = SweepConfig(Tone(F_HZ, F_HZ, 0.05, 0.7), **kw)
    # One level (start = stop): f_k = f_0, the same phase sum and the same sine.
    stepped = SweepConfig(Stepped(F_HZ, F_HZ, 1.0, 0.05, 0.7), **kw)
    return tone, stepped


@pytest.mark.slow
def test_a_new_stimulus_runs_through_the_simulators_bit_for_bit():
    tone, stepped = _configs()
    assert tone.n_steps == stepped.n_steps
    np.testing.assert_array_equal(tone.freq_hz, stepped.freq_hz)
    k = np.arange(-3, tone.n_steps)
    np.testing.assert_array_equal(tone.drive_code(k), stepped.drive_code(k))
    device = fast_device()
    run = jax.jit(lambda m, d: m(d))
    for a, b in zip(
        run(gyrojax.SweepModel(tone), device),
        run(gyrojax.SweepModel(stepped), device),
        strict=True,
    ):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    for a, b in zip(
        gyrojax.simulate_sweep_reference(device, tone),
        gyrojax.simulate_sweep_reference(device, stepped),
        strict=True,
    ):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_a_new_stimulus_bounds_the_planners_peak_reading():
    from fitting.plan.design import peak_reading_lsb

    tone, stepped = _configs()
    device = fast_device()
    assert peak_reading_lsb(tone, device) == peak_reading_lsb(stepped, device)


def test_a_registered_stimulus_round_trips_through_the_sidecar(tmp_path, monkeypatch):
    tone, _ = _configs()
    rows = np.linspace(-1.0, 1.0, tone.n_rows)
    rec = SweepRecording(tone, tone.time_s, tone.freq_hz, rows, -rows)
    with pytest.raises(RecordingError, match="'stimulus.kind' is 'tone'"):
        read_sweep(write_sweep(tmp_path / "unregistered", rec)[0])
    monkeypatch.setitem(STIMULUS_KINDS, "tone", Tone)
    back = read_sweep(write_sweep(tmp_path / "tone", rec)[0])
    assert back.config == tone
    np.testing.assert_array_equal(back.d_q, -rows)


@pytest.mark.parametrize("cls", list(STIMULUS_KINDS.values()))
def test_every_kind_rebuilds_from_its_json(cls):
    example = {
        "chirp": lambda: stim.Chirp(3435.0, 3438.0, 2.0, 0.5),
        "stepped": lambda: stim.Stepped(3435.0, 3438.0, 0.5, 0.2, 0.5),
        "multisine": lambda: stim.Multisine(3435.0, 3438.0, 7, 2.0, 0.5),
    }[cls.kind]()
    doc = example.to_json()
    keys = {k: doc[k] for k in ("start_hz", "stop_hz", "amplitude", *cls.sidecar_keys)}
    assert stim.stimulus_from_keys(doc["kind"], keys) == example
    assert example.swept == (cls is not stim.Multisine)
    with pytest.raises(TypeError):
        AbstractStimulus()


def test_the_cli_kind_table_matches_the_registry():
    from gyrojax.commands import simulate

    assert simulate.STIMULUS_KIND_NAMES == tuple(STIMULUS_KINDS)
    assert set(simulate.DEFAULT_SPAN_HZ) == set(STIMULUS_KINDS)
    keys = {k for cls in STIMULUS_KINDS.values() for k in cls.sidecar_keys}
    assert set(simulate.KIND_ONLY) == keys
    for name, kinds in simulate.KIND_ONLY.items():
        assert kinds == tuple(k for k, c in STIMULUS_KINDS.items() if name in c.sidecar_keys)


def test_no_module_tests_the_concrete_stimulus_type():
    concrete = re.compile(r"isinstance\([^)]*\b(Chirp|Stepped|Multisine)\b")
    offenders = [
        f"{path.relative_to(ROOT)}:{n}"
        for top in ("gyrojax", "fitting")
        for path in (ROOT / top).rglob("*.py")
        for n, line in enumerate(path.read_text().splitlines(), 1)
        if concrete.search(line) or re.search(r"\.kind == \"(chirp|stepped|multisine)\"", line)
    ]
    assert offenders == []


def test_a_design_moved_to_another_band_or_duration_keeps_its_shape():
    """`with_band`/`with_duration`: a stepped sweep keeps its level count (its step and
    dwell follow), a chirp or multisine its other design values."""
    from gyrojax.stimulus import Chirp, Multisine, Stepped

    st = Stepped(3430.0, 3440.0, 0.5, 0.2)
    moved = st.with_band(3435.0, 3437.0).with_duration(8.4)
    assert moved.n_levels == st.n_levels == 21
    assert moved.step_hz == pytest.approx(0.1, rel=1e-12)
    assert moved.duration_s == pytest.approx(8.4, rel=1e-12)
    assert moved.band_hz == (3435.0, 3437.0)
    ch = Chirp(3430.0, 3440.0, 4.0, 0.7).with_band(3437.0, 3435.0).with_duration(2.5)
    assert (ch.start_hz, ch.stop_hz, ch.duration_s, ch.amplitude) == (3437.0, 3435.0, 2.5, 0.7)
    ms = Multisine(3430.0, 3440.0, 12, 4.0).with_band(3435.0, 3437.0)
    assert (ms.n_tones, ms.duration_s, ms.band_hz) == (12, 4.0, (3435.0, 3437.0))
