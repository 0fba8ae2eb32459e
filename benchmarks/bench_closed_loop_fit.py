"""The closed-loop fit: the cost of a Jacobian against the primal run, and whole fits.

Usage::

    python benchmarks/bench_closed_loop_fit.py [--seconds S] [--repeat N] [--rounds R]
        [--cli N] [--baseline DIR]

On a `pf-sweep` recording it measures (medians of `--repeat` calls after a warm-up) the
model's primal run, its Jacobian (four forward-mode tangents) and their ratio, simulated
noise runs, the linearised covariance's sweeps, the first call of each, and `gyrojax fit
REC.csv` as whole processes with an empty and then a warm compilation cache.
`--baseline DIR` (a source tree of the code before) runs every measurement for both
trees in one invocation, alternated round by round (`--rounds` worker processes each),
so that the table compares them on a shared machine. Writes
`benchmarks/results/closed_loop_fit.md`.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

# The environment as the caller gave it, before this process imports gyrojax (which adds
# its XLA flags to `XLA_FLAGS`): each tree's processes start from it and set their own.
CALLER_ENV = dict(os.environ)

HERE = Path(__file__).resolve().parent


def _seconds(fn) -> float:
    """Wall seconds of one call of `fn`."""
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def timed(fn, repeat):
    """The first call's seconds and the median of `repeat` more."""
    first = _seconds(fn)
    return first, statistics.median(_seconds(fn) for _ in range(repeat))


def timed_pair(fa, fb, repeat):
    """`timed` of `fa` and of `fb`, their timed calls alternated call by call, and the
    ratios b/a of each alternated pair (a drifting machine's speed cancels in them)."""
    first_a, first_b = _seconds(fa), _seconds(fb)
    pairs = [(_seconds(fa), _seconds(fb)) for _ in range(repeat)]
    runs_a, runs_b = zip(*pairs, strict=True)
    ratios = [b / a for a, b in pairs]
    return (first_a, statistics.median(runs_a)), (first_b, statistics.median(runs_b)), ratios


def _recording(seconds):
    import jax

    from gyrojax.loop import simulate_closed_loop
    from gyrojax.scenario import build_scenario
    from gyrojax.telemetry import write_telemetry

    sc = build_scenario("pf-sweep", duration_s=seconds)
    tmp = Path(tempfile.mkdtemp(prefix="bench_clfit_"))
    tel = simulate_closed_loop(sc.params, sc.config, jax.random.PRNGKey(5))
    write_telemetry(tmp / "pf", tel, sc.params, sc.config, seed=5, scenario=sc.name)
    return sc, tmp / "pf.csv"


def measure(csv: Path, repeat: int) -> dict:
    """The in-process timings (first call, median of `repeat`) on the recording `csv`."""
    import jax

    from fitting.closed_loop.model import ClosedLoopModel, noise_realisations
    from fitting.closed_loop.start import pf_start
    from fitting.parameters import RESONATOR, ParameterReference
    from gyrojax.telemetry import read_telemetry

    rec = read_telemetry(csv)
    start, _ = pf_start(rec)
    ref = ParameterReference.of(start)
    model = ClosedLoopModel(rec.params, rec.config, ref)
    theta = RESONATOR.from_device(start, ref)
    out = {}
    out["primal"], out["jacobian"], out["jacobian_ratios"] = timed_pair(
        lambda: model.predict(theta), lambda: model.predict_and_jacobian(theta), repeat
    )
    keys = jax.random.split(jax.random.PRNGKey(1), 8)
    out["noise8"] = timed(
        lambda: noise_realisations(model, rec.config, theta, keys), max(1, repeat - 1)
    )
    try:
        from fitting.closed_loop.fit import LINEAR_PROBES
        from fitting.closed_loop.model import linearised_noise
    except ImportError:  # a tree from before the linearised covariance
        return out
    import numpy as np

    _, jac = model.predict_and_jacobian(theta)
    u = np.transpose(jac, (2, 0, 1))  # the score's cotangents, one per parameter
    out["linearised"] = timed(
        lambda: linearised_noise(model, rec.config, theta, LINEAR_PROBES, cotangents=u), repeat
    )
    return out


def cli(csv: Path, cache_dir: Path, tree: Path | None):
    """One whole `gyrojax fit` process (of `tree`'s code when given): wall s, stdout."""
    env = dict(CALLER_ENV, JAX_COMPILATION_CACHE_DIR=str(cache_dir))
    if tree is not None:
        env["PYTHONPATH"] = str(tree)
    t0 = time.perf_counter()
    out = subprocess.run(
        [sys.executable, "-m", "gyrojax.cli", "fit", str(csv), "--no-progress"],
        capture_output=True,
        text=True,
        env=env,
        check=True,
        cwd=str(tree) if tree is not None else None,
    )
    return time.perf_counter() - t0, out.stdout


