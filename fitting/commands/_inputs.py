"""Input handling shared by the `fit`, `posterior` and `compare` commands."""

from __future__ import annotations


def recording_path(arg, default_name: str):
    """`arg`, or the bundled recording `default_name` when `arg` is None (exit 2 if absent)."""
    from gyrojax.cli import CommandError
    from gyrojax.datasets import bundled_path

    if arg is not None:
        return arg
    try:
        return bundled_path(default_name)
    except FileNotFoundError as e:
        raise CommandError(str(e), 2) from None


def load_sweep(arg, default_name: str | None = None):
    """Read and validate a sweep recording; a malformed one is a `CommandError` (exit 2)."""
    from gyrojax.cli import CommandError
    from gyrojax.datasets import DEFAULT_SWEEP
    from gyrojax.io import RecordingError, read_sweep

    try:
        return read_sweep(recording_path(arg, default_name or DEFAULT_SWEEP))
    except RecordingError as e:
        raise CommandError(str(e), 2) from None
