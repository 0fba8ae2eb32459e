"""A fixed workload that times the machine itself, for the speed another benchmark ran at.

It does not use gyrojax, so it reads the same on any commit: a pure-Python loop, a NumPy
solve, and XLA:CPU compiling and running a fixed JAX program (a scan of a small
nonlinear state update and its forward-mode Jacobian, the kind of program the suite
compiles). Each repeat is a fresh process without `XLA_FLAGS`, then two at once (the
suite's two workers); `reference(python)` returns the medians.
`python benchmarks/machine_speed.py [--repeat N]` prints them.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys

WORKLOAD = r"""
import json, time
t = time.perf_counter()
s = 0
for i in range(5_000_000):
    s += i * i
python_s = time.perf_counter() - t
import numpy as np
a = np.random.default_rng(0).normal(size=(400, 400))
t = time.perf_counter()
for _ in range(40):
    np.linalg.solve(a, a)
numpy_s = time.perf_counter() - t
import jax
import jax.numpy as jnp
jax.config.update("jax_enable_x64", True)
jax.config.update("jax_enable_compilation_cache", False)
A = jnp.asarray(np.random.default_rng(1).normal(size=(24, 24)) / 8.0)

def run(p):
    def body(c, k):
        c = jnp.tanh(A @ c * p[0] + p[1]) + p[2] * jnp.sin(c + 0.001 * k)
        return c, jnp.stack([c.sum(), jnp.max(c), c @ c])
    return jax.lax.scan(body, jnp.ones(24), jnp.arange(20_000.0), unroll=8)[1]

f = jax.jit(jax.jacfwd(run))
p = jnp.asarray([0.9, 0.1, 0.3])
t = time.perf_counter()
compiled = f.lower(p).compile()
compile_s = time.perf_counter() - t
compiled(p).block_until_ready()
t = time.perf_counter()
for _ in range(5):
    compiled(p).block_until_ready()
run_s = time.perf_counter() - t
print(json.dumps(dict(python_s=python_s, numpy_s=numpy_s, compile_s=compile_s, run_s=run_s)))
"""

PARTS = ("python_s", "numpy_s", "compile_s", "run_s")


def _start(python: str) -> subprocess.Popen:
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    return subprocess.Popen([python, "-c", WORKLOAD], stdout=subprocess.PIPE, text=True, env=env)


def _result(proc: subprocess.Popen) -> dict[str, float]:
    out, _ = proc.communicate()
    if proc.returncode:
        raise RuntimeError(f"the machine-speed workload exited {proc.returncode}")
    return json.loads(out.strip().splitlines()[-1])


def reference(python: str = sys.executable, repeat: int = 3) -> dict[str, float]:
    """Medians over `repeat` fresh processes of `python`: each part's seconds, their sum
    (`total_s`), and the sum's mean over two processes run at once (`pair_s`, as the
    suite's two workers run)."""
    runs, pairs = [], []
    for _ in range(repeat):
        runs.append(_result(_start(python)))
        both = [_result(p) for p in (_start(python), _start(python))]
        pairs.append(statistics.mean(sum(r[k] for k in PARTS) for r in both))
    med = {k: statistics.median(r[k] for r in runs) for k in PARTS}
    med["total_s"] = statistics.median(sum(r[k] for k in PARTS) for r in runs)
    med["pair_s"] = statistics.median(pairs)
    return med


def describe(ref: dict[str, float]) -> str:
    """`ref` as one table cell: the total, its parts, and two at once."""
    parts = ", ".join(f"{k[:-2]} {ref[k]:.2f}" for k in PARTS)
    return f"{ref['total_s']:.2f} s ({parts}); two at once {ref['pair_s']:.2f} s each"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeat", type=int, default=3, help="fresh processes (default 3)")
    args = ap.parse_args(argv)
    if args.repeat < 1:
        ap.error(f"--repeat must be at least 1, got {args.repeat}")
    print(describe(reference(repeat=args.repeat)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
