"""A pytest plugin that adds up JAX's compilation time per test file (`bench_suite.py`).

Loaded with `-p compile_seconds` (this folder on `PYTHONPATH`), it listens to
`jax.monitoring`'s tracing, lowering and XLA-compilation durations and, at the end of
each pytest process (every xdist worker), writes `{file: {stage: seconds}}` as JSON into
the folder `GYROJAX_COMPILE_SECONDS_DIR` names. Compilations in subprocesses a test starts
(CLI subprocesses, notebook kernels) are not seen.
"""

from __future__ import annotations

import collections
import json
import os
from pathlib import Path

import jax.monitoring
import pytest

STAGES = {
    "/jax/core/compile/jaxpr_trace_duration": "trace",
    "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower",
    "/jax/core/compile/backend_compile_duration": "compile",
}
_seconds: dict[str, dict[str, float]] = collections.defaultdict(
    lambda: dict.fromkeys(STAGES.values(), 0.0)
)
_current = {"file": "(outside tests)"}


def _listen(event: str, duration: float, **_) -> None:
    stage = STAGES.get(event)
    if stage is not None:
        _seconds[_current["file"]][stage] += duration


jax.monitoring.register_event_duration_secs_listener(_listen)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    _current["file"] = item.nodeid.split("::")[0]
    yield


def pytest_sessionfinish(session):
    folder = os.environ.get("GYROJAX_COMPILE_SECONDS_DIR")
    if not folder:
        return
    worker = os.environ.get("PYTEST_XDIST_WORKER", "controller")
    path = Path(folder) / f"{worker}-{os.getpid()}.json"
    path.write_text(json.dumps(_seconds), encoding="utf-8")


def totals(folder: Path) -> tuple[dict[str, float], dict[str, float]]:
    """All processes' seconds per stage, and the compile seconds (all stages) per file."""
    stages = dict.fromkeys(STAGES.values(), 0.0)
    per_file: dict[str, float] = collections.defaultdict(float)
    for path in Path(folder).glob("*.json"):
        for file, by_stage in json.loads(path.read_text(encoding="utf-8")).items():
            for stage, s in by_stage.items():
                stages[stage] += s
                per_file[file] += s
    return stages, dict(per_file)
