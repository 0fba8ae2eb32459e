r"""The paper's Sec. 5 experiments, one function per figure, on the simulated instrument.

Each function runs the simulated gyro of `gyrojax.scenario` the way the paper ran the
real one and returns an `ExperimentResult`: rows of paper value, simulated value, unit,
the figure a model constant was calibrated from (a match by construction, never a
prediction) and a note. Which constant is calibrated from which figure is docs/design.md
§9; everything else is a prediction, bias stability and instability read through
`gyrojax.allan`. The sweep experiment fits with `fitting`, imported when it runs (this
package is an application of the library, which never imports `fitting`).

Public names: one function per figure (`fig5_14_sweeps`, ..., `fig18_temperature`), the
table of them `EXPERIMENTS`, and `STREAMED`; the result type is `fitting.reproduce.results`.
"""

from __future__ import annotations

import time
from pathlib import Path

import jax
import numpy as np

from gyrojax import analytic
from gyrojax.calibration import paper_params
from gyrojax.loop import run_closed_loop
from gyrojax.params import DriveMode
from gyrojax.scenario import SCALE_FACTOR_RATES_DPS, SCALE_FACTOR_START_S, build_scenario
from gyrojax.stimulus import Stepped
from gyrojax.sweep import SweepConfig, paper_chirp_config

from . import published as P
from .results import ExperimentResult, Row
from .sizes import Sizes
from .stream import streamed_run
from .zro import fig16_17_zro

FS = 200_000.0
SWEEP_GAIN = 1e10
"""LSB per metre per code of the simulated sweeps (the bundled recordings'): not the
paper's, whose converter scale is not stated, so LSB values are on another scale."""
SWEEP_ADC_BITS = 20
SWEEP_NOISE_LSB = 3.0

CAL_DELAY = "Fig. 5: loop delay set to give φe = −5.56°"
CAL_TC = "Fig. 13: compensator T_c = 2.5 s chosen for ≈10 s settling"
CAL_SF = "Fig. 15: sense DAC gain chosen for 6537 LSB/(°/s) compensated"
CAL_TAU_T = "Fig. 18: dτ/dT = 10.3 ns/°C from the 0.78° span"
CAL_TEMPCO = "Fig. 18: coupling tempcos k', d' solved from both ZRO slopes"


def _dec(x, n):
    """Means over consecutive blocks of `n` (drops a ragged end)."""
    x = np.asarray(x, dtype=float)
    m = x.size // n * n
    return x[:m].reshape(-1, n).mean(axis=1)


def _fixed_point_deg() -> float:
    """The sampled chain's compensator fixed point φe(f_r) + ε at the locked drive."""
    dev = DriveMode.paper(FS)
    tau = float(dev.loop_delay_s)
    fd = float(analytic.locked_drive_frequency_for_delay_hz(P.paper.FX_HZ, P.paper.QX, tau, FS))
    return float(
        analytic.sampled_compensator_fixed_point_deg(fd, P.paper.REFERENCE_OFFSET_HZ, dev, FS)
    )


# --- Figs. 5 and 14: sweeps before and after compensation ------------------------------


