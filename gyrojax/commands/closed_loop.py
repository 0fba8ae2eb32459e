"""`gyrojax simulate closed-loop`: simulate the whole closed loop and write its telemetry.

Runs one of the named scenarios of `gyrojax.scenario` (default `paper`: the paper's
gyro at zero rate, the online compensator switched on at 20 s), or with `--like
SIDECAR.json` exactly the run a telemetry sidecar describes, and writes a
`gyrojax-telemetry/1` recording, `STEM.csv` + `STEM.json` (docs/design.md §4, 5). The scan
runs in chunks of simulated time that are streamed to disk as they come
(`iter_closed_loop_chunks` into `TelemetryWriter`), so memory does not grow with the
duration; a progress bar in simulated seconds (rate, ETA) on a terminal.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from ..scenario_names import SCENARIO_DESCRIPTIONS
from .options import (
    UsageError,
    add_duration,
    add_out_stem,
    add_progress,
    add_seed,
    nonnegative_float,
    positive_float,
    show_progress,
)


def register(subparsers) -> None:
    """Add `closed-loop` to the subcommands of `gyrojax simulate`."""
    p = subparsers.add_parser(
        "closed-loop",
        help="simulate the closed loop (PLL, AGC, FTR, online compensator) -> telemetry",
        description=(
            "Simulate the gyroscope's digital control loop (PLL, AGC, double-loop FTR and "
            "the online phase-delay compensator of the paper) from rest and write the "
            "decimated telemetry as STEM.csv and STEM.json (gyrojax-telemetry/1, with the "
            "whole configuration and a 'truth' block). The telemetry is streamed to "
            "disk chunk by chunk (memory does not grow with --duration-s); the files "
            "appear only when the run completes. With --like SIDECAR.json it re-simulates "
            "the run that sidecar describes (resonator, electronics, controller, "
            "environment, noise, seed, duration; its 'truth' block is ignored and written "
            "afresh): edit e.g. resonator.fx_hz, resonator.Qx or electronics.loop_delay_s "
            "in a copy of a sidecar to simulate that device."
        ),
        epilog="scenarios: " + "; ".join(f"{k}: {v}" for k, v in SCENARIO_DESCRIPTIONS.items()),
    )
    add_out_stem(p)
    p.add_argument(
        "--scenario",
        default=None,
        choices=tuple(SCENARIO_DESCRIPTIONS),
        help="what to simulate (default: paper)",
    )
    p.add_argument(
        "--like",
        metavar="SIDECAR",
        type=Path,
        default=None,
        help="re-simulate the run this gyrojax-telemetry/1 sidecar (STEM.json, or its "
        "STEM / STEM.csv) describes, instead of a scenario; --seed and --duration-s, when "
        "given, replace the sidecar's; --scenario, --sample-rate-hz, --decimation and "
        "--no-compensation do not apply",
    )
    add_duration(p, "the scenario's, 60 s for paper; with --like the sidecar's")
    add_seed(p, default=None, what="the noise (default: 0; with --like the sidecar's)")
    p.add_argument(
        "--noise",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="force and pick-off noise and the noise terms below, or with --no-noise none of "
        "them (the ADC still rounds) (default: --noise; with --like the sidecar's)",
    )
    p.add_argument(
        "--no-compensation",
        dest="compensation",
        action="store_false",
        help="no reference tone and phi_0 held at 0: the uncompensated gyro",
    )
    p.add_argument(
        "--sample-rate-hz",
        type=positive_float,
        default=None,
        help="controller rate f_s (default: 200000)",
    )
    p.add_argument(
        "--decimation",
        type=int,
        default=None,
        help="controller steps per telemetry row (default: the scenario's, 200 = 1 kHz "
        "at 200 kHz); must be a multiple of the loop-update decimation (20). The CSV "
        "has 15 columns, about 250 bytes a row: at 1 kHz an hour is 3.6 M rows, "
        "about 0.9 GB; a larger decimation shrinks it in proportion (2000: 0.09 GB)",
    )
    terms = p.add_argument_group(
        "noise terms (IEEE Std 952; each replaces the scenario's or sidecar's value; "
        "docs/design.md §4)"
    )
    terms.add_argument(
        "--bias-instability-dph",
        type=nonnegative_float,
        default=None,
        metavar="B",
        help="flicker (1/f) rate noise of bias instability B, deg/h (Allan floor 0.664 B); "
        "turns the rate-noise state on",
    )
    terms.add_argument(
        "--flicker-corners-hz",
        type=positive_float,
        nargs=2,
        default=None,
        metavar=("LOW", "HIGH"),
        help="lowest and highest corner of the flicker generator (default 1e-4 1)",
    )
    terms.add_argument(
        "--rate-random-walk-dph-rth",
        type=nonnegative_float,
        default=None,
        metavar="K",
        help="rate random walk K, deg/h/sqrt(h); turns the rate-noise state on",
    )
    terms.add_argument(
        "--warmup-c",
        type=float,
        default=None,
        metavar="A",
        help="switch-on warm-up: the device is A (1 - exp(-t/tau_w)) K warmer (the zro "
        "scenario's is calibrated to Fig. 16); turns the per-row plant on",
    )
    terms.add_argument(
        "--warmup-time-s",
        type=nonnegative_float,
        default=None,
        metavar="TAU_W",
        help="the warm-up's time constant tau_w, s (0: a step at switch-on)",
    )
    terms.add_argument(
        "--delay-drift-s",
        type=nonnegative_float,
        default=None,
        metavar="S",
        help="stationary rms of the loop delay's Gauss-Markov drift, s (default 0); turns "
        "the per-row plant on",
    )
    add_progress(p)
    p.set_defaults(func=run)


NOISE_TERM_FIELDS = (
    "bias_instability_dph",
    "rate_random_walk_dph_rth",
    "warmup_c",
    "warmup_time_s",
    "delay_drift_s",
)
"""`NoiseParams` fields set by a flag of the same name (`--bias-instability-dph`, ...)."""


def with_noise_terms(sc, args):
    """`sc` with the noise-term flags applied, the config switched on where they need it.

    B or K turn on `LoopConfig.rate_noise`, a warm-up or a delay drift
    `time_varying_plant`; `check_noise_terms` (in the driver) refuses the rest.
    """
    import equinox as eqx
    import jax.numpy as jnp

    changes = {f: getattr(args, f) for f in NOISE_TERM_FIELDS if getattr(args, f) is not None}
    if args.flicker_corners_hz is not None:
        low, high = args.flicker_corners_hz
        changes["flicker_corner_low_hz"], changes["flicker_corner_high_hz"] = low, high
    if not changes:
        return sc
    if not sc.config.noise:
        raise UsageError(
            "--no-noise with a noise-term flag: the terms are simulated only with noise on"
        )
    noise = sc.params.noise
    for field, value in changes.items():
        noise = eqx.tree_at(lambda n, f=field: getattr(n, f), noise, jnp.asarray(float(value)))
    config = sc.config
    if float(noise.bias_instability_dph) > 0 or float(noise.rate_random_walk_dph_rth) > 0:
        config = config.with_(rate_noise=True)
    if float(noise.warmup_c) != 0 or float(noise.delay_drift_s) > 0:
        config = config.with_(time_varying_plant=True)
    params = eqx.tree_at(lambda p: p.noise, sc.params, noise)
    return dataclasses.replace(sc, config=config, params=params)


def like_scenario(args):
    """The `Scenario` a telemetry sidecar describes, with `--seed`/`--duration-s`/`--noise`."""
    from ..scenario import Scenario
    from ..telemetry import config_from_telemetry_sidecar, sidecar_seed
    from ..validation import read_sidecar

    refused = [
        flag
        for flag, given in (
            ("--scenario", args.scenario is not None),
            ("--sample-rate-hz", args.sample_rate_hz is not None),
            ("--decimation", args.decimation is not None),
            ("--no-compensation", not args.compensation),
        )
        if given
    ]
    if refused:
        raise UsageError(
            f"--like takes the whole run from the sidecar; {', '.join(refused)} cannot be "
            f"combined with it (edit the sidecar instead)"
        )
    # `read_sidecar` finds STEM.json beside STEM.csv; a RecordingError names file and key.
    meta, side = read_sidecar(args.like)
    config, params = config_from_telemetry_sidecar(meta, side)
    changes = {}
    if args.duration_s is not None:
        changes["duration_s"] = args.duration_s
    if args.noise is not None:
        changes["noise"] = args.noise
    if changes:
        config = config.with_(**changes)
    sim = meta["simulation"]  # a section: checked by `config_from_telemetry_sidecar`
    name = sim.get("scenario") if isinstance(sim.get("scenario"), str) else None
    seed = args.seed if args.seed is not None else sidecar_seed(meta, side)
    what = f"like {side}" + (f" (scenario {name})" if name else "")
    return Scenario(name or "like", config, params, what), seed


def run(args) -> int:
    """Build the scenario, simulate in chunks, write the recording, print a summary."""
    import jax
    import numpy as np

    from ..loop.run import iter_closed_loop_chunks
    from ..scenario import build_scenario
    from ..telemetry import TelemetryWriter

    if args.like is not None:
        sc, seed = like_scenario(args)
    else:
        # An impossible configuration is a ConfigError (exit 2, gyrojax.cli).
        sc = build_scenario(
            args.scenario or "paper",
            duration_s=args.duration_s,
            noise=True if args.noise is None else args.noise,
            compensation=args.compensation,
            sample_rate_hz=200_000.0 if args.sample_rate_hz is None else args.sample_rate_hz,
        )
        seed = 0 if args.seed is None else args.seed
        if args.decimation is not None:
            sc = dataclasses.replace(sc, config=sc.config.with_(decimation=args.decimation))
    sc = with_noise_terms(sc, args)
    if sc.config.n_rows < 1:
        raise UsageError(
            f"--duration-s {args.duration_s:g} s is shorter than one telemetry row "
            f"({sc.config.decimation / sc.config.sample_rate_hz:g} s)"
        )
    progress = show_progress(args)
    key = jax.random.PRNGKey(seed)
    # Chunks go to disk as they come; only the last second's rows stay, for the summary.
    tail = LastRows(int(sc.config.output_rate_hz))
    with TelemetryWriter(
        args.out,
        sc.params,
        sc.config,
        seed=seed,
        scenario=sc.name,
        generator="gyrojax simulate closed-loop",
    ) as out:
        for chunk in iter_closed_loop_chunks(sc.params, sc.config, key, progress=progress):
            out.write(chunk)
            tail.add(chunk)
    csv_file, json_file = out.csv_file, out.json_file
    tel = tail.telemetry()
    last = slice(max(0, len(tel.time_s) - int(sc.config.output_rate_hz)), None)
    print(
        f"wrote {csv_file} and {json_file}: scenario {sc.name}, {sc.config.duration_s:g} s, "
        f"{sc.config.n_rows} rows at {sc.config.output_rate_hz:g} Hz; last second: drive "
        f"{np.mean(tel.drive_freq_hz[last]):.5f} Hz, phi_0 {np.mean(tel.comp_phase_deg[last]):.4f}"
        f" deg, rate {np.mean(tel.rate_dps[last]):.4f} deg/s; seed {seed}"
    )
    for note in run_notes(sc, tel):
        print(f"note: {note}")
    return 0


class LastRows:
    """The last `n` rows of a stream of `Telemetry` chunks (memory: `n` rows + a chunk)."""

    def __init__(self, n: int):
        self.n = max(1, n)
        self.parts: list = []
        self.rows = 0

    def add(self, chunk) -> None:
        self.parts.append(chunk)
        self.rows += len(chunk.time_s)
        while self.rows - len(self.parts[0].time_s) >= self.n:
            self.rows -= len(self.parts.pop(0).time_s)

    def telemetry(self):
        """The kept rows (the last `n`, or all when fewer) as one numpy `Telemetry`."""
        import numpy as np

        from ..loop import Telemetry

        cols = zip(*self.parts, strict=True)
        return Telemetry(*(np.concatenate(c)[-self.n :] for c in cols))


def run_notes(sc, tel) -> list[str]:
    """What a person must know before reading the summary: e.g. a compensator that never ran."""
    notes = []
    cfg, ctl = sc.config, sc.params.controller
    on_s = float(ctl.compensation_on_s)
    end_s = float(tel.time_s[-1]) if len(tel.time_s) else 0.0
    if not cfg.compensation:
        notes.append("compensation off: phi_0 is held at its initial value")
    elif on_s >= end_s:
        notes.append(
            f"the compensator switches on at {on_s:g} s, after the end of this {end_s:g} s "
            f"run: phi_0 {float(ctl.demod_phase_deg):g} deg is its initial value, not an "
            f"estimate; run longer (--duration-s)"
        )
    return notes
