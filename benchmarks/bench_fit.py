"""Benchmark of `gyrojax fit` against the alternatives, on the bundled 20 s chirp.

In one run: `gyrojax fit` in a fresh process; the time-domain fit in-process, cold and
warm; the steady-state baseline; a careful scipy time-domain fit of the same chain;
`fit_many` batches against a loop of `fit_sweep`; with `--startup`, fresh processes with
an empty and a warm compilation cache (and `--baseline CHECKOUT`, another checkout's).
What each item times is in `benchmarks/README.md` ("How each script measures").

Usage: `python benchmarks/bench_fit.py [--out benchmarks/results/fit.md] [--quick]
[--startup [--repeats N] [--baseline DIR]]`.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import scipy.linalg
import scipy.optimize
import scipy.signal

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import jax  # noqa: E402

import fitting  # noqa: E402
from gyrojax.datasets import DEFAULT_SWEEP, bundled_path  # noqa: E402
from gyrojax.io import atomic_write_text, read_sweep  # noqa: E402
from gyrojax.params import DriveMode  # noqa: E402
from gyrojax.stimulus import Chirp  # noqa: E402
from gyrojax.sweep import SweepConfig, SweepModel  # noqa: E402
from gyrojax.synthetic import synthesize_sweep  # noqa: E402

NAMES = ("f_hz", "Q", "phase_delay_deg")


def errors_in_sigma(result, truth):
    return {n: (result.value(n) - truth[n], result.std(n)) for n in NAMES}


def timed(fn):
    t0 = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t0


def _env(root=ROOT, cache_dir=None):
    env = dict(os.environ, PYTHONPATH=str(root) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    if cache_dir is not None:
        env["JAX_COMPILATION_CACHE_DIR"] = str(cache_dir)
    return env


def cli_cold_run():
    env = _env()
    t0 = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, "-m", "gyrojax.cli", "fit"], capture_output=True, text=True, env=env
    )
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"gyrojax fit failed:\n{proc.stdout}\n{proc.stderr}")
    return wall


def fresh_fit(cache_dir, root=ROOT):
    """One fresh `python -m gyrojax.cli fit --json` process: `(wall_s, fit JSON)`.

    Run from a scratch folder so that `root` (this checkout or a baseline) is the only
    copy of `gyrojax` and `fitting` on the path.
    """
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "fit.json"
        t0 = time.perf_counter()
        proc = subprocess.run(
            [sys.executable, "-m", "gyrojax.cli", "fit", "--json", str(out)],
            capture_output=True,
            text=True,
            env=_env(root, cache_dir),
            cwd=tmp,
        )
        wall = time.perf_counter() - t0
        if proc.returncode != 0:
            raise RuntimeError(f"gyrojax fit failed:\n{proc.stdout}\n{proc.stderr}")
        return wall, json.loads(out.read_text())


IMPORTS = "import gyrojax.cli, gyrojax.commands.fit, gyrojax.io, fitting"


def fresh_imports(root=ROOT):
    """Wall time of a process that only imports what `gyrojax fit` imports."""
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", IMPORTS], check=True, env=_env(root), cwd=root)
    return time.perf_counter() - t0


def startup_benchmark(repeats: int, baseline: Path | None, scipy_run):
    """Medians of fresh-process fits, empty and warm cache, and of the scipy fit.

    Returns `(rows, fits)`: per code root `{label: (cold, warm, imports, fit_s)}` lists
    and the fit JSON of the last run of each root.
    """
    roots = [("this checkout", ROOT)]
    if baseline is not None:
        roots.insert(0, ("baseline", baseline))
    times = {label: {"cold": [], "warm": [], "imports": [], "fit_s": []} for label, _ in roots}
    times["scipy"] = {"wall": []}
    fits = {}
    scratch = Path(tempfile.mkdtemp(prefix="bench_fit_cache_"))
    try:
        warm_dirs = {}
        for label, root in roots:  # fill each warm cache once
            warm_dirs[label] = scratch / f"warm-{len(warm_dirs)}"
            fresh_fit(warm_dirs[label], root)
        for i in range(repeats):
            for label, root in roots:
                cold_dir = scratch / f"cold-{label.replace(' ', '_')}-{i}"
                wall, _ = fresh_fit(cold_dir, root)
                times[label]["cold"].append(wall)
                wall, fit = fresh_fit(warm_dirs[label], root)
                times[label]["warm"].append(wall)
                times[label]["fit_s"].append(float(fit["wall_s"]))
                times[label]["imports"].append(fresh_imports(root))
                fits[label] = fit
            times["scipy"]["wall"].append(scipy_run())
            print(f"   round {i + 1}/{repeats} done", flush=True)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    med = {k: {kk: statistics.median(v) for kk, v in d.items()} for k, d in times.items()}
    return med, times, fits


def max_relative_difference(a, b, skip=("wall_s",)):
    """Largest relative difference between two fit JSON documents' numbers (and any
    non-numeric mismatch), skipping `skip` keys."""
    worst = [0.0, None]
    other = []

    def walk(x, y, path):
        if isinstance(x, dict):
            for k in x:
                if k in skip:
                    continue
                if not isinstance(y, dict) or k not in y:
                    other.append(path + "/" + k)
                    continue
                walk(x[k], y[k], path + "/" + k)
        elif isinstance(x, list):
            if not isinstance(y, list) or len(x) != len(y):
                other.append(path)
                return
            for j, (u, v) in enumerate(zip(x, y, strict=True)):
                walk(u, v, f"{path}[{j}]")
        elif isinstance(x, float | int) and isinstance(y, float | int) and not isinstance(x, bool):
            if x != y:
                rel = abs(x - y) / max(abs(x), abs(y))
                if rel > worst[0]:
                    worst[:] = [rel, path]
        elif x != y:
            other.append(path)

    walk(a, b, "")
    return worst[0], worst[1], other


# --- the careful scipy user's solution -----------------------------------------------


class ScipyTimeDomainModel:
    """The sweep chain with scipy: exact delayed-ZOH plant by `lfilter`, LPF by `sosfilt`.

    Everything that does not depend on the parameters (DDS phase, references, drive
    code, filter design) is computed once.
    """

    def __init__(self, config: SweepConfig):
        fs = config.sample_rate_hz
        n = config.n_rows * config.decimation
        k = np.arange(n)
        theta = 2.0 * np.pi * config.stimulus.phase_cycles(k, fs)
        self.u = config.stimulus.amplitude * np.sin(theta)
        phi0 = np.deg2rad(config.demod_phase_deg)
        self.ref_sin = np.sin(theta + phi0)
        self.ref_cos = np.cos(theta + phi0)
        self.sos = config.lowpass.sos()
        self.rows = config.row_steps
        self.fs = fs

    def plant(self, f_hz, Q, tau_s):
        """lfilter coefficients of x_k = H(z) u_k for the delayed ZOH (modified z)."""
        ts = 1.0 / self.fs
        w = 2.0 * np.pi * f_hz
        A = np.array([[0.0, 1.0], [-(w**2), -w / Q]])
        B = np.array([[0.0], [1.0]])
        t = tau_s / ts
        d = int(np.floor(t))
        alpha = t - d

        def van_loan(tt):
            M = np.zeros((3, 3))
            M[:2, :2] = A
            M[:2, 2:] = B
            E = scipy.linalg.expm(M * tt)
            return E[:2, :2], E[:2, 2]

        Phi0, G0 = van_loan((1.0 - alpha) * ts)
        Phi1, G1 = van_loan(alpha * ts)
        Ad = Phi0 @ Phi1
        g0, g1 = G0, Phi0 @ G1
        b = np.zeros(d + 4)
        for g, shift in ((g0, d), (g1, d + 1)):
            b[shift + 1] += g[0]
            b[shift + 2] += Ad[0, 1] * g[1] - Ad[1, 1] * g[0]
        a = np.array([1.0, -np.trace(Ad), np.linalg.det(Ad)])
        return b, a

    def __call__(self, f_hz, Q, tau_s, gain):
        b, a = self.plant(f_hz, Q, tau_s)
        xm = gain * scipy.signal.lfilter(b, a, self.u)
        d_i = scipy.signal.sosfilt(self.sos, xm * self.ref_sin)[self.rows]
        d_q = scipy.signal.sosfilt(self.sos, xm * self.ref_cos)[self.rows]
        return d_i, d_q


def scipy_fit(recording, start: DriveMode):
    model = ScipyTimeDomainModel(recording.config)
    f0, q0, g0 = float(start.f_hz), float(start.Q), float(start.gain)
    data = np.concatenate([recording.d_i, recording.d_q])

    def params(x):
        return f0 + x[0], q0 * np.exp(x[1]), x[2] * 1e-6, g0 * np.exp(x[3])

    def resid(x):
        return np.concatenate(model(*params(x))) - data

    x0 = np.array([0.0, 0.0, float(start.loop_delay_s) * 1e6, 0.0])
    sol = scipy.optimize.least_squares(resid, x0, method="trf", x_scale="jac", jac="2-point")
    f, q, tau, g = params(sol.x)
    fs = recording.config.sample_rate_hz
    phi = -360.0 * f * (tau + 0.5 / fs)
    # Its covariance, as such a user would compute it: independent rows.
    J = sol.jac
    s2 = float(sol.fun @ sol.fun) / (sol.fun.size - 4)
    cov = s2 * np.linalg.inv(J.T @ J)
    std_f = float(np.sqrt(cov[0, 0]))
    return {"f_hz": f, "Q": q, "phase_delay_deg": phi, "nfev": sol.nfev, "std_f": std_f}


# --- batches -----------------------------------------------------------------------


def batch_benchmark(sizes):
    """Production-test sweep: 0.5 s chirp ±40 Hz of Q ≈ 500 devices (100 k steps each)."""
    config = SweepConfig(Chirp(3400.0, 3480.0, 0.5), adc_bits=20)
    model = SweepModel(config)
    fitter = fitting.TimeDomainFitter(config, model)
    rng = np.random.default_rng(0)
    n = max(sizes)
    devices = [
        DriveMode(
            3440.0 + rng.uniform(-5, 5),
            500.0 * np.exp(rng.uniform(-0.2, 0.2)),
            rng.uniform(0.0, 10e-6),
            1e10 * np.exp(rng.uniform(-0.2, 0.2)),
        )
        for _ in range(n)
    ]
    recs = [synthesize_sweep(d, config, 3.0, seed=i, model=model) for i, d in enumerate(devices)]
    rows = []
    fitting.fit_sweep(recs[0], fitter=fitter)  # compile the single fit
    _, t_loop = timed(lambda: [fitting.fit_sweep(r, fitter=fitter) for r in recs[:16]])
    per_loop = t_loop / 16
    for b in sizes:
        t0 = time.perf_counter()
        fitting.fit_many(recs[:b], fitter=fitter)
        cold = time.perf_counter() - t0
        res, warm = timed(lambda b=b: fitting.fit_many(recs[:b], fitter=fitter))
        warm = min(warm, timed(lambda b=b: fitting.fit_many(recs[:b], fitter=fitter))[1])
        z = [
            (r.value("phase_delay_deg") - rec.truth["phase_delay_deg"]) / r.std("phase_delay_deg")
            for r, rec in zip(res, recs[:b], strict=True)
        ]
        rows.append((b, cold, warm, warm / b, float(np.max(np.abs(z)))))
    return config, per_loop, rows


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "fit.md"))
    parser.add_argument("--quick", action="store_true", help="skip the scipy fit and batch 64")
    parser.add_argument(
        "--startup",
        action="store_true",
        help="only the start-up benchmark: fresh processes, empty and warm cache, vs scipy",
    )
    parser.add_argument("--repeats", type=int, default=3, help="start-up rounds (median)")
    parser.add_argument(
        "--baseline",
        type=Path,
        default=None,
        help="another checkout whose gyrojax/fitting to time the same way (before/after)",
    )
    args = parser.parse_args(argv)
    if args.startup:
        return startup_main(args)

    rec = read_sweep(bundled_path(DEFAULT_SWEEP))
    truth = rec.truth
    lines = []
    load_before = os.getloadavg()[0]
    repeats = 1 if args.quick else 2
    print("1. gyrojax fit in a fresh process ...", flush=True)
    cli_wall = min(cli_cold_run() for _ in range(repeats))

    print("2. time-domain fit in-process ...", flush=True)
    t0 = time.perf_counter()
    td = fitting.fit_sweep(rec)
    td_cold = time.perf_counter() - t0
    td_warm = min(timed(lambda: fitting.fit_sweep(rec))[1] for _ in range(3))
    fitter = fitting.TimeDomainFitter(rec.config)
    td_reuse = min(timed(lambda: fitting.fit_sweep(rec, fitter=fitter))[1] for _ in range(3))

    print("3. steady-state fit ...", flush=True)
    fitting.fit_steady_state(rec)
    ss, ss_wall = timed(lambda: fitting.fit_steady_state(rec))

    sp = None
    if not args.quick:
        print("4. scipy least_squares + lfilter/sosfilt ...", flush=True)

        def careful_scipy_user():
            start = fitting.fit_steady_state(rec, quality=False).device
            return scipy_fit(rec, start)

        runs = [timed(careful_scipy_user) for _ in range(repeats)]
        sp, sp_wall = runs[0][0], min(t for _, t in runs)

    print("5. batches ...", flush=True)
    sizes = (1, 16) if args.quick else (1, 16, 64)
    bconfig, per_loop, brows = batch_benchmark(sizes)

    def err_row(label, r, wall, note):
        e = errors_in_sigma(r, truth)
        ef, sf = e["f_hz"]
        eq, sq = e["Q"]
        ep, sp_ = e["phase_delay_deg"]
        return (
            f"| {label} | {wall:.2f} | {ef:+.2e} ({ef / sf:+.1f}σ) | {eq / truth['Q']:+.2e} "
            f"({eq / sq:+.1f}σ) | {ep:+.2e} ({ep / sp_:+.1f}σ) | {note} |"
        )

    lines += [
        "# Fit benchmark (`benchmarks/bench_fit.py`)",
        "",
        f"Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs; "
        f"jax {jax.__version__}, backend {jax.default_backend()}. Bundled recording "
        f"`data/{DEFAULT_SWEEP}`: 20 s chirp, 4 M controller steps, 20 000 rows. "
        f"Load average {load_before:.1f} before and {os.getloadavg()[0]:.1f} after the run "
        f"(the machine is shared; times are the best of {repeats}–3 repeats, first calls "
        f"single).",
        "",
        "## The 20 s chirp",
        "",
        "| method | wall (s) | f error (Hz) | Q error (rel.) | φe error (deg) | notes |",
        "| --- | --- | --- | --- | --- | --- |",
        f"| `gyrojax fit` (fresh process: import, load, compile, fit, print) | {cli_wall:.2f} "
        f"| | | | CI's command |",
        err_row(
            "time-domain fit, first call (compile included)",
            td,
            td_cold,
            f"{td.iterations} LM steps",
        ),
        err_row("time-domain fit, compiled (model rebuilt)", td, td_warm, "honest σ (whitened)"),
        err_row(
            "time-domain fit, compiled, `TimeDomainFitter` reused",
            td,
            td_reuse,
            "what a batch of recordings of one sweep costs each",
        ),
        err_row("steady-state (Lorentzian) fit", ss, ss_wall, "σ assumes independent rows"),
    ]
    if sp is not None:
        ef = sp["f_hz"] - truth["f_hz"]
        eq = sp["Q"] / truth["Q"] - 1.0
        ep = sp["phase_delay_deg"] - truth["phase_delay_deg"]
        lines.append(
            f"| scipy `least_squares` (2-point FD) on `lfilter`/`sosfilt` chain, from the "
            f"steady-state fit | {sp_wall:.2f} | {ef:+.2e} ({ef / sp['std_f']:+.1f}σ naive) "
            f"| {eq:+.2e} | {ep:+.2e} | {sp['nfev']} evaluations (+ FD columns) |"
        )
        lines += [
            "",
            f"Ratios: scipy / gyrojax-compiled = {sp_wall / td_warm:.1f}× "
            f"({sp_wall / td_reuse:.1f}× with the fitter reused), scipy / "
            f"gyrojax-first-call = {sp_wall / td_cold:.1f}×, scipy / `gyrojax fit` fresh "
            f"process = {sp_wall / cli_wall:.2f}×.",
        ]
    lines += [
        "",
        "Errors are against the sidecar's `truth`; (σ) is the error in the method's own "
        "reported standard deviations. The steady-state error is the model's bias "
        "(the resonator has not settled while the chirp crosses it).",
        "",
        "## Batches (`fit_many`, one vmapped solve)",
        "",
        f"Production-test sweep: {bconfig.stimulus.duration_s:g} s chirp "
        f"{bconfig.stimulus.start_hz:g}–{bconfig.stimulus.stop_hz:g} Hz "
        f"({bconfig.n_steps} steps, {bconfig.n_rows} rows), devices with f, Q, τ, gain drawn "
        f"around 3440 Hz, Q 500. A loop of compiled `fit_sweep` calls costs "
        f"{per_loop:.3f} s per recording.",
        "",
        "| batch | first call (s) | compiled (s) | per recording (s) | vs loop | max abs z (φe) |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for b, cold, warm, per, zmax in brows:
        lines.append(
            f"| {b} | {cold:.2f} | {warm:.2f} | {per:.3f} | {per / per_loop:.2f}× | {zmax:.2f} |"
        )
    text = "\n".join(lines) + "\n"
    print(text)
    atomic_write_text(args.out, text)
    print(f"wrote {args.out}")


def startup_main(args):
    rec = read_sweep(bundled_path(DEFAULT_SWEEP))

    def careful_scipy_user():
        t0 = time.perf_counter()
        start = fitting.fit_steady_state(rec, quality=False).device
        scipy_fit(rec, start)
        return time.perf_counter() - t0

    careful_scipy_user()  # the steady-state start's compile is not the scipy user's cost
    load_before = os.getloadavg()
    print(f"6. start-up, {args.repeats} rounds ...", flush=True)
    med, times, fits = startup_benchmark(args.repeats, args.baseline, careful_scipy_user)
    load_after = os.getloadavg()
    sp = med["scipy"]["wall"]
    labels = [k for k in med if k != "scipy"]
    lines = [
        "## Start-up: `gyrojax fit` in fresh processes (empty and warm compilation cache)",
        "",
        f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; "
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs; Python "
        f"{platform.python_version()}, jax {jax.__version__}. Load average "
        f"{load_before[0]:.1f} / {load_before[1]:.1f} (1 / 5 min) before, "
        f"{load_after[0]:.1f} / {load_after[1]:.1f} after. Medians of {args.repeats} rounds; "
        "each round runs, per code root, a process with a new empty "
        "`JAX_COMPILATION_CACHE_DIR`, one with a cache filled beforehand, an import-only "
        "process, then the scipy fit (in this process), so that all share the load.",
        "",
        "| code | process | median (s) | all runs (s) | vs scipy |",
        "| --- | --- | ---: | --- | ---: |",
    ]
    for label in labels:
        for key, what in (
            ("cold", "`gyrojax fit --json`, empty cache"),
            ("warm", "`gyrojax fit --json`, warm cache"),
            ("imports", f"imports only (`{IMPORTS}`)"),
            ("fit_s", "of which `fit_sweep` (warm cache, its `wall_s`)"),
        ):
            runs = ", ".join(f"{t:.2f}" for t in times[label][key])
            lines.append(
                f"| {label} | {what} | {med[label][key]:.2f} | {runs} | "
                f"{med[label][key] / sp:.2f}× |"
            )
    runs = ", ".join(f"{t:.2f}" for t in times["scipy"]["wall"])
    lines.append(
        f"| scipy | `least_squares` on `lfilter`/`sosfilt`, from the steady-state fit "
        f"(in-process) | {sp:.2f} | {runs} | 1.00× |"
    )
    lines += [
        "",
        "Targets (issue #9, part 5): empty cache ≤ 1× scipy, warm cache ≤ 0.4× scipy.",
    ]
    if "baseline" in fits:
        rel, where, other = max_relative_difference(fits["baseline"], fits["this checkout"])
        lines += [
            "",
            f"Fit JSON, this checkout against the baseline: largest relative difference "
            f"of a number {rel:.2e} (at `{where}`)"
            + (f"; other differences: {', '.join(other)}" if other else "")
            + ".",
        ]
    text = "\n".join(lines) + "\n"
    print(text)
    # Replace this section of the results file (the full run's tables stay).
    out = Path(args.out)
    before = out.read_text() if out.exists() else ""
    head = before.split("## Start-up:")[0].rstrip("\n")
    atomic_write_text(out, (head + "\n\n" if head else "") + text)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
