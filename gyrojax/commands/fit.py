"""`gyrojax fit`: identify f, Q, loop delay and gain from a sweep recording.

Without a path it fits the bundled 20 s chirp (`gyrojax.datasets.DEFAULT_SWEEP`). It
prints value ± std per parameter (and truth, error and error/std when the sidecar has
`truth`); `--json` writes `gyrojax-fit/1` (docs/design.md §5), `--plot` a PNG of data
against model. A fit that cannot be trusted (no resonance in the sweep, a recording too
short for the ring-down, no convergence, Q not identified) prints why and exits
non-zero with the code `gyrojax.commands.exit_codes.EXIT_CODES` gives its failure.
"""

from __future__ import annotations

import argparse
import textwrap
import time

from .exit_codes import exit_code_help
from .fit_batch import SUMMARY_COLUMNS
from .options import (
    add_json,
    add_plot,
    add_progress,
    int_at_least,
    output_file,
    positive_float,
)
from .shard import add_distributed, add_shard

EPILOG = (
    textwrap.fill(
        exit_code_help(
            "ResonanceNotInSweep",
            "RecordingTooShort",
            "FitNotConverged",
            "NotIdentified",
            "BatchIncomplete",
        ),
        88,
    )
    + """

The time-domain model is the exact signal chain (resonator transient, delayed
zero-order hold, mixers, LPF, decimation) with the LPF-correlated row noise whitened
exactly, so its standard deviations are honest. The steady-state model is the
Lorentzian-with-delay baseline; on a chirp it is biased and its std assumes
independent rows.

Closed-loop telemetry (gyrojax-telemetry/1) is fitted by the whole loop simulator
(PLL, AGC, FTR, compensator, demodulator LPFs) from rest, as the sidecar describes it,
with the drive mode's f, Q, loop delay and gain free (the sidecar's truth is never
read), started from the P-F relations of the settled levels. Its noise is filtered by
the loops (rows and channels are correlated), so the std come from the scores'
covariance with the sidecar's noise propagated through the linearised loop
(--covariance simulated: over --noise-runs runs of the recording's own configuration;
--noise-runs 0: a data-driven Newey-West sandwich); a settled-level chi2 test flags a
model mismatch and widens them. A recording whose lock phase never moves (no setpoint
program, no compensator switching on) cannot separate f, Q and the delay (exit 6).
"""
)


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "fit",
        help="identify f, Q, loop delay and gain from a sweep, a lab table or closed-loop "
        "telemetry",
        description=(
            "Fit the natural frequency, Q, loop delay and gain (and the phase delay "
            "phi_e = -360 f (tau + Ts/2)) of the drive mode to a gyrojax-sweep/1 recording "
            "(STEM.csv with its STEM.json sidecar), or f, Q, gain, delay slope, reference "
            "phase and feedthrough to a lab frequency-response table (a CSV without sidecar "
            "whose header has a frequency column and x,y or amplitude,phase: a lock-in "
            "sweeper or network-analyser export), or f, Q, loop delay and gain to closed-loop "
            "telemetry (gyrojax-telemetry/1, e.g. a P-F sweep of the PLL's phase setpoint: "
            "`gyrojax simulate closed-loop --scenario pf-sweep`) by differentiating the "
            "closed-loop simulator through the recorded drive frequency, drive level, D_I "
            "and D_Q."
        ),
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "recording",
        nargs="*",
        metavar="RECORDING.csv",
        help="sweep recordings (STEM.csv with STEM.json beside it), closed-loop telemetry "
        "recordings or frequency-response tables; several, or globs, with --summary; "
        "default: the bundled 20 s chirp",
    )
    add_json(parser, "the gyrojax-fit/1 result")
    parser.add_argument(
        "--summary",
        metavar="OUT.csv",
        type=output_file((".csv",)),
        help="fit every RECORDING (sweeps and tables, globs expanded) and write one row each: "
        + ",".join(SUMMARY_COLUMNS)
        + "; a failed recording gets its row and the others still run (exit 10 if any "
        "failed)",
    )
    add_shard(parser)
    add_distributed(parser)
    add_plot(parser, "plot data against the fitted model")
    parser.add_argument(
        "--model",
        choices=("time-domain", "steady-state"),
        default="time-domain",
        help="exact time-domain chain (default) or the steady-state Lorentzian baseline",
    )
    parser.add_argument(
        "--offsets", action="store_true", help="also fit constant offsets of D_I and D_Q"
    )
    parser.add_argument(
        "--max-steps",
        type=int_at_least(1),
        default=64,
        help="most Levenberg-Marquardt steps (default 64)",
    )
    parser.add_argument(
        "--robust",
        action="store_true",
        help="sweeps: leave isolated spikes (found in the whitened residual, reported by "
        "row) out of the fit; tables: Huber loss, down-weight outlying points",
    )
    parser.add_argument(
        "--noise-lsb",
        type=positive_float,
        default=None,
        help="sweeps: the ADC noise, LSB rms per controller sample, to test the residual's "
        "level against (default: the sidecar's controller.adc_noise_lsb, the ADC's stated noise)",
    )
    parser.add_argument(
        "--clock-ppm",
        type=positive_float,
        default=None,
        metavar="PPM",
        help="uncertainty (1 sigma, ppm) of the recording's frequency reference (the "
        "controller's or instrument's clock) to add to the std of f, the delay and the gain "
        "(fitting.clock); default: none, f is relative to the recorded frequencies",
    )
    table = parser.add_argument_group(
        "frequency-response tables",
        "Header names (case-insensitive, a unit in brackets or as a last _token understood: "
        "Hz kHz MHz GHz; dB dBV dBm 'dB re ...'; deg rad mdeg): frequency freq|frequency; "
        "response x,y or amplitude|r|magnitude|mag with phase (plain 'phase' is radians, as "
        "Zurich Instruments LabOne sweeper exports write it: frequency, x, y, r, phase). "
        "Separators , ; tab or spaces; # and %% lines are comments; a preamble before the "
        "header is skipped. Also read: Touchstone .s1p/.s2p (scikit-rf), Nanonis "
        "frequency-sweep .dat, and headerless numeric columns with --columns "
        "freq_hz=N,x=N,y=N (column numbers from 1).",
    )
    table.add_argument(
        "--table",
        action="store_true",
        help="read the input as a frequency-response table (default: when --columns is "
        "given, or it has no sidecar and its header looks like one)",
    )
    table.add_argument(
        "--columns",
        metavar="ROLE=NAME,...",
        type=column_map,
        help="map other header names to roles freq_hz, x, y, amplitude, amplitude_db, "
        "phase, e.g. 'freq_hz=Freq (Hz),amplitude=R,phase=Theta'",
    )
    table.add_argument(
        "--phase-unit",
        choices=("deg", "rad", "mdeg", "mrad"),
        default=None,
        help="unit of the phase column (default: from its name; plain 'phase' is rad)",
    )
    table.add_argument(
        "--s-param",
        metavar="Sij",
        default=None,
        help="Touchstone files (.s1p, .s2p): the S-parameter to fit (default S21 of a "
        "two-port, S11 of a one-port); recorded in the result",
    )
    table.add_argument(
        "--conjugate",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="the instrument's phase convention is e^{+i omega t} (the phase rises through "
        "the resonance): fit the complex conjugate; --no-conjugate: fit the table as it is. "
        "Default: detected from the sense in which the response circles, with a note when "
        "it is conjugated",
    )
    table.add_argument(
        "--modes",
        type=modes_count,
        default=None,
        metavar="N|auto",
        help="fit N resonances (each its own f, Q, gain and phase, under a common delay "
        "slope and background); default auto: as many as the residual holds (up to 4), "
        "by the residual's peak test confirmed by an F test (docs/design.md §5); a mode the "
        "test finds but the fit cannot identify exits 6, naming its frequency",
    )
    table.add_argument(
        "--no-background",
        dest="background",
        action="store_false",
        help="no complex feedthrough background (default: fitted)",
    )
    closed = parser.add_argument_group(
        "closed-loop telemetry",
        "A gyrojax-telemetry/1 recording (STEM.csv + STEM.json) is recognised by its "
        "sidecar's format. --max-steps counts Jacobian evaluations (each a forward-mode "
        "run of the whole loop); --json, --plot and --progress apply.",
    )
    closed.add_argument(
        "--covariance",
        choices=("linearised", "simulated"),
        default="linearised",
        help="how the noise reaches the std: 'linearised' (default), the stated force, "
        "pick-off and ADC noise propagated exactly through the loop linearised about the "
        "fit (one forward and one adjoint run); 'simulated', --noise-runs runs of the "
        "recording's configuration (nonlinearity included, the std to ~12 %% at 32)",
    )
    closed.add_argument(
        "--noise-runs",
        type=int_at_least(0),
        default=32,
        help="simulated noise realisations of the recording's configuration at the fit, "
        "for --covariance simulated (default 32: the std to ~12 %%); 0: the data-driven "
        "Newey-West sandwich only (either --covariance)",
    )
    add_progress(parser)
    parser.set_defaults(func=run)


