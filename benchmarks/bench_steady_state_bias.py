"""The steady-state (Lorentzian) fit's bias on chirps of the paper's gyro, against duration.

Why the project fits the time-domain chain (docs/design.md §1): a chirp across a
Q ≈ 8130 resonance never reaches the steady state a Lorentzian assumes. Each row simulates
the bundled recording's design (±2 Hz around f, 200 kHz, 2nd-order 20 Hz LPF, 20-bit ADC)
at one duration, noise-free so that only the model's bias remains, and fits it with
`fitting.fit_steady_state` and with the time-domain fit.

Usage: `python benchmarks/bench_steady_state_bias.py [--durations 20 60 200]
[--out benchmarks/results/steady_state_bias.md]`.
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import fitting  # noqa: E402
from gyrojax.datasets import DEFAULT_SWEEP, bundled_path  # noqa: E402
from gyrojax.io import atomic_write_text, read_sweep  # noqa: E402
from gyrojax.params import DriveMode  # noqa: E402
from gyrojax.stimulus import Chirp  # noqa: E402
from gyrojax.sweep import SweepConfig  # noqa: E402
from gyrojax.synthetic import synthesize_sweep  # noqa: E402


def row(device, base: SweepConfig, duration_s: float) -> str:
    st = base.stimulus
    config = SweepConfig(
        stimulus=Chirp(st.start_hz, st.stop_hz, duration_s, st.amplitude),
        sample_rate_hz=base.sample_rate_hz,
        demod_phase_deg=base.demod_phase_deg,
        lpf_order=base.lpf_order,
        lpf_cutoff_hz=base.lpf_cutoff_hz,
        decimation=base.decimation,
        adc_bits=None,
    )
    rec = synthesize_sweep(device, config)
    t0 = time.perf_counter()
    ss = fitting.fit_steady_state(rec)
    td = fitting.fit_sweep(rec, noise_lsb=1.0, check=False)
    wall = time.perf_counter() - t0
    truth = rec.truth
    cells = [f"{duration_s:g}", f"{4.0 / duration_s:.3g}"]
    for fit in (ss, td):
        cells += [
            f"{fit.value('phase_delay_deg') - truth['phase_delay_deg']:+.3g}",
            f"{fit.value('f_hz') - truth['f_hz']:+.3g}",
            f"{100 * (fit.value('Q') / truth['Q'] - 1):+.3g}",
        ]
    cells.append(f"{wall:.1f}")
    return "| " + " | ".join(cells) + " |"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--durations", type=float, nargs="+", default=[20, 60, 200])
    out = ROOT / "benchmarks/results/steady_state_bias.md"
    parser.add_argument("--out", type=Path, default=out)
    args = parser.parse_args(argv)

    bundled = read_sweep(bundled_path(DEFAULT_SWEEP))
    t = bundled.truth
    device = DriveMode(t["f_hz"], t["Q"], t["loop_delay_s"], t["gain"])
    rows = []
    for d in args.durations:
        print(f"chirp of {d:g} s ...", flush=True)
        rows.append(row(device, bundled.config, d))
    text = "\n".join(
        [
            "# The steady-state fit's bias against chirp duration"
            " (`benchmarks/bench_steady_state_bias.py`)",
            "",
            f"Machine: {platform.machine()}, Python {platform.python_version()}. The bundled"
            " recording's design (`data/chirp_20s.json`: ±2 Hz around the paper's"
            f" f = {t['f_hz']:g} Hz, Q = {t['Q']:g}), noise-free and unquantised, at each"
            " duration; errors against the simulated truth. The time-domain fit is given a"
            " nominal 1 LSB noise for its weights (the recording has none).",
            "",
            "| duration (s) | rate (Hz/s) | steady-state: φe error (°) | f error (Hz) |"
            " Q error (%) | time-domain: φe error (°) | f error (Hz) | Q error (%) |"
            " both fits (s) |",
            "|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
            *rows,
            "",
        ]
    )
    atomic_write_text(args.out, text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
