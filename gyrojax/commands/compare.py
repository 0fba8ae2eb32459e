"""`gyrojax compare`: the online compensator's φ0 held against the sweep posterior.

Reads a sweep recording and a `gyrojax-telemetry/1` log of the online compensator,
samples the sweep posterior, and reports the online φ0 (settled mean, std, settling
time), the posterior φe at the logged drive frequency, their difference and z-score, the
predicted systematic error of the P-F method and the bias-corrected online estimate, and
a posterior predictive of the online reading from closed-loop runs over posterior draws.
"""

from __future__ import annotations

import argparse
import textwrap
import time

from .exit_codes import exit_code_help
from .options import add_json, add_plot, add_progress, add_seed, int_at_least
from .posterior import FIT_FAILURES

EPILOG = (
    textwrap.fill(
        exit_code_help(
            *FIT_FAILURES, "ChainNotConverged", "SurrogateMismatch", "CompensatorNotSettled"
        )
        + " Codes 3-6 come from the sweep's least-squares fit.",
        88,
    )
    + """

Without --sweep/--telemetry the bundled recordings of the same simulated gyro are used
(data/chirp_20s.csv and data/online_paper.csv).
"""
)


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "compare",
        help="online phase-delay compensator vs the sweep posterior",
        description=(
            "Compare the online compensator's phi_0 (telemetry log) with the posterior of "
            "the phase delay from a sweep, with the P-F method's predicted bias and a "
            "closed-loop posterior predictive."
        ),
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--sweep", metavar="RECORDING.csv", help="gyrojax-sweep/1 recording")
    parser.add_argument(
        "--telemetry", metavar="TELEMETRY.csv", help="gyrojax-telemetry/1 compensator log"
    )
    add_json(parser, "gyrojax-compare/1")
    add_plot(parser, "posterior band, online phi_0 trace, predicted bias")
    parser.add_argument(
        "--draws",
        type=int_at_least(0),
        default=16,
        help="posterior draws for the closed-loop predictive (default 16; 0 to skip)",
    )
    parser.add_argument(
        "--walkers", type=int_at_least(2), default=32, help="emcee walkers (default 32)"
    )
    parser.add_argument(
        "--closed-loop",
        action="store_true",
        help="also fit the telemetry itself by differentiating the closed-loop simulator "
        "(as `gyrojax fit TELEMETRY.csv`; a few minutes) and set its model-based phi_e(f_d) "
        "beside the online phi_0 and the sweep posterior: three estimates of one quantity",
    )
    add_seed(parser, what="the sampler and the predictive runs")
    add_progress(parser)
    parser.set_defaults(func=run)


