"""The `gyrojax` command: one entry point, one subcommand per job, one exit-code table.

The subcommands live in `gyrojax.commands` (the application layer; the library modules
of `gyrojax` and `fitting` never import it). Each has a `register(subparsers)` that adds
its parser and sets `func`; heavy imports (JAX, matplotlib) happen inside `func`, so
`gyrojax --help` imports no JAX. `func(args)` returns the process exit code.

Failures reach this layer as typed exceptions (`gyrojax.errors`, and
`gyrojax.commands.options.UsageError` for options); the table of
`gyrojax.commands.exit_codes` turns each into one line on stderr and a documented exit
code. Anything else is a bug and keeps its traceback. SIGINT at any moment is one line
and exit 130 (`install_interrupt_handler`; docs/design.md, "Interrupts").
"""

from __future__ import annotations

import os
import signal
import sys

# Before anything slower is imported: a Ctrl-C during the imports is one line too.
_INTERRUPT_RETRY_S = 0.02
"""How soon an interrupt that arrived where Python would swallow it is raised again."""
_SWALLOWING = ("_xla_gc_callback", "__del__")
"""Functions in which a raised `KeyboardInterrupt` is printed as "Exception ignored"
and dropped (a garbage-collector callback, a finaliser): JAX's `_xla_gc_callback` runs
at every collection, so a Ctrl-C of a fit often lands there. An import in progress is
waited for too: a C extension whose initialisation is interrupted prints its own
traceback and raises `ImportError`."""
_EARLY_GRACE_S = 0.5
"""An interrupt between this module's import and `main` is acted on by `main`, or raised
after this long when no `main` runs (the module imported as a library)."""
_pending = False
_in_main = False
_raised = False
"""Set once a `KeyboardInterrupt` was raised: code it lands in may turn it into another
exception (a C extension's import gives `ImportError`), which is then the interrupt."""


def _swallowed_here(frame) -> bool:
    """Whether `frame` or a caller is a finaliser, a garbage-collector callback or an
    import."""
    import gc

    callbacks = {getattr(cb, "__code__", None) for cb in gc.callbacks}
    while frame is not None:
        code = frame.f_code
        if (
            code.co_name in _SWALLOWING
            or code in callbacks
            or code.co_filename.startswith("<frozen importlib")
        ):
            return True
        frame = frame.f_back
    return False


def _on_interrupt(signum, frame):
    """Raise `KeyboardInterrupt`, or, inside a frame that would drop it, again shortly."""
    global _pending, _raised
    if _swallowed_here(frame):
        _pending = True
        signal.setitimer(signal.ITIMER_REAL, _INTERRUPT_RETRY_S)
        return
    _pending = False
    _raised = True
    raise KeyboardInterrupt


def _on_retry(signum, frame):
    if _pending:
        _on_interrupt(signal.SIGINT, frame)


def _before_main(signum, frame):
    """Until `main` runs: note the interrupt (the entry script's own code is between)."""
    global _pending
    _pending = True
    signal.setitimer(signal.ITIMER_REAL, _EARLY_GRACE_S)


def install_interrupt_handler() -> None:
    """SIGINT raises `KeyboardInterrupt` in the main thread, never where it is dropped.

    Python's own handler raises it in whatever Python code runs when the signal comes,
    including a garbage-collector callback, where the interpreter prints it and carries
    on (the command then finishes and writes its output). This handler sees such a
    frame and raises it again `_INTERRUPT_RETRY_S` later, from a SIGALRM timer.
    """
    import threading

    if (
        not hasattr(signal, "setitimer")
        or threading.current_thread() is not threading.main_thread()
    ):
        return
    if signal.getsignal(signal.SIGALRM) in (signal.SIG_DFL, _on_retry):
        signal.signal(signal.SIGALRM, _on_retry)
        signal.signal(signal.SIGINT, _on_interrupt if _in_main else _before_main)


