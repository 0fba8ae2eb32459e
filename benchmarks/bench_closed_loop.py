"""Closed-loop step rate: `gyrojax.loop` (JAX, jit + scan) against numba, same model.

The numba reference is the per-sample loop an FPGA engineer would write (carriers from
`sin`/`cos`, DF2T Butterworth LPFs, the delay line and the exact delayed-ZOH plant step
by step, the PLL/AGC/FTR/compensator registers every `control_decimation` steps),
written independently of `gyrojax.loop` (`tests/test_loop_reference.py` checks that the
two agree).

Usage::

    python benchmarks/bench_closed_loop.py [--seconds S] [--batches 8,64] [--repeat N] [--out MD]

Writes `--out` (default `benchmarks/results/closed_loop.md`): steps per second (medians
of `--repeat` calls) for numba, JAX single and `vmap` batches, noise off and on (both
noise generators), and the ratios against numba measured in the same run; then the
unrolled block scan's compilation against one block's and the run length where it pays
(benchmarks/README.md).
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

try:
    import numba
except ImportError:  # the benchmark still runs the JAX half
    numba = None


# --- the numba reference ------------------------------------------------------------


def reference_inputs(params, config):
    """Everything the numba loop needs, as numpy: plant taps, SOS, gains, limits."""
    import jax.numpy as jnp

    from gyrojax.loop import DEG, LOCK_FRACTION, effective_loop_delay_s, effective_resonator
    from gyrojax.loop.plant import (
        delayed_plant,
        environment_rate_dps,
        environment_temperature_c,
    )

    env = params.environment
    t0 = environment_temperature_c(env, 0.0)
    res = effective_resonator(params, t0)
    tau = effective_loop_delay_s(params, config, t0, 0.0)
    plant = delayed_plant(res, tau, config)
    omega = float(environment_rate_dps(env, config, 0.0)) * DEG
    Ad = np.asarray(plant.Ad + omega * plant.dAd)
    G = np.asarray(plant.G + omega * plant.dG)  # (L, 4, 2)
    c, el = params.controller, params.electronics
    f64 = lambda x: float(jnp.asarray(x))  # noqa: E731
    sos = config.demod_lowpass.sos()
    sos_r = config.reference_lowpass.sos()
    scalars = np.array(
        [
            f64(el.adc_gain_x),
            f64(el.adc_gain_y),
            f64(el.dac_gain_x),
            f64(el.dac_gain_y),
            f64(el.carrier_phase_deg) * DEG,
            f64(c.f_center_hz),
            f64(c.pll_kp),
            f64(c.pll_ki),
            f64(c.pll_range_hz),
            f64(c.amplitude_ref),
            f64(c.agc_kp),
            f64(c.agc_ki),
            f64(c.drive_limit),
            f64(c.ftr_kp),
            f64(c.ftr_ki),
            f64(c.reference_offset_hz),
            f64(c.reference_amplitude) if config.compensation else 0.0,
            f64(c.comp_ki) if config.compensation else 0.0,
            f64(c.reference_on_s),
            f64(c.compensation_on_s),
            f64(c.demod_phase_deg) * DEG,
            LOCK_FRACTION * f64(c.amplitude_ref),
            float(2 ** (config.adc_bits - 1)) if config.adc_bits else 0.0,
        ]
    )
    return Ad, G, sos, sos_r, scalars


def _reference_loop(n_rows, dec, M, ts, Ad, G, sos, sos_r, p, out, sigma):
    """Per-sample closed loop; writes [f, phi0, a_d, A, D_I, D_Q, D_ref, V_Ω, V_Q] rows.

    `sigma`: rms of the four noises per step (force per unit mass on x, y; pick-off LSB
    on x, y), `np.random.standard_normal` each step when any is non-zero, as
    `gyrojax.loop` adds them (the speed reference of the noisy loop; the draws differ).
    """
    noisy = sigma[0] != 0.0 or sigma[1] != 0.0 or sigma[2] != 0.0 or sigma[3] != 0.0
    nfx = nfy = npx = npy = 0.0
    gx, gy, kx, ky, trim, fc = p[0], p[1], p[2], p[3], p[4], p[5]
    pll_kp, pll_ki, pll_range, a_ref = p[6], p[7], p[8], p[9]
    agc_kp, agc_ki, a_max, ftr_kp, ftr_ki = p[10], p[11], p[12], p[13], p[14]
    dfr, a_r, comp_ki, t_ref, t_comp, phi0, lock, full = (
        p[15],
        p[16],
        p[17],
        p[18],
        p[19],
        p[20],
        p[21],
        p[22],
    )
    L = G.shape[0]
    ns, nr = sos.shape[0], sos_r.shape[0]
    s = np.zeros(4)
    s_new = np.zeros(4)
    hist = np.zeros((L, 2))  # hist[t] = force of step k - t
    z = np.zeros((4, ns, 2))
    zr = np.zeros((nr, 2))
    v = np.zeros(4)
    dem = np.zeros(4)
    # registers and integrators [Δf, a_d, V_Ω, V_Q, φ0]
    lo = np.array([-pll_range, 0.0, -np.inf, -np.inf, -np.pi])
    hi = np.array([pll_range, a_max, np.inf, np.inf, np.pi])
    kp = np.array([pll_kp, agc_kp, ftr_kp, ftr_kp, 0.0])
    ki = np.array([pll_ki, agc_ki, ftr_ki, ftr_ki, comp_ki]) * (M * ts)
    integ = np.zeros(5)
    integ[4] = phi0
    err = np.zeros(5)
    u = np.zeros(5)
    f, a_d, v_rate, v_quad = fc, 0.0, 0.0, 0.0
    theta, theta_r = 0.0, 0.0
    d_ref = 0.0
    k = 0
    for n in range(n_rows):
        t_row = n * dec * ts
        ref_amp = a_r if t_row >= t_ref else 0.0
        gate = 1.0 if t_row >= t_comp else 0.0
        for _ in range(dec):
            if noisy:
                nfx = sigma[0] * np.random.standard_normal()  # noqa: NPY002 (numba: own state)
                nfy = sigma[1] * np.random.standard_normal()  # noqa: NPY002 (numba: own state)
                npx = sigma[2] * np.random.standard_normal()  # noqa: NPY002 (numba: own state)
                npy = sigma[3] * np.random.standard_normal()  # noqa: NPY002 (numba: own state)
            xm = gx * s[0] + npx
            ym = gy * s[2] + npy
            if full > 0.0:
                xm = min(max(np.round(xm), -full), full - 1.0)
                ym = min(max(np.round(ym), -full), full - 1.0)
            a = 2.0 * np.pi * theta
            ar = 2.0 * np.pi * theta_r
            s0, c0 = math.sin(a + phi0), math.cos(a + phi0)
            s1, c1 = math.sin(a + trim), math.cos(a + trim)
            cr0 = math.cos(ar + phi0)
            sr1 = math.sin(ar + trim)
            v[0], v[1], v[2], v[3] = xm * s0, xm * c0, ym * s0, ym * c0
            vr = xm * cr0
            for ch in range(4):
                x = v[ch]
                for i in range(ns):
                    y = sos[i, 0] * x + z[ch, i, 0]
                    z[ch, i, 0] = sos[i, 1] * x - sos[i, 4] * y + z[ch, i, 1]
                    z[ch, i, 1] = sos[i, 2] * x - sos[i, 5] * y
                    x = y
                dem[ch] = x
            x = vr
            for i in range(nr):
                y = sos_r[i, 0] * x + zr[i, 0]
                zr[i, 0] = sos_r[i, 1] * x - sos_r[i, 4] * y + zr[i, 1]
                zr[i, 1] = sos_r[i, 2] * x - sos_r[i, 5] * y
                x = y
            d_ref = x
            # DAC forces of this step into the delay line, then the plant.
            for t in range(L - 1, 0, -1):
                hist[t, 0] = hist[t - 1, 0]
                hist[t, 1] = hist[t - 1, 1]
            hist[0, 0] = kx * (a_d * s1 + ref_amp * sr1) + nfx
            hist[0, 1] = -ky * (v_rate * s1 + v_quad * c1) + nfy
            for r in range(4):
                acc = 0.0
                for c in range(4):
                    acc += Ad[r, c] * s[c]
                for t in range(L):
                    acc += G[t, r, 0] * hist[t, 0] + G[t, r, 1] * hist[t, 1]
                s_new[r] = acc
            for r in range(4):
                s[r] = s_new[r]
            theta += f * ts
            theta -= math.floor(theta)
            theta_r += (f + dfr) * ts
            theta_r -= math.floor(theta_r)
            k += 1
            if k % M == 0:  # controller update from this step's LPF outputs
                amp = math.hypot(dem[0], dem[1])
                err[0] = math.atan2(dem[0], -dem[1]) if amp > lock else 0.0
                err[1] = a_ref - amp
                err[2] = dem[2]
                err[3] = dem[3]
                err[4] = -gate * d_ref
                for i in range(5):
                    step = ki[i] * err[i]
                    pre = kp[i] * err[i] + integ[i]
                    held = (pre >= hi[i] and step > 0) or (pre <= lo[i] and step < 0)
                    if not held:
                        integ[i] += step
                    integ[i] = min(max(integ[i], lo[i]), hi[i])
                    u[i] = min(max(kp[i] * err[i] + integ[i], lo[i]), hi[i])
                f = fc + u[0]
                a_d, v_rate, v_quad, phi0 = u[1], u[2], u[3], u[4]
        out[n, 0] = f
        out[n, 1] = phi0
        out[n, 2] = a_d
        out[n, 3] = math.hypot(dem[0], dem[1])
        out[n, 4] = dem[0]
        out[n, 5] = dem[1]
        out[n, 6] = d_ref
        out[n, 7] = v_rate
        out[n, 8] = v_quad


REFERENCE_COLUMNS = (
    "drive_freq_hz",
    "comp_phase_rad",
    "drive_amplitude",
    "amplitude",
    "d_i",
    "d_q",
    "d_ref",
    "rate_out",
    "quad_out",
)

if numba is not None:
    _reference_loop_nb = numba.njit(cache=False, fastmath=False)(_reference_loop)


def noise_sigma(params, config):
    """The four per-step noise rms of `gyrojax.loop.run.step_noise` at T(0), as numpy."""
    from gyrojax.loop import effective_resonator
    from gyrojax.loop.plant import environment_temperature_c
    from gyrojax.noise import pickoff_sigma, thermomechanical_force_psd, white_sigma

    fs, nz, el = config.sample_rate_hz, params.noise, params.electronics
    t0 = environment_temperature_c(params.environment, 0.0)
    psd = nz.thermomechanical * thermomechanical_force_psd(effective_resonator(params, t0), t0)
    force = np.asarray(white_sigma(psd, fs), dtype=np.float64)
    pick = [
        float(el.adc_gain_x) * float(pickoff_sigma(nz.pickoff_x_m_rthz, fs)),
        float(el.adc_gain_y) * float(pickoff_sigma(nz.pickoff_y_m_rthz, fs)),
    ]
    return np.concatenate([force, pick])


def run_reference(params, config, use_numba=True):
    """The numba (or plain Python) closed loop; rows × `REFERENCE_COLUMNS`.

    With `config.noise` the four noises are drawn per step (`noise_sigma`; no delay
    drift): the same work as the noisy `gyrojax.loop`, other draws.
    """
    Ad, G, sos, sos_r, scalars = reference_inputs(params, config)
    sigma = noise_sigma(params, config) if config.noise else np.zeros(4)
    out = np.zeros((config.n_rows, len(REFERENCE_COLUMNS)))
    fn = _reference_loop_nb if (use_numba and numba is not None) else _reference_loop
    fn(
        config.n_rows,
        config.decimation,
        config.control_decimation,
        config.sample_period_s,
        Ad,
        G,
        sos,
        sos_r,
        scalars,
        out,
        sigma,
    )
    return out


# --- timing --------------------------------------------------------------------------


def _best(fn, repeat):
    """The median wall time of `repeat` calls (robust on a shared machine)."""
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return float(np.median(times))


NOISY = "jax, 1 trajectory, noise on (splitmix)"
ONE_BLOCK = f"{NOISY}, one block per iteration"


def unroll_breakeven(single, params, config, key, times, steps, repeat):
    """Compile seconds of `config`'s program at one block per iteration and at
    `BLOCK_UNROLL` (fresh programs: the run length moved by a row each time), seconds per
    step from the alternated `times`, and the run length where the two costs meet."""
    from gyrojax.loop.run import BLOCK_UNROLL

    compile_s = {1: [], BLOCK_UNROLL: []}
    row_s = config.decimation * config.sample_period_s
    for i in range(repeat):
        cfg = config.with_(duration_s=config.duration_s + (i + 1) * row_s)
        for u in compile_s:
            t = time.perf_counter()
            single.lower(params, cfg, key, block_unroll=u).compile()
            compile_s[u].append(time.perf_counter() - t)
    per_step = {
        1: float(np.median(times[ONE_BLOCK])) / steps,
        BLOCK_UNROLL: float(np.median(times[NOISY])) / steps,
    }
    rows = {u: (float(np.median(compile_s[u])), per_step[u]) for u in compile_s}
    extra = rows[BLOCK_UNROLL][0] - rows[1][0]
    saved = per_step[1] - per_step[BLOCK_UNROLL]
    return {"rows": rows, "steps": extra / saved if saved > 0 else math.inf}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=2.0, help="simulated time per run")
    ap.add_argument("--batches", default="8,64", help="vmap batch sizes")
    ap.add_argument("--repeat", type=int, default=3, help="median of N")
    ap.add_argument(
        "--out",
        type=Path,
        default=Path(__file__).resolve().parent / "results" / "closed_loop.md",
        help="markdown table written here (atomically)",
    )
    args = ap.parse_args(argv)
    load_before = os.getloadavg()

    import jax

    from gyrojax.calibration import paper_params
    from gyrojax.loop import LoopConfig, run_closed_loop, with_drive_mode
    from gyrojax.loop.run import BLOCK_UNROLL, UNROLL_MIN_STEPS

    cfg = LoopConfig(duration_s=args.seconds, noise=False, compensation=True)
    params = paper_params(cfg)
    steps = cfg.n_steps
    problem = (
        f"closed loop of the paper-calibrated gyro (`gyrojax.calibration.paper_params`), "
        f"{args.seconds:g} s at {cfg.sample_rate_hz:g} Hz = {steps} steps, control block "
        f"M = {cfg.control_decimation}, compensator on, noise off unless stated"
    )
    print(problem, flush=True)

    key = jax.random.PRNGKey(0)
    single = jax.jit(run_closed_loop, static_argnums=1, static_argnames="block_unroll")

    # The single trajectories run in the layout of a long run (the block scan unrolled by
    # `BLOCK_UNROLL`, the default from `UNROLL_MIN_STEPS` steps on): the rate per step
    # does not depend on the length once compiled. A shorter run's default (one block per
    # iteration) is timed beside it, and the break-even length after the table.
    def jax_run(c, unroll=BLOCK_UNROLL):
        return lambda: jax.block_until_ready(single(params, c, key, block_unroll=unroll))

    # One trajectory: every run alternated call by call, so that a shared machine's load
    # falls on all alike (the ratios against numba are the targets'). Noise on: the
    # default generator, the one before it, the plant re-discretised every
    # `plant_update_rows` rows (temperature, delay drift), numba with the same four draws.
    noisy = cfg.with_(noise=True, noise_generator="splitmix")
    singles = {
        "jax, 1 trajectory": jax_run(cfg),
        NOISY: jax_run(noisy),
        ONE_BLOCK: jax_run(noisy, unroll=1),
        "jax, 1 trajectory, noise on (threefry)": jax_run(noisy.with_(noise_generator="threefry")),
        "jax, 1 trajectory, noise on, time-varying plant": jax_run(
            noisy.with_(time_varying_plant=True)
        ),
    }
    if numba is not None:
        run_reference(params, LoopConfig(duration_s=0.01, noise=False))  # compile
        singles["numba, 1 trajectory"] = lambda: run_reference(params, cfg)
        singles["numba, 1 trajectory, noise on"] = lambda: run_reference(params, noisy)
    for call in singles.values():
        call()  # compile
    times = {name: [] for name in singles}
    for _ in range(args.repeat):
        for name, call in singles.items():
            times[name].append(_best(call, 1))
    rate = {name: steps / float(np.median(t)) for name, t in times.items()}
    numba_rate = rate.get("numba, 1 trajectory", math.nan)
    numba_noisy = rate.get("numba, 1 trajectory, noise on", math.nan)
    order = ["numba, 1 trajectory", "jax, 1 trajectory"]
    rows = [(name, rate[name], rate[name]) for name in order if name in rate]

    # Batches vary the device as a posterior-predictive check does: draws of (f_x, Q, τ),
    # so every trajectory differs (a vmap over unused keys would be computed once).
    rng = np.random.default_rng(0)
    for b in [int(x) for x in args.batches.split(",") if x]:
        draws = (
            float(params.resonator.fx_hz) + 0.01 * rng.standard_normal(b),
            float(params.resonator.Qx) * (1.0 + 0.01 * rng.standard_normal(b)),
            float(params.electronics.loop_delay_s) * (1.0 + 0.01 * rng.standard_normal(b)),
        )
        fb = jax.jit(
            jax.vmap(
                lambda f, q, tau: run_closed_loop(with_drive_mode(params, f, q, tau), cfg, key)
            )
        )
        jax.block_until_ready(fb(*draws))
        t = _best(lambda fb=fb, d=draws: jax.block_until_ready(fb(*d)), args.repeat)
        rows.append((f"jax, vmap batch {b} (f_x, Q, τ draws)", steps / t, b * steps / t))
    rows += [(name, rate[name], rate[name]) for name in singles if name not in order]
    breakeven = unroll_breakeven(single, params, noisy, key, times, steps, args.repeat)

    lines = [
        "# Closed-loop step rate (`benchmarks/bench_closed_loop.py`)",
        "",
        f"Generated by `python benchmarks/bench_closed_loop.py --seconds {args.seconds:g} "
        f"--batches {args.batches} --repeat {args.repeat}`.",
        "",
        f"- machine: {platform.machine()}, {os.cpu_count()} CPUs; Python "
        f"{platform.python_version()}, jax {jax.__version__} ({jax.devices()[0].platform}), "
        f"numba {numba.__version__ if numba is not None else 'not installed'}",
        f"- load average before / after: {load_before[0]:.1f} / {os.getloadavg()[0]:.1f} "
        "(on a shared machine compare the ratios, measured in this run, not the rates)",
        f"- problem: {problem}; medians of {args.repeat} calls after a compiling call; "
        "batches `vmap` over draws of (f_x, Q, τ), so every trajectory differs",
        "- numba: the per-sample loop of the same model (`tests/test_loop_reference.py` "
        "checks that the two agree); with noise it draws the same four Gaussians per step; "
        "the one-trajectory runs alternated call by call",
        "",
        "| run | steps/s per trajectory | total steps/s | vs numba | vs numba, noise on |",
        "|---|---|---|---|---|",
    ]
    for name, per, total in rows:
        ratio = per / numba_rate if numba_rate == numba_rate else math.nan
        ratio_n = per / numba_noisy if numba_noisy == numba_noisy else math.nan
        lines.append(
            f"| {name} | {per / 1e6:.2f} M | {total / 1e6:.2f} M | {ratio:.2f} | {ratio_n:.2f} |"
        )
    lines += [
        "",
        f"Single trajectories: the block scan unrolled by {BLOCK_UNROLL} (the default for "
        f"runs of at least `UNROLL_MIN_STEPS` = {UNROLL_MIN_STEPS:,} steps), except the "
        "row marked one block per iteration (the default for shorter runs).",
        "",
        "Unrolled block scan, noise on (`gyrojax.loop.run.UNROLL_MIN_STEPS`): compilation "
        f"(trace, lower, XLA) of the one-trajectory program, median of {args.repeat} "
        "fresh compilations alternated, and the break-even run length, the extra "
        "compilation over the time each step saves (from the alternated timings above):",
        "",
        "| blocks per iteration | compile (s) | µs per step |",
        "|---|---|---|",
        *(f"| {u} | {c:.2f} | {1e6 * t:.4f} |" for u, (c, t) in breakeven["rows"].items()),
        "",
        f"Break-even: {breakeven['steps'] / 1e6:.1f} M steps "
        f"({breakeven['steps'] / noisy.sample_rate_hz:.0f} s at "
        f"{noisy.sample_rate_hz:g} Hz).",
    ]
    text = "\n".join(lines) + "\n"
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_name(args.out.name + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(args.out)
    sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
