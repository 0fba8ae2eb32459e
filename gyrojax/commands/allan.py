"""`gyrojax allan RATE.csv`: Allan deviation and IEEE 952 noise terms of a gyro rate record.

Reads a CSV with a time column and a rate column (°/s, or LSB with `--scale-factor`), or
a `gyrojax-telemetry/1` recording (its `rate_dps` channel), computes the overlapping
Allan deviation with χ² intervals (`gyrojax.allan.overlapping_adev`), fits the IEEE 952
coefficients Q, N, B, K, R to the Allan variance (`gyrojax.allan.fit_noise_terms`), and
prints a table with units and ±1σ; `--json` and `--plot` write the same. docs/design.md §16.
"""

from __future__ import annotations

import argparse
import math
import sys
import textwrap

from .exit_codes import exit_code_help
from .options import UsageError, add_json, add_plot, int_at_least, positive_float

ALLAN_FORMAT = "gyrojax-allan/1"
DEFAULT_TERMS = ("N", "B", "K", "R")
ALL_TERMS = ("Q", "N", "B", "K", "R")
CHI2_WARNING = 4.0
"""A fit whose χ²/dof exceeds this is reported as not describing the curve. χ²/dof of a
right model scatters by √(2/ν): for ν ≥ 8 degrees of freedom 4 is ≥ 6 of that above 1
(a short grid's warning is weaker evidence)."""
TIME_STEP_TOLERANCE = 0.01
"""A time step more than this fraction of the record's median step away from it (a
dropped or repeated sample, or jitter) makes the record non-uniform."""

EPILOG = textwrap.fill(exit_code_help(), 88) + textwrap.dedent(
    """

    terms (IEEE Std 952 Annex C; sigma^2 of each, tau in s, rate in deg/s):
      Q quantisation      3 Q^2/tau^2          Q in arcsec (only with --terms Q,...)
      N angle random walk N^2/tau              N in deg/sqrt(h)
      B bias instability  B^2 (2 ln2/pi)       B in deg/h (floor 0.664 B)
      K rate random walk  K^2 tau/3            K in deg/h/sqrt(h)
      R rate ramp         R^2 tau^2/2          R in deg/h^2
    A term whose fitted square is within 2 sigma of zero is reported as an upper bound.
    """
)


def name_list(text: str) -> tuple[str, ...]:
    """An argparse `type` for `--terms N,B,K,R`."""
    names = tuple(n.strip().upper() for n in text.split(",") if n.strip())
    bad = [n for n in names if n not in ALL_TERMS]
    if not names or bad or len(set(names)) != len(names):
        raise argparse.ArgumentTypeError(
            f"expected distinct terms from {','.join(ALL_TERMS)}, got {text!r}"
        )
    return tuple(n for n in ALL_TERMS if n in names)


def tau_list(text: str) -> tuple[float, ...]:
    """An argparse `type` for `--taus 1,10,100` (seconds)."""
    return tuple(positive_float(t.strip()) for t in text.split(",") if t.strip()) or (
        positive_float(""),
    )


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "allan",
        help="Allan deviation of a gyro rate record and its IEEE 952 noise terms (N, B, K, R)",
        description=textwrap.fill(
            "Overlapping Allan deviation of a gyro rate record (allantools) with chi-square "
            "confidence intervals, and the IEEE Std 952 noise coefficients fitted to the "
            "Allan variance by weighted least squares, with their standard deviations. "
            "RATE.csv has a time column (uniform, increasing) and a rate column in deg/s, "
            "or is a gyrojax-telemetry/1 recording (STEM.csv with STEM.json).",
            88,
        ),
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("rate_csv", metavar="RATE.csv", help="the rate record (CSV with a header)")
    p.add_argument(
        "--rate-column", default="rate_dps", metavar="NAME", help="rate column (default rate_dps)"
    )
    p.add_argument(
        "--time-column", default="time_s", metavar="NAME", help="time column, s (default time_s)"
    )
    p.add_argument(
        "--scale-factor",
        type=positive_float,
        metavar="LSB_PER_DPS",
        help="the rate column is in LSB: divide by this to get deg/s",
    )
    p.add_argument(
        "--sample-rate-hz",
        type=positive_float,
        metavar="HZ",
        help="sample rate of a record without a time column (the time column is then not read)",
    )
    p.add_argument(
        "--skip-s",
        type=float,
        default=0.0,
        metavar="S",
        help="drop the first S seconds (e.g. a loop's lock-in) (default 0)",
    )
    p.add_argument(
        "--terms",
        type=name_list,
        default=DEFAULT_TERMS,
        metavar="LIST",
        help="terms to fit, from Q,N,B,K,R (default N,B,K,R)",
    )
    p.add_argument(
        "--taus",
        type=tau_list,
        metavar="S,...",
        help="averaging times, s (default: 4 per octave from one sample to a quarter record)",
    )
    p.add_argument(
        "--tau-min",
        type=positive_float,
        metavar="S",
        help="start the default grid at S seconds (default: one sample). Set it above the "
        "rate output's own filtering: a record low-pass filtered with time constant T falls "
        "short of the white-noise line by about 3T/2tau in variance, which no IEEE 952 term "
        "describes, so a fit from one sample misreads every term (100 T: 1.5 %%)",
    )
    p.add_argument(
        "--per-octave",
        type=int_at_least(1),
        default=4,
        metavar="K",
        help="averaging times per octave of the default grid (default 4)",
    )
    add_json(p, f"the curve and the coefficients as JSON ({ALLAN_FORMAT})")
    add_plot(p, "write the log-log Allan deviation with its intervals and the fitted terms")
    p.set_defaults(func=run)