def worker(csv: Path, repeat: int, tree: Path | None) -> dict:
    """`measure` in a subprocess running `tree`'s code (this checkout's when None)."""
    env = dict(CALLER_ENV)
    if tree is not None:
        env["PYTHONPATH"] = str(tree)
    out = subprocess.run(
        [
            sys.executable,
            str(Path(__file__).resolve()),
            "--worker",
            str(csv),
            "--repeat",
            str(repeat),
        ],
        capture_output=True,
        text=True,
        env=env,
        check=True,
        cwd=str(tree) if tree is not None else str(HERE.parent),
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=None, help="pf-sweep duration (24 s)")
    ap.add_argument("--repeat", type=int, default=3, help="timed calls per measurement")
    ap.add_argument("--rounds", type=int, default=2, help="worker processes per tree")
    ap.add_argument("--cli", type=int, default=1, help="whole-process fits per cache state")
    ap.add_argument("--baseline", type=Path, default=None, help="source tree of the code before")
    ap.add_argument("--worker", type=Path, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker is not None:
        print(json.dumps(measure(args.worker, args.repeat)))
        return 0

    import jax
    from machine_speed import describe, reference

    sc, csv = _recording(args.seconds)
    steps = sc.config.n_steps
    load0 = os.getloadavg()[0]
    speed0 = reference()
    trees = {"this": None}
    if args.baseline is not None:
        trees = {"before": args.baseline.resolve(), "this": None}
    # Worker processes alternated tree by tree, round by round (a shared machine's load
    # drifts over minutes): per measurement the median over rounds.
    rounds = {name: [] for name in trees}
    for _ in range(args.rounds):
        for name, tree in trees.items():
            rounds[name].append(worker(csv, args.repeat, tree))
    inproc = {
        name: {
            key: [statistics.median(r[key][i] for r in runs) for i in range(2)]
            for key in runs[0]
            if key != "jacobian_ratios"
        }
        for name, runs in rounds.items()
    }
    # The Jacobian against its primal: the median over every alternated pair of calls.
    jacobian_ratio = {
        name: statistics.median(x for r in runs for x in r["jacobian_ratios"])
        for name, runs in rounds.items()
    }
    cold = {name: [] for name in trees}
    warm = {name: [] for name in trees}
    lines_fit = {}
    for _ in range(args.cli):
        for name, tree in trees.items():
            cache = Path(tempfile.mkdtemp(prefix="bench_clfit_cache_"))
            cold[name].append(cli(csv, cache, tree)[0])
            w, text = cli(csv, cache, tree)
            warm[name].append(w)
            lines_fit[name] = next((ln for ln in text.splitlines() if ln.startswith("model:")), "")
    load1 = os.getloadavg()[0]
    speed1 = reference()

    names = list(trees)
    head = " | ".join(f"{n}: steady (s) | {n}: first (s) | {n}: vs its primal" for n in names)
    lines = [
        f"# Closed-loop fit ({time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())})",
        "",
        f"Machine: {platform.machine()}, {os.cpu_count()} CPUs, "
        f"Python {platform.python_version()}, "
        f"jax {jax.__version__}; load average {load0:.1f} -> {load1:.1f}. pf-sweep "
        f"{sc.config.duration_s:g} s at {sc.config.sample_rate_hz:g} Hz ({steps / 1e6:.1f} M "
        f"controller steps, {sc.config.n_rows} rows). Medians of {args.repeat} calls in "
        f"each of {args.rounds} worker processes per tree, alternated; the Jacobian's "
        f"ratio to its primal is the median over its calls alternated call by call with "
        f"the primal's (the other ratios divide medians)"
        + (f"; `before` is {args.baseline}, run in the same invocation." if args.baseline else "."),
        "",
        f"Machine reference (`machine_speed.py`, a fixed workload without gyrojax code, "
        f"median of 3 fresh processes): {describe(speed0)} before, {describe(speed1)} after.",
        "",
        f"| what | {head} |",
        "|---|" + "---:|" * (3 * len(names)),
    ]
    labels = (
        ("primal", "primal run (noise off, ideal ADC)", 1),
        ("jacobian", "Jacobian: primal + 4 tangents", 1),
        ("noise8", "8 simulated noise runs (vmap), per run", 8),
        ("linearised", "linearised covariance (4 probes + adjoint of 4 cotangents)", 1),
    )
    for key, label, per in labels:
        cells = []
        for n in names:
            if key not in inproc[n]:
                cells += ["—", "—", "—"]
                continue
            first, steady = inproc[n][key]
            ratio = steady / per / inproc[n]["primal"][1]
            if key == "jacobian":
                ratio = jacobian_ratio[n]
            cells += [f"{steady / per:.2f}", f"{first / per:.2f}", f"{ratio:.2f}×"]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "| `gyrojax fit pf.csv`, whole process | "
        + " | ".join(f"{n}: wall (s)" for n in names)
        + " |",
        "|---|" + "---:|" * len(names),
        f"| empty compilation cache (median of {args.cli}) | "
        + " | ".join(f"{statistics.median(cold[n]):.1f}" for n in names)
        + " |",
        f"| warm cache (median of {args.cli}) | "
        + " | ".join(f"{statistics.median(warm[n]):.1f}" for n in names)
        + " |",
        "",
        *(f"The fit's own line ({n}): `{lines_fit[n]}`" for n in names),
        "",
    ]
    text = "\n".join(lines)
    print(text)
    out = HERE / "results" / "closed_loop_fit.md"
    out.parent.mkdir(exist_ok=True)
    tmp_out = out.with_suffix(".md.tmp")
    tmp_out.write_text(text)
    tmp_out.replace(out)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
