"""`gyrojax plan`: the shortest identification sweep that meets σ targets for a device class.

Predicts, for each candidate sweep (chirp: band and duration; stepped: step, dwell,
span; multisine: tones and band), the Cramér–Rao covariance a time-domain fit of its
recording reports (`fitting.plan.design`), enforces the hardware's constraints, and recommends
the least duration that meets every target for the worst device of the class, or
with `--at-duration-s` the best σ at that duration; the best design's band is refined
by gradient through the Fisher information, each design driven at the largest amplitude
that does not clip. Writes `plan.json`, `plan.md`, `front.png` and `recommended.json`
(the design's sidecar, for `gyrojax simulate sweep --like`) into `--out` (resumable from
its `plan_cache.json`). docs/design.md §17.
"""

from __future__ import annotations

import argparse
import textwrap
from pathlib import Path

from .design import output_folder
from .exit_codes import exit_code_help
from .options import UsageError, add_progress, show_progress

EPILOG = textwrap.fill(exit_code_help(), 88) + textwrap.dedent(
    """

    PLAN.toml: tables [controller] (like = a gyrojax-sweep/1 sidecar whose controller,
    LPF, ADC and decimation the designs use), [device] (f_hz, Q, loop_delay_s, gain,
    noise_lsb) and [device.spread], [targets] (σ by gyrojax-fit/1 name), [families.chirp],
    [families.stepped], [families.multisine] (amplitude = "max", the default: the largest
    that does not clip the worst device, σ ∝ 1/amplitude; or a number); every key is in
    data/plan_example.toml. DIR/recommended.json is the recommended design's sidecar with
    the device planned for as 'assumed': gyrojax simulate sweep --like DIR/recommended.json.
    --quick: the paper's gyro on the bundled chirp's controller at the ADC noise where the
    bundled 20 s ±2 Hz chirp gives σ(φe) = 0.01°, target σ(φe) = 0.01°.
    """
)


def plan_file(text: str) -> Path:
    path = Path(text)
    if not path.is_file():
        raise argparse.ArgumentTypeError(f"{path}: no such plan file")
    return path


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "plan",
        help="plan the shortest identification sweep meeting σ targets (Fisher information)",
        description=(
            "Search sweep designs (chirp, stepped, Schroeder multisine) for the shortest one "
            "whose predicted fit uncertainty meets every target for the worst device of a "
            "class, from the exact chain's Jacobian under the exact whitened noise model."
        ),
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    which = p.add_mutually_exclusive_group(required=True)
    which.add_argument("--config", metavar="PLAN.toml", type=plan_file, help="the plan")
    which.add_argument(
        "--quick",
        action="store_true",
        help="the paper's gyro, target σ(φe) = 0.01°, a small search (about two minutes)",
    )
    p.add_argument(
        "--at-duration-s",
        type=float,
        default=None,
        metavar="T",
        help="objective: the best σ at this duration (default: the plan's objective, "
        "least duration meeting every target)",
    )
    p.add_argument("--out", required=True, metavar="DIR", type=output_folder, help="output folder")
    add_progress(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from tqdm import tqdm

    from fitting.plan.study import PlanStudy, run_plan

    if args.at_duration_s is not None and not args.at_duration_s > 0:
        raise UsageError(f"--at-duration-s must be > 0, got {args.at_duration_s!r}")
    study = PlanStudy.quick() if args.quick else PlanStudy.from_toml(args.config)
    if args.at_duration_s is not None:
        study = study.at_duration(args.at_duration_s)
    n = len(study.candidates())
    with tqdm(total=n, desc="plan", unit="design", disable=not show_progress(args)) as bar:
        result = run_plan(study, args.out, progress=bar.update)
    best = result.recommended
    if best is None:
        print(f"no design meets the targets; see {args.out / 'plan.md'}")
    else:
        s = best.nominal.std("phase_delay_deg")
        print(
            f"recommended: {best.candidate.family} {best.candidate.params}, "
            f"{best.candidate.duration_s:g} s, σ(φe) = {s:.3g}° nominal; "
            f"{args.out / 'plan.md'}"
        )
    return 0