def run(args) -> int:
    import numpy as np

    from fitting import posterior_draws
    from fitting.compare.online import (
        compare_online,
        online_reading,
        predict_online_phase,
    )
    from fitting.posterior.sweep import sweep_posterior

    from ..io import write_json
    from .inputs import load_sweep, load_telemetry
    from .options import UsageError, show_progress

    t0 = time.perf_counter()
    progress = show_progress(args)
    sweep = load_sweep(args.sweep, command="gyrojax compare")
    tel = load_telemetry(args.telemetry, command="gyrojax compare")
    fs_sweep = sweep.config.sample_rate_hz
    fs_tel = tel.config.sample_rate_hz
    if fs_sweep != fs_tel:
        raise UsageError(
            f"{tel.path}: controller.sample_rate_hz {fs_tel:g} differs from the sweep's "
            f"{fs_sweep:g} ({sweep.name}); phase delays of different controllers are not "
            f"comparable"
        )
    ctl = tel.params.controller
    switch_on = float(ctl.compensation_on_s)
    _check_same_device(sweep, tel)
    reading = online_reading(
        tel["time_s"], tel["comp_phase_deg"], tel["drive_freq_hz"], switch_on, source=tel.path
    )
    post = sweep_posterior(sweep, n_walkers=args.walkers, seed=args.seed, progress=progress)
    cols = posterior_draws(post)  # ChainNotConverged if the chain is too short
    predictive = traces = None
    if args.draws:
        rng = np.random.default_rng(args.seed)
        pick = rng.choice(len(post.samples), size=args.draws, replace=False)
        draws = {k: v[pick] for k, v in cols.items()}
        predictive, traces = predict_online_phase(
            draws, tel.params, tel.config, seed=args.seed, progress=progress
        )
    report = compare_online(
        cols,
        reading,
        float(ctl.reference_offset_hz),
        fs_tel,
        predictive_deg=predictive,
        truth=tel.sidecar.get("truth"),
    )
    if "true_phase_delay_deg" in tel.columns and report["truth"] is not None:
        # Simulated logs carry the true phi_e(f_d) per row: its value during the reading
        # shows how far the delay drifted between the sweep's nominal value and the log.
        t = np.asarray(tel["time_s"])
        window = t >= reading.window_from_s
        true_phi = np.asarray(tel["true_phase_delay_deg"])[window]
        report["truth"] = dict(
            report["truth"], phase_delay_during_reading_deg=float(np.mean(true_phi))
        )
    if args.closed_loop:
        from fitting.closed_loop.fit import fit_closed_loop
        from fitting.compare.online import closed_loop_estimate

        fit = fit_closed_loop(tel, progress=progress, seed=args.seed)
        report["closed_loop"] = closed_loop_estimate(
            fit,
            reading,
            report["posterior_phase_delay_at_drive_deg"],
            float(ctl.reference_offset_hz),
            fs_tel,
        )
    report["sweep"] = sweep.name
    report["telemetry"] = str(tel.path)
    report["posterior"] = {
        "autocorr_time_max": float(np.max(post.diagnostics.autocorr_time)),
        "ess_min": float(np.min(post.diagnostics.ess)),
        "surrogate_max_loglik_error_nats": post.surrogate_check.max_loglik_error_nats,
        "surrogate_max_residual_error_sigma": post.surrogate_check.max_residual_error_sigma,
    }
    print(format_report(report))
    if args.json:
        write_json(args.json, report)
        print(f"wrote {args.json}")
    if args.plot:
        from fitting.compare.plots import plot_compare

        plot_compare(report, tel, post, traces, args.plot)
        print(f"wrote {args.plot}")
    print(f"total {time.perf_counter() - t0:.1f} s")
    return 0


AGREE_Z = 3.0
"""|z| up to which the verdict calls two estimates consistent (3σ: 0.27 % false alarms)."""


