"""`gyrojax plan --quick`: what it recommends for the paper's gyro, and its wall time.

Runs `fitting.plan.study.run_plan(PlanStudy.quick())` in this process (the command's
work, without the CLI's progress bar) into a temporary folder and writes
`benchmarks/results/plan.md`: the recommendation (family, band, duration), its
predicted σ for the nominal and the worst device, the bundled 20 s ±2 Hz chirp's σ(φe)
and the time it would need for the recommendation's σ(φe) (σ² ∝ 1/T on its own design),
the grid's best before the band refinement, and the wall and CPU time with the load
average (on a shared machine the CPU time is the steadier measure).

Usage::

    python benchmarks/bench_plan.py [--markdown OUT.md] [--no-refine]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))


def _fmt_params(ev) -> str:
    st = ev.candidate.config.stimulus
    band = f"{st.start_hz:.7g}–{st.stop_hz:.7g} Hz"
    return f"{ev.candidate.family} {band}, {ev.candidate.duration_s:g} s"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--markdown", type=Path, default=HERE / "results" / "plan.md")
    p.add_argument("--no-refine", action="store_true", help="grid and duration step only")
    args = p.parse_args(argv)

    import jax

    from fitting.plan.design import feasible
    from fitting.plan.study import PlanStudy, run_plan

    load0 = os.getloadavg()
    t0, c0 = time.perf_counter(), time.process_time()
    study = PlanStudy.quick()
    if args.no_refine:
        study = dataclasses.replace(study, refine=False)
    with tempfile.TemporaryDirectory() as out:
        result = run_plan(study, Path(out))
        plan_md = (Path(out) / "plan.md").read_text()
    wall = time.perf_counter() - t0
    cpu = time.process_time() - c0
    load1 = os.getloadavg()
    best, ref = result.recommended, result.reference
    if best is None:
        print("no recommendation", file=sys.stderr)
        return 1
    s_rec = best.nominal.std("phase_delay_deg")
    s_ref = ref.nominal.std("phase_delay_deg")
    t_ref = ref.candidate.duration_s
    t_eq = t_ref * (s_ref / s_rec) ** 2
    t_rec = best.candidate.duration_s
    grid = [
        e
        for e in result.evaluations
        if feasible(e, study.targets) and "band_hz" not in e.candidate.params
    ]
    grid_best = min(grid, key=lambda e: e.candidate.duration_s) if grid else None
    dev = study.devices
    lines = [
        "# `gyrojax plan --quick` (benchmarks/bench_plan.py)",
        "",
        f"Machine: {platform.machine()}, {os.cpu_count()} CPUs; "
        f"Python {platform.python_version()}, jax {jax.__version__} ({jax.default_backend()}). "
        f"Load average {load0[0]:.1f} before, {load1[0]:.1f} after.",
        "",
        f"Device: the paper's gyro, ±{dev.spread_f_hz:g} Hz, ±{100 * dev.spread_Q:g} % Q, "
        f"±{100 * dev.spread_gain:g} % gain; ADC noise {dev.noise_lsb:.4g} LSB "
        f"(where the bundled chirp predicts σ(φe) = 0.01°); target σ(φe) ≤ "
        f"{study.targets.std['phase_delay_deg']:g}°; band refinement "
        f"{'off' if args.no_refine else 'on'}.",
        "",
        "| quantity | value |",
        "|---|---:|",
        f"| recommended | {_fmt_params(best)} |",
        f"| σ(φe) nominal device | {s_rec:.4g}° |",
        f"| σ(φe) worst device ({best.worst_device['phase_delay_deg']}) | "
        f"{best.worst['phase_delay_deg']:.4g}° |",
        f"| bundled 20 s ±2 Hz chirp, σ(φe) nominal | {s_ref:.4g}° |",
        f"| bundled chirp's duration for the recommendation's σ(φe) | {t_eq:.3g} s |",
        f"| time saved per device | {t_eq - t_rec:.3g} s ({t_eq / t_rec:.3g}× shorter) |",
    ]
    a_rec = best.candidate.config.stimulus.amplitude
    a_ref = ref.candidate.config.stimulus.amplitude
    if a_rec != a_ref:
        # sigma proportional to 1/a: the bundled chirp driven as hard as the recommendation.
        t_same = t_eq * (a_ref / a_rec) ** 2
        lines += [
            f"| amplitude (the largest without clipping the worst device) | {a_rec:g} "
            f"(bundled chirp: {a_ref:g}) |",
            f"| bundled chirp at that amplitude: duration for the same σ(φe) | {t_same:.3g} s "
            f"({t_same / t_rec:.3g}× the recommendation) |",
        ]
    if grid_best is not None:
        lines.append(
            f"| grid's shortest feasible design (before refinement) | {_fmt_params(grid_best)}, "
            f"σ(φe) worst {grid_best.worst['phase_delay_deg']:.4g}° |"
        )
    lines += [
        f"| wall time (search, refinement, plan.md/json/png) | {wall:.0f} s |",
        f"| CPU time of this process (all threads) | {cpu:.0f} s |",
        f"| candidates evaluated | {len(result.evaluations)} |",
        "",
        "## The plan.md it wrote",
        "",
        *("> " + line if line else ">" for line in plan_md.splitlines()),
        "",
    ]
    text = "\n".join(lines)
    args.markdown.parent.mkdir(parents=True, exist_ok=True)
    args.markdown.write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
