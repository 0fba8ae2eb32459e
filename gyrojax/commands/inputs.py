"""Reading the recordings a command is given (or the bundled ones when none is).

`input_kind` names what a path is (`gyrojax.commands.kinds.detect_kind`: a sweep or
telemetry recording by its sidecar's `format`, or a lab table; the outputs of earlier
runs, `OUTPUT_FORMATS` and a `--summary` CSV, are never inputs or sidecars).
`load_sweep` and `load_telemetry` read one; a command that needs a sweep and is given a
table says so (docs/design.md, "Lab tables").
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


def recording_path(arg, default_name: str):
    """`arg`, or the bundled recording `default_name` when `arg` is None."""
    from ..datasets import bundled_path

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
    as `gyrojax.validation.read_sidecar` would read it (a JSON object; else None, and the
    reader says what is wrong)."""
    try:
        raw = Path(path).read_bytes()
        meta = json.loads(raw.decode("utf-8-sig"))
    except (OSError, ValueError):
        return None, None
    if not isinstance(meta, dict):
        return None, None
    fmt = meta.get("format")
    return (fmt if isinstance(fmt, str) else None), meta


def input_kind(path) -> str:
    """`"sweep"`, `"telemetry"` or `"table"` for a command-line input: the name of
    `gyrojax.commands.kinds.detect_kind(path)` (which raises `RecordingError` for a
    missing file, a folder or an earlier run's output)."""
    from .kinds import detect_kind

    return detect_kind(path).name


def has_recording_sidecar(path) -> bool:
    """Whether `path` has a sidecar that is a recording's (not an earlier run's output)."""
    from ..validation import sidecar_path

    if path is None:
        return True
    side = sidecar_path(path)
    return side.exists() and json_format(side) not in OUTPUT_FORMATS


def has_sweep_header(path) -> bool:
    """Whether the first line of `path` names the sweep columns `d_i` and `d_q`."""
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
    command needs. `known`: `gyrojax.commands.kinds.detect(arg)` if the caller has it (the
    sidecar is then not parsed again).
    """
    from ..datasets import DEFAULT_SWEEP
    from ..io import read_sweep
    from .kinds import detect

    path = recording_path(arg, default_name or DEFAULT_SWEEP)
    sidecar = None
    if arg is not None:
        found, sidecar = detect(path) if known is None else known
        kind = found.name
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
    from ..telemetry import read_telemetry

    path = recording_path(arg, default_name)
    if arg is not None and input_kind(path) == "table":
        raise UsageError(
            f"{path}: is a frequency-response table; {command} needs closed-loop telemetry "
            f"(gyrojax-telemetry/1: STEM.csv with its STEM.json sidecar, e.g. from gyrojax "
            f"simulate closed-loop)"
        )
    return read_telemetry(path)
