"""Ctrl-C at any moment of a command: exit 130, one line on stderr, no output file.

Each command runs as a user runs it (the installed entry point through `timeout
--preserve-status -s INT DELAY`, so the exit status is the command's own). The delays
start at 0.5 s (the imports; an earlier signal can land in the interpreter's own start-up,
before any of gyrojax's code) and go into the work (JAX's
compilation and the solver, where JAX's garbage-collector callback runs). The unit test
interrupts inside a finaliser and a garbage-collector callback, where Python's own
handler raises `KeyboardInterrupt` only for it to be printed and dropped.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from gyrojax.datasets import DEFAULT_SWEEP, bundled_path

SWEEP = str(bundled_path(DEFAULT_SWEEP))
ENTRY = shutil.which("gyrojax") or ""
needs_timeout = pytest.mark.skipif(
    not (shutil.which("timeout") and ENTRY), reason="needs coreutils timeout and gyrojax on PATH"
)


def _interrupted(argv, delay_s: float, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        ["timeout", "--preserve-status", "-s", "INT", f"{delay_s:g}", ENTRY, *argv],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=120,
        # JAX_PLATFORMS=cpu: no probe for accelerators, whose warnings would reach stderr.
        env={**os.environ, "PYTHONUNBUFFERED": "1", "JAX_PLATFORMS": "cpu"},
    )


def _check(proc, cwd: Path, outputs) -> None:
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 130, (proc.returncode, proc.stderr[-2000:])
    assert lines == ["interrupted"], proc.stderr[-2000:]
    left = sorted(p.name for p in cwd.iterdir() if p.name in outputs or ".tmp" in p.name)
    assert left == [], left


@pytest.mark.slow
@needs_timeout
@pytest.mark.parametrize("delay_s", [0.5, 0.9, 1.5])
def test_fit_interrupted(tmp_path, delay_s):
    # The fit of the bundled chirp takes several seconds: every delay lands inside it. None
    # is shorter: on a loaded machine a signal at 0.1 s can arrive while the interpreter is
    # still importing `site` ("Fatal Python error: init_import_site", exit 1), before any
    # code of gyrojax's has run.
    proc = _interrupted(["fit", SWEEP, "--json", "y.json"], delay_s, tmp_path)
    _check(proc, tmp_path, {"y.json"})


@needs_timeout
@pytest.mark.slow
@pytest.mark.parametrize(
    ("argv", "outputs"),
    [
        (["posterior", SWEEP, "--steps", "200", "--json", "p.json"], {"p.json"}),
        (["simulate", "sweep", "--out", "s.csv"], {"s.csv", "s.json"}),
        (["design", "--quick", "--out", "dq"], {"dq/summary.json"}),
    ],
)
@pytest.mark.parametrize("delay_s", [0.5, 1.0])
def test_commands_interrupted(tmp_path, argv, outputs, delay_s):
    proc = _interrupted(argv, delay_s, tmp_path)
    _check(proc, tmp_path, outputs)


_SWALLOW_SCRIPT = textwrap.dedent(
    """
    import gc, os, signal, time
    from gyrojax import cli

    cli._in_main = True
    cli.install_interrupt_handler()
    where = os.environ["WHERE"]

    class Finalised:
        def __del__(self):
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.001)  # the handler runs here, inside the finaliser

    def collector(phase, info):
        if phase == "start" and not fired:
            fired.append(1)
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.001)

    fired = []
    try:
        if where == "finaliser":
            Finalised()
        else:
            gc.callbacks.append(collector)
            gc.collect()
        time.sleep(2.0)
        print("not interrupted")
    except KeyboardInterrupt:
        print("interrupted after the callback")
    """
)


@pytest.mark.parametrize("where", ["finaliser", "gc-callback"])
def test_interrupt_inside_a_callback_is_not_dropped(where):
    # Python's default handler raises inside the callback, where it is printed as
    # "Exception ignored" and dropped: the script would print "not interrupted".
    proc = subprocess.run(
        [sys.executable, "-c", _SWALLOW_SCRIPT],
        capture_output=True,
        text=True,
        timeout=60,
        env={**os.environ, "WHERE": where},
    )
    assert proc.stdout.strip() == "interrupted after the callback", proc.stdout + proc.stderr
    assert "Exception ignored" not in proc.stderr, proc.stderr


def test_handler_leaves_a_library_process_alone():
    # Imported (not run), gyrojax.cli keeps Python's own handling in a process that set
    # its own SIGINT handler.
    script = (
        "import signal\n"
        "h = lambda s, f: None\n"
        "signal.signal(signal.SIGINT, h)\n"
        "import gyrojax.cli\n"
        "print(signal.getsignal(signal.SIGINT) is h)\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=60, check=True
    )
    assert proc.stdout.strip() == "True"
    assert signal.getsignal(signal.SIGINT) is not None


def test_import_and_main_leave_a_host_process_alone(tmp_path):
    # A program (a test worker, a notebook) that imports gyrojax.cli or calls its `main`
    # keeps its own SIGINT/SIGALRM handling: only the gyrojax command installs its handler.
    script = (
        # The handlers it had before (Python's own, or SIG_IGN inherited from a parent
        # started in the background) are the ones it keeps.
        "import signal\n"
        "before = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGALRM)\n"
        "import gyrojax.cli as cli\n"
        "assert signal.getsignal(signal.SIGINT) is before[0]\n"
        "code = cli.main(['fit', 'no-such-recording.csv'])\n"
        "assert signal.getsignal(signal.SIGINT) is before[0]\n"
        "assert signal.getsignal(signal.SIGALRM) is before[1]\n"
        "print(code)\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=120, cwd=tmp_path
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() not in ("", "0"), proc.stdout  # the fit failed: a non-zero code
