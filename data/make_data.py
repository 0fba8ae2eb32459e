"""Regenerate the recordings shipped in `data/`, bit for bit.

Each recording is made by the `gyrojax simulate sweep` (or `closed-loop`) command itself, with every
setting spelled out below (none left to the command's defaults), so this script writes
exactly the bytes that command writes. Run from anywhere:

    python data/make_data.py            # rewrites data/chirp_20s.*, stepped.*, online_paper.*
    python data/make_data.py --out-dir /tmp/check --only chirp_20s

See `data/README.md` for what the recordings hold.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent

# The paper's resonator (Table 1) with phi_e = -5.56 deg at resonance, read by a 20-bit
# ADC with 3 LSB rms of noise (see gyrojax.commands.simulate.DEFAULT_NOISE_LSB).
DEVICE = [
    "--f-hz", "3436.88",
    "--q", "8129.82",
    "--phase-delay-deg", "-5.56",
    "--gain", "1e10",
]  # fmt: skip
CONTROLLER = [
    "--sample-rate-hz", "200000",
    "--decimation", "200",
    "--lpf-order", "2",
    "--lpf-cutoff-hz", "20",
    "--demod-phase-deg", "0",
    "--adc-bits", "20",
    "--noise-lsb", "3",
]  # fmt: skip

RECORDINGS = {
    # 20 s linear chirp over +-2 Hz: the default input of `gyrojax fit`.
    "chirp_20s": [
        "--kind", "chirp",
        "--start-hz", "3434.88",
        "--stop-hz", "3438.88",
        "--duration-s", "20",
        "--amplitude", "1",
        "--seed", "1",
    ],
    # Stepped sine over +-1 Hz in 0.1 Hz steps of 2 s each (21 steps, 42 s).
    "stepped": [
        "--kind", "stepped",
        "--start-hz", "3435.88",
        "--stop-hz", "3437.88",
        "--step-hz", "0.1",
        "--dwell-s", "2",
        "--amplitude", "1",
        "--seed", "2",
    ],
}  # fmt: skip


# Online-compensator telemetry of the same simulated gyro (the paper scenario: drive
# from rest, compensator switched on at 20 s, 40 s in all, noise and a 58 ns rms delay
# drift on; the paper's instrument has none since the noise calibration of
# docs/design.md §9, the log keeps it so the compensator has a drift to track), logged
# at 100 Hz: the input of `gyrojax compare` next to chirp_20s.
TELEMETRY = {
    "online_paper": [
        "--scenario", "paper",
        "--delay-drift-s", "58e-9",
        "--duration-s", "40",
        "--seed", "1",
        "--decimation", "2000",
        "--sample-rate-hz", "200000",
    ],
}  # fmt: skip

ALL = (*RECORDINGS, *TELEMETRY)


def command(name: str, out_dir: Path) -> list[str]:
    """The `gyrojax` arguments that write recording `name` into `out_dir`."""
    if name in TELEMETRY:
        return [
            "simulate",
            "closed-loop",
            *TELEMETRY[name],
            "--no-progress",
            "--out",
            str(out_dir / name),
        ]
    return [
        "simulate",
        "sweep",
        *RECORDINGS[name],
        *DEVICE,
        *CONTROLLER,
        "--out",
        str(out_dir / name),
    ]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        description="Regenerate the simulated recordings shipped in data/ bit for bit "
        "(each through `gyrojax simulate sweep` or `gyrojax simulate closed-loop`)."
    )
    parser.add_argument(
        "--out-dir", type=Path, default=HERE, help="where to write them (default: data/)"
    )
    parser.add_argument(
        "--only",
        choices=sorted(ALL),
        action="append",
        help="regenerate only this recording (repeatable; default: all)",
    )
    args = parser.parse_args(argv)

    from gyrojax.cli import main as gyrojax_main

    for name in args.only or ALL:
        argv = command(name, args.out_dir)
        print("gyrojax " + " ".join(argv), flush=True)
        code = gyrojax_main(argv)
        if code:
            return code
    return 0


if __name__ == "__main__":
    sys.exit(main())
