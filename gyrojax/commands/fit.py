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
covariance over simulated noise runs of the recording's own configuration
(--noise-runs; 0: a data-driven Newey-West sandwich); a settled-level chi2 test flags a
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
        "--noise-runs",
        type=int_at_least(0),
        default=32,
        help="simulated noise realisations of the recording's configuration at the fit, "
        "for the covariance (default 32: the std to ~12 %%); 0: the data-driven "
        "Newey-West sandwich only",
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


def is_table(args, path, known=None) -> bool:
    """Whether `path` is a frequency-response table rather than a sweep recording.

    `--columns` on a recording whose sidecar says it is a sweep or telemetry is refused,
    never a silent change of model; `--table` reads it as a table on purpose. `known`:
    its `gyrojax.commands.inputs.recording_kind`, when the caller has it.
    """
    from .inputs import recording_kind
    from .options import UsageError

    if args.table:
        return True
    kind = (recording_kind(path) if known is None else known)[0]
    if kind != "table" and args.columns is not None:
        raise UsageError(
            f"{path}: --columns applies to frequency-response tables, and this is a "
            f"{kind} recording (its sidecar says so); drop --columns to fit it as a {kind}, "
            f"or add --table to read its columns as a table"
        )
    return kind == "table"


def fit_table_file(args, path, known=None):
    """Read and fit one frequency-response table: `(table, result)` (`known` unused: a
    table has no sidecar)."""
    from fitting.table_fit import fit_response_table
    from gyrojax.table_io import read_response_table

    from .options import UsageError

    if args.noise_lsb is not None:
        raise UsageError("--noise-lsb applies to sweep recordings")
    if args.model != "time-domain":
        raise UsageError("--model applies to sweep recordings (a table has one model)")
    table = read_response_table(
        path, columns=args.columns, phase_unit=args.phase_unit, s_param=args.s_param
    )
    result = fit_response_table(
        table,
        fit_background=args.background,
        robust=args.robust,
        conjugate=args.conjugate,
        modes=args.modes,
    )
    return table, with_clock(args, result)


def run_table(args, path, t0: float) -> int:
    """`gyrojax fit TABLE.csv`: the steady-state fit of a settled frequency response."""
    table, result = fit_table_file(args, path)
    f = table.freq_hz
    print(f"{table.path}: frequency-response table, {len(f)} points, {f.min():g}–{f.max():g} Hz")
    print(f"model: response-table; {result.wall_s:.2f} s")
    print(result.table())
    from fitting.table_plots import plot_response_fit

    return finish(args, result, lambda out: plot_response_fit(table, result, out), t0)


def finish(args, result, plot, t0: float) -> int:
    """Print the notes, write `--json` and `--plot`, print the wall time; exit code 0."""
    from gyrojax.io import write_json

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


def is_telemetry(path, known=None) -> bool:
    """Whether `path` is a closed-loop `gyrojax-telemetry/1` recording (by its sidecar;
    `known`: its `recording_kind`, when the caller has it)."""
    if path is None:
        return False
    from .inputs import recording_kind

    return (recording_kind(path) if known is None else known)[0] == "telemetry"


def check_telemetry_options(args) -> None:
    """Sweep- and table-only options given for a telemetry recording are a usage error."""
    from .options import UsageError

    for flag, given in (
        ("--model", args.model != "time-domain"),
        ("--offsets", args.offsets),
        ("--robust", args.robust),
        ("--noise-lsb", args.noise_lsb is not None),
        ("--table", args.table),
        ("--columns", args.columns is not None),
        ("--phase-unit", args.phase_unit is not None),
        ("--no-background", not args.background),
        ("--s-param", args.s_param is not None),
        ("--conjugate", args.conjugate is not None),
        ("--modes", args.modes is not None),
    ):
        if given:
            raise UsageError(f"{flag} does not apply to closed-loop telemetry recordings")


def fit_telemetry_file(args, path, known=None):
    """Read and fit one closed-loop telemetry recording: `(recording, result)` (`known`:
    its `recording_kind`, whose parsed sidecar is used)."""
    from fitting.closed_loop_fit import fit_closed_loop
    from gyrojax.telemetry import read_telemetry

    from .options import show_progress

    check_telemetry_options(args)
    recording = read_telemetry(path, None if known is None else known[1])
    result = fit_closed_loop(
        recording,
        max_steps=args.max_steps,
        noise_runs=args.noise_runs,
        progress=show_progress(args),
    )
    return recording, with_clock(args, result)


