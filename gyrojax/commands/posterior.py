"""`gyrojax posterior`: emcee posterior of f, Q, loop delay, gain, φe and the ADC noise.

Without a path it samples the bundled 20 s chirp. Prints mean, std and the 90 % interval
per parameter, each to the digits its spread needs, with units (and the truth when the
sidecar has one); `--json` writes `gyrojax-posterior/1`, `--chain` keeps the chain in
HDF5, written in blocks (an interrupted run resumes from it; a chain file of another
recording or other settings, or one that is not a readable chain, is refused with exit 2
and `--fresh` starts over), `--plot` draws a corner plot. A chain shorter than 50
autocorrelation times is reported as not converged and exits 7.
"""

from __future__ import annotations

import argparse
import textwrap
import time

from .exit_codes import exit_code_help
from .options import add_json, add_plot, add_progress, add_seed, int_at_least, output_file

FIT_FAILURES = ("ResonanceNotInSweep", "RecordingTooShort", "FitNotConverged", "NotIdentified")

EPILOG = (
    textwrap.fill(
        exit_code_help(*FIT_FAILURES, "ChainNotConverged", "SurrogateMismatch")
        + " Codes 3-6 come from the least-squares fit that starts the chain.",
        88,
    )
    + """

Likelihood: exact Gaussian likelihood of the LPF-correlated rows (whitened with the
recording's filter), noise level sampled with a Jeffreys prior. It is evaluated through
the second-order expansion of the exact carrier-rate chain about the least-squares
solution, checked against the exact chain at posterior draws (reported in nats).
Priors: f uniform on the sweep band; Q log-uniform on [10, 1e7]; tau uniform on
[0, 100 us); gain log-uniform within x1000 of the fit; sigma log-uniform on [1e-3, 1e4] LSB.
"""
)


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
    parser.add_argument(
        "--walkers", type=int_at_least(2), default=32, help="emcee walkers (default 32)"
    )
    parser.add_argument(
        "--steps",
        type=int_at_least(10),
        default=None,
        help="total chain length (default: extend until 50 autocorrelation times)",
    )
    add_seed(parser, what="the walkers and the sampler")
    add_json(parser, "gyrojax-posterior/1")
    parser.add_argument(
        "--chain",
        metavar="OUT.h5",
        type=output_file((".h5", ".hdf5")),
        help=(
            "HDF5 chain file; resumed if it exists and holds a chain of the same recording "
            "and settings (refused otherwise)"
        ),
    )
    parser.add_argument(
        "--fresh",
        action="store_true",
        help="discard an existing --chain file (whatever it holds) instead of resuming",
    )
    add_plot(parser, "corner plot of the posterior")
    add_progress(parser)
    parser.set_defaults(func=run)


def run(args) -> int:
    from fitting.posterior.sampling import read_chain_fingerprint
    from fitting.posterior.sweep import sweep_posterior

    from ..io import write_json
    from .inputs import load_sweep
    from .options import show_progress

    t0 = time.perf_counter()
    recording = load_sweep(args.recording, command="gyrojax posterior")
    if args.chain is not None and not args.fresh and args.chain.exists():
        read_chain_fingerprint(args.chain)  # an unreadable chain file fails first, in one line
    print(f"{recording.name}: least-squares fit, then {args.walkers} walkers")
    post = sweep_posterior(
        recording,
        n_walkers=args.walkers,
        n_steps=args.steps,
        seed=args.seed,
        chain_path=args.chain,
        fresh=args.fresh,
        progress=show_progress(args),
    )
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
        from fitting.posterior.plots import plot_corner

        plot_corner(post, args.plot)
        print(f"wrote {args.plot}")
    print(f"total {time.perf_counter() - t0:.1f} s")
    if not post.converged:
        post.check_converged()  # raises ChainNotConverged
    return 0