def read_rate(args):
    """`(rate_dps, sample_rate_hz, source)` from the command's file and options."""
    import numpy as np

    from ..errors import RecordingError
    from ..io import read_csv_columns
    from .kinds import TELEMETRY, detect_kind

    path = args.rate_csv
    if path is not None and detect_kind(path) is TELEMETRY:
        from ..telemetry import read_telemetry

        rec = read_telemetry(path)
        if args.rate_column not in rec.columns:
            raise RecordingError(
                f"{rec.path}: missing column '{args.rate_column}' (header has "
                f"{', '.join(rec.columns)})"
            )
        rate, fs = rec.columns[args.rate_column], rec.config.output_rate_hz
        source, file = "gyrojax-telemetry/1", rec.path
    else:
        wanted = [args.rate_column] + ([] if args.sample_rate_hz else [args.time_column])
        cols = read_csv_columns(path, wanted)
        rate, file, source = cols[args.rate_column], path, "csv"
        if args.sample_rate_hz:
            fs = args.sample_rate_hz
        else:
            fs = sample_rate_of(cols[args.time_column], path, args.time_column)
    if args.scale_factor:
        rate = rate / args.scale_factor
    if args.skip_s:
        if not 0 <= args.skip_s < rate.size / fs:
            raise UsageError(
                f"--skip-s {args.skip_s:g} must be >= 0 and shorter than the record "
                f"({rate.size / fs:g} s)"
            )
        rate = rate[int(math.ceil(args.skip_s * fs - 1e-9)) :]
    if rate.size < 3:
        raise RecordingError(
            f"{file}: {rate.size} rate samples; the Allan variance at one sample needs at "
            "least 3 (two second differences)"
        )
    return np.asarray(rate, dtype=np.float64), float(fs), source, file


def sample_rate_of(time_s, path, column: str) -> float:
    """The sample rate of a uniform, increasing time column (`RecordingError` naming the
    first row that breaks it; data row i is file row i + 2)."""
    import numpy as np

    from ..errors import RecordingError

    if time_s.size < 2:
        raise RecordingError(f"{path}: {time_s.size} data rows; the Allan variance needs 3")
    step = np.diff(time_s)
    bad = np.flatnonzero(step <= 0)
    if bad.size:
        i = int(bad[0]) + 1
        raise RecordingError(
            f"{path}: row {i + 2}, column '{column}': {time_s[i]!r} does not increase "
            f"(previous row {time_s[i - 1]!r})"
        )
    dt = float(np.median(step))
    bad = np.flatnonzero(np.abs(step - dt) > TIME_STEP_TOLERANCE * dt)
    if bad.size:
        i = int(bad[0]) + 1
        raise RecordingError(
            f"{path}: row {i + 2}, column '{column}': time step {step[i - 1]:.6g} s differs "
            f"from the record's {dt:.6g} s by over {TIME_STEP_TOLERANCE:.0%} (the Allan "
            "deviation needs uniform sampling)"
        )
    return (time_s.size - 1) / float(time_s[-1] - time_s[0])


def default_taus(args, n_samples: int, fs: float):
    """The octave grid (`--per-octave`), from `--tau-min` when given (`UsageError` when
    that leaves no averaging time)."""
    from ..allan import octave_taus

    taus = octave_taus(n_samples, 1.0 / fs, args.per_octave)
    if args.tau_min is None:
        return taus
    kept = taus[taus >= args.tau_min * (1.0 - 1e-9)]
    if kept.size == 0:
        raise UsageError(
            f"--tau-min {args.tau_min:g} leaves no averaging time: the default grid ends at "
            f"{taus[-1]:g} s (a quarter of the record)"
        )
    return kept


