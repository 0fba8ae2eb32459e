"""The `gyrojax` command: one entry point, one subcommand per job.

Each subcommand lives in its own module with a `register(subparsers)` function, which
adds its parser and sets `func`; heavy imports (JAX, matplotlib) happen inside `func`,
so `gyrojax --help` is instant. `func(args)` returns the process exit code.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# Modules that each add one top-level subcommand, in the order `--help` lists them.
COMMAND_MODULES = (
    # "fitting.commands.fit", "fitting.commands.posterior", "fitting.commands.compare",
    # "gyrojax.commands.simulate": each is added here when its module exists.
    "fitting.commands.fit",
    "fitting.commands.posterior",
    "fitting.commands.compare",
    "gyrojax.commands.simulate",
)


class CommandError(Exception):
    """A user-facing failure: printed as one line on stderr, exit code `code`."""

    def __init__(self, message: str, code: int = 2):
        super().__init__(message)
        self.code = code


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="gyrojax",
        description=(
            "Differentiable model of a MEMS Coriolis vibratory gyroscope and its digital "
            "control loop: simulate sweeps and the closed loop, identify the resonator and "
            "the loop phase delay from a recorded sweep, and compare with the online "
            "phase-delay compensator."
        ),
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except CommandError as e:
        print(f"gyrojax {args.command}: error: {e}", file=sys.stderr)
        return e.code
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