def modes_count(text: str) -> int | None:
    """`--modes 2` -> 2, `--modes auto` -> None."""
    if text.strip().lower() == "auto":
        return None
    try:
        n = int(text)
    except ValueError:
        n = 0
    if n < 1:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1 or 'auto', got {text!r}")
    return n


def column_map(text: str) -> dict[str, str]:
    """`--columns 'freq_hz=Freq (Hz),amplitude=R'` -> `{"freq_hz": "Freq (Hz)", ...}`."""
    out = {}
    for part in text.split(","):
        role, sep, name = part.partition("=")
        if not sep or not role.strip() or not name.strip():
            raise argparse.ArgumentTypeError(
                f"expected ROLE=NAME pairs separated by commas, got {part!r}"
            )
        out[role.strip()] = name.strip()
    return out


def with_clock(args, result):
    """`result` with `--clock-ppm` added to its covariance (`fitting.clock`)."""
    if not args.clock_ppm:
        return result
    from fitting.clock import with_clock_uncertainty

    return with_clock_uncertainty(result, args.clock_ppm)


def fit_file(args, path):
    """Detect, read and fit one input by its kind (`gyrojax.commands.kinds`):
    `(kind, recording, result)`. The sidecar is parsed once (by `kind_for`)."""
    from .kinds import kind_for

    kind, sidecar = kind_for(args, path)
    kind.check_options(args)
    recording = kind.read(args, path, sidecar)
    return kind, recording, with_clock(args, kind.fit(args, recording))


