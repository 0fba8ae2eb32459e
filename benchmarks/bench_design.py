"""Design-study throughput: trajectory-steps per second against batch, devices and numba.

Runs the compiled chunk of `gyrojax.studies.runner` for the paper's instrument (noise on,
16-bit ADC) at several total batches over 1, 2 and 4 forced host devices, against the
numba closed loop of `bench_closed_loop.py` on one core and in a `prange` over all
cores; `--profile` breaks the chunk's cost down. The method (what is timed, how load is
shared, what the CPU-time column means) is in `benchmarks/README.md` ("How each script
measures").

Usage::

    python benchmarks/bench_design.py [--devices 1,2,4] [--batches 8,32,128,256]
        [--seconds S] [--repeat N] [--numba-batch N] [--markdown OUT.md] [--profile]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


def study_for(batch: int, seconds: float, n_dev: int):
    """The benchmark's study: `batch` settings of a_r (every trajectory differs)."""
    import numpy as np

    from gyrojax.studies.study import Axis, Study

    amps = tuple(np.linspace(0.1, 0.5, batch))
    return Study(
        duration_s=seconds,
        design={"compensation_on_s": 0.0, "compensator_time_constant_s": 0.25},
        axes=(Axis("reference_amplitude", amps),),
        window_s=0.5 * seconds,
        arw=False,
        arw_band_hz=(1.0, 10.0),  # unused: arw off
        chunk_s=seconds,
        device_batch=max(1, batch // n_dev),
    )


def numba_reference(seconds: float, n_par: int):
    """The numba calls on the benchmark's trajectory: (one core, prange, steps, threads).

    Each is a zero-argument function running the `bench_closed_loop` kernel (compiled
    here, before it is returned): one trajectory, or `n_par` in a `numba.prange` loop.
    """
    import jax
    import numba
    import numpy as np

    sys.path.insert(0, str(HERE))
    from bench_closed_loop import (
        REFERENCE_COLUMNS,
        _reference_loop_nb,
        noise_sigma,
        reference_inputs,
    )

    from gyrojax.studies.batch import group_trajectories
    from gyrojax.studies.study import static_groups

    study = study_for(8, seconds, 1)
    static, settings = static_groups(study)[0]
    tr = group_trajectories(study, static, settings)
    cfg = tr.config
    leaves = [x[0] if f else x for x, f in zip(jax.tree.leaves(tr.params), tr.batched, strict=True)]
    params = jax.tree.unflatten(jax.tree.structure(tr.params), leaves)
    Ad, G, sos, sos_r, scalars = reference_inputs(params, cfg)
    sigma = noise_sigma(params, cfg)

    @numba.njit(parallel=True)
    def parallel(n_rows, dec, M, ts, Ad, G, sos, sos_r, p, out, sigma):
        for b in numba.prange(out.shape[0]):
            _reference_loop_nb(n_rows, dec, M, ts, Ad, G, sos, sos_r, p, out[b], sigma)

    out = np.zeros((n_par, cfg.n_rows, len(REFERENCE_COLUMNS)))
    args = (cfg.n_rows, cfg.decimation, cfg.control_decimation, cfg.sample_period_s)
    # The kernel itself (`run_reference` would also time its JAX-side inputs).
    one = (*args, Ad, G, sos, sos_r, scalars, np.zeros_like(out[0]), sigma)
    many = (*args, Ad, G, sos, sos_r, scalars, out, sigma)
    _reference_loop_nb(*one)  # compile
    parallel(*many)
    assert np.all(np.isfinite(out))
    return (
        lambda: _reference_loop_nb(*one),
        lambda: parallel(*many),
        cfg.n_steps,
        numba.get_num_threads(),
    )


class ThreadStates:
    """Samples how many of the process's other threads are runnable ("R"), every 0.5 ms.

    Runnable means running or waiting for a core, so the count says how many threads
    have work at once whatever the machine's load (Linux `/proc/self/task/*/stat`).
    Samples are taken only between `on()` and `off()`.
    """

    def __init__(self):
        import threading

        self.counts = []
        self._on, self._stop = threading.Event(), threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        import threading

        me = str(threading.get_native_id())
        while not self._stop.is_set():
            if not self._on.wait(0.01):
                continue
            n = 0
            for t in os.listdir("/proc/self/task"):
                if t == me:
                    continue
                try:
                    with open(f"/proc/self/task/{t}/stat") as f:
                        n += f.read().rsplit(")", 1)[1].split()[0] == "R"
                except OSError:
                    pass
            self.counts.append(n)
            time.sleep(0.0005)

    def on(self):
        self._on.set()

    def off(self):
        self._on.clear()

    def close(self) -> list[float]:
        """Stop; the fractions of samples with 0, 1, 2 and 3+ runnable threads."""
        self._stop.set()
        self._thread.join()
        n = max(1, len(self.counts))
        out = [sum(c == k for c in self.counts) / n for k in (0, 1, 2)]
        return [*out, sum(c >= 3 for c in self.counts) / n]


def measure(
    batch: int,
    seconds: float,
    repeat: int,
    n_par: int,
    variant: str = "full",
    threads: bool = False,
) -> dict:
    """Child process: time the chunk call at `batch` trajectories on every device.

    With `n_par` > 0 the numba reference runs in the same process, its calls alternated
    with the JAX calls (so that the machine's load falls on both alike). `variant`:
    `full` (the runner's chunk), `noise-off` (the same study without noise) or
    `no-stats` (`scan_rows` under the same `vmap`, returning one value: no statistics,
    and no telemetry channels that only they read). `threads`: also sample how many
    threads are runnable during the JAX calls (`ThreadStates`).
    """
    import jax
    import numpy as np

    from gyrojax.studies.batch import group_trajectories
    from gyrojax.studies.runner import compiled_chunk, window_spec
    from gyrojax.studies.sharding import batch_mesh, batch_sharding, replicated, to_global
    from gyrojax.studies.study import static_groups

    n_dev = jax.device_count()
    study = study_for(batch, seconds, n_dev)
    if variant == "noise-off":
        study = study.with_(noise=False)
    static, settings = static_groups(study)[0]
    tr = group_trajectories(study, static, settings)
    spec, gpc = window_spec(study, tr.config)
    treedef = jax.tree.structure(tr.params)
    call, start = compiled_chunk(tr.config, spec, gpc, treedef, tr.batched)
    if variant == "no-stats":
        from gyrojax.loop.run import scan_rows

        axes = jax.tree.unflatten(treedef, [0 if f else None for f in tr.batched])

        def one(params, key, state, group0):
            state, tel = scan_rows(params, tr.config, key, state, group0, gpc, batched=True)
            return state, tel.rate_dps[-1]

        def bare(leaves, keys, state, group0):
            params = jax.tree.unflatten(treedef, leaves)
            return jax.vmap(one, in_axes=(axes, 0, 0, None))(params, keys, state, group0)

        call = jax.jit(bare)
    mesh = batch_mesh()
    bs, rep = batch_sharding(mesh), replicated(mesh)
    leaves = [
        to_global(x, bs) if f else to_global(x, rep)
        for x, f in zip(jax.tree.leaves(tr.params), tr.batched, strict=True)
    ]
    keys = to_global(tr.keys, bs)
    g0 = to_global(np.asarray(0, np.int64), rep)
    state0 = start(leaves)
    t = time.perf_counter()
    jax.block_until_ready(call(leaves, keys, state0, g0))
    compile_s = time.perf_counter() - t
    fns = {"jax": lambda: jax.block_until_ready(call(leaves, keys, state0, g0))}
    if n_par:
        one, many, nb_steps, threads = numba_reference(seconds, n_par)
        fns.update(numba_1=one, numba_par=many)
    times = {k: [] for k in fns}
    cpu = {k: [] for k in fns}
    for _ in range(repeat):
        for k, fn in fns.items():
            t, c = time.perf_counter(), time.process_time()
            fn()
            times[k].append(time.perf_counter() - t)
            cpu[k].append(time.process_time() - c)
    states = None
    if threads:  # in calls of their own: the sampler's CPU time is not the chunk's
        states = ThreadStates()
        states.on()
        for _ in range(repeat):
            fns["jax"]()
        states.off()
    wall = float(np.median(times["jax"]))
    steps = tr.config.n_steps
    out = {
        "devices": n_dev,
        "batch": batch,
        "compile_s": compile_s,
        "wall_s": wall,
        "total_steps_per_s": batch * steps / wall,
        "per_trajectory_steps_per_s": steps / wall,
        "cpu_ns_per_step": 1e9 * float(np.median(cpu["jax"])) / (batch * steps),
        "load": os.getloadavg()[0],
        "variant": variant,
        "us_per_block": 1e6 * wall / (steps // tr.config.control_decimation),
    }
    if states is not None:
        out["runnable_fractions"] = states.close()
    if n_par:
        out["numba_1_steps_per_s"] = nb_steps / float(np.median(times["numba_1"]))
        out["numba_par_steps_per_s"] = n_par * nb_steps / float(np.median(times["numba_par"]))
        out["numba_1_cpu_ns_per_step"] = 1e9 * float(np.median(cpu["numba_1"])) / nb_steps
        out["numba_par_cpu_ns_per_step"] = (
            1e9 * float(np.median(cpu["numba_par"])) / (n_par * nb_steps)
        )
        out["numba_threads"] = threads
    return out


def _child(args_list, env=None) -> dict:
    out = subprocess.run(
        [sys.executable, __file__, *args_list],
        capture_output=True, text=True, env=env, check=True,
    )  # fmt: skip
    return json.loads(out.stdout.strip().splitlines()[-1])


def _load() -> str:
    try:
        return " / ".join(f"{v:.2f}" for v in os.getloadavg())
    except OSError:
        return "n/a"


def profile(args) -> int:
    """`--profile`: where a chunk's time goes, and whether its threads work at once."""
    say = print
    say(
        f"Design-study chunk profile, {args.seconds:g} s per call, medians of {args.repeat}; "
        f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, load {_load()}"
    )
    say()
    say(
        "| devices | batch | variant | load | wall (s) | ns per traj-step | CPU ns per "
        "traj-step | µs per control block | runnable threads 1 / 2 / 3+ |"
    )
    say("|---:|---:|---|---:|---:|---:|---:|---:|---|")
    for d in [int(x) for x in args.devices.split(",")]:
        env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={d}")
        for b in [int(x) for x in args.batches.split(",")]:
            if b % d:
                continue
            for v in ("full", "noise-off", "no-stats"):
                cmd = ["--child", str(b), "--seconds", str(args.seconds), "--repeat",
                       str(args.repeat), "--variant", v, "--no-numba"]  # fmt: skip
                r = _child(cmd + (["--threads"] if v == "full" else []), env=env)
                fr = r.get("runnable_fractions")
                thr = "" if fr is None else " / ".join(f"{100 * x:.0f} %" for x in fr[1:])
                say(
                    f"| {d} | {b} | {v} | {r['load']:.1f} | {r['wall_s']:.3f} "
                    f"| {1e9 / r['total_steps_per_s']:.0f} | {r['cpu_ns_per_step']:.0f} "
                    f"| {r['us_per_block']:.1f} | {thr} |"
                )
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--devices", default="1,2,4")
    p.add_argument("--batches", default="8,32,128,256")
    p.add_argument("--seconds", type=float, default=0.2, help="simulated seconds per call")
    p.add_argument("--repeat", type=int, default=5, help="median of N calls")
    p.add_argument("--numba-batch", type=int, default=8, help="trajectories per prange call")
    p.add_argument("--no-numba", action="store_true", help="skip the numba reference")
    p.add_argument("--markdown", default=None, help="also write the table here")
    p.add_argument(
        "--profile",
        action="store_true",
        help="instead: the chunk with noise off and without statistics against the full "
        "chunk, and how many threads are runnable at once (no numba)",
    )
    p.add_argument("--child", type=int, default=None, help=argparse.SUPPRESS)
    p.add_argument("--variant", default="full", help=argparse.SUPPRESS)
    p.add_argument("--threads", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    n_par = 0 if args.no_numba or args.profile else args.numba_batch
    if args.child is not None:
        r = measure(args.child, args.seconds, args.repeat, n_par, args.variant, args.threads)
        print(json.dumps(r))
        return 0
    if args.profile:
        return profile(args)
    lines = []

    def say(line=""):
        print(line, flush=True)
        lines.append(line)

    t_start = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    load0 = _load()
    rows = []
    for d in [int(x) for x in args.devices.split(",")]:
        env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={d}")
        for b in [int(x) for x in args.batches.split(",")]:
            if b % d:
                continue
            cmd = ["--child", str(b), "--seconds", str(args.seconds), "--repeat",
                   str(args.repeat), "--numba-batch", str(n_par)]  # fmt: skip
            rows.append(_child(cmd, env=env))
            r = rows[-1]
            print(
                f"  devices {r['devices']} batch {r['batch']}: {r['wall_s']:.3f} s, "
                f"{r['total_steps_per_s'] / 1e6:.2f} M/s total (load {r['load']:.1f})",
                file=sys.stderr,
                flush=True,
            )
    load1 = _load()
    t_end = time.strftime("%H:%M UTC", time.gmtime())
    say(
        f"Design-study chunk, paper gyro, noise on, 16-bit ADC, {args.seconds:g} s simulated "
        f"per call at 200 kHz; {t_start} – {t_end}; {platform.machine()}, "
        f"{os.cpu_count()} cores; load average (1/5/15 min) {load0} before, {load1} after; "
        f"medians of {args.repeat} calls, numba ({n_par} trajectories per prange call) "
        f"alternated with JAX in each row's process."
    )
    say()
    say(
        "| devices | batch | load | compile (s) | wall per call (s) | total (M traj-steps/s) "
        "| per trajectory (M steps/s) | numba 1 core (M) | numba all cores (M) "
        "| vs numba 1 core | vs numba all cores | CPU ns per traj-step: JAX / numba 1 / "
        "numba prange | CPU-time ratio numba prange / JAX |"
    )
    say("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|---:|")
    nan = float("nan")
    for r in rows:
        tot = r["total_steps_per_s"]
        n1, n2 = r.get("numba_1_steps_per_s", nan), r.get("numba_par_steps_per_s", nan)
        c0 = r["cpu_ns_per_step"]
        c1, c2 = r.get("numba_1_cpu_ns_per_step", nan), r.get("numba_par_cpu_ns_per_step", nan)
        say(
            f"| {r['devices']} | {r['batch']} | {r['load']:.1f} | {r['compile_s']:.1f} "
            f"| {r['wall_s']:.3f} | {tot / 1e6:.2f} | {r['per_trajectory_steps_per_s'] / 1e6:.3f} "
            f"| {n1 / 1e6:.2f} | {n2 / 1e6:.2f} | {tot / n1:.2f}× | {tot / n2:.2f}× "
            f"| {c0:.0f} / {c1:.0f} / {c2:.0f} | {c2 / c0:.2f}× |"
        )
    if args.markdown:
        Path(args.markdown).write_text("\n".join(lines) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
