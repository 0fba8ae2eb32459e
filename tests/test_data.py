"""The bundled telemetry log: same gyro as the bundled sweep, regenerated bit for bit."""

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from gyrojax.io import read_sweep
from gyrojax.telemetry import read_telemetry

DATA = Path(__file__).resolve().parents[1] / "data"


def test_telemetry_and_sweep_describe_the_same_gyro():
    sweep = read_sweep(DATA / "chirp_20s.csv")
    tel = read_telemetry(DATA / "online_paper.csv")
    for k in ("f_hz", "Q", "loop_delay_s", "phase_delay_deg"):
        assert tel.sidecar["truth"][k] == sweep.truth[k], k
    assert tel.config.sample_rate_hz == sweep.config.sample_rate_hz
    assert tel.sidecar["truth"]["reference_offset_hz"] == 80.0
    # The compensator was switched on and moved phi_0 from 0 towards phi_e.
    phi = np.asarray(tel["comp_phase_deg"])
    assert phi[0] == 0.0 and abs(phi[-1] - sweep.truth["phase_delay_deg"]) < 0.2


@pytest.mark.slow
def test_make_data_regenerates_the_telemetry_byte_for_byte(tmp_path):
    spec = importlib.util.spec_from_file_location("make_data", DATA / "make_data.py")
    make_data = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(make_data)
    assert make_data.main(["--out-dir", str(tmp_path), "--only", "online_paper"]) == 0
    for suffix in (".json", ".csv"):
        new, shipped = tmp_path / f"online_paper{suffix}", DATA / f"online_paper{suffix}"
        if new.read_bytes() != shipped.read_bytes():
            pytest.fail(f"{shipped} is not what `python data/make_data.py` writes now")
