"""`gyrojax design`: map the compensator's trade-offs in one batched, resumable study.

Runs a design study (`gyrojax.studies`): every point of a grid over the online
compensator's settings (reference offset and amplitude, LPF orders and cutoffs,
integrator time constant) and a seeded production spread of devices, as `vmap`ped
batches of the closed loop sharded over every device JAX sees, in chunks of simulated
time saved under `--out`, so an interrupted study resumes where it stopped. Writes
`study.nc`, `points.csv`, `summary.json` (the recommended setting and why, the Pareto
front), `heatmap.png` and `pareto.png` into the folder `--out`. `--refine` improves the
recommended setting by forward-mode gradient steps through the simulator.
"""

from __future__ import annotations

import argparse
import os
import textwrap
from pathlib import Path

from .exit_codes import exit_code_help
from .options import add_progress, add_seed, int_at_least, show_progress
from .shard import add_distributed, start_distributed

EPILOG = textwrap.fill(exit_code_help("StudyIncomplete"), 88) + textwrap.dedent(
    """

    STUDY.toml: tables [study], [design], [axes], [devices], [metrics], [objective],
    [refine], [plot]; every key is documented in data/study_example.toml. Axes that
    change an LPF order or cutoff compile separately; the rest run in one vmapped batch.
    Resume files live in OUT/chunks; a rerun with the same study continues from them
    (--fresh discards them), on any number of processes and devices.

    Several processes (one machine or a cluster; README "Running on a cluster"): start
    the same command once per process, with --coordinator/--num-processes/--process-id
    or under srun/mpirun; OUT must be on a filesystem every process sees. Each process
    simulates its share of the blocks and saves its own chunks; process 0 writes the
    results. The numbers do not depend on the number of processes or devices.
    """
)


def output_folder(text: str) -> Path:
    """An argparse `type` for `--out DIR`: a folder (created if missing) in a writable parent."""
    path = Path(text)
    if path.exists() and not path.is_dir():
        raise argparse.ArgumentTypeError(f"{path} exists and is not a folder")
    parent = path if path.is_dir() else (path.parent if str(path.parent) else Path("."))
    if not parent.is_dir():
        raise argparse.ArgumentTypeError(f"{path}: folder {parent} does not exist")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise argparse.ArgumentTypeError(f"{path}: folder {parent} is not writable")
    return path


def study_file(text: str) -> Path:
    path = Path(text)
    if not path.is_file():
        raise argparse.ArgumentTypeError(f"{path}: no such study file")
    return path


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "design",
        help="design study of the online compensator: grid x devices -> metrics, recommendation",
        description=(
            "Map the online phase-delay compensator's trade between bias, noise, settling "
            "time and rate-output ripple over a grid of its settings and a production "
            "spread of devices, in one batched, sharded and resumable run; recommend a "
            "setting for the study's stated objective."
        ),
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    which = p.add_mutually_exclusive_group(required=True)
    which.add_argument("--config", metavar="STUDY.toml", type=study_file, help="the study")
    which.add_argument(
        "--quick",
        action="store_true",
        help="a built-in 8-point study (reference offset x amplitude, 3 s, noise on): "
        "about a minute on 2 cores",
    )
    p.add_argument("--out", required=True, metavar="DIR", type=output_folder, help="output folder")
    p.add_argument(
        "--refine",
        action="store_true",
        help="improve the recommended setting by forward-mode gradient steps ([refine])",
    )
    p.add_argument(
        "--fresh", action="store_true", help="discard the resume files in DIR/chunks first"
    )
    p.add_argument(
        "--max-chunks",
        type=int_at_least(1),
        default=None,
        metavar="N",
        help="stop after N compiled chunks (a later run resumes): for time-limited jobs",
    )
    p.add_argument(
        "--cpu-devices",
        default="auto",
        metavar="N|auto",
        type=cpu_devices,
        help="on a CPU, lay the batch out over N host devices (XLA's "
        "--xla_force_host_platform_device_count; results do not depend on it): one XLA "
        "CPU device keeps little more than one core busy, one per core all of them "
        "(benchmarks/results/design.md). "
        "Default auto: one per core this process may use (its CPU affinity: under srun, "
        "the task's cores), unless XLA_FLAGS already sets a count",
    )
    add_distributed(p)
    add_seed(p, default=None, what="the noise (default: the study's)")
    add_progress(p)
    p.set_defaults(func=run)


HOST_DEVICE_FLAG = "--xla_force_host_platform_device_count"