def _check_same_device(sweep, tel) -> None:
    """Refuse a sweep and a telemetry log that cannot describe one device and controller."""
    import numpy as np

    from .options import UsageError

    st = sweep.config.stimulus
    fd = np.asarray(tel["drive_freq_hz"], dtype=float)
    lo, hi = float(np.min(fd[len(fd) // 2 :])), float(np.max(fd[len(fd) // 2 :]))
    band_lo, band_hi = st.band_hz
    if hi < band_lo or lo > band_hi:
        raise UsageError(
            f"{tel.path}: the loop drives at {lo:.4f}..{hi:.4f} Hz, outside the sweep "
            f"{sweep.name}'s band {band_lo:g}..{band_hi:g} Hz: the sweep and the "
            f"telemetry are not of one device (or the sweep missed its resonance)"
        )


def verdict(r: dict) -> str:
    """One sentence: do the online reading and the sweep posterior describe one φe?

    With posterior draws the closed-loop predictive decides: it includes the loop's noise
    and the delay drift of the simulated instrument, which the bias-corrected z (a
    constant delay between the sweep and the log) does not. Without draws the
    bias-corrected z decides. |z| <= `AGREE_Z` is consistent.
    """
    pp = r.get("posterior_predictive")
    zc = r["corrected_z_score"]
    if pp:
        z, basis = pp["z_score"], "closed-loop predictive over posterior draws"
        other = f"; bias-corrected z = {zc:+.2f} assumes a constant delay"
    else:
        z, basis = zc, "bias-corrected difference (no draws: assumes a constant delay)"
        other = ""
    if abs(z) <= AGREE_Z:
        return (
            f"verdict: CONSISTENT — the online phi_0 is what the sweep posterior predicts "
            f"({basis}: z = {z:+.2f}, |z| <= {AGREE_Z:g}{other})"
        )
    return (
        f"verdict: INCONSISTENT — the online phi_0 differs from what the sweep posterior "
        f"predicts by more than their uncertainties ({basis}: z = {z:+.2f}, |z| > "
        f"{AGREE_Z:g}{other}): different devices or conditions, a drifting delay, or a "
        f"compensator that has not settled"
    )


LEGEND = (
    "symbols: phi_0 = the compensator's demodulation phase (its estimate of the loop "
    "phase delay); phi_e(f) = -360 f (tau + Ts/2), the loop phase delay at frequency f; "
    "f_d = the logged drive frequency; f_x = the drive mode's natural frequency; f_r = "
    "f_d + reference offset; formula = posterior phi_e(f_d) + predicted P-F bias."
)


def format_report(r: dict) -> str:
    on = r["online"]
    post = r["posterior_phase_delay_at_drive_deg"]
    b = r["predicted_bias_deg"]
    lines = [
        verdict(r),
        f"online phi_0          {on['mean_deg']:+.5f} deg, std {on['std_deg']:.3g} deg "
        f"(settled {on['settling_time_s']:.1f} s after switch-on at {on['switch_on_s']:g} s; "
        f"drive {on['drive_freq_hz']:.5f} Hz)",
        f"posterior phi_e(f_d)  {post['mean']:+.6f} deg ± {post['std']:.2g} "
        f"(90 %: {post['q05']:+.6f} … {post['q95']:+.6f})",
        f"difference            {r['difference_deg']:+.5f} deg, z = {r['z_score']:+.2f}",
        f"predicted P-F bias    {b['mean']:+.5f} deg = residual phase at f_r "
        f"{b['residual_phase_deg']:+.5f} + delay dispersion over "
        f"{b['reference_offset_hz']:g} Hz {b['dispersion_deg']:+.5f}",
        f"bias-corrected online {r['bias_corrected_online_deg']:+.5f} deg; difference "
        f"{r['corrected_difference_deg']:+.5f} deg, z = {r['corrected_z_score']:+.2f}",
    ]
    pp = r.get("posterior_predictive")
    if pp:
        lines.append(
            f"closed-loop predictive {pp['mean']:+.5f} deg ± {pp['std']:.2g} over {pp['draws']} "
            f"draws (formula {pp['formula_prediction_deg']:+.5f}); observed − predicted "
            f"{pp['observed_minus_predicted_deg']:+.5f} deg, z = {pp['z_score']:+.2f}"
        )
    cl = r.get("closed_loop")
    if cl:
        p = cl["phase_delay_at_drive_deg"]
        lines.append(
            f"closed-loop fit       phi_e(f_d) {p['value']:+.5f} deg ± {p['std']:.2g} (the log "
            f"itself, by the loop simulator); minus posterior {cl['minus_posterior_deg']:+.5f} "
            f"deg, z = {cl['minus_posterior_z']:+.2f} (predicted 0)"
        )
        lines.append(
            f"                      predicts online phi_0 {cl['predicted_online_deg']:+.5f} deg "
            f"(+ P-F bias {cl['predicted_bias_deg']:+.5f}); observed − predicted "
            f"{cl['online_minus_predicted_deg']:+.5f} deg, z = "
            f"{cl['online_minus_predicted_z']:+.2f}"
            + (
                f" (fit flagged a model mismatch; its std widened x{cl['std_inflation']:.3g})"
                if cl["mismatch"]
                else ""
            )
        )
    t = r.get("truth")
    if t and "phase_delay_during_reading_deg" in t:
        lines.append(
            f"truth during reading  phi_e(f_d) {t['phase_delay_during_reading_deg']:+.5f} deg "
            f"(the simulated delay drifts; the raw z-scores assume it does not, the "
            f"predictive includes it)"
        )
    if t and "phase_delay_deg" in t:
        lines.append(
            f"truth                 phi_e(f_x) {t['phase_delay_deg']:+.5f} deg"
            + (
                f", compensator fixed point {t['compensator_fixed_point_deg']:+.5f} deg"
                if "compensator_fixed_point_deg" in t
                else ""
            )
        )
    lines.append(textwrap.fill(LEGEND, 88))
    return "\n".join(lines)