def fig5_14_sweeps(sizes: Sizes, seed: int = 0, phi0_deg: float | None = None) -> ExperimentResult:
    """Open-loop sweeps of the drive mode with demodulation phase 0 and φ0.

    φe from the time-domain fit of a ±2 Hz chirp (`fitting.fit_sweep`, with its σ); the
    residual in-phase value D_I at the amplitude peak from a stepped sweep read at the
    end of each dwell (settled, as a steady-state response curve is), centred on f_x.
    `phi0_deg` is the compensator's setting (default: the sampled chain's fixed point,
    `analytic.sampled_compensator_fixed_point_deg`; the runner passes the Fig. 13 runs'
    settled mean when it has them).
    """
    from .. import fit_sweep

    t0 = time.perf_counter()
    source = "Fig. 13 runs (settled mean)" if phi0_deg is not None else "analytic fixed point"
    phi0 = _fixed_point_deg() if phi0_deg is None else float(phi0_deg)
    device = DriveMode.paper(FS, gain=SWEEP_GAIN)
    fits, steps = {}, {}
    fx = P.paper.FX_HZ
    half = sizes.stepped_span_hz
    stim = Stepped(fx - half, fx + half, sizes.stepped_step_hz, sizes.stepped_dwell_s, 1.0)
    from gyrojax.synthetic import synthesize_sweep

    for label, phase in (("before", 0.0), ("after", phi0)):
        chirp = paper_chirp_config(
            sizes.chirp_s, adc_bits=SWEEP_ADC_BITS, demod_phase_deg=phase, sample_rate_hz=FS
        )
        rec = synthesize_sweep(device, chirp, SWEEP_NOISE_LSB, seed=seed)
        fit = fit_sweep(rec)
        fits[label] = (fit.value("phase_delay_deg"), fit.std("phase_delay_deg"))
        cfg = SweepConfig(stim, FS, phase, 2, 20.0, 200, SWEEP_ADC_BITS)
        srec = synthesize_sweep(device, cfg, SWEEP_NOISE_LSB, seed=seed + 1)
        per = int(round(sizes.stepped_dwell_s * FS / 200))
        last = (np.arange(stim.n_levels) + 1) * per - 1
        di, dq = srec.d_i[last], srec.d_q[last]
        steps[label] = (stim.start_hz + np.arange(stim.n_levels) * stim.step_hz, di, dq)
    amp = {k: np.hypot(v[1], v[2]) for k, v in steps.items()}
    peak = {k: int(np.argmax(a)) for k, a in amp.items()}
    di_peak = {k: float(steps[k][1][peak[k]]) for k in steps}
    fall = 100.0 * (1.0 - abs(di_peak["after"]) / abs(di_peak["before"]))
    phi_e, phi_e_sd = fits["before"]
    resid, resid_sd = fits["after"][0] - phi0, fits["after"][1]
    ratio = {k: abs(di_peak[k]) / amp[k][peak[k]] for k in steps}
    rows = [
        Row(
            "Fig. 5",
            "φe from the sweep fit, demodulation phase 0",
            P.PHASE_DELAY_DEG,
            phi_e,
            "deg",
            CAL_DELAY,
            f"fitted ±{phi_e_sd:.1e}° (1σ) from a {sizes.chirp_s:g} s chirp",
        ),
        Row(
            "Fig. 14",
            "loop phase left after compensation (fit − φ0)",
            None,
            resid,
            "deg",
            None,
            f"φ0 = {phi0:.4f}° ({source}); fitted ±{resid_sd:.1e}°; the paper shows the "
            "curve, no number; the P-F method's ε at f_r and the delay's dispersion over "
            "80 Hz leave it",
        ),
        Row(
            "Fig. 14",
            "residual D_I at the amplitude peak, before",
            P.RESIDUAL_IN_PHASE_BEFORE_LSB,
            di_peak["before"],
            "LSB",
            None,
            f"|D_I|/|D| = {ratio['before']:.4f} (sin 5.56° = 0.0969); the LSB scale is the "
            "simulated converter's, not the paper's (not stated)",
        ),
        Row(
            "Fig. 14",
            "residual D_I at the amplitude peak, after",
            P.RESIDUAL_IN_PHASE_AFTER_LSB,
            di_peak["after"],
            "LSB",
            None,
            f"|D_I|/|D| = {ratio['after']:.2e}; same converter scale as the row above",
        ),
        Row(
            "Fig. 14",
            "fall of the residual D_I at the peak",
            P.RESIDUAL_IN_PHASE_FALL_PCT,
            fall,
            "%",
            None,
            "scale-free; the simulated loop is left with only ε and the dispersion "
            "(≈0.02-0.04°), the paper's with ≈0.1° (2000/100,000 LSB)",
        ),
    ]
    series = {
        "step_freq_hz": steps["before"][0],
        "step_amp_before": amp["before"],
        "step_di_before": steps["before"][1],
        "step_amp_after": amp["after"],
        "step_di_after": steps["after"][1],
    }
    settings = {
        "chirp_s": sizes.chirp_s,
        "stepped": f"{stim.n_levels} steps of {stim.step_hz:g} Hz, {stim.dwell_s:g} s each",
        "phi0_deg": phi0,
        "phi0_source": source,
        "adc_bits": SWEEP_ADC_BITS,
        "noise_lsb": SWEEP_NOISE_LSB,
        "seed": seed,
    }
    return ExperimentResult(
        "sweeps", ("Fig. 5", "Fig. 14"), rows, series, settings, time.perf_counter() - t0
    )


# --- Fig. 13: five runs of the compensator ---------------------------------------------


