"""Reading the recordings a command is given (or the bundled ones when none is).

`input_kind` says what a path is (a sweep or telemetry recording by its sidecar's
`format`, or a lab table), after refusing a missing file, a folder, and the outputs of
earlier runs (`gyrojax-fit/1` and the other result formats, a `--summary` CSV), which
are never inputs or sidecars. `load_sweep` and `load_telemetry` read one; a command that
needs a sweep and is given a table says so (docs/design.md, "Lab tables").
"""

from __future__ import annotations

import json
from pathlib import Path

from .options import UsageError

OUTPUT_FORMATS = (
    "gyrojax-fit/1",
    "gyrojax-posterior/1",
    "gyrojax-compare/1",
    "gyrojax-design/1",
)
"""`format` keys of files gyrojax writes as results: never a recording's sidecar."""
RECORDING_FORMATS = ("gyrojax-sweep/1", "gyrojax-telemetry/1")


def recording_path(arg, default_name: str):
    """`arg`, or the bundled recording `default_name` when `arg` is None."""
    from gyrojax.datasets import bundled_path

    if arg is not None:
        return arg
    try:
        return bundled_path(default_name)
    except FileNotFoundError as e:
        raise UsageError(str(e)) from None


def json_format(path) -> str | None:
    """The `format` key of a JSON file, or None (absent, unreadable, not an object)."""
    return sidecar_object(path)[0]


def is_summary_csv(path) -> bool:
    """Whether `path` is a `gyrojax fit --summary` output (its header is the summary's)."""
    from .fit_batch import SUMMARY_COLUMNS

    try:
        with open(path, encoding="utf-8-sig") as fh:
            first = fh.readline().strip()
    except (OSError, UnicodeDecodeError):
        return False
    return first.split(",")[:3] == list(SUMMARY_COLUMNS[:3])


def sidecar_object(path) -> tuple[str | None, dict | None]:
    """`(format, sidecar)` of a JSON file parsed once: `json_format`'s answer, and the object
    as `gyrojax.validation.read_sidecar` would read it (strict UTF-8, a JSON object; else
    None, and the reader says what is wrong)."""
    try:
        raw = Path(path).read_bytes()
        meta = json.loads(raw.decode("utf-8-sig"))
    except (OSError, ValueError):
        return None, None
    if not isinstance(meta, dict):
        return None, None
    fmt = meta.get("format")
    strict = not raw.startswith(b"\xef\xbb\xbf")
    return (fmt if isinstance(fmt, str) else None), (meta if strict else None)


def input_kind(path) -> str:
    """`"sweep"`, `"telemetry"` or `"table"` for a command-line input (`recording_kind`)."""
    return recording_kind(path)[0]


def recording_kind(path) -> tuple[str, dict | None]:
    """`(kind, sidecar)`: `"sweep"`, `"telemetry"` or `"table"` for a command-line input,
    and the recording's sidecar as parsed to tell (for its reader's `sidecar=`: one parse
    per recording), or None.

    A recording is a sweep or telemetry when its sidecar (`STEM.json`) says so by its
    `format`; a CSV without such a sidecar (none, or an earlier run's result beside it)
    is a table unless its header is a sweep's (`time_s, d_i, d_q`: the sweep reader then
    says the sidecar is missing). Raises `RecordingError` for a missing file, a folder or
    an earlier run's output.
    """
    from gyrojax.errors import RecordingError
    from gyrojax.table_io import looks_like_response_table
    from gyrojax.validation import sidecar_path

    if path is None:
        return "sweep", None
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
        if fmt == "gyrojax-telemetry/1":
            return "telemetry", meta
        if fmt is not None:
            return "sweep", meta
    if is_summary_csv(p):
        raise RecordingError(f"{p}: is a gyrojax fit --summary output, not a recording")
    side = sidecar_path(p)
    fmt, meta = sidecar_object(side) if side != p and side.exists() else (None, None)
    if fmt == "gyrojax-telemetry/1":
        return "telemetry", meta
    if fmt is not None and fmt not in OUTPUT_FORMATS:
        return "sweep", meta
    if side.exists() and fmt is None and not looks_like_response_table(p):
        return "sweep", None  # a sidecar without a format: the sweep reader says what is wrong
    if looks_like_response_table(p) or not _has_sweep_header(p):
        return "table", None
    return "sweep", None


def has_recording_sidecar(path) -> bool:
    """Whether `path` has a sidecar that is a recording's (not an earlier run's output)."""
    from gyrojax.validation import sidecar_path

    if path is None:
        return True
    side = sidecar_path(path)
    return side.exists() and json_format(side) not in OUTPUT_FORMATS


def _has_sweep_header(path) -> bool:
    try:
        with open(path, encoding="utf-8-sig", errors="replace") as fh:
            first = fh.readline()
    except OSError:
        return False
    names = {n.strip().strip("\"'").lower() for n in first.split(",")}
    return {"d_i", "d_q"} <= names


def load_sweep(arg, default_name: str | None = None, command: str = "this command", known=None):
    """Read and validate a sweep recording (`gyrojax.errors.RecordingError` if malformed).

    A lab table or a telemetry recording given instead is a `UsageError` saying what the
    command needs. `known`: `recording_kind(arg)` if the caller has it (not asked again).
    """
    from gyrojax.datasets import DEFAULT_SWEEP
    from gyrojax.io import read_sweep

    path = recording_path(arg, default_name or DEFAULT_SWEEP)
    sidecar = None
    if arg is not None:
        kind, sidecar = recording_kind(path) if known is None else known
        if kind == "table":
            raise UsageError(
                f"{path}: is a frequency-response table (no gyrojax-sweep/1 sidecar); "
                f"{command} needs a sweep recording (STEM.csv with its STEM.json sidecar, "
                f"e.g. from gyrojax simulate sweep); fit a table with gyrojax fit {path}"
            )
        if kind == "telemetry":
            raise UsageError(
                f"{path}: is closed-loop telemetry (gyrojax-telemetry/1); {command} needs a "
                f"sweep recording (gyrojax-sweep/1); fit telemetry with gyrojax fit {path}"
            )
    return read_sweep(path, sidecar)


def load_telemetry(arg, default_name: str = "online_paper.csv", command: str = "this command"):
    """Read and validate a telemetry recording (`RecordingError` if malformed); a lab
    table given instead is a `UsageError`."""
    from gyrojax.telemetry import read_telemetry

    path = recording_path(arg, default_name)
    if arg is not None and input_kind(path) == "table":
        raise UsageError(
            f"{path}: is a frequency-response table; {command} needs closed-loop telemetry "
            f"(gyrojax-telemetry/1: STEM.csv with its STEM.json sidecar, e.g. from gyrojax "
            f"simulate closed-loop)"
        )
    return read_telemetry(path)