def run_telemetry(args, path, t0: float, known=None) -> int:
    """`gyrojax fit TELEMETRY.csv`: identify the drive mode through the closed loop."""
    from fitting.closed_loop_plots import plot_closed_loop_fit
    from fitting.closed_loop_start import settled_levels

    recording, result = fit_telemetry_file(args, path, known)
    cfg = recording.config
    scenario = recording.sidecar.get("simulation", {}).get("scenario")
    levels = settled_levels(recording)
    phases = [lv.control_phase_deg for lv in levels]
    print(
        f"{recording.path}: closed-loop telemetry"
        + (f" (scenario {scenario})" if scenario else "")
        + f", {cfg.n_rows} rows at {cfg.output_rate_hz:g} Hz, fs {cfg.sample_rate_hz:g} Hz; "
        f"{len(levels)} settled levels, lock phase phi_s - phi_0 {min(phases):+.3g} .. "
        f"{max(phases):+.3g} deg"
    )
    print(
        f"model: closed-loop (the loop simulator, differentiated); converged in "
        f"{result.iterations} evaluations, {result.wall_s:.1f} s"
    )
    print(result.table(recording.sidecar.get("truth")))
    print(result.quality.summary())
    return finish(args, result, lambda out: plot_closed_loop_fit(recording, result, out), t0)


def check_sweep_options(args) -> None:
    """Table-only options given for a sweep recording are a usage error."""
    from .options import UsageError

    for flag, given in (
        ("--columns", args.columns is not None),
        ("--phase-unit", args.phase_unit is not None),
        ("--no-background", not args.background),
        ("--s-param", args.s_param is not None),
        ("--conjugate", args.conjugate is not None),
        ("--modes", args.modes is not None),
    ):
        if given:
            raise UsageError(f"{flag} applies to frequency-response tables (see --table)")


def fit_sweep_file(args, path, known=None):
    """Read and fit one sweep recording: `(recording, result)` (`known`: its
    `recording_kind`, whose parsed sidecar is used)."""
    import fitting

    from .inputs import load_sweep

    check_sweep_options(args)
    recording = load_sweep(path, known=known)
    result = fitting.fit_sweep(
        recording,
        model=args.model,
        fit_offsets=args.offsets,
        max_steps=args.max_steps,
        robust=args.robust,
        noise_lsb=args.noise_lsb,
    )
    return recording, with_clock(args, result)


SUMMARY_BATCH_STEPS = 2**23
"""Most controller steps (recordings × steps each) of one batched solve of `--summary`:
the chain's forward-mode solve holds a few `gyrojax.sweep.BYTES_PER_STEP` per step."""


def fit_paths(args, paths):
    """`(path, result or GyrojaxError, wall_s)` for each of `paths`, in order.

    Sweeps of one configuration go through `fitting.fit_many` together, each solve stage
    one `vmap`ped solve over up to `SUMMARY_BATCH_STEPS` controller steps; tables,
    telemetry and sweeps of other configurations are fitted group by group (looped). A
    typed failure (`gyrojax.errors`) is its recording's outcome; the others still run.
    """
    import fitting
    from gyrojax.errors import GyrojaxError

    from .inputs import load_sweep, recording_kind

    done: dict = {}
    groups: list = []  # [config, [(index, recording, read_s)]]
    for i, path in enumerate(paths):
        t0 = time.perf_counter()
        try:
            known = recording_kind(path)  # the sidecar parsed once per recording
            if is_telemetry(path, known):
                result = fit_telemetry_file(args, path, known)[1]
            elif is_table(args, path, known):
                result = fit_table_file(args, path)[1]
            else:
                check_sweep_options(args)
                rec = load_sweep(path, known=known)
                group = next((g for g in groups if g[0] == rec.config), None)
                if group is None:
                    groups.append(group := [rec.config, []])
                group[1].append((i, rec, time.perf_counter() - t0))
                continue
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


def run(args) -> int:
    from .inputs import recording_kind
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
    path = paths[0] if paths else None
    known = recording_kind(path)  # the sidecar parsed once
    if is_telemetry(path, known):
        return run_telemetry(args, path, t0, known)
    if is_table(args, path, known):
        return run_table(args, path, t0)
    recording, result = fit_sweep_file(args, path, known)
    cfg = recording.config
    st = cfg.stimulus
    print(
        f"{recording.name}: {st.kind} {st.start_hz:g}–{st.stop_hz:g} Hz, {len(recording.d_i)} "
        f"rows, fs {cfg.sample_rate_hz:g} Hz, decimation {cfg.decimation}, "
        f"LPF {cfg.lpf_order}×{cfg.lpf_cutoff_hz:g} Hz"
    )
    print(f"model: {result.model}; converged in {result.iterations} steps, {result.wall_s:.1f} s")
    print(result.table(recording.truth))
    line = f"residual rms {result.residual_rms:.4g} LSB"
    if result.noise_lsb is not None:
        line += f"; ADC noise inferred from the whitened residual {result.noise_lsb:.4g} LSB"
    print(line)
    if result.quality is not None:
        print(result.quality.summary())
    from fitting.plots import plot_fit

    return finish(args, result, lambda out: plot_fit(recording, result, out), t0)
