"""The options every command spells the same way, and the checks on them.

One place for `--seed`, `--json`, `--plot`, `--progress/--no-progress`,
`--noise/--no-noise`, `--duration-s` and output paths, so that the commands agree on
names, defaults and error messages. Nothing here imports JAX: `gyrojax --help` stays fast.

A bad option is a `UsageError` (exit code 2 in `gyrojax.commands.exit_codes.EXIT_CODES`);
output paths are checked when the options are parsed, before any long computation starts.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

SEED_MAX = 2**63 - 1


class UsageError(Exception):
    """A command-line option that cannot be carried out; printed as one line, exit 2."""


def output_file(suffixes: tuple[str, ...] | None = None):
    """An argparse `type` for a file the command will write: checked before any work.

    Refuses a path that is a directory, whose folder does not exist or is not writable,
    or (with `suffixes`) whose suffix is not one of them.
    """

    def check(text: str) -> Path:
        path = Path(text)
        if path.is_dir():
            raise argparse.ArgumentTypeError(f"{path} is a directory, expected a file name")
        folder = path.parent if str(path.parent) else Path(".")
        if not folder.is_dir():
            raise argparse.ArgumentTypeError(f"{path}: folder {folder} does not exist")
        if not os.access(folder, os.W_OK | os.X_OK):
            raise argparse.ArgumentTypeError(f"{path}: folder {folder} is not writable")
        if path.exists() and not os.access(path, os.W_OK):
            raise argparse.ArgumentTypeError(f"{path}: exists and is not writable")
        if suffixes is not None and path.suffix.lower() not in suffixes:
            raise argparse.ArgumentTypeError(
                f"{path}: expected a file ending in {' or '.join(suffixes)}"
            )
        return path

    return check


def output_stem(text: str) -> Path:
    """An argparse `type` for `--out STEM` (STEM.csv and STEM.json are written)."""
    from ..validation import stem_files, stem_of

    if Path(text).is_dir():
        raise argparse.ArgumentTypeError(
            f"{text} is a folder; give a stem such as {Path(text) / 'run'} "
            f"(writes run.csv and run.json there)"
        )
    for path in stem_files(text):
        output_file()(str(path))
    return stem_of(text)


def seed(text: str) -> int:
    """An argparse `type` for `--seed`: an integer in 0 .. 2**63 - 1."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if not 0 <= value <= SEED_MAX:
        raise argparse.ArgumentTypeError(f"must be in 0..2**63-1, got {value}")
    return value


def _finite_float(text: str, bound: str, ok) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (ok(value) and value < float("inf")):
        raise argparse.ArgumentTypeError(f"must be a finite number {bound}, got {text}")
    return value


def positive_float(text: str) -> float:
    """An argparse `type` for a finite value > 0."""
    return _finite_float(text, "> 0", lambda v: v > 0)


def nonnegative_float(text: str) -> float:
    """An argparse `type` for a finite value >= 0."""
    return _finite_float(text, ">= 0", lambda v: v >= 0)


def int_at_least(low: int):
    """An argparse `type` for an integer >= `low`."""

    def check(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"must be >= {low}, got {value}")
        return value

    return check


def add_seed(parser, default: int | None = 0, what: str = "the noise") -> None:
    shown = "" if default is None else f" (default: {default})"
    parser.add_argument(
        "--seed", type=seed, default=default, help=f"PRNG seed of {what}, 0..2**63-1{shown}"
    )


def add_json(parser, what: str) -> None:
    parser.add_argument(
        "--json", metavar="OUT.json", type=output_file((".json",)), help=f"write {what}"
    )


def add_plot(parser, what: str) -> None:
    parser.add_argument(
        "--plot",
        metavar="OUT.png",
        type=output_file((".png", ".pdf", ".svg")),
        help=f"{what} (PNG, PDF or SVG by suffix)",
    )


def add_progress(parser) -> None:
    parser.add_argument(
        "--progress",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="progress bars on stderr (default: only when stderr is a terminal)",
    )


def show_progress(args) -> bool:
    """`--progress/--no-progress`, else whether stderr is a terminal."""
    return sys.stderr.isatty() if args.progress is None else bool(args.progress)


def add_noise(parser, text: str) -> None:
    parser.add_argument(
        "--noise", action=argparse.BooleanOptionalAction, default=True, help=f"{text}"
    )


def add_duration(parser, default_text: str) -> None:
    parser.add_argument(
        "--duration-s",
        type=positive_float,
        default=None,
        metavar="S",
        help=f"simulated seconds (default: {default_text})",
    )


def add_out_stem(parser) -> None:
    parser.add_argument(
        "--out",
        required=True,
        metavar="STEM",
        type=output_stem,
        help="write STEM.csv and STEM.json",
    )
