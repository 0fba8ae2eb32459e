"""`gyrojax posterior`: emcee posterior of f, Q, loop delay, gain, φe and the ADC noise.

Without a path it samples the bundled 20 s chirp. Prints mean, std and the 90 % interval
per parameter (and the truth when the sidecar has one); `--json` writes
`gyrojax-posterior/1`, `--chain` keeps the chain in HDF5 (an interrupted run resumes from
it), `--plot` draws a corner plot. A chain shorter than 50 autocorrelation times is
reported as not converged and exits 7.
"""

from __future__ import annotations

import argparse
import time

EPILOG = """\
exit codes: 0 ok, 2 unreadable recording or bad option, 3-6 the least-squares fit that
starts the chain failed (see `gyrojax fit --help`), 7 chain not converged (shorter than
50 autocorrelation times), 8 the fast likelihood disagrees with the exact chain.

Likelihood: exact Gaussian likelihood of the LPF-correlated rows (whitened with the
recording's filter), noise level sampled with a Jeffreys prior. It is evaluated through
the second-order expansion of the exact carrier-rate chain about the least-squares
solution, checked against the exact chain at posterior draws (reported in nats).
Priors: f uniform on the sweep band; Q log-uniform on [10, 1e7]; tau uniform on
[0, 100 us); gain log-uniform within x1000 of the fit; sigma log-uniform on [1e-3, 1e4] LSB.
"""


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "posterior",
        help="emcee posterior of the resonator and the phase delay from a sweep",
        description=(
            "Sample the posterior of f, Q, loop delay, gain, phase delay phi_e and the ADC "
            "noise level from a gyrojax-sweep/1 recording with emcee."
        ),
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "recording",
        nargs="?",
        metavar="RECORDING.csv",
        help="sweep recording (STEM.csv + STEM.json); default: the bundled 20 s chirp",
    )
    parser.add_argument("--walkers", type=int, default=32, help="emcee walkers (default 32)")
    parser.add_argument(
        "--steps",
        type=int,
        default=None,
        help="total chain length (default: extend until 50 autocorrelation times)",
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of walkers and sampler")
    parser.add_argument("--json", metavar="OUT.json", help="write gyrojax-posterior/1")
    parser.add_argument("--chain", metavar="OUT.h5", help="HDF5 chain file; resumed if it exists")
    parser.add_argument(
        "--fresh", action="store_true", help="discard an existing --chain instead of resuming"
    )
    parser.add_argument("--plot", metavar="OUT.png", help="corner plot of the posterior")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.set_defaults(func=run)


def run(args) -> int:
    from fitting.commands._inputs import load_sweep
    from fitting.errors import FitError
    from fitting.posterior import sweep_posterior
    from gyrojax.cli import CommandError
    from gyrojax.io import write_json

    t0 = time.perf_counter()
    if args.walkers < 2:
        raise CommandError(f"--walkers must be >= 2, got {args.walkers}", 2)
    if args.steps is not None and args.steps < 10:
        raise CommandError(f"--steps must be >= 10, got {args.steps}", 2)
    recording = load_sweep(args.recording)
    print(f"{recording.name}: least-squares fit, then {args.walkers} walkers")
    try:
        post = sweep_posterior(
            recording,
            n_walkers=args.walkers,
            n_steps=args.steps,
            seed=args.seed,
            chain_path=args.chain,
            fresh=args.fresh,
            progress=not args.no_progress,
        )
    except FitError as e:
        raise CommandError(f"fit failed ({type(e).__name__}): {e}", e.exit_code) from None
    except ValueError as e:
        raise CommandError(str(e), 2) from None
    except RuntimeError as e:
        raise CommandError(str(e), 8) from None
    d = post.diagnostics
    print(post.table())
    print(
        f"acceptance {d.acceptance:.3f}; autocorrelation time max {max(d.autocorr_time):.1f} "
        f"steps; {d.n_steps} steps = {d.n_steps / max(d.autocorr_time):.0f} tau; "
        f"ESS min {min(d.ess):.0f}"
    )
    c = post.surrogate_check
    print(
        f"fast likelihood vs exact chain at {c.n_points} posterior draws: "
        f"{c.max_loglik_error_nats:.2g} nats, residual {c.max_residual_error_sigma:.2g} sigma"
    )
    if args.json:
        write_json(args.json, post.to_json())
        print(f"wrote {args.json}")
    if args.plot:
        from fitting.posterior_plots import plot_corner

        plot_corner(post, args.plot)
        print(f"wrote {args.plot}")
    print(f"total {time.perf_counter() - t0:.1f} s")
    if not post.converged:
        raise CommandError(
            f"chain not converged: {d.n_steps} steps is fewer than "
            f"{d.min_autocorr_times:g} autocorrelation times ({max(d.autocorr_time):.1f} "
            f"steps each); run longer (--steps) or resume with --chain",
            7,
        )
    return 0