def fig13_compensation(sizes: Sizes, seed: int = 0) -> ExperimentResult:
    """Five seeded runs of the paper scenario (noise on), the compensator
    switched on at `compensation_on_s`; each read by `fitting.compare.online.online_reading`
    (settling time and settled φ0)."""
    from ..compare.online import online_reading

    t0 = time.perf_counter()
    sc = build_scenario("paper", duration_s=sizes.compensation_s)
    design = {
        "compensation_on_s": sizes.compensation_on_s,
        "compensator_time_constant_s": sizes.compensator_time_constant_s,
    }
    params = paper_params(sc.config, design=design)
    keys = jax.random.split(jax.random.PRNGKey(seed), sizes.compensation_seeds)
    tel = jax.jit(jax.vmap(lambda k: run_closed_loop(params, sc.config, k)))(keys)
    tel = jax.tree.map(np.asarray, tel)
    readings = [
        online_reading(
            tel.time_s[i], tel.comp_phase_deg[i], tel.drive_freq_hz[i], sizes.compensation_on_s
        )
        for i in range(sizes.compensation_seeds)
    ]
    settle = np.array([r.settling_time_s for r in readings])
    final = np.array([r.mean_deg for r in readings])
    rel = 100.0 * abs(final.mean() - P.PHASE_DELAY_DEG) / abs(P.PHASE_DELAY_DEG)
    n = len(final)
    rows = [
        Row(
            "Fig. 13",
            "settling time after switch-on",
            P.SETTLING_TIME_S,
            float(settle.mean()),
            "s",
            CAL_TC,
            f"mean of {n} runs ({settle.min():.1f}-{settle.max():.1f} s); "
            "settled: inside max(2 % of the move, 4σ)",
        ),
        Row(
            "Fig. 13",
            f"spread of the {n} settled φ0 (max − min)",
            P.SETTLED_SPREAD_DEG,
            float(np.ptp(final)),
            "deg",
            None,
            'paper: "within 0.1°"; from the white noise alone over '
            f"{sizes.compensation_s:g} s runs (no delay drift: Fig. 17 bounds it to ≲1 ns)",
        ),
        Row(
            "Fig. 13",
            "settled φ0 (mean of the runs)",
            P.PHASE_DELAY_DEG,
            float(final.mean()),
            "deg",
            None,
            "the method settles at φe(f_r) + ε, not φe(f_x) (docs/design.md §4)",
        ),
        Row(
            "Fig. 13",
            "|settled φ0 − sweep φe| / |φe|",
            P.SETTLED_VS_SWEEP_PCT,
            rel,
            "%",
            None,
            'paper: "within 0.2 %"; ε = +0.153° at f_r against −0.129° of delay '
            "dispersion over 80 Hz leaves +0.024° (0.43 %)",
        ),
    ]
    series = {"time_s": _dec(tel.time_s[0], 100)}
    for i in range(n):
        series[f"phi0_deg_{i}"] = _dec(tel.comp_phase_deg[i], 100)
    settings = {
        "duration_s": sizes.compensation_s,
        "switch_on_s": sizes.compensation_on_s,
        "T_c_s": sizes.compensator_time_constant_s,
        "runs": n,
        "seed": seed,
        "settled_phi0_deg": final.tolist(),
        "settling_time_s": settle.tolist(),
    }
    return ExperimentResult(
        "compensation", ("Fig. 13",), rows, series, settings, time.perf_counter() - t0
    )


# --- Fig. 15: scale factor --------------------------------------------------------------


def _nonlinearity(rates, out, limit):
    """Least-squares line over |Ω| ≤ `limit` (zero included): |slope| and the largest
    residual over the full-scale output |slope|·limit, in ppm."""
    sel = np.abs(rates) <= limit + 1e-9
    k, b = np.polyfit(rates[sel], out[sel], 1)
    resid = out - (k * rates + b)
    return abs(k), float(np.max(np.abs(resid[sel])) / (abs(k) * limit) * 1e6), resid


