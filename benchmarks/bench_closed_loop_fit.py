"""The closed-loop fit: the cost of a Jacobian against the primal run, and whole fits.

Usage::

    python benchmarks/bench_closed_loop_fit.py [--seconds S] [--repeat N] [--cli N]

On a `pf-sweep` recording (`--seconds`, default the scenario's 24 s at 200 kHz, noise
on) it measures, medians of `--repeat` calls after one warm-up call each:

- the model's primal run (`ClosedLoopModel.predict`, noise off, ideal ADC);
- its Jacobian (`predict_and_jacobian`: the primal plus four forward-mode tangents,
  `gyrojax.loop.closed_loop_jvp`), and the ratio of the two;
- eight simulated noise runs of the recording's configuration (`noise_realisations`,
  one `vmap`ped batch), per run;
- the first call of each (trace + compile + run);

and then `gyrojax fit REC.csv` as whole processes (`--cli` times, default 1), first
with an empty JAX compilation cache, then with the cache it left: the number a user
sees. Writes `benchmarks/results/closed_loop_fit.md`.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


def timed(fn, repeat):
    t0 = time.perf_counter()
    fn()
    first = time.perf_counter() - t0
    runs = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        runs.append(time.perf_counter() - t0)
    return first, statistics.median(runs)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=None, help="pf-sweep duration (24 s)")
    ap.add_argument("--repeat", type=int, default=3, help="timed calls per measurement")
    ap.add_argument("--cli", type=int, default=1, help="whole-process fits per cache state")
    args = ap.parse_args(argv)

    import jax

    from fitting.closed_loop_model import ClosedLoopModel, noise_realisations
    from fitting.closed_loop_start import pf_start
    from fitting.parameters import RESONATOR, ParameterReference
    from gyrojax.loop import simulate_closed_loop
    from gyrojax.scenario import build_scenario
    from gyrojax.telemetry import read_telemetry, write_telemetry

    sc = build_scenario("pf-sweep", duration_s=args.seconds)
    tmp = Path(tempfile.mkdtemp(prefix="bench_clfit_"))
    tel = simulate_closed_loop(sc.params, sc.config, jax.random.PRNGKey(5))
    write_telemetry(tmp / "pf", tel, sc.params, sc.config, seed=5, scenario=sc.name)
    rec = read_telemetry(tmp / "pf.csv")
    start, _ = pf_start(rec)
    ref = ParameterReference.of(start)
    model = ClosedLoopModel(rec.params, rec.config, ref)
    theta = RESONATOR.from_device(start, ref)
    steps = sc.config.n_steps
    load0 = os.getloadavg()[0]

    primal_first, primal = timed(lambda: model.predict(theta), args.repeat)
    jac_first, jac = timed(lambda: model.predict_and_jacobian(theta), args.repeat)
    keys = jax.random.split(jax.random.PRNGKey(1), 8)
    noise_first, noise = timed(
        lambda: noise_realisations(model, rec.config, theta, keys), max(1, args.repeat - 1)
    )

    def cli(cache_dir):
        env = dict(os.environ, JAX_COMPILATION_CACHE_DIR=str(cache_dir))
        t0 = time.perf_counter()
        out = subprocess.run(
            [sys.executable, "-m", "gyrojax.cli", "fit", str(tmp / "pf.csv"), "--no-progress"],
            capture_output=True,
            text=True,
            env=env,
            check=True,
        )
        return time.perf_counter() - t0, out.stdout

    cold, warm = [], []
    for _ in range(args.cli):
        cache = Path(tempfile.mkdtemp(prefix="bench_clfit_cache_"))
        cold.append(cli(cache)[0])
        w, text = cli(cache)
        warm.append(w)
    evals = next((ln for ln in text.splitlines() if ln.startswith("model:")), "")
    load1 = os.getloadavg()[0]

    rows = [
        ("primal run (noise off, ideal ADC)", primal, primal_first, 1.0),
        ("Jacobian: primal + 4 tangents", jac, jac_first, jac / primal),
        ("8 simulated noise runs (vmap), per run", noise / 8, noise_first / 8, noise / 8 / primal),
    ]
    lines = [
        f"# Closed-loop fit ({time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())})",
        "",
        f"Machine: {platform.machine()}, {os.cpu_count()} CPUs, "
        f"Python {platform.python_version()}, "
        f"jax {jax.__version__}; load average {load0:.1f} -> {load1:.1f}. pf-sweep "
        f"{sc.config.duration_s:g} s at {sc.config.sample_rate_hz:g} Hz ({steps / 1e6:.1f} M "
        f"controller steps, {sc.config.n_rows} rows). Medians of {args.repeat}.",
        "",
        "| what | steady (s) | first call (s) | vs primal |",
        "|---|---:|---:|---:|",
        *(f"| {n} | {s:.2f} | {f:.2f} | {r:.2f}× |" for n, s, f, r in rows),
        "",
        "| `gyrojax fit pf.csv`, whole process | wall (s) |",
        "|---|---:|",
        f"| empty compilation cache (median of {len(cold)}) | {statistics.median(cold):.1f} |",
        f"| warm cache (median of {len(warm)}) | {statistics.median(warm):.1f} |",
        "",
        f"The fit's own line: `{evals}`",
        "",
    ]
    text = "\n".join(lines)
    print(text)
    out = HERE / "results" / "closed_loop_fit.md"
    out.parent.mkdir(exist_ok=True)
    out.write_text(text)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
