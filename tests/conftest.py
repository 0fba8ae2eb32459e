"""Strict test setup: float64 on, deterministic keys, shared problems in `helpers.py`."""

import ctypes
import faulthandler
import gc
import os
import tempfile
from pathlib import Path

import jax
import numpy as np
import pytest

import gyrojax  # noqa: F401  (turns on x64)


@pytest.hookimpl(trylast=True)  # after pytest's faulthandler plugin: see `_record_crashes`
def pytest_configure(config):
    _record_crashes(config)
    assert jax.config.jax_enable_x64, "gyrojax must enable float64 on import"
    # JAX's persistent compilation cache is off in the suite (for this process, the xdist
    # workers and every CLI call or notebook kernel they start, through the environment).
    # With it on, workers crashed inside JAX's serialisation of compiled closed-loop
    # programs: a segmentation fault reading an entry and an abort writing one, in three
    # full runs (tests/test_closed_loop_fit.py coverage, tests/test_loop_noise.py); the
    # cause is not found. The CLI's own cache (`gyrojax.cli.enable_compilation_cache`) is
    # unchanged for users.
    os.environ["JAX_ENABLE_COMPILATION_CACHE"] = "false"
    jax.config.update("jax_enable_compilation_cache", False)


# A worker that dies of a fatal signal is reported by xdist only as "crashed"; the stack
# faulthandler prints goes to the worker's stderr, whose head is lost in a long log. Each
# worker writes its dump to a file here instead, and the controller prints the files' heads
# in the terminal summary, where the end of a CI log shows them.
_CRASH_FILES: list = []


def _record_crashes(config):
    worker = getattr(config, "workerinput", None)
    if worker is None:
        os.environ.setdefault("GYROJAX_CRASH_DIR", tempfile.mkdtemp(prefix="gyrojax-crash-"))
        return
    folder = os.environ.get("GYROJAX_CRASH_DIR")
    if folder:
        handle = open(Path(folder) / f"{worker['workerid']}-{os.getpid()}.txt", "w")
        _CRASH_FILES.append(handle)
        faulthandler.enable(file=handle, all_threads=True)


# A test whose worker died of a fatal signal runs once more: with `--dist loadfile` xdist
# puts the rest of its file, that test included, back in the queue for the replacement
# worker. The crash is reported (below) but fails the run only if the test crashes again or
# fails when rerun. The crashes seen were inside XLA's native code, at random places (the
# dumps printed here say where).
_CRASHED: list[str] = []


@pytest.hookimpl(optionalhook=True)  # an xdist hook: absent with -p no:xdist
def pytest_handlecrashitem(crashitem, report, sched):
    if crashitem in _CRASHED:  # the second crash of the same test is a failure
        return
    _CRASHED.append(crashitem)
    report.outcome = "rerun"


def pytest_report_teststatus(report):
    if report.outcome == "rerun":
        return "rerun", "R", "RERUN"


_FILE_SECONDS: dict[str, float] = {}


def pytest_runtest_logreport(report):
    """Seconds per test file (setup, call and teardown), for the summary's slowest files."""
    path = report.nodeid.split("::")[0]
    _FILE_SECONDS[path] = _FILE_SECONDS.get(path, 0.0) + report.duration


def pytest_terminal_summary(terminalreporter):
    if getattr(terminalreporter.config, "workerinput", None) is not None:
        return
    if len(_FILE_SECONDS) > 1:
        slowest = sorted(_FILE_SECONDS.items(), key=lambda kv: -kv[1])[:12]
        total = sum(_FILE_SECONDS.values())
        terminalreporter.section(f"slowest files (of {total:.0f} worker-seconds)", sep="-")
        for path, seconds in slowest:
            terminalreporter.write_line(f"{seconds:7.1f} s  {path}")
    if _CRASHED:
        terminalreporter.section("crashed workers", sep="-")
        for nodeid in _CRASHED:
            terminalreporter.write_line(f"worker crashed in {nodeid}; the test was run again")
    folder = os.environ.get("GYROJAX_CRASH_DIR")
    if not folder:
        return
    dumps = [p for p in sorted(Path(folder).glob("*.txt")) if p.stat().st_size]
    for dump in dumps[:3]:  # the crashing thread's innermost frames first
        terminalreporter.section(f"fatal signal in worker {dump.stem}", sep="-")
        for line in _crash_head(dump.read_text(errors="replace"))[:45]:
            terminalreporter.write_line(line)


def _crash_head(text: str) -> list[str]:
    """The dump's first line, then its threads: the current one, then those in JAX or the
    tests (not the tqdm monitor or execnet's reader), each innermost frame first."""
    lines = [line for line in text.splitlines() if line and not line.startswith("Extension")]
    blocks: list[list[str]] = []
    for line in lines[1:]:
        if line.startswith(("Thread 0x", "Current thread")) or not blocks:
            blocks.append([])
        blocks[-1].append(line)

    def rank(block):
        body = "\n".join(block)
        return (
            0 if block[0].startswith("Current") else 1 if "/jax/" in body or "tests/" in body else 2
        )

    return lines[:1] + [line for block in sorted(blocks, key=rank) for line in block]


@pytest.fixture(scope="module", autouse=True)
def _release_compiled_programs():
    """After a test file, drop JAX's compiled programs once the worker holds too many.

    A worker that keeps every program it compiled grows by thousands of memory mappings per
    minute; near the kernel's `vm.max_map_count` (65 530 by default) XLA's compiler then
    fails to map memory and the worker dies (the crashes this suite's dumps showed, always
    late in a worker's life, never on rerun). Below half that limit (and `_MAX_RSS_BYTES`
    resident, counted once the file's garbage and free heap are returned) the programs
    stay, so the next file reuses what it shares with this one (the bundled chirp's fitter,
    the paper's loop). One file adds at most ~10 000 mappings (`tests/test_fit.py`), so a
    worker stays below three quarters of the limit."""
    yield
    gc.collect()
    _return_free_heap()
    if _mappings() > _max_mappings() // 2 or _resident_bytes() > _MAX_RSS_BYTES:
        jax.clear_caches()
        gc.collect()
        _return_free_heap()


_MAX_RSS_BYTES = 6 << 30  # per worker: CI's machine, like this one, has 24 GiB for two


def _return_free_heap() -> None:
    """Give the heap's free pages back to the OS (glibc's `malloc_trim`; elsewhere nothing).

    glibc keeps what Python and XLA freed, so without it a worker's resident size does not
    fall when the programs are dropped and, once over `_MAX_RSS_BYTES`, every later file
    would drop the programs the next one shares."""
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass


def _mappings() -> int:
    """This process's memory mappings (Linux); elsewhere a count that always releases."""
    try:
        with open("/proc/self/maps", "rb") as f:
            return sum(1 for _ in f)
    except OSError:
        return 1 << 30


def _max_mappings() -> int:
    try:
        return int(Path("/proc/sys/vm/max_map_count").read_text())
    except (OSError, ValueError):
        return 65530


def _resident_bytes() -> int:
    try:
        fields = Path("/proc/self/statm").read_text().split()
        return int(fields[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return 1 << 62


@pytest.fixture
def getkey():
    """Fresh, reproducible PRNG keys: `getkey()` returns the next one."""
    key = [jax.random.PRNGKey(20261213)]

    def nxt():
        key[0], sub = jax.random.split(key[0])
        return sub

    return nxt


@pytest.fixture
def rng():
    return np.random.default_rng(12345)