def fig15_scale_factor(
    sizes: Sizes, seed: int = 0, folder=None, *, progress: bool = False, on_chunk=None
) -> ExperimentResult:
    """The rate table 0, ±0.1 … ±200 °/s (`scale-factor-settled`, noise on) without and
    with compensation; each rate's output is the mean of the second half of its dwell."""
    t0 = time.perf_counter()
    folder = Path(folder) if folder is not None else None
    if folder is None:
        import tempfile

        folder = Path(tempfile.mkdtemp(prefix="gyrojax-sf-"))
    n_rates = 2 * len(SCALE_FACTOR_RATES_DPS)
    duration = SCALE_FACTOR_START_S + n_rates * sizes.scale_factor_dwell_s
    res = {}
    for label, comp in (("raw", False), ("comp", True)):
        sc = build_scenario("scale-factor-settled", duration_s=duration, compensation=comp)
        run = streamed_run(
            sc.params,
            sc.config,
            seed,
            folder / label,
            channels=("rate_out", "input_rate_dps"),
            bin_s=0.1,
            chunk_s=sizes.chunk_s,
            progress=progress,
            desc=f"scale factor {label}",
            on_chunk=on_chunk,
        )
        t = run.bins["time_s"]
        rates, outs = [], []
        dwell = sizes.scale_factor_dwell_s
        # (start, end) of each reading: the zero rate's over the last half of the start
        # (after lock and compensator settling), each rate's over the second half of its dwell.
        windows = [(0.5 * SCALE_FACTOR_START_S, SCALE_FACTOR_START_S)] + [
            (SCALE_FACTOR_START_S + (i + 0.5) * dwell, SCALE_FACTOR_START_S + (i + 1) * dwell)
            for i in range(n_rates)
        ]
        for lo, hi in windows:
            w = (t > lo) & (t < hi)
            rates.append(float(np.median(run.bins["input_rate_dps"][w])))
            outs.append(float(run.bins["rate_out"][w].mean()))
        res[label] = (np.array(rates), np.array(outs))
    fig = {}
    for label, (rates, outs) in res.items():
        sf, nl50, resid = _nonlinearity(rates, outs, 50.0)
        _, nl200, resid200 = _nonlinearity(rates, outs, 200.0)
        fig[label] = (sf, nl50, nl200, resid200 / (sf * 200.0) * 1e6)
    dwell = f"{sizes.scale_factor_dwell_s:g} s dwells, second half averaged"
    nl_note = (
        "max |residual| of the least-squares line over the full-scale output; the "
        "simulated loop is linear (noise-free: 4.9 ppm within ±50 °/s, 1.5 within ±200), "
        "this is the dwell means' noise (≈2 ppm of ±50 °/s per 5 s mean) and settling; "
        "the paper's converters' nonlinearity is not modelled (docs/design.md §9)"
    )
    rows = [
        Row(
            "Fig. 15",
            "scale factor without compensation",
            P.SCALE_FACTOR_RAW,
            fig["raw"][0],
            "LSB/(deg/s)",
            None,
            "Eq. 17 gives the compensated value × cos 5.56° (0.9953): "
            "the paper's 2.3 % drop is more than the lock phase explains",
        ),
        Row(
            "Fig. 15",
            "scale factor with compensation",
            P.SCALE_FACTOR_COMPENSATED,
            fig["comp"][0],
            "LSB/(deg/s)",
            CAL_SF,
            dwell,
        ),
        Row(
            "Fig. 15",
            "nonlinearity within ±50 °/s, without",
            P.NONLINEARITY_50_RAW_PPM,
            fig["raw"][1],
            "ppm",
            None,
            nl_note,
        ),
        Row(
            "Fig. 15",
            "nonlinearity within ±50 °/s, with",
            P.NONLINEARITY_50_COMPENSATED_PPM,
            fig["comp"][1],
            "ppm",
            None,
            nl_note,
        ),
        Row(
            "Fig. 15",
            "nonlinearity within ±200 °/s, without",
            P.NONLINEARITY_200_RAW_PPM,
            fig["raw"][2],
            "ppm",
            None,
            nl_note,
        ),
        Row(
            "Fig. 15",
            "nonlinearity within ±200 °/s, with",
            P.NONLINEARITY_200_COMPENSATED_PPM,
            fig["comp"][2],
            "ppm",
            None,
            "the paper's rise is the reference tone leaking through its LPF at high rates: "
            "in the model that leak is an 80 Hz line of 1.9e-7·Ω, linear and of zero mean, "
            "so it adds nothing; " + nl_note,
        ),
    ]
    series = {
        "rates_dps": res["raw"][0],
        "raw_out": res["raw"][1],
        "comp_out": res["comp"][1],
        "raw_resid_ppm": fig["raw"][3],
        "comp_resid_ppm": fig["comp"][3],
    }
    settings = {
        "dwell_s": sizes.scale_factor_dwell_s,
        "duration_s": duration,
        "seed": seed,
        "nonlinearity": "max |residual| / (|K| x limit), least squares over |rate| <= limit",
    }
    return ExperimentResult(
        "scale-factor", ("Fig. 15",), rows, series, settings, time.perf_counter() - t0
    )


# --- Fig. 18: temperature ----------------------------------------------------------------


