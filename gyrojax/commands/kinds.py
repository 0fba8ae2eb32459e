"""The kinds of recording `gyrojax fit` takes, each declared once: detect, read, fit, print.

`RecordingKind` is one kind; `KINDS` holds the sweep, closed-loop telemetry and lab-table
kinds, `detect(path)` says which one a path is (with its sidecar, parsed once) and
`kind_for(args, path)` adds the fit command's `--table`/`--columns`. A new kind of
recording is one entry in `KINDS` (docs/design.md §6, "Extension points").
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from .options import UsageError

__all__ = [
    "KINDS",
    "SWEEP",
    "TABLE",
    "TELEMETRY",
    "RecordingKind",
    "detect",
    "detect_kind",
    "kind_for",
]


@dataclass(frozen=True)
class RecordingKind:
    """One kind of recording the CLI reads and fits.

    **Arguments:**

    - `name`: what messages call it (`"sweep"`, `"telemetry"`, `"table"`).
    - `sidecar_format`: the `format` of the `STEM.json` sidecar that marks it, or None for
      a kind without sidecar.
    - `detect`: `(path, has_sidecar) -> bool` for a kind recognised by its content (a
      path without a recording sidecar; `has_sidecar`: one without a `format` is beside
      it), or None.
    - `read_as_table`: whether `--table` may read its CSV as a lab table instead (and
      `--columns` is refused without it); a kind that cannot refuses both itself.
    - `check_options`: `args -> None`, raising `UsageError` for options of other kinds.
    - `read`: `(args, path, sidecar=None) -> recording` (`path` None: the bundled default,
      sweeps only; `sidecar`: the parsed `STEM.json` from `detect`, not read again).
    - `fit`: `(args, recording) -> result`, an `fitting.AbstractResult`.
    - `report`: `(recording, result) -> None`: prints what was read and fitted.
    - `plot`: `(recording, result, out) -> None`: the `--plot` PNG.
    """

    name: str
    sidecar_format: str | None
    detect: Callable | None
    read_as_table: bool
    check_options: Callable
    read: Callable
    fit: Callable
    report: Callable
    plot: Callable


# --- which fit options apply to which kind ----------------------------------------------

_TABLE_ONLY = ("table",)
FIT_OPTIONS = (
    # flag, whether `args` gives it, the kinds it applies to, what to call those kinds
    ("--model", lambda a: a.model != "time-domain", ("sweep",), "sweep recordings"),
    ("--offsets", lambda a: a.offsets, ("sweep",), "sweep recordings"),
    ("--noise-lsb", lambda a: a.noise_lsb is not None, ("sweep",), "sweep recordings"),
    ("--robust", lambda a: a.robust, ("sweep", "table"), "sweeps and tables"),
    ("--table", lambda a: a.table, ("sweep", "table"), "sweeps and tables"),
    ("--columns", lambda a: a.columns is not None, _TABLE_ONLY, "frequency-response tables"),
    ("--phase-unit", lambda a: a.phase_unit is not None, _TABLE_ONLY, "frequency-response tables"),
    ("--no-background", lambda a: not a.background, _TABLE_ONLY, "frequency-response tables"),
    ("--s-param", lambda a: a.s_param is not None, _TABLE_ONLY, "frequency-response tables"),
    ("--conjugate", lambda a: a.conjugate is not None, _TABLE_ONLY, "frequency-response tables"),
    ("--modes", lambda a: a.modes is not None, _TABLE_ONLY, "frequency-response tables"),
)
"""`gyrojax fit`'s kind-specific options, declared once: a kind's `check_options` refuses
every option given that does not list it (`--table` and `--columns` on a sweep are
settled before, by `kind_for`, which reads the sweep's CSV as a table)."""


def options_check(kind: str) -> Callable:
    """The `check_options` of kind `kind`, from `FIT_OPTIONS`."""

    def check(args) -> None:
        for flag, given, kinds, which in FIT_OPTIONS:
            if kind not in kinds and given(args):
                if kind == "telemetry":
                    raise UsageError(f"{flag} does not apply to closed-loop telemetry recordings")
                raise UsageError(
                    f"{flag} applies to {which}"
                    + (" (see --table)" if kinds == _TABLE_ONLY else "")
                )

    return check


# --- sweeps -------------------------------------------------------------------------


def _read_sweep(args, path, sidecar=None):
    from ..datasets import DEFAULT_SWEEP
    from ..io import read_sweep
    from .inputs import recording_path

    return read_sweep(recording_path(path, DEFAULT_SWEEP), sidecar)


def _fit_sweep(args, recording):
    import fitting

    return fitting.fit_sweep(
        recording,
        model=args.model,
        fit_offsets=args.offsets,
        max_steps=args.max_steps,
        robust=args.robust,
        noise_lsb=args.noise_lsb,
    )


def _report_sweep(recording, result) -> None:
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


def _plot_sweep(recording, result, out) -> None:
    from fitting.sweep.plots import plot_fit

    plot_fit(recording, result, out)


# --- closed-loop telemetry ------------------------------------------------------------


def _read_telemetry(args, path, sidecar=None):
    from ..telemetry import read_telemetry

    return read_telemetry(path, sidecar)


def _fit_telemetry(args, recording):
    from fitting.closed_loop.fit import fit_closed_loop

    from .options import show_progress

    return fit_closed_loop(
        recording,
        max_steps=args.max_steps,
        noise_runs=args.noise_runs,
        covariance=args.covariance,
        progress=show_progress(args),
    )


def _report_telemetry(recording, result) -> None:
    from fitting.closed_loop.start import settled_levels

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


def _plot_telemetry(recording, result, out) -> None:
    from fitting.closed_loop.plots import plot_closed_loop_fit

    plot_closed_loop_fit(recording, result, out)


# --- lab frequency-response tables ----------------------------------------------------


def _detect_table(path: Path, has_sidecar: bool) -> bool:
    from ..table_io import looks_like_response_table
    from .inputs import has_sweep_header

    # A sidecar without a format is a sweep's unless the file reads as a table (the
    # sweep reader then says what the sidecar lacks).
    return looks_like_response_table(path) or (not has_sidecar and not has_sweep_header(path))


def _read_table(args, path, sidecar=None):  # a table has no sidecar
    from ..table_io import read_response_table

    return read_response_table(
        path, columns=args.columns, phase_unit=args.phase_unit, s_param=args.s_param
    )


def _fit_table(args, table):
    from fitting.table.fit import fit_response_table

    return fit_response_table(
        table,
        fit_background=args.background,
        robust=args.robust,
        conjugate=args.conjugate,
        modes=args.modes,
    )


def _report_table(table, result) -> None:
    f = table.freq_hz
    print(f"{table.path}: frequency-response table, {len(f)} points, {f.min():g}–{f.max():g} Hz")
    print(f"model: {result.model}; {result.wall_s:.2f} s")
    print(result.table())


def _plot_table(table, result, out) -> None:
    from fitting.table.plots import plot_response_fit

    plot_response_fit(table, result, out)


SWEEP = RecordingKind(
    "sweep",
    "gyrojax-sweep/1",
    None,
    True,
    options_check("sweep"),
    _read_sweep,
    _fit_sweep,
    _report_sweep,
    _plot_sweep,
)
TELEMETRY = RecordingKind(
    "telemetry",
    "gyrojax-telemetry/1",
    None,
    False,
    options_check("telemetry"),
    _read_telemetry,
    _fit_telemetry,
    _report_telemetry,
    _plot_telemetry,
)
TABLE = RecordingKind(
    "table",
    None,
    _detect_table,
    True,
    options_check("table"),
    _read_table,
    _fit_table,
    _report_table,
    _plot_table,
)
KINDS = (SWEEP, TELEMETRY, TABLE)
"""Every kind, sweeps first: a sidecar of an unknown format, or a file no kind's `detect`
claims, is read as a sweep, whose reader says what is wrong with it."""


def detect_kind(path) -> RecordingKind:
    """The kind of a command-line input (None: the bundled sweep): `detect(path)[0]`."""
    return detect(path)[0]


def detect(path) -> tuple[RecordingKind, dict | None]:
    """`(kind, sidecar)` of a command-line input (None: the bundled sweep); `sidecar` is its
    `STEM.json` as parsed to tell (None for a kind without one, or one that did not parse:
    its reader then says what is wrong).

    By the `format` of the path (a `.json` sidecar given) or of its sidecar `STEM.json`;
    without a recording sidecar, the first kind whose `detect` claims the file; else a
    sweep. Raises `RecordingError` for a missing file, a folder and an earlier run's
    output (a result JSON, a `--summary` CSV), which are never inputs or sidecars.
    """
    from ..errors import RecordingError
    from ..validation import sidecar_path
    from .inputs import OUTPUT_FORMATS, is_summary_csv, sidecar_object

    if path is None:
        return SWEEP, None
    p = Path(path)
    if p.is_dir():
        raise RecordingError(
            f"{p}: is a folder; give the recording files (a glob such as '{p}/*.csv' with "
            f"--summary fits them all)"
        )
    if not p.exists():
        raise RecordingError(f"{p}: does not exist")
    if p.suffix.lower() == ".json":
        fmt, meta = sidecar_object(p)
        if fmt in OUTPUT_FORMATS:
            raise RecordingError(f"{p}: is a {fmt} result of an earlier run, not a recording")
        if fmt is not None:
            return _by_format(fmt), meta
    if is_summary_csv(p):
        raise RecordingError(f"{p}: is a gyrojax fit --summary output, not a recording")
    side = sidecar_path(p)
    fmt, meta = sidecar_object(side) if side != p and side.exists() else (None, None)
    if fmt is not None and fmt not in OUTPUT_FORMATS:
        return _by_format(fmt), meta
    has_sidecar = side.exists() and fmt is None
    for kind in KINDS:
        if kind.detect is not None and kind.detect(p, has_sidecar):
            return kind, None
    return SWEEP, None  # a sidecar without a format: the sweep reader says what is wrong


def _by_format(fmt: str) -> RecordingKind:
    for kind in KINDS:
        if kind.sidecar_format == fmt:
            return kind
    return SWEEP


def kind_for(args, path) -> tuple[RecordingKind, dict | None]:
    """`detect(path)` for `gyrojax fit`: `--table` reads a sweep's CSV as a table;
    `--columns` on a recording whose sidecar says it is another kind is refused, never a
    silent change of model."""
    kind, sidecar = detect(path)
    if not kind.read_as_table:
        return kind, sidecar  # its check_options refuses --table and --columns
    if args.table:
        return TABLE, None
    if kind is not TABLE and args.columns is not None:
        raise UsageError(
            f"{path}: --columns applies to frequency-response tables, and this is a "
            f"{kind.name} recording (its sidecar says so); drop --columns to fit it as a "
            f"{kind.name}, or add --table to read its columns as a table"
        )
    return kind, sidecar
