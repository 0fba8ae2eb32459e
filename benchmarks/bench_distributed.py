"""1 process against 2 cooperating processes (`jax.distributed`, 127.0.0.1): wall times.

Times whole commands as a user runs them: a small design study as 1 process on 1 and 2
host devices and as 2 processes, and `gyrojax fit REC... --summary` of 8 lab tables as 1
and 2 processes, from a warm persistent compilation cache. The method is in
`benchmarks/README.md` ("How each script measures"); results in
`benchmarks/results/distributed.md`.

Usage::

    python benchmarks/bench_distributed.py [--repeat 3] [--markdown OUT.md]
"""

from __future__ import annotations

import argparse
import os
import platform
import re
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
STUDY = """
[study]
name = "bench-distributed"
duration_s = 2.0
seed = 1
chunk_s = 1.0
device_batch = 4

[design]
compensation_on_s = 0.5
compensator_time_constant_s = 0.2

[axes]
reference_offset_hz = [60.0, 80.0, 120.0, 160.0]
reference_amplitude = [0.3, 0.5]

[devices]
count = 2
seed = 2
fx_hz_std = 0.1

[metrics]
window_s = 1.0
arw_band_hz = [2.0, 20.0]
applied_rate_dps = 10.0
"""
TIMEOUT_S = 900


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def launch(args: list[str], processes: int, devices: int, env: dict) -> tuple[float, str]:
    """Run `gyrojax ARGS` as `processes` processes; (wall s, process 0's output)."""
    env = dict(env, XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}")
    port = free_port()
    procs = []
    t0 = time.perf_counter()
    for k in range(processes):
        dist = []
        if processes > 1:
            dist = ["--coordinator", f"127.0.0.1:{port}", "--num-processes", str(processes)]
            dist += ["--process-id", str(k)]
        cmd = [sys.executable, "-m", "gyrojax.cli", *args, *dist]
        procs.append(
            subprocess.Popen(
                cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env,
                cwd=ROOT, start_new_session=True,
            )
        )  # fmt: skip
    try:
        outs = [p.communicate(timeout=TIMEOUT_S)[0] for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    wall = time.perf_counter() - t0
    if any(p.returncode not in (0, 10) for p in procs):
        raise RuntimeError(f"{args[0]} failed: {outs[0][-2000:]}")
    return wall, outs[0]


def tables(folder: Path, n: int) -> list[str]:
    from gyrojax.datasets import bundled_path

    lines = bundled_path("lab_table_example.csv").read_text().splitlines()
    head = [i for i, line in enumerate(lines) if line.startswith("freq_hz")][0]
    paths = []
    for k in range(n):
        body = []
        for line in lines[head + 1 :]:
            f, amp, ph = line.split(",")
            body.append(f"{f},{float(amp) * (1 + 0.1 * k)!r},{ph}")
        path = folder / f"table{k}.csv"
        path.write_text("\n".join([*lines[: head + 1], *body]) + "\n")
        paths.append(str(path))
    return paths


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--markdown", default=None, help="also write the table here")
    args = p.parse_args(argv)
    work = Path(tempfile.mkdtemp(prefix="bench-distributed-"))
    env = dict(os.environ, JAX_COMPILATION_CACHE_DIR=str(work / "cache"))
    env["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
    env.pop("GYROJAX_DISTRIBUTED", None)
    toml = work / "study.toml"
    toml.write_text(STUDY)
    recs = tables(work, 8)

    def design(k):
        return ["design", "--config", str(toml), "--out", str(work / f"s{k}"), "--fresh",
                "--no-progress"]  # fmt: skip

    def fit(k):
        return ["fit", *recs, "--summary", str(work / f"f{k}.csv"), "--no-progress"]

    configs = [  # (name, command, processes, devices per process)
        ("design, 1 process x 1 device", design, 1, 1),
        ("design, 1 process x 2 devices", design, 1, 2),
        ("design, 2 processes x 1 device", design, 2, 1),
        ("fit --summary (8 tables), 1 process", fit, 1, 1),
        ("fit --summary (8 tables), 2 processes", fit, 2, 1),
    ]
    walls = {c[0]: [] for c in configs}
    runs = {c[0]: [] for c in configs}
    cold = {}
    loads = []
    for r in range(args.repeat + 1):
        for i, (name, make, procs, devs) in enumerate(configs):
            extra = ["--cpu-devices", str(devs)] if make is design else []
            wall, out = launch([*make(i), *extra], procs, devs, env)
            m = re.search(r"on (\d+) device\(s\) in ([0-9.]+) s", out)
            if r == 0:
                cold[name] = wall
            else:
                walls[name].append(wall)
                if m:
                    runs[name].append(float(m.group(2)))
            loads.append(os.getloadavg()[0])
            print(f"run {r}: {name}: {wall:.1f} s" + (f" (study {m.group(2)} s)" if m else ""))
    base = {"design": statistics.median(walls[configs[0][0]])}
    base["fit"] = statistics.median(walls[configs[3][0]])
    lines = [
        "# 1 process against 2 cooperating processes (jax.distributed on 127.0.0.1)",
        "",
        f"Generated by `python benchmarks/bench_distributed.py --repeat {args.repeat}`.",
        "",
        f"- machine: {platform.machine()}, {os.cpu_count()} CPUs; Python "
        f"{platform.python_version()}; load average during the runs "
        f"{min(loads):.1f}-{max(loads):.1f} (a shared machine: the ratios count, not the "
        f"seconds)",
        "- study: 8 settings x 2 devices x 3 kinds = 48 trajectories of 2 s at 200 kHz "
        "(19.2 M trajectory-steps), blocks of 4, chunks of 1 s; fit: 8 lab tables",
        "- wall: launch to the last process's exit, median of the timed runs (compiled "
        "programs loaded from a persistent cache); cold: the first run, compiling",
        "",
        "| command | wall (s) | vs 1 process x 1 device | study's own time (s) | cold (s) |",
        "| --- | --- | --- | --- | --- |",
    ]
    for name, make, _, _ in configs:
        w = statistics.median(walls[name])
        ref = base["design" if make is design else "fit"]
        own = f"{statistics.median(runs[name]):.1f}" if runs[name] else "-"
        lines.append(f"| {name} | {w:.1f} | {ref / w:.2f}x | {own} | {cold[name]:.1f} |")
    text = "\n".join(lines) + "\n"
    print(text)
    if args.markdown:
        Path(args.markdown).write_text(text, encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
