"""Sweep simulation speed: JAX evaluations against a numba loop of the same chain.

Controller steps/s of the open-loop sweep chain of `gyrojax.sweep` as `SweepModel`,
`simulate_sweep_reference`, `jax.jacfwd` of `SweepModel`, and a `numba.njit` loop of the
same recurrence, checked against `SweepModel` to 1e-9 of max|D| before it is timed
(exit 1, no table, otherwise), and the peak memory per controller step that
`gyrojax.sweep.BYTES_PER_STEP` bounds. The method is in `benchmarks/README.md` ("How each
script measures"). Writes `benchmarks/results/sweep.md`.

Usage: `python benchmarks/bench_sweep.py [--quick] [--repeats N] [--output PATH]`.
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).resolve().parent / "results" / "sweep.md"


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


_PEAK_RSS = """
import resource, sys
import gyrojax
from gyrojax.params import DriveMode
from gyrojax.stimulus import Chirp
from gyrojax.sweep import SweepConfig
from gyrojax.synthetic import synthesize_sweep
seconds = float(sys.argv[1])
config = SweepConfig(Chirp(3434.88, 3438.88, seconds, 1.0), adc_bits=20)
synthesize_sweep(DriveMode(3436.88, 8129.82, 2e-6, 1e10), config, noise_lsb=3.0)
print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024)
"""


def peak_bytes_per_step(short_s: float, long_s: float) -> tuple[float, float, float]:
    """Peak resident memory of `synthesize_sweep` (the CLI's simulation, noise on) in fresh
    processes for two chirp lengths: `(peak short, peak long, slope bytes per step)`."""
    import subprocess

    peaks = []
    for seconds in (short_s, long_s):
        out = subprocess.run(
            [sys.executable, "-c", _PEAK_RSS, str(seconds)],
            capture_output=True,
            text=True,
            check=True,
        )
        peaks.append(float(out.stdout.split()[-1]))
    slope = (peaks[1] - peaks[0]) / ((long_s - short_s) * 200_000.0)
    return peaks[0], peaks[1], slope


def _timed(fn, repeats):
    """(compile+first call seconds, median seconds of `repeats` later calls)."""
    t0 = time.perf_counter()
    fn()
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return first, statistics.median(times)


def _numba_sweep_fn():
    import numba

    @numba.njit(cache=False, fastmath=False)
    def sweep(Ad, g0, g1, d, gain, amp, f0, df_per_step, fs, phi0, sos, dec, rows, nbuf):
        ts = 1.0 / fs
        nsec = sos.shape[0]
        zi = np.zeros((nsec, 2))
        zq = np.zeros((nsec, 2))
        buf = np.zeros(nbuf)
        s0 = 0.0
        s1 = 0.0
        phase = 0.0
        head = 0  # buf[(head + j) % nbuf] = u_{k-j}
        out_i = np.empty(rows)
        out_q = np.empty(rows)
        two_pi = 2.0 * np.pi
        k = 0
        for n in range(rows):
            yi = 0.0
            yq = 0.0
            for _ in range(dec):
                xm = gain * s0
                arg = two_pi * phase + phi0
                vi = xm * np.sin(arg)
                vq = xm * np.cos(arg)
                for i in range(nsec):
                    b0, b1, b2 = sos[i, 0], sos[i, 1], sos[i, 2]
                    a1, a2 = sos[i, 4], sos[i, 5]
                    yi = b0 * vi + zi[i, 0]
                    zi[i, 0] = b1 * vi - a1 * yi + zi[i, 1]
                    zi[i, 1] = b2 * vi - a2 * yi
                    vi = yi
                    yq = b0 * vq + zq[i, 0]
                    zq[i, 0] = b1 * vq - a1 * yq + zq[i, 1]
                    zq[i, 1] = b2 * vq - a2 * yq
                    vq = yq
                u = amp * np.sin(two_pi * phase)
                head = (head - 1) % nbuf
                buf[head] = u
                ud = buf[(head + d) % nbuf]
                ud1 = buf[(head + d + 1) % nbuf]
                n0 = Ad[0, 0] * s0 + Ad[0, 1] * s1 + g0[0] * ud + g1[0] * ud1
                n1 = Ad[1, 0] * s0 + Ad[1, 1] * s1 + g0[1] * ud + g1[1] * ud1
                s0 = n0
                s1 = n1
                nxt = phase + (f0 + df_per_step * k) * ts
                phase = nxt - np.floor(nxt)
                k += 1
            out_i[n] = yi
            out_q[n] = yq
        return out_i, out_q

    return sweep


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        epilog="Results: benchmarks/results/sweep.md (markdown table, overwritten).",
    )
    parser.add_argument("--quick", action="store_true", help="2 s chirp instead of 20 s")
    parser.add_argument("--repeats", type=int, default=5, help="timed runs per method (>=5)")
    parser.add_argument("--output", type=Path, default=RESULTS, help="markdown file to write")
    args = parser.parse_args(argv)
    if args.repeats < 5:
        parser.error("--repeats must be >= 5")

    import jax
    import jax.numpy as jnp

    import gyrojax
    from gyrojax.plant import discretize_drive_mode

    duration = 2.0 if args.quick else 20.0
    config = gyrojax.paper_chirp_config(duration_s=duration)
    device = gyrojax.DriveMode.paper()
    n_steps = config.n_rows * config.decimation
    print(f"chirp {duration:g} s: {n_steps} controller steps, {config.n_rows} rows", flush=True)

    t0 = time.perf_counter()
    model = gyrojax.SweepModel(config)
    t_build = time.perf_counter() - t0
    run_model = jax.jit(lambda m, d: m(d))

    def params_fn(p):
        d_i, d_q = model(gyrojax.DriveMode(p[0], p[1], p[2], p[3]))
        return jnp.stack([d_i, d_q])

    jac = jax.jit(jax.jacfwd(params_fn))
    p0 = jnp.stack([device.f_hz, device.Q, device.loop_delay_s, device.gain])

    # (d) numba, with the plant matrices of gyrojax.plant (the same discretisation).
    plant, d = discretize_drive_mode(device, config.sample_rate_hz)
    st = config.stimulus
    nbuf = config.delay_line_length
    numba_args = (
        np.asarray(plant.Ad),
        np.asarray(plant.gamma0[:, 0]),
        np.asarray(plant.gamma1[:, 0]),
        int(d),
        float(device.gain),
        float(st.amplitude),
        float(st.start_hz),
        (st.stop_hz - st.start_hz) / st.n_steps(config.sample_rate_hz),
        float(config.sample_rate_hz),
        float(np.deg2rad(config.demod_phase_deg)),
        np.ascontiguousarray(config.lowpass.sos()),
        int(config.decimation),
        int(config.n_rows),
        int(nbuf),
    )
    sweep_numba = _numba_sweep_fn()

    block = jax.block_until_ready
    outputs = {}

    def keep(key, fn):
        def call():
            outputs[key] = fn()

        return call

    methods = [
        (
            "SweepModel (block-parallel, jit)",
            keep("model", lambda: block(run_model(model, device))),
        ),
        (
            "simulate_sweep_reference (nested scan)",
            lambda: block(gyrojax.simulate_sweep_reference(device, config)),
        ),
        ("jacfwd(SweepModel), 4 params", lambda: block(jac(p0))),
        ("numba njit sequential loop", keep("numba", lambda: sweep_numba(*numba_args))),
    ]
    results = []
    for name, fn in methods:
        first, med = _timed(fn, args.repeats)
        results.append((name, first, med))
        rate = n_steps / med / 1e6
        print(f"{name:40s} first {first:7.3f} s  median {med:8.4f} s  {rate:8.2f} M steps/s")

    # Same computation: numba's rows against SweepModel's, within the chain's budget.
    ref = tuple(np.asarray(v) for v in outputs["model"])
    nb = outputs["numba"]
    diff = max(np.max(np.abs(a - b)) for a, b in zip(nb, ref, strict=True))
    rel = diff / max(np.max(np.abs(b)) for b in ref)
    print(f"numba vs SweepModel: {rel:.2e} of max|D|", flush=True)
    if not rel < 1e-9:
        print(f"FAIL: numba and SweepModel differ by {rel:.2e} > 1e-9", file=sys.stderr)
        return 1
    t_numba = results[-1][2]
    # Long enough that the recording, not the compilation, sets the peak.
    short_s, long_s = (20.0, 80.0) if args.quick else (40.0, 200.0)
    print(f"peak memory of {short_s:g} s and {long_s:g} s chirps ...", flush=True)
    peak_short, peak_long, per_step = peak_bytes_per_step(short_s, long_s)
    from gyrojax.sweep import BYTES_PER_STEP

    lines = [
        "# Sweep simulation benchmark",
        "",
        f"Generated by `python benchmarks/bench_sweep.py{' --quick' if args.quick else ''}`.",
        "",
        f"- date: {datetime.datetime.now().astimezone().isoformat(timespec='seconds')}",
        f"- machine: `{platform.machine()}`, {_cpu_model()}, {os.cpu_count()} cores",
        f"- jax {jax.__version__}, numba {__import__('numba').__version__}, "
        f"numpy {np.__version__}, python {platform.python_version()}",
        f"- load average at start: {', '.join(f'{x:.2f}' for x in os.getloadavg())}",
        f"- problem: paper chirp ±2 Hz around 3436.88 Hz, {duration:g} s at 200 kHz = "
        f"{n_steps} controller steps, decimation {config.decimation}, LPF order "
        f"{config.lpf_order} at {config.lpf_cutoff_hz:g} Hz; paper drive mode.",
        f"- numba output agrees with SweepModel to {rel:.1e} of max|D| (checked < 1e-9).",
        f"- median of {args.repeats} runs after one warm-up call; 'first call' includes "
        "JIT compilation.",
        f"- `SweepModel(config)` precomputes the drive code and mixer references in numpy "
        f"once per recording ({t_build:.2f} s here, not in the per-call times); the numba "
        "loop computes its sines every call.",
        "- **caveat**: measured on a machine shared with other engineers' jobs at the same "
        "time; absolute rates are noisy, ratios measured in one run are more robust.",
        "",
        "| method | first call (s) | median (s) | M steps/s | speed vs numba |",
        "|---|---:|---:|---:|---:|",
    ]
    for name, first, med in results:
        lines.append(
            f"| {name} | {first:.3f} | {med:.4f} | {n_steps / med / 1e6:.2f} | "
            f"{t_numba / med:.2f}x |"
        )
    lines += [
        "",
        "jacfwd rate counts each controller step once (it carries the value and 4 tangents).",
        "",
        f"Peak resident memory of `synthesize_sweep` (noise on) in a fresh process: "
        f"{peak_short / 2**20:.0f} MiB for a {short_s:g} s chirp, {peak_long / 2**20:.0f} MiB "
        f"for {long_s:g} s: {per_step:.0f} bytes per controller step "
        f"(`gyrojax.sweep.BYTES_PER_STEP` = {BYTES_PER_STEP}, the bound the simulators "
        "check against physical memory).",
        "",
    ]
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text("\n".join(lines))
    print(f"wrote {args.output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