def fig18_temperature(
    sizes: Sizes, seed: int = 0, folder=None, *, progress: bool = False, on_chunk=None
) -> ExperimentResult:
    """The −20 → 40 °C ramp (`temperature` scenario, noise on) without and with
    compensation: the compensation phase's change (a line of φ0 against T over the
    ramp, × 60 °C) and the ZRO's temperature slopes."""
    t0 = time.perf_counter()
    folder = Path(folder) if folder is not None else None
    if folder is None:
        import tempfile

        folder = Path(tempfile.mkdtemp(prefix="gyrojax-temp-"))
    chans = ("rate_dps", "comp_phase_deg", "temperature_c", "drive_freq_hz")
    out = {}
    start = min(10.0, 0.2 * sizes.temperature_s)
    for label, comp in (("raw", False), ("comp", True)):
        sc = build_scenario("temperature", duration_s=sizes.temperature_s, compensation=comp)
        run = streamed_run(
            sc.params,
            sc.config,
            seed,
            folder / label,
            channels=chans,
            bin_s=0.1,
            chunk_s=sizes.chunk_s,
            progress=progress,
            desc=f"temperature {label}",
            on_chunk=on_chunk,
        )
        b = {k: _dec(v, 10) for k, v in run.bins.items()}  # 1 s means, as logged
        ramp = b["time_s"] > start + 0.05 * (sizes.temperature_s - start)
        fit = {
            k: float(np.polyfit(b["temperature_c"][ramp], b[k][ramp], 1)[0])
            for k in ("rate_dps", "comp_phase_deg", "drive_freq_hz")
        }
        out[label] = (b, fit)
    span = out["comp"][1]["comp_phase_deg"] * 60.0
    dfd = out["comp"][1]["drive_freq_hz"] * 60.0
    ramp = (
        f"{sizes.temperature_s:g} s run, ramp after {start:g} s (the incubator's hours compressed)"
    )
    rows = [
        Row(
            "Fig. 18",
            "compensation phase change, −20 → 40 °C",
            P.COMP_PHASE_SPAN_DEG,
            abs(span),
            "deg",
            CAL_TAU_T,
            f"slope of φ0 against T × 60 °C; {ramp}",
        ),
        Row(
            "Fig. 18",
            "ZRO temperature sensitivity without compensation",
            P.ZRO_TEMPCO_RAW_DPS_PER_C,
            out["raw"][1]["rate_dps"],
            "deg/s/degC",
            CAL_TEMPCO,
            "slope of the 1 s ZRO against T over the ramp; a compressed ramp reads low (a "
            "120 s ramp by 10-18 %, a 600 s one by 1-3 %), the drive PLL lagging the "
            "resonance that moves at −30 ppm/°C (the 120 s ramp's ZRO sits ≈+0.06 °/s off "
            "its static value): a dynamic effect of the compressed ramp",
        ),
        Row(
            "Fig. 18",
            "ZRO temperature sensitivity with compensation",
            P.ZRO_TEMPCO_COMPENSATED_DPS_PER_C,
            out["comp"][1]["rate_dps"],
            "deg/s/degC",
            CAL_TEMPCO,
            "the in-phase damping's drift d', which φ0 cannot remove; as the row above",
        ),
        Row(
            "Fig. 18",
            "drive frequency change, −20 → 40 °C",
            "trace only",
            dfd,
            "Hz",
            None,
            "from the assumed silicon −30 ppm/°C (not from the paper) and the lock phase",
        ),
    ]
    series = {}
    for label, (b, _) in out.items():
        series[f"{label}_temperature_c"] = b["temperature_c"]
        series[f"{label}_rate_dps"] = b["rate_dps"]
        series[f"{label}_phi0_deg"] = b["comp_phase_deg"]
        series[f"{label}_drive_freq_hz"] = b["drive_freq_hz"]
    series["time_s"] = out["raw"][0]["time_s"]
    settings = {"duration_s": sizes.temperature_s, "ramp_start_s": start, "seed": seed}
    return ExperimentResult(
        "temperature", ("Fig. 18",), rows, series, settings, time.perf_counter() - t0
    )


EXPERIMENTS = {
    "sweeps": fig5_14_sweeps,
    "compensation": fig13_compensation,
    "zro": fig16_17_zro,
    "scale-factor": fig15_scale_factor,
    "temperature": fig18_temperature,
}
"""Experiment name -> function, in the order the table lists them."""

STREAMED = ("zro", "scale-factor", "temperature")
"""Experiments that stream their runs in resumable chunks (take `folder`, `progress`)."""