def _launched_as_command() -> bool:
    """Whether this process is the `gyrojax` command (its console script, or
    `python -m gyrojax.cli`), not a program that imported this module."""
    path = getattr(sys.modules.get("__main__"), "__file__", None) or ""
    name = os.path.basename(path)
    return name in ("gyrojax", "gyrojax.exe", "gyrojax-script.py") or path.endswith(
        os.path.join("gyrojax", "cli.py")
    )


try:
    if signal.getsignal(signal.SIGINT) is signal.default_int_handler and _launched_as_command():
        install_interrupt_handler()
    import argparse
    import importlib
    from importlib import metadata

    from .commands import COMMAND_MODULES
    from .commands.exit_codes import EXIT_CODES, exit_code_help, exit_code_of
except KeyboardInterrupt:
    print("interrupted", file=sys.stderr)
    sys.exit(130)


def _version() -> str:
    try:
        return metadata.version("gyrojax")
    except metadata.PackageNotFoundError:  # running from a checkout that is not installed
        return "unknown"


def compilation_cache_dir() -> str:
    """Where the CLI keeps JAX's persistent compilation cache.

    `JAX_COMPILATION_CACHE_DIR` if set, else `gyrojax/jax` under the user's cache folder
    (`XDG_CACHE_HOME`, by default `~/.cache`). A second run of a command with the same
    shapes then loads its compiled code instead of compiling it again.
    """
    given = os.environ.get("JAX_COMPILATION_CACHE_DIR")
    if given:
        return given
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "gyrojax", "jax")


def enable_compilation_cache() -> None:
    """Turn on JAX's persistent compilation cache for this process (see `compilation_cache_dir`).

    Before JAX is imported this only sets its environment variables; after, it updates
    the configuration. Every compilation is cached (JAX's default skips those under 1 s,
    and a fit has many of 0.1-1 s).
    """
    path = compilation_cache_dir()
    settings = {
        "jax_compilation_cache_dir": path,
        "jax_persistent_cache_min_compile_time_secs": 0.0,
        "jax_persistent_cache_min_entry_size_bytes": 0,
    }
    if "jax" in sys.modules:
        import jax

        for name, value in settings.items():
            jax.config.update(name, value)
    else:
        for name, value in settings.items():
            os.environ.setdefault(name.upper(), str(value))


class OneLineParser(argparse.ArgumentParser):
    """An argparse parser whose usage errors are one line and a `--help` hint (exit 2);
    its subcommands' parsers are of the same class."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(
        prog="gyrojax",
        description=(
            "Differentiable model of a MEMS Coriolis vibratory gyroscope and its digital "
            "control loop: simulate sweeps and the closed loop, identify the resonator and "
            "the loop phase delay from a recorded sweep, and compare with the online "
            "phase-delay compensator."
        ),
        epilog="Every command has --help. " + exit_code_help(*(n for n, *_ in EXIT_CODES)),
    )
    parser.add_argument("--version", action="version", version=f"gyrojax {_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv=None) -> int:
    """Run one `gyrojax` command line (`argv`, by default `sys.argv[1:]`); the exit code.

    Called from another program (a test, a notebook), it leaves that process's signal
    handlers as it found them."""
    global _in_main
    _in_main = True
    handlers = None
    if not _launched_as_command() and threading_is_main():
        handlers = (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGALRM))
    install_interrupt_handler()
    command = "?"
    try:
        if _pending:
            raise KeyboardInterrupt
        parser = build_parser()
        args = parser.parse_args(argv)
        command = args.command
        enable_compilation_cache()
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except Exception as e:
        if _raised:
            print("interrupted", file=sys.stderr)
            return 130
        code = exit_code_of(e)
        if code is None:
            raise
        label = "error" if code == 2 else f"{type(e).__name__}"
        print(f"gyrojax {command}: {label}: {e}", file=sys.stderr)
        return code
    finally:
        if handlers is not None:
            _in_main = False
            if hasattr(signal, "setitimer"):
                signal.setitimer(signal.ITIMER_REAL, 0)
            signal.signal(signal.SIGINT, handlers[0])
            signal.signal(signal.SIGALRM, handlers[1])


def threading_is_main() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()


if __name__ == "__main__":
    sys.exit(main())
