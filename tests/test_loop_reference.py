"""`gyrojax.loop` against an independent per-sample implementation of the same model.

The reference (`benchmarks/bench_closed_loop.py`, numba) runs the loop as an FPGA does:
one sample at a time, carriers from `sin`/`cos`, five DF2T Butterworth cascades, the
delay line and the plant matrices step by step. `gyrojax.loop` instead solves each
control block of M samples at once (block kernels of the plant, block filters, rotated
carrier tables), so agreement tests that algebra, not a shared code path. Only the
one-step plant matrices are shared (they are `gyrojax.plant`'s, tested there).
"""

import importlib.util
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from gyrojax.calibration import paper_params
from gyrojax.loop import LoopConfig, run_closed_loop_jit

BENCH = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_closed_loop.py"

# The numba reference runs in a process of its own: numba's LLVM and XLA's then never share
# a test worker (two LLVMs in one process is a known source of crashes, numba issue 7857),
# and the worker keeps only JAX's.
_REFERENCE_SCRIPT = """
import sys, importlib.util
import numpy as np
from gyrojax.loop import LoopConfig
from gyrojax.calibration import paper_params
spec = importlib.util.spec_from_file_location("bench_closed_loop", sys.argv[1])
bench = importlib.util.module_from_spec(spec)
spec.loader.exec_module(bench)
cfg = LoopConfig(duration_s=1.5, noise=False, compensation=True, adc_bits=None)
design = {"compensation_on_s": 0.5, "compensator_time_constant_s": 0.25}
ref = bench.run_reference(paper_params(cfg, design=design), cfg)
np.savez(sys.argv[2], ref=ref, columns=np.array(bench.REFERENCE_COLUMNS))
"""


def _run_reference(tmp_path) -> tuple[np.ndarray, list[str]]:
    """The per-sample reference's channels, and their names, from a subprocess."""
    if importlib.util.find_spec("numba") is None:
        pytest.skip("numba is not installed")
    out = tmp_path / "reference.npz"
    subprocess.run(
        [sys.executable, "-c", _REFERENCE_SCRIPT, str(BENCH), str(out)],
        check=True,
        timeout=600,
    )
    with np.load(out) as saved:
        return saved["ref"], [str(c) for c in saved["columns"]]


@pytest.mark.slow
def test_block_solution_matches_per_sample_loop(tmp_path):
    """1.5 s from rest (startup, lock, compensator switched on at 0.5 s), noise-free and
    unrounded: every channel within 1e-7 of its range. Round-off through 3e5 steps of
    the IIR filters (whose feed-forward coefficients are 1e-13) and the two orders of
    summation is what remains: measured 5e-9."""
    cfg = LoopConfig(duration_s=1.5, noise=False, compensation=True, adc_bits=None)
    design = {"compensation_on_s": 0.5, "compensator_time_constant_s": 0.25}
    params = paper_params(cfg, design=design)
    ref, columns = _run_reference(tmp_path)
    tel = jax.tree.map(np.asarray, run_closed_loop_jit(params, cfg, jax.random.PRNGKey(0)))
    ours = {
        "drive_freq_hz": tel.drive_freq_hz,
        "comp_phase_rad": np.radians(tel.comp_phase_deg),
        "drive_amplitude": tel.drive_amplitude,
        "amplitude": tel.amplitude,
        "d_i": tel.d_i,
        "d_q": tel.d_q,
        "d_ref": tel.d_ref,
        "rate_out": tel.rate_out,
        "quad_out": tel.quad_out,
    }
    for i, name in enumerate(columns):
        scale = np.max(np.abs(ref[:, i]))
        assert np.max(np.abs(ours[name] - ref[:, i])) < 1e-7 * scale, name
    # The run did what it should: locked, amplitude held, φ0 moved by ≈ 5.5°.
    assert np.degrees(ref[-1, 1]) == pytest.approx(-5.53, abs=0.05)
