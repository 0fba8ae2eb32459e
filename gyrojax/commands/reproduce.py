"""`gyrojax reproduce`: the paper's Sec. 5 figures on the simulated instrument, as a table.

Runs the experiments of `fitting.reproduce` (sweeps before and after compensation,
Figs. 5 and 14; five compensator runs, Fig. 13; scale factor, Fig. 15; zero-rate output
and Allan deviation, Figs. 16-17; temperature, Fig. 18) and writes `DIR/reproduction.md`
(paper value, simulated value, prediction or calibrated, why they differ) with a PNG per
experiment. Results are saved under `DIR/experiments`, long runs' chunks under
`DIR/chunks`, so an interrupted reproduction resumes where it stopped.
"""

from __future__ import annotations

import argparse
import textwrap

from .design import output_folder
from .exit_codes import exit_code_help
from .options import UsageError, add_progress, add_seed, show_progress

NAMES = ("sweeps", "compensation", "zro", "scale-factor", "temperature")
"""The experiments (`fitting.reproduce.runner.EXPERIMENT_NAMES`; spelled here without JAX)."""

EPILOG = textwrap.fill(exit_code_help(), 88) + textwrap.dedent(
    """

    experiments: sweeps (Figs. 5, 14), compensation (Fig. 13), zro (Figs. 16, 17),
    scale-factor (Fig. 15), temperature (Fig. 18). --quick: about 3-5 minutes on 2
    cores (2 min ZRO records); without it the paper's durations (60 min ZRO records,
    three compensated tests: about half an hour). A rerun loads finished experiments from
    DIR/experiments and resumes a streamed run from DIR/chunks.
    """
)


def experiment_list(text: str) -> tuple[str, ...]:
    """An argparse `type` for `--only NAME,...`."""
    names = tuple(n.strip() for n in text.split(",") if n.strip())
    bad = [n for n in names if n not in NAMES]
    if not names or bad:
        raise argparse.ArgumentTypeError(
            f"unknown experiment {', '.join(bad) or '(none)'}; choose from {', '.join(NAMES)}"
        )
    return names


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "reproduce",
        help="the paper's Sec. 5 figures on the simulated gyro: table, PNGs (resumable)",
        description=(
            "Reproduce the paper's experiments (Figs. 5, 13-18) on the simulated "
            "instrument and write DIR/reproduction.md: for every figure the paper's "
            "value, the simulated value, whether it is a prediction or a match by "
            "construction (and from which figure the constant was calibrated), and why "
            "they differ; with a PNG per experiment."
        ),
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--out", required=True, metavar="DIR", type=output_folder, help="output folder")
    p.add_argument(
        "--quick",
        action="store_true",
        help="shortened records (a few minutes on 2 cores) instead of the paper's durations",
    )
    p.add_argument(
        "--only",
        metavar="NAME,...",
        type=experiment_list,
        default=None,
        help=f"run only these experiments ({', '.join(NAMES)})",
    )
    add_seed(p, default=0, what="the noise of every experiment")
    add_progress(p)
    p.set_defaults(func=run)


def run(args) -> int:
    """Run (or load) the experiments, write the table and the figures, print the table."""
    from pathlib import Path

    from fitting.reproduce.report import table_lines, write_report
    from fitting.reproduce.runner import run_reproduction
    from fitting.reproduce.sizes import FULL, QUICK

    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out} exists and is not a folder")
    out.mkdir(exist_ok=True)
    sizes = QUICK if args.quick else FULL
    rep = run_reproduction(
        out, sizes, only=args.only, seed=args.seed, progress=show_progress(args), log=print
    )
    files = write_report(rep, out)
    rows = [row for r in rep.results.values() for row in r.rows]
    print("\n".join(table_lines(rows)))
    print(
        f"{len(rep.computed)} experiment(s) computed, {len(rep.loaded)} loaded, in "
        f"{rep.wall_s:.1f} s; wrote " + ", ".join(files.values())
    )
    return 0