SUMMARY_BATCH_STEPS = 2**23
"""Most controller steps (recordings × steps each) of one batched solve of `--summary`:
the chain's forward-mode solve holds a few `gyrojax.sweep.BYTES_PER_STEP` per step."""


def fit_paths(args, paths):
    """`(path, result or GyrojaxError, wall_s)` for each of `paths`, in order.

    Sweeps of one configuration go through `fitting.fit_many` together, each solve stage
    one `vmap`ped solve over up to `SUMMARY_BATCH_STEPS` controller steps; the other kinds
    (and sweeps of other configurations) are fitted one kind's way each, group by group. A
    typed failure (`gyrojax.errors`) is its recording's outcome; the others still run.
    """
    import fitting

    from ..errors import GyrojaxError
    from .kinds import SWEEP, kind_for

    done: dict = {}
    groups: list = []  # [config, [(index, recording, read_s)]]
    for i, path in enumerate(paths):
        t0 = time.perf_counter()
        try:
            kind, sidecar = kind_for(args, path)  # the sidecar parsed once per recording
            kind.check_options(args)
            recording = kind.read(args, path, sidecar)
            if kind is SWEEP:
                group = next((g for g in groups if g[0] == recording.config), None)
                if group is None:
                    groups.append(group := [recording.config, []])
                group[1].append((i, recording, time.perf_counter() - t0))
                continue
            result = with_clock(args, kind.fit(args, recording))
        except GyrojaxError as e:
            result = e
        done[i] = (result, time.perf_counter() - t0)
    for config, members in groups:
        size = max(1, SUMMARY_BATCH_STEPS // config.n_steps)
        for lo in range(0, len(members), size):
            chunk = members[lo : lo + size]
            t0 = time.perf_counter()
            results = fitting.fit_many(
                [rec for _, rec, _ in chunk],
                model=args.model,
                fit_offsets=args.offsets,
                max_steps=args.max_steps,
                robust=args.robust,
                noise_lsb=args.noise_lsb,
                return_errors=True,
            )
            each = (time.perf_counter() - t0) / len(chunk)
            for (i, _, read_s), res in zip(chunk, results, strict=True):
                ok = not isinstance(res, GyrojaxError)
                done[i] = (with_clock(args, res) if ok else res, read_s + each)
    for i, path in enumerate(paths):
        yield (path, *done[i])


def finish(args, result, plot, t0: float) -> int:
    """Print the notes, write `--json` and `--plot`, print the wall time; exit code 0."""
    from ..io import write_json

    for note in result.notes:
        print(f"note: {note}")
    if args.json:
        write_json(args.json, result.to_json())
        print(f"wrote {args.json}")
    if args.plot:
        plot(args.plot)
        print(f"wrote {args.plot}")
    print(f"total {time.perf_counter() - t0:.1f} s")
    return 0


def run(args) -> int:
    from .options import UsageError

    t0 = time.perf_counter()
    paths = list(args.recording or [])
    if len(paths) > 1 or args.summary:
        if args.json or args.plot:
            raise UsageError(
                "--json and --plot take one recording; for many, use --summary OUT.csv"
            )
        from .fit_batch import run_batch

        return run_batch(args, lambda share: fit_paths(args, share))
    kind, recording, result = fit_file(args, paths[0] if paths else None)
    kind.report(recording, result)
    return finish(args, result, lambda out: kind.plot(recording, result, out), t0)