def run(args) -> int:
    """Read, compute the deviation, fit the terms, print the table, write JSON and plot."""
    from ..allan import chi2_interval, fit_noise_terms, overlapping_adev
    from ..errors import RecordingError
    from ..io import write_json

    if args.taus is not None and args.tau_min is not None:
        raise UsageError("--tau-min sets the default grid's start: give --taus or --tau-min")
    rate, fs, source, file = read_rate(args)
    taus = default_taus(args, rate.size, fs) if args.taus is None else args.taus
    try:
        adev = overlapping_adev(rate, fs, taus)
        fit = fit_noise_terms(adev, args.terms)
    except ValueError as e:
        raise RecordingError(f"{file}: {e}") from None
    # The intervals at the noise type the fit finds dominant at each τ.
    lo, hi, edf = chi2_interval(adev.adev, adev.m, adev.n_samples, fit.alpha, adev.ci)
    result = {
        "format": ALLAN_FORMAT,
        "input": {
            "file": str(file),
            "source": source,
            "rate_column": args.rate_column,
            "scale_factor_lsb_per_dps": args.scale_factor,
            "n_samples": int(rate.size),
            "sample_rate_hz": fs,
            "duration_s": rate.size / fs,
            "tau_min_s": args.tau_min,
        },
        "coefficients": {
            name: {
                "value": t.value,
                "std": t.std,
                "present": t.present,
                "upper_bound": t.upper_bound,
                "unit": t.unit,
            }
            for name, t in fit.terms.items()
        },
        "fit": {
            "method": "non-negative weighted least squares on the Allan variance; "
            "sandwich covariance with the model's correlated point covariance",
            "chi2_per_dof": fit.chi2_per_dof,
            "describes_curve": bool(fit.chi2_per_dof <= CHI2_WARNING),
            "iterations": fit.iterations,
        },
        "curve": {
            "tau_s": adev.taus.tolist(),
            "adev_dps": adev.adev.tolist(),
            "lo_dps": lo.tolist(),
            "hi_dps": hi.tolist(),
            "ci": adev.ci,
            "edf": edf.tolist(),
            "alpha": fit.alpha.tolist(),
            "n_terms": adev.n_terms.tolist(),
            "fit_adev_dps": fit.fit_adev.tolist(),
        },
    }
    print(
        f"{file}: {rate.size} samples at {fs:g} Hz ({rate.size / fs:g} s), "
        f"{adev.taus.size} averaging times {adev.taus[0]:g}..{adev.taus[-1]:g} s"
    )
    print("\n".join(table_lines(fit)))
    if fit.chi2_per_dof > CHI2_WARNING:
        print(
            f"warning: chi2/dof {fit.chi2_per_dof:.3g} > {CHI2_WARNING:g}: the fitted terms do "
            "not describe this curve (the rate output's own filter at short tau: start the "
            "grid above it with --tau-min; or a noise term not in --terms)",
            file=sys.stderr,
        )
    if args.json:
        write_json(args.json, result)
        print(f"wrote {args.json}")
    if args.plot:
        plot(args.plot, adev, lo, hi, fit, str(file))
        print(f"wrote {args.plot}")
    return 0


def table_lines(fit) -> list[str]:
    """The coefficients as a table: name, value ± 1σ or an upper bound, unit."""
    from ..allan import TERM_NAMES

    lines = [f"{'term':<22} {'value':>12}   {'±1σ':>10}  unit"]
    for name, t in fit.terms.items():
        label = f"{name} {TERM_NAMES[name]}"
        if t.present:
            lines.append(f"{label:<22} {t.value:>12.4g} ± {t.std:>10.2g}  {t.unit}")
        else:
            lines.append(
                f"{label:<22} {'< ' + format(t.upper_bound, '.3g'):>12}   {'':>10}  "
                f"{t.unit} (not present)"
            )
    lines.append(f"fit chi2/dof {fit.chi2_per_dof:.3g} (generalised, correlated points)")
    return lines


def plot(path, adev, lo, hi, fit, title: str) -> None:
    """Log-log ADEV (°/h) with its χ² intervals, each fitted term and their sum."""
    from ..allan import TERM_NAMES
    from ..figures import save_figure, use_agg

    use_agg()
    import matplotlib.pyplot as plt

    k = 3600.0
    fig, ax = plt.subplots(figsize=(7, 5))
    ax.errorbar(
        adev.taus,
        adev.adev * k,
        yerr=[(adev.adev - lo) * k, (hi - adev.adev) * k],
        fmt="o",
        ms=3,
        color="k",
        label=f"overlapping ADEV, {adev.ci:.1%} interval",
    )
    for name, t in fit.terms.items():
        if t.present:
            ax.loglog(
                adev.taus,
                fit.term_adev[name] * k,
                "--",
                label=f"{name} {TERM_NAMES[name]} {t.value:.3g} {t.unit}",
            )
    ax.loglog(adev.taus, fit.fit_adev * k, "-", color="C3", label="fitted sum")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("averaging time τ (s)")
    ax.set_ylabel("Allan deviation (°/h)")
    ax.set_title(title, fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    save_figure(fig, path)
    plt.close(fig)
