"""`gyrojax simulate closed-loop`: simulate the whole closed loop and write its telemetry.

Runs one of the named scenarios of `gyrojax.scenario` (default `paper`: the paper's
gyro at zero rate, the online compensator switched on at 20 s) and writes a
`gyrojax-telemetry/1` recording, `STEM.csv` + `STEM.json` (DESIGN Sec. 4, 5). The scan
runs in chunks of simulated time, with a progress bar on a terminal.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys

SCENARIO_HELP = {
    "paper": "zero rate at 25 degC, compensator on at 20 s (60 s)",
    "rate-steps": "rate steps 0, +-10, +-100 deg/s, 5 s each (30 s)",
    "scale-factor": "the paper's scale-factor table +-0.1..+-200 deg/s, 2 s each (50 s)",
    "temperature": "temperature ramp -20 -> 40 degC with the delay's tempco (120 s)",
}
"""The scenarios of `gyrojax.scenario.SCENARIOS` (listed here so that `--help` needs no JAX)."""


def register(subparsers) -> None:
    """Add `closed-loop` to the subcommands of `gyrojax simulate`."""
    p = subparsers.add_parser(
        "closed-loop",
        help="simulate the closed loop (PLL, AGC, FTR, online compensator) -> telemetry",
        description=(
            "Simulate the gyroscope's digital control loop (PLL, AGC, double-loop FTR and "
            "the online phase-delay compensator of the paper) from rest and write the "
            "decimated telemetry as STEM.csv and STEM.json (gyrojax-telemetry/1, with the "
            "whole configuration and a 'truth' block)."
        ),
        epilog="scenarios: " + "; ".join(f"{k}: {v}" for k, v in SCENARIO_HELP.items()),
    )
    p.add_argument("--out", required=True, metavar="STEM", help="write STEM.csv and STEM.json")
    p.add_argument(
        "--scenario",
        default="paper",
        choices=tuple(SCENARIO_HELP),
        help="what to simulate (default: paper)",
    )
    p.add_argument(
        "--duration",
        type=float,
        default=None,
        metavar="S",
        help="simulated seconds (default: the scenario's, 60 s for paper)",
    )
    p.add_argument("--seed", type=int, default=0, help="PRNG seed of the noise (default: 0)")
    p.add_argument(
        "--no-noise",
        dest="noise",
        action="store_false",
        help="no force, pick-off or delay-drift noise (the ADC still rounds)",
    )
    p.add_argument(
        "--no-compensation",
        dest="compensation",
        action="store_false",
        help="no reference tone and phi_0 held at 0: the uncompensated gyro",
    )
    p.add_argument(
        "--sample-rate-hz",
        type=float,
        default=200_000.0,
        help="controller rate f_s (default: 200000)",
    )
    p.add_argument(
        "--decimation",
        type=int,
        default=None,
        help="controller steps per telemetry row (default: the scenario's, 200 = 1 kHz "
        "at 200 kHz); must be a multiple of the loop-update decimation (20)",
    )
    p.add_argument(
        "--progress",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="progress bar (default: on when stderr is a terminal)",
    )
    p.set_defaults(func=run)


def run(args) -> int:
    """Build the scenario, simulate in chunks, write the recording, print a summary."""
    import jax
    import numpy as np

    from gyrojax.cli import CommandError
    from gyrojax.loop import simulate_closed_loop
    from gyrojax.scenario import build_scenario
    from gyrojax.telemetry import write_telemetry

    if args.duration is not None and not args.duration > 0:
        raise CommandError(f"--duration must be > 0, got {args.duration:g}")
    if not 0 <= args.seed < 2**63:
        raise CommandError(f"--seed must be in 0..2**63-1, got {args.seed}")
    if not args.sample_rate_hz > 0:
        raise CommandError(f"--sample-rate-hz must be > 0, got {args.sample_rate_hz:g}")
    try:
        sc = build_scenario(
            args.scenario,
            duration_s=args.duration,
            noise=args.noise,
            compensation=args.compensation,
            sample_rate_hz=args.sample_rate_hz,
        )
    except ValueError as e:
        raise CommandError(str(e)) from None
    if args.decimation is not None:
        try:
            sc = dataclasses.replace(sc, config=sc.config.with_(decimation=args.decimation))
        except ValueError as e:
            raise CommandError(f"--decimation: {e}") from None
    if sc.config.n_rows < 1:
        raise CommandError(
            f"--duration {args.duration:g} s is shorter than one telemetry row "
            f"({sc.config.decimation / sc.config.sample_rate_hz:g} s)"
        )
    progress = sys.stderr.isatty() if args.progress is None else args.progress
    key = jax.random.PRNGKey(args.seed)
    tel = simulate_closed_loop(sc.params, sc.config, key, progress=progress)
    csv_file, json_file = write_telemetry(
        args.out,
        tel,
        sc.params,
        sc.config,
        seed=args.seed,
        scenario=sc.name,
        generator="gyrojax simulate closed-loop",
    )
    last = slice(max(0, sc.config.n_rows - int(sc.config.output_rate_hz)), None)
    print(
        f"wrote {csv_file} and {json_file}: scenario {sc.name}, {sc.config.duration_s:g} s, "
        f"{sc.config.n_rows} rows at {sc.config.output_rate_hz:g} Hz; last second: drive "
        f"{np.mean(tel.drive_freq_hz[last]):.5f} Hz, phi_0 {np.mean(tel.comp_phase_deg[last]):.4f}"
        f" deg, rate {np.mean(tel.rate_dps[last]):.4f} deg/s; seed {args.seed}"
    )
    return 0
