r"""Regenerate `data/lab_table_example.csv`: a synthetic bench frequency-response table.

Simulated (seed `SEED`) as a lock-in sweeper records the paper's drive mode on the
bench, from the analytic steady state written out below independently of
`fitting.table.fit`: a delay slope and reference phase, a drive-to-sense feedthrough,
white noise, an up sweep then a down re-sweep across the peak, a slow drift, one
outlier row (`OUTLIER_ROW`). The values and why: docs/design.md §5 ("The bundled
example table"). The same bytes on every platform; `tests/test_response_table.py`
regenerates and compares.

Run from anywhere:

    python data/make_lab_table.py            # rewrites data/lab_table_example.csv
    python data/make_lab_table.py --out /tmp/table.csv
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
OUT = HERE / "lab_table_example.csv"
SEED = 20260704
F0_HZ = 3436.88
Q = 8129.82
PEAK_V = 0.25
GAIN = PEAK_V * (2.0 * math.pi * F0_HZ) ** 2 / Q
TAU_S = 12e-6
PHASE_REF_DEG = 35.0
BACKGROUND_V = 0.004 * complex(math.cos(math.radians(60.0)), math.sin(math.radians(60.0)))
NOISE_V = 2.5e-4
DRIFT_F_HZ = 2e-4
DRIFT_GAIN = 5e-4
OUTLIER_SIGMA = 40.0
PREAMBLE_LINES = 4
OUTLIER_INDEX = 30
"""The glitch is the 31st point of the upward pass."""
OUTLIER_ROW = PREAMBLE_LINES + 1 + OUTLIER_INDEX + 1
"""Its row in the file: the preamble, the header, then the points."""
TRUTH = {
    "f_hz": F0_HZ,
    "Q": Q,
    "gain": GAIN,
    "delay_slope_s": TAU_S,
    "reference_phase_deg": PHASE_REF_DEG,
    "reference_freq_hz": F0_HZ,
    "background_re": BACKGROUND_V.real,
    "background_im": BACKGROUND_V.imag,
    "noise": NOISE_V,
    "peak_amplitude": PEAK_V,
    "bandwidth_hz": F0_HZ / Q,
}
"""The device and instrument that made the table (f and gain at mid-acquisition)."""


def frequencies_hz() -> np.ndarray:
    """The setpoints in acquisition order: the upward pass, then the re-sweep."""
    u = np.linspace(-1.0, 1.0, 121)
    up = np.round(F0_HZ + 3.0 * np.sinh(2.5 * u) / math.sinh(2.5), 3)
    central = up[np.abs(up - F0_HZ) <= 0.4]
    down = central[::-2][:15]
    return np.concatenate([up, down])


def response(freq_hz: np.ndarray, f_hz, gain) -> np.ndarray:
    """The steady state at `freq_hz` of a resonator at `f_hz` (arrays: drift per row)."""
    w = 2.0 * np.pi * freq_hz
    w0 = 2.0 * np.pi * np.asarray(f_hz)
    h = 1.0 / (w0**2 - w**2 + 1j * w * w0 / Q)
    phase = 2.0 * np.pi * (freq_hz - F0_HZ) * TAU_S + np.radians(PHASE_REF_DEG)
    return np.asarray(gain) * h * np.exp(-1j * phase) + BACKGROUND_V


def make_table() -> str:
    """The CSV text of the example table."""
    rng = np.random.default_rng(SEED)
    f = frequencies_hz()
    t = np.linspace(-0.5, 0.5, f.size)  # acquisition progress, centred
    z = response(f, F0_HZ + DRIFT_F_HZ * t, GAIN * (1.0 + DRIFT_GAIN * t))
    z = z + NOISE_V * (rng.standard_normal(f.size) + 1j * rng.standard_normal(f.size))
    z[OUTLIER_INDEX] += OUTLIER_SIGMA * NOISE_V
    lines = [
        "# gyrojax example lab table: SIMULATED bench sweep of the paper's drive mode",
        f"# truth: f_hz={F0_HZ} Q={Q} peak_amplitude={PEAK_V} V tau={TAU_S} s "
        f"phase_ref_deg={PHASE_REF_DEG} at {F0_HZ} Hz",
        f"# feedthrough 4 mV at 60 deg, noise {NOISE_V} V rms per component, drift, one "
        f"glitch at row {OUTLIER_ROW}",
        f"# made by data/make_lab_table.py (seed {SEED}); amplitude V rms, phase deg",
        "freq_hz,amplitude,phase_deg",
    ]
    assert len(lines) == PREAMBLE_LINES + 1
    for fk, zk in zip(f, z, strict=True):
        lines.append(f"{fk:.3f},{abs(zk):.7g},{math.degrees(np.angle(zk)):.7g}")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=OUT, help=f"where to write (default {OUT})")
    args = parser.parse_args(argv)
    sys.path.insert(0, str(HERE.parent))
    from gyrojax.io import atomic_write_text

    atomic_write_text(args.out, make_table())
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
