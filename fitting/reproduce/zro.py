r"""Figs. 16 and 17: zero-rate output, bias stability and Allan deviation, simulated.

Records of the `zro` scenario (zero rate at 25 °C, noise and warm-up on) without
and with compensation, streamed in resumable chunks (`fitting.reproduce.stream`) and
kept as 0.1 s means. The ZRO is the record's mean; the bias stability the standard
deviation of its 1 s means (the paper logged at 1 Hz); the ARW and the bias instability
are read off the overlapping Allan deviation by `gyrojax.allan` (−½ line at τ = 1 s;
minimum / 0.664), never from Eq. 17.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from gyrojax import allan, calibration, scenario
from gyrojax.calibration import WARMUP_TIME_S, paper_warmup_c
from gyrojax.noise import DPH_PER_DPS, warmup_bias_stability, warmup_rate_means
from gyrojax.scenario import build_scenario

from . import published as P
from .results import ExperimentResult, Row
from .sizes import Sizes
from .stream import streamed_run

CAL_ZRO = "Fig. 16: couplings k, d solved from Eq. 17 for −0.71 → −0.21 °/s"
CAL_WARMUP = (
    "Fig. 16: warm-up amplitude solved for the raw bias stability 23.3 °/h through Fig. 18's "
    "−0.009 °/s/°C (τ_w chosen)"
)
ARW_REGION_MAX_S = 3.0
"""An automatic −½ region must reach down to this τ to be read as the ARW at 1 s."""
CAL_ARW = "Fig. 17: pick-off noise chosen so the noise budget is 0.77 °/h/√Hz"


def closed_form(compensation: bool) -> dict:
    """The warm-up's and the white noise's closed forms for the `zro` record (°/h).

    Bias stability: `gyrojax.noise.warmup_bias_stability`; Allan: white $N^2/\tau$ plus
    `warmup_allan_variance`; the bias instability is its minimum / 0.664.
    """
    tempco = P.ZRO_TEMPCO_COMPENSATED_DPS_PER_C if compensation else P.ZRO_TEMPCO_RAW_DPS_PER_C
    warmup_c = paper_warmup_c()
    start, record = calibration.ZRO_WARMUP_S, calibration.ZRO_RECORD_S
    amp = warmup_c * abs(tempco) * DPH_PER_DPS
    n = calibration.PAPER_ARW_DPH_RTHZ
    bs = warmup_bias_stability(amp, WARMUP_TIME_S, start, record, P.ZRO_SAMPLE_S, n)
    taus = np.logspace(-1, np.log10(record / 4.0), 400)
    avar = calibration.zro_allan_variance(taus, tempco)
    i = int(np.argmin(avar))
    shift = warmup_rate_means(warmup_c * tempco, WARMUP_TIME_S, start, record, record)
    return {
        "bs_dph": bs,
        "bi_dph": float(np.sqrt(avar[i])) / 0.664,
        "bi_tau_s": float(taus[i]),
        "zro_shift_dps": float(shift[0]),
    }


def _dec(x, n):
    x = np.asarray(x, dtype=float)
    m = x.size // n * n
    return x[:m].reshape(-1, n).mean(axis=1)


# --- Figs. 16 and 17: zero-rate output, bias stability, Allan deviation ------------------


def _zro_record(sizes, seed, compensation, folder, progress, on_chunk, label):
    sc = build_scenario(
        "zro", duration_s=sizes.zro_warmup_s + sizes.zro_record_s, compensation=compensation
    )
    run = streamed_run(
        sc.params,
        sc.config,
        seed,
        folder,
        channels=("rate_dps",),
        bin_s=0.1,
        chunk_s=sizes.chunk_s,
        progress=progress,
        desc=label,
        on_chunk=on_chunk,
    )
    rate = run.bins["rate_dps"][int(round(sizes.zro_warmup_s / run.bin_s)) :]
    dph = rate * 3600.0
    one_s = _dec(dph, int(round(P.ZRO_SAMPLE_S / run.bin_s)))
    out = {
        "zro_dps": float(rate.mean()),
        "bs_dph": float(np.std(one_s, ddof=1)),
        "one_s_dph": one_s,
        "arw": None,
        "bi": None,
        "arw_note": "",
        "bi_note": "",
    }
    adev = allan.overlapping_adev(dph, 1.0 / run.bin_s)
    out["taus"], out["adev"] = adev.taus, adev.adev
    out["adev_lo"], out["adev_hi"] = adev.lo, adev.hi
    arw = None
    try:
        arw = allan.angle_random_walk(adev, rate_unit="deg/h")
    except ValueError:
        pass
    if arw is not None and arw.fit_taus.min() <= ARW_REGION_MAX_S:
        out["arw"] = arw.density
        lo, hi = float(arw.fit_taus.min()), float(arw.fit_taus.max())
        out["arw_note"] = f"; −½ region found at τ = {lo:.2g}-{hi:.2g} s"
    else:
        # No run of slope -1/2 near τ = 1 s: read the -1/2 line through σ(1 s) itself.
        t1 = float(adev.taus[np.argmin(np.abs(np.log(adev.taus)))])
        out["arw"] = allan.angle_random_walk(adev, rate_unit="deg/h", fit_range=(t1, t1)).density
        out["arw_note"] = f"; no −½ region near 1 s, so this is σ({t1:g} s)·√τ"
    try:
        bi = allan.bias_instability(adev, rate_unit="deg/h")
        if bi.tau_s <= adev.taus[0]:
            out["bi_note"] = (
                f"; not read: the minimum is at the curve's short end (τ = {bi.tau_s:g} s, "
                "where the loops' bandwidth flattens it), not a floor"
            )
        else:
            out["bi"] = bi.value
            out["bi_note"] = f"; minimum at τ = {bi.tau_s:.3g} s"
    except ValueError as e:
        out["bi_note"] = f"; not read: {e}"
    return out


def fig16_17_zro(
    sizes: Sizes, seed: int = 0, folder=None, *, progress: bool = False, on_chunk=None
) -> ExperimentResult:
    """Zero-rate records without and with compensation (`zro` scenario, noise and the
    warm-up on), streamed in resumable chunks under `folder`: the ZRO, the bias stability
    (std of the 1 s means over the record, the paper's 1 Hz logging) and, through
    `gyrojax.allan`, the ARW and the bias instability (Allan minimum / 0.664)."""
    t0 = time.perf_counter()
    folder = Path(folder) if folder is not None else None
    if folder is None:
        import tempfile

        folder = Path(tempfile.mkdtemp(prefix="gyrojax-zro-"))
    raw = _zro_record(sizes, seed, False, folder / "raw", progress, on_chunk, "ZRO raw")
    comp = [
        _zro_record(
            sizes,
            seed + i,
            True,
            folder / f"compensated-{i}",
            progress,
            on_chunk,
            f"ZRO compensated {i + 1}/{sizes.zro_compensated_runs}",
        )
        for i in range(sizes.zro_compensated_runs)
    ]

    def mean(key):
        vals = [c[key] for c in comp if c[key] is not None]
        return float(np.mean(vals)) if vals else None

    rec = f"{sizes.zro_record_s:g} s record after {sizes.zro_warmup_s:g} s of settling"
    n = len(comp)
    avg = f"mean of {n} compensated runs" if n > 1 else "one compensated run"
    short = ""
    if sizes.zro_record_s < P.ZRO_RECORD_S:
        short = (
            f"; the record is {sizes.zro_record_s:g} s, not the paper's 3600 s: the warm-up "
            "moves less in it, so the std and the Allan floor are not the hour's"
        )
    cf_raw, cf_comp = closed_form(False), closed_form(True)
    warm = f"{paper_warmup_c():.2f} K, τ_w = {WARMUP_TIME_S:g} s"

    def note(key):  # a compensated row's note: the compensated runs' own
        return next((c[key] for c in comp if c[key]), "")

    def bi_note(cf, which):
        return (
            f"Allan minimum / 0.664 (IEEE 952); {which}: the white noise meeting the warm-up "
            f"trend, closed form {cf['bi_dph']:.3g} °/h at τ = {cf['bi_tau_s']:.2g} s (full "
            "hour); no flicker term (B = 0): the trend alone already reaches Fig. 17's floor"
        )

    rows = [
        Row(
            "Fig. 16",
            "ZRO without compensation",
            P.ZRO_RAW_DPS,
            raw["zro_dps"],
            "deg/s",
            CAL_ZRO,
            f"{rec}; the warm-up moves the hour's mean by {cf_raw['zro_shift_dps']:+.3f} °/s",
        ),
        Row(
            "Fig. 16",
            "ZRO with compensation",
            P.ZRO_COMPENSATED_DPS,
            mean("zro_dps"),
            "deg/s",
            CAL_ZRO,
            f"{avg}; the warm-up moves the hour's mean by {cf_comp['zro_shift_dps']:+.3f} °/s",
        ),
        Row(
            "Fig. 16",
            "bias stability without compensation (1 s means)",
            P.BIAS_STABILITY_RAW_DPH,
            raw["bs_dph"],
            "deg/h",
            CAL_WARMUP,
            f"std of the 1 s means; warm-up {warm} (closed form {cf_raw['bs_dph']:.3g} °/h)"
            + short,
        ),
        Row(
            "Fig. 16",
            "bias stability with compensation (1 s means)",
            P.BIAS_STABILITY_COMPENSATED_DPH,
            mean("bs_dph"),
            "deg/h",
            None,
            f"{avg}; the same warm-up through Fig. 18's −0.003 °/s/°C (closed form "
            f"{cf_comp['bs_dph']:.3g} °/h): the tempcos' ratio is 3, Fig. 16's 4.5" + short,
        ),
        Row(
            "Fig. 17",
            "ARW without compensation",
            P.ARW_RAW_DPH_RTHZ,
            raw["arw"],
            "deg/h/rtHz",
            CAL_ARW,
            "−½ line of the overlapping ADEV at τ = 1 s (FTR crossover "
            f"{scenario.ZRO_FTR_CROSSOVER_HZ:g} Hz, 0.1 s means)" + raw["arw_note"],
        ),
        Row(
            "Fig. 17",
            "ARW with compensation",
            P.ARW_COMPENSATED_DPH_RTHZ,
            mean("arw"),
            "deg/h/rtHz",
            None,
            "the simulated tone adds no noise of its own" + note("arw_note"),
        ),
        Row(
            "Fig. 17",
            "bias instability without compensation",
            P.BIAS_INSTABILITY_RAW_DPH,
            raw["bi"],
            "deg/h",
            None,
            bi_note(cf_raw, "raw") + raw["bi_note"],
        ),
        Row(
            "Fig. 17",
            "bias instability with compensation",
            P.BIAS_INSTABILITY_COMPENSATED_DPH,
            mean("bi"),
            "deg/h",
            None,
            bi_note(cf_comp, "compensated, the trend a third") + note("bi_note"),
        ),
    ]
    series = {
        "raw_one_s_dph": raw["one_s_dph"],
        "comp_one_s_dph": comp[0]["one_s_dph"],
        "raw_taus": raw["taus"],
        "raw_adev": raw["adev"],
        "comp_taus": comp[0]["taus"],
        "comp_adev": comp[0]["adev"],
        "raw_adev_lo": raw["adev_lo"],
        "raw_adev_hi": raw["adev_hi"],
        "comp_adev_lo": comp[0]["adev_lo"],
        "comp_adev_hi": comp[0]["adev_hi"],
    }
    settings = {
        "record_s": sizes.zro_record_s,
        "warmup_s": sizes.zro_warmup_s,
        "compensated_runs": n,
        "seed": seed,
        "bin_s": 0.1,
        "bias_stability_averaging_s": P.ZRO_SAMPLE_S,
        "compensated_zro_dps": [c["zro_dps"] for c in comp],
        "compensated_bs_dph": [c["bs_dph"] for c in comp],
    }
    return ExperimentResult(
        "zro", ("Fig. 16", "Fig. 17"), rows, series, settings, time.perf_counter() - t0
    )