def cpu_devices(text: str) -> int | None:
    """`--cpu-devices`: a count >= 1, or `auto` (None: one per core)."""
    if text == "auto":
        return None
    try:
        n = int(text)
    except ValueError:
        n = 0
    if n < 1:
        raise argparse.ArgumentTypeError(f"expected a count >= 1 or 'auto', got {text!r}")
    return n


def usable_cores() -> int:
    """The cores this process may run on (its affinity mask; a scheduler's binding)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def configure_cpu_devices(requested: int | None) -> str | None:
    """Set XLA's host device count before JAX starts; a note when it cannot apply.

    `requested` None (auto) is one device per core unless `XLA_FLAGS` already names a
    count. Once JAX has started (a caller that imported it) the flag cannot change.
    """
    import os
    import sys

    flags = os.environ.get("XLA_FLAGS", "")
    if requested is None and HOST_DEVICE_FLAG in flags:
        return None
    n = requested if requested is not None else usable_cores()
    if "jax" in sys.modules:
        if requested is not None:
            return f"--cpu-devices {requested} ignored: JAX had already started in this process"
        return None
    kept = " ".join(f for f in flags.split() if not f.startswith(HOST_DEVICE_FLAG))
    os.environ["XLA_FLAGS"] = f"{kept} {HOST_DEVICE_FLAG}={n}".strip()
    return None


class StudyIncomplete(Exception):
    """A study stopped by `--max-chunks` before its end (exit code 11; a rerun resumes)."""


def run(args) -> int:
    """Read the study, run it (resuming), write the files, print the recommendation."""
    note = configure_cpu_devices(args.cpu_devices)  # before anything imports JAX
    if note:
        print(f"note: {note}")
    start_distributed(args)  # before the first JAX computation
    from ..studies.study import load_study, quick_study

    study = quick_study() if args.quick else load_study(args.config)
    if args.seed is not None:
        study = study.with_(seed=args.seed)
    out = Path(args.out)
    out.mkdir(exist_ok=True)  # every process: a missing shared folder is an error later

    from ..studies.report import refine_recommended, write_report
    from ..studies.runner import run_study

    progress = show_progress(args)
    result = run_study(study, out, progress=progress, max_chunks=args.max_chunks, fresh=args.fresh)
    if not result.complete:
        raise StudyIncomplete(
            f"stopped after {result.chunks_computed} new chunk(s) (--max-chunks); "
            f"{out}/chunks holds the finished ones: run again to resume"
        )
    refinement = None
    if args.refine:
        from ..studies.recommend import recommend

        best = recommend(result.dataset, study)["setting"]
        refinement = refine_recommended(study, best, progress=progress)
    from ..studies.sharding import is_writer

    if not is_writer():  # multi-host: process 0 writes the files
        return 0
    files = write_report(result, out, refinement=refinement)
    _print_summary(result, files, refinement)
    return 0


def _print_summary(result, files: dict, refinement) -> None:
    import json

    summary = json.loads(Path(files["summary"]).read_text())
    rec = summary["recommendation"]
    setting = ", ".join(f"{k}={v:g}" for k, v in rec["setting"].items()) or "(single point)"
    m = rec["metrics"]

    def fmt(v, unit):
        return "n/a" if v is None else f"{v:.4g} {unit}"

    print(
        f"study {result.study.name}: {summary['points']} points ({summary['settings']} "
        f"settings x {max(1, summary['devices'])} device(s)), {summary['settled']} locked "
        f"and settled; {result.trajectories} trajectories on {result.devices} device(s) "
        f"in {result.wall_s:.1f} s"
    )
    print(f"recommended: {setting}: {rec['why']}")
    print(
        f"  |bias| {fmt(m['abs_bias_true_deg'], 'deg')}, settling "
        f"{fmt(m['settling_time_s'], 's')}, ripple {fmt(m['ripple_dps'], 'deg/s')}, "
        f"ARW penalty {fmt(m['arw_penalty'], 'x')}; Pareto front: "
        f"{len(rec['pareto_front'])} setting(s)"
    )
    if refinement is not None:
        s, e = refinement["start"], refinement["end"]
        theta = ", ".join(f"{k}={v:.5g}" for k, v in e["theta"].items())
        print(
            f"refined ({refinement['accepted_steps']} steps): {theta}; objective "
            f"{s['objective']:.4g} -> {e['objective']:.4g} (bias {e['bias_deg']:+.4g} deg)"
        )
    print("wrote " + ", ".join(files[k] for k in files))
