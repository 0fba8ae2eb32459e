r"""The paper-calibrated default instrument: the device, converters, noise and thermal model.

The device is Table 1 of the paper. What the paper does not state (couplings, converter
gains, noise, temperature coefficients, the switch-on warm-up) is chosen so that the
simulated gyro lands near its measured figures, each value with its reason beside it, and
derived values are computed from the figures by the closed forms of `gyrojax.analytic`,
so changing a target changes them consistently.

Public names: `paper_calibration`, `Calibration`, `paper_params`, `paper_resonator`,
`paper_electronics`, `paper_thermal`, `paper_noise`, `predicted_arw_dph_rthz`,
`constant_environment`, `paper_warmup_c`, `zro_allan_variance`,
`delay_drift_allan_bound_s`. The named runs built on it are `gyrojax.scenario`.

docs/design.md §9 (what is calibrated from which figure).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import (
    _x64,  # noqa: F401
    paper,
)
from .analytic import compensator_fixed_point_deg, locked_drive_frequency_for_delay_hz
from .loop import (
    DEG,
    Electronics,
    Environment,
    LoopConfig,
    LoopParams,
    NoiseParams,
    Thermal,
    design_controller,
)
from .noise import DPH_PER_DPS, thermomechanical_force_psd, warmup_bias_stability
from .params import (
    PAPER_AX_M,
    PAPER_FX_HZ,
    PAPER_FY_HZ,
    PAPER_MASS_KG,
    PAPER_PHASE_DELAY_DEG,
    PAPER_QX,
    PAPER_QY,
    Resonator,
    loop_delay_from_phase,
    phase_delay_deg,
)

DPS_TO_RAD = np.pi / 180.0

# --- the paper's figures the defaults are calibrated to (docs/design.md §9; `gyrojax.paper`)
PAPER_ZRO_RAW_DPS = paper.ZRO_RAW_DPS
PAPER_ZRO_COMPENSATED_DPS = paper.ZRO_COMPENSATED_DPS
PAPER_ZRO_TEMPCO_RAW_DPS_PER_C = paper.ZRO_TEMPCO_RAW_DPS_PER_C
PAPER_ZRO_TEMPCO_COMPENSATED_DPS_PER_C = paper.ZRO_TEMPCO_COMPENSATED_DPS_PER_C
PAPER_COMP_PHASE_SPAN_DEG = paper.COMP_PHASE_SPAN_DEG
PAPER_ARW_DPH_RTHZ = paper.ARW_DPH_RTHZ
PAPER_SCALE_FACTOR_CODE_PER_DPS = paper.SCALE_FACTOR_CODE_PER_DPS
PAPER_REFERENCE_OFFSET_HZ = paper.REFERENCE_OFFSET_HZ
REFERENCE_TEMPERATURE_C = 25.0

# --- converters (not in the paper; chosen, see each) --------------------------------
ADC_BITS = 16
ADC_GAIN_X_LSB_PER_M = 2.0 ** (ADC_BITS - 2) / PAPER_AX_M
"""5 µm of drive motion is half the 16-bit range (16384 LSB): headroom for startup."""
ADC_GAIN_Y_LSB_PER_M = 10.0 * ADC_GAIN_X_LSB_PER_M
"""The sense pick-off has 10× the gain: its LSB (3.1e-11 m) is comparable to the pick-off
noise per sample (2.6e-11 m rms at 200 kHz), so the held-at-zero sense channel is
dithered (no dead band in the FTR) and the ADC's rounding is white, 0.15 °/h/√Hz of the
0.77 total (`predicted_arw_dph_rthz`)."""
DAC_GAIN_X = 3.0
"""Drive force per unit mass per code (m/s²). Holding 5 µm at Q = 8130 takes
$\\omega_x^2A_x/Q_x$ = 0.287 m/s², i.e. 0.096 code; the 0.5-code drive limit is 5.2× that,
so from rest the amplitude reaches 5 µm in $\approx (2Q_x/\\omega_x)\\ln(5.2/4.2)$ = 0.16 s.
The reference tone's 0.5 code at 80 Hz above resonance moves the mass by 68 nm
(1.4 % of the drive motion), which the compensator resolves to ~1e-4° (`design_controller`)."""
REFERENCE_AMPLITUDE = 0.5
DRIVE_LIMIT = 0.5


def paper_dac_gain_y(sample_rate_hz: float) -> float:
    r"""Sense DAC gain that makes the compensated scale factor the paper's 6537 code/(°/s).

    $|V_\Omega| = 2A_x\omega_x\Omega/(k_{dac,y}\,\mathrm{sinc}(f_x/f_s))$ at
    $\varphi_x^* = -90^\circ$ (Eq. 17).
    """
    return (
        2.0
        * PAPER_AX_M
        * 2.0
        * np.pi
        * PAPER_FX_HZ
        * DPS_TO_RAD
        / (PAPER_SCALE_FACTOR_CODE_PER_DPS * np.sinc(PAPER_FX_HZ / sample_rate_hz))
    )


@dataclass(frozen=True)
class Calibration:
    """Couplings and temperature coefficients derived from the paper's figures."""

    kxy: float  # rad²/s², quadrature stiffness per unit mass (kxy = kyx)
    dxy: float  # rad/s, nonproportional damping per unit mass (dxy = dyx)
    kxy_per_c: float
    dxy_per_c: float
    loop_delay_s_per_c: float
    lock_phase_raw_deg: float  # δ = φx* + 90° uncompensated
    lock_phase_compensated_deg: float


def paper_calibration(sample_rate_hz: float = 200_000.0) -> Calibration:
    r"""Solve Eq. 17 for the couplings that give the paper's ZRO before and after.

    At the lock the resonator runs at $\varphi_x^* = -90^\circ + \delta$ with
    $\delta = \varphi_0 - \varphi_e(f_d)$ (PLL, Eq. 6), and with $V_\Omega$ divided by the
    nominal scale factor $-2A_x\omega_x/k_{dac}$ the zero-rate output is (Eq. 17, sense
    coupling $k = k_{yx}$, $d = d_{yx}$)

    $\mathrm{ZRO} = \dfrac{k\sin\delta + d\,\omega_d\cos\delta}{2\omega_x}$.

    Uncompensated $\delta_{raw} = -\varphi_e(f_d) = 5.56^\circ$; compensated
    $\delta_c = \varphi_e(f_r) + \varepsilon - \varphi_e(f_d) = +0.024^\circ$
    (`analytic.compensator_fixed_point_deg`). ZRO $-0.71$ and $-0.21$ °/s give
    $k = -3.91\times10^3$ rad²/s² (quadrature $k/2\omega_x$ ≈ −5.2 °/s equivalent) and
    $d = -7.26\times10^{-3}$ rad/s (the in-phase error the compensator cannot remove).

    Temperature: the compensation phase moves 0.78° from −20 to 40 °C, so
    $d\tau/dT$ = 0.78°/(60 °C · 360° · $f_r$) = 10.3 ns/°C. The compensated ZRO slope
    (−0.003 °/s/°C) is $d'/2$; the raw slope (−0.009 °/s/°C) adds
    $(k'\sin\delta + k\cos\delta\,\delta')/2\omega$ with $\delta' = 360^\circ f_d\tau'$,
    which fixes $k'$.
    """
    fs = sample_rate_hz
    tau = float(loop_delay_from_phase(PAPER_PHASE_DELAY_DEG, PAPER_FX_HZ, fs))
    fd = float(locked_drive_frequency_for_delay_hz(PAPER_FX_HZ, PAPER_QX, tau, fs))
    phi_e_fd = float(phase_delay_deg(fd, tau, fs))
    phi0 = float(
        compensator_fixed_point_deg(fd, PAPER_REFERENCE_OFFSET_HZ, PAPER_FX_HZ, PAPER_QX, tau, fs)
    )
    d_raw = -phi_e_fd * DEG
    d_comp = (phi0 - phi_e_fd) * DEG
    wx = 2.0 * np.pi * PAPER_FX_HZ
    wd = 2.0 * np.pi * fd
    M = np.array(
        [
            [np.sin(d_raw) / (2 * wx), wd * np.cos(d_raw) / (2 * wx)],
            [np.sin(d_comp) / (2 * wx), wd * np.cos(d_comp) / (2 * wx)],
        ]
    )
    zro = np.array([PAPER_ZRO_RAW_DPS, PAPER_ZRO_COMPENSATED_DPS]) * DPS_TO_RAD
    k, d = np.linalg.solve(M, zro)

    fr = PAPER_FX_HZ + PAPER_REFERENCE_OFFSET_HZ
    tau_per_c = PAPER_COMP_PHASE_SPAN_DEG / (60.0 * 360.0 * fr)
    s_c = PAPER_ZRO_TEMPCO_COMPENSATED_DPS_PER_C * DPS_TO_RAD
    s_r = PAPER_ZRO_TEMPCO_RAW_DPS_PER_C * DPS_TO_RAD
    d_per_c = 2.0 * s_c * wx / wd
    delta_per_c = 360.0 * fd * tau_per_c * DEG
    k_per_c = (
        2.0 * wx * s_r - k * np.cos(d_raw) * delta_per_c - d_per_c * wd * np.cos(d_raw)
    ) / np.sin(d_raw)
    return Calibration(
        kxy=float(k),
        dxy=float(d),
        kxy_per_c=float(k_per_c),
        dxy_per_c=float(d_per_c),
        loop_delay_s_per_c=float(tau_per_c),
        lock_phase_raw_deg=float(d_raw / DEG),
        lock_phase_compensated_deg=float(d_comp / DEG),
    )


def predicted_arw_dph_rthz(params: LoopParams, config: LoopConfig) -> dict:
    r"""Angle random walk of the FTR rate output, by source, in °/h/√Hz (σ_Allan(1 s)).

    Under FTR a sense-mode disturbance is fed back as force, and at low frequency the
    in-phase force $F_I$ reads as a rate $F_I/(2A_x\omega_x)$; the in-phase part of a
    white process of one-sided PSD $S$ has one-sided PSD $2S$, so the two-sided rate PSD
    is $N^2 = S_F/(2A_x\omega_x)^2$ with $S_F$ the force-equivalent PSD:

    - thermomechanical force noise: $S_F = 4k_BT\,\omega_y/(Q_ym)$;
    - pick-off noise $e_n$ (m/√Hz), which the loop nulls, so the mass moves by it:
      $S_F = e_n^2(\omega_y^2-\omega_x^2)^2$ (quasi-static sense gain);
    - the ADC's rounding, white at $q^2/12$ per sample: $e_q = q/\sqrt{6f_s}$.

    **Returns:** `{"thermomechanical", "pickoff", "quantisation", "total"}`.
    """
    res = params.resonator
    wx = 2.0 * np.pi * float(res.fx_hz)
    wy = 2.0 * np.pi * float(res.fy_hz)
    x = 2.0 * float(params.controller.amplitude_ref) / float(params.electronics.adc_gain_x)
    scale = 1.0 / (2.0 * x * wx) / DPS_TO_RAD * 3600.0
    t_c = float(np.asarray(params.environment.temperature_c)[0])
    s_th = float(params.noise.thermomechanical) * float(thermomechanical_force_psd(res, t_c)[1])
    split = wy**2 - wx**2
    e_n = float(params.noise.pickoff_y_m_rthz)
    if config.adc_bits is None:
        e_q = 0.0
    else:
        e_q = 1.0 / float(params.electronics.adc_gain_y) / np.sqrt(6.0 * config.sample_rate_hz)
    parts = {
        "thermomechanical": np.sqrt(s_th) * scale,
        "pickoff": e_n * split * scale,
        "quantisation": e_q * split * scale,
    }
    parts["total"] = float(np.sqrt(sum(v**2 for v in parts.values())))
    return {k: float(v) for k, v in parts.items()}


def paper_pickoff_density_m_rthz(sample_rate_hz: float = 200_000.0) -> float:
    r"""Pick-off noise density that puts the ARW at the paper's 0.77 °/h/√Hz.

    Table 1's sense mode alone is thermomechanically 0.62 °/h/√Hz at 25 °C
    ($4k_BT\omega_y/Q_ym$ = 4.2e-13 (m/s²)²/Hz), the 16-bit sense ADC's rounding adds
    0.15; the rest, 0.43 °/h/√Hz, is the pick-off front end: $e_n$ = 0.082 pm/√Hz
    (`predicted_arw_dph_rthz`).
    """
    config = LoopConfig(sample_rate_hz=sample_rate_hz, adc_bits=ADC_BITS)
    probe = _probe_params(config, pickoff=1e-12)
    parts = predicted_arw_dph_rthz(probe, config)
    rest = PAPER_ARW_DPH_RTHZ**2 - parts["thermomechanical"] ** 2 - parts["quantisation"] ** 2
    return float(np.sqrt(rest) / parts["pickoff"] * 1e-12)


def _probe_params(config, pickoff):
    """Paper device with a given pick-off density, for the noise budget (no design)."""
    cal = paper_calibration(config.sample_rate_hz)
    el = paper_electronics(config.sample_rate_hz)
    ctl = design_controller(paper_resonator(cal), el, config).controller
    noise = NoiseParams(1.0, pickoff, pickoff, DELAY_DRIFT_S, DELAY_DRIFT_TIME_S)
    return LoopParams(
        paper_resonator(cal), el, ctl, constant_environment(), paper_thermal(cal), noise
    )


# Temperature coefficients of the resonator (typical silicon, not from the paper).
FX_TEMPCO_PPM_PER_C = -30.0
"""Silicon's Young's modulus falls ≈ 60 ppm/°C, so the frequency ≈ −30 ppm/°C."""
QX_TEMPCO_PER_C = -0.003
"""Q falls with temperature (thermoelastic and gas damping); −0.3 %/°C."""
DELAY_DRIFT_S = 0.0
r"""No stationary drift of τ by default. Fig. 17 bounds it: a Gauss–Markov drift of rms
σ_τ (300 s) reads through the quadrature leakage (dZRO/dδ = −323 °/h per degree of lock
phase, Eq. 17 with the calibrated k) as a rate of rms 0.40 °/h per ns, whose Allan
variance below 300 s is a random walk's, $2\sigma^2\tau/3T_c$; at the raw curve's
minimum (τ ≈ 10 s) the warm-up and the white noise already reach Fig. 17's floor, so the
drift must add less than the estimate's 1σ scatter there: σ_τ ≤ 1.2 ns, 0.5 °/h of
Fig. 16's 23.3 °/h (`delay_drift_allan_bound_s`, docs/design.md §9). The machinery
stays (`NoiseParams.delay_drift_s`, `--delay-drift-s`)."""
DELAY_DRIFT_TIME_S = 300.0


def paper_resonator(cal: Calibration | None = None) -> Resonator:
    """Table 1 with the calibrated symmetric couplings."""
    cal = paper_calibration() if cal is None else cal
    return Resonator(
        fx_hz=PAPER_FX_HZ,
        fy_hz=PAPER_FY_HZ,
        Qx=PAPER_QX,
        Qy=PAPER_QY,
        kxy=cal.kxy,
        kyx=cal.kxy,
        dxy=cal.dxy,
        dyx=cal.dxy,
        mass_kg=PAPER_MASS_KG,
    )


def paper_electronics(
    sample_rate_hz: float = 200_000.0, phase_delay_deg_at_fx: float = PAPER_PHASE_DELAY_DEG
) -> Electronics:
    """Converters above and the loop delay giving `phase_delay_deg_at_fx` at $f_x$."""
    return Electronics(
        loop_delay_s=float(
            loop_delay_from_phase(phase_delay_deg_at_fx, PAPER_FX_HZ, sample_rate_hz)
        ),
        carrier_phase_deg=0.0,
        adc_gain_x=ADC_GAIN_X_LSB_PER_M,
        adc_gain_y=ADC_GAIN_Y_LSB_PER_M,
        dac_gain_x=DAC_GAIN_X,
        dac_gain_y=paper_dac_gain_y(sample_rate_hz),
    )


def constant_environment(rate_dps: float = 0.0, temperature_c: float = REFERENCE_TEMPERATURE_C):
    return Environment(
        rate_times_s=np.array([0.0]),
        rate_dps=np.array([float(rate_dps)]),
        temperature_times_s=np.array([0.0]),
        temperature_c=np.array([float(temperature_c)]),
    )


def paper_thermal(cal: Calibration | None = None) -> Thermal:
    cal = paper_calibration() if cal is None else cal
    return Thermal(
        reference_c=REFERENCE_TEMPERATURE_C,
        fx_hz_per_c=FX_TEMPCO_PPM_PER_C * 1e-6 * PAPER_FX_HZ,
        qx_rel_per_c=QX_TEMPCO_PER_C,
        kxy_per_c=cal.kxy_per_c,
        dxy_per_c=cal.dxy_per_c,
        loop_delay_s_per_c=cal.loop_delay_s_per_c,
    )


def paper_noise(sample_rate_hz: float = 200_000.0) -> NoiseParams:
    e_n = paper_pickoff_density_m_rthz(sample_rate_hz)
    return NoiseParams(
        thermomechanical=1.0,
        pickoff_x_m_rthz=e_n,
        pickoff_y_m_rthz=e_n,
        delay_drift_s=DELAY_DRIFT_S,
        delay_drift_time_s=DELAY_DRIFT_TIME_S,
    )


def paper_params(
    config: LoopConfig,
    *,
    environment: Environment | None = None,
    resonator: Resonator | None = None,
    electronics: Electronics | None = None,
    design: dict | None = None,
) -> LoopParams:
    """The paper-calibrated instrument for `config`, loops designed by `design_controller`.

    **Arguments:**

    - `config`: the static configuration (sample rate, LPFs).
    - `environment`: rate/temperature tables (default: 0 °/s at 25 °C).
    - `resonator`, `electronics`: replace the calibrated device or converters.
    - `design`: keyword arguments for `design_controller` (bandwidths, switch-on times).
    """
    fs = config.sample_rate_hz
    cal = paper_calibration(fs)
    res = paper_resonator(cal) if resonator is None else resonator
    el = paper_electronics(fs) if electronics is None else electronics
    ctl = design_controller(res, el, config, **(design or {})).controller
    return LoopParams(
        resonator=res,
        electronics=el,
        controller=ctl,
        environment=constant_environment() if environment is None else environment,
        thermal=paper_thermal(cal),
        noise=paper_noise(fs),
    )


# --- the zero-rate record of Figs. 16 and 17 and its switch-on warm-up ---------------

ZRO_WARMUP_S = 20.0
"""`zro`: drive lock, FTR and compensator (on at 2 s, T_c = 2.5 s) settled after 20 s."""
ZRO_RECORD_S = 3600.0
"""`zro`: the paper's 60 min record (Fig. 16), after `ZRO_WARMUP_S`."""
WARMUP_TIME_S = 3600.0
r"""Time constant of the switch-on warm-up (`NoiseParams.warmup_time_s`). Not in the
paper: a gyro board in its housing at room temperature warms over tens of minutes to
hours, and Fig. 16's raw record drifts through the whole hour; chosen, not fitted. The
Allan predictions depend on it (docs/design.md §9 tabulates 600 s to a ramp)."""


def paper_warmup_c(sample_rate_hz: float = 200_000.0) -> float:
    r"""Warm-up amplitude $A$ (K) that gives Fig. 16's raw bias stability, 23.3 °/h.

    The device heats by $A(1 - e^{-t/\tau_w})$ after switch-on, which the raw ZRO follows
    at Fig. 18's −0.009 °/s/°C (the calibrated $k'$, $d'$ and $d\tau/dT$); the std of the
    1 s means of the record ($t$ from `ZRO_WARMUP_S` for `ZRO_RECORD_S`) is
    `gyrojax.noise.warmup_bias_stability`, linear in $A$, with the ARW's $N^2/1\,$s
    added, so $A = \sqrt{23.3^2 - N^2}/s_1$, $s_1$ the trend's std at $A$ = 1 K. Only the raw
    figure is used: the compensated bias stability (the same trend at −0.003 °/s/°C) is
    a prediction.
    """
    del sample_rate_hz  # the closed form does not depend on it
    per_kelvin = abs(PAPER_ZRO_TEMPCO_RAW_DPS_PER_C) * DPH_PER_DPS
    unit = warmup_bias_stability(
        per_kelvin, WARMUP_TIME_S, ZRO_WARMUP_S, ZRO_RECORD_S, paper.ZRO_SAMPLE_S
    )
    return float(np.sqrt(paper.BIAS_STABILITY_RAW_DPH**2 - PAPER_ARW_DPH_RTHZ**2) / unit)


def zro_allan_variance(taus, tempco_dps_per_c: float) -> np.ndarray:
    r"""Closed-form Allan variance ((°/h)²) of the `zro` record: the ARW budget's white
    noise, $N^2/\tau$, plus the warm-up (`paper_warmup_c`) seen through the ZRO tempco
    `tempco_dps_per_c` (`gyrojax.noise.warmup_allan_variance`)."""
    from .noise import warmup_allan_variance

    taus = np.asarray(taus, dtype=float)
    amp = paper_warmup_c() * abs(tempco_dps_per_c) * DPH_PER_DPS
    return PAPER_ARW_DPH_RTHZ**2 / taus + warmup_allan_variance(
        taus, amp, WARMUP_TIME_S, ZRO_WARMUP_S, ZRO_RECORD_S
    )


def delay_drift_allan_bound_s(sample_rate_hz: float = 200_000.0) -> float:
    r"""The largest stationary delay drift (rms, s; `DELAY_DRIFT_TIME_S`) Fig. 17 leaves room for.

    The drift $\sigma_\tau$ moves the raw lock phase by $\sigma_\delta = 360^\circ f_x\sigma_\tau$,
    the ZRO by $(dZRO/d\delta)\,\sigma_\delta$ ($(k\cos\delta - d\,\omega_d\sin\delta)/2\omega_x$,
    Eq. 17), a Gauss–Markov rate (`gyrojax.noise.gauss_markov_allan_variance`). At the raw
    curve's closed-form minimum (white noise and the warm-up, `fitting.reproduce.zro`) the
    warm-up already puts the bias instability at the top of Fig. 17's band, so the drift may
    add no more than the estimate's own 1σ scatter there, $\sqrt{2/\nu}$ of the variance
    ($\nu$: Greenhall's white-noise edf of an hour of 0.1 s means).
    """
    from .allan import greenhall_edf
    from .noise import gauss_markov_allan_variance

    cal = paper_calibration(sample_rate_hz)
    wx = 2.0 * np.pi * PAPER_FX_HZ
    d = cal.lock_phase_raw_deg * DEG
    slope = (cal.kxy * np.cos(d) - cal.dxy * wx * np.sin(d)) / (2.0 * wx)  # rad/s per rad
    per_s = abs(slope) / DPS_TO_RAD * DPH_PER_DPS * (2.0 * np.pi * PAPER_FX_HZ)  # °/h per s of τ
    taus = np.logspace(0, 2, 201)
    avar = zro_allan_variance(taus, PAPER_ZRO_TEMPCO_RAW_DPS_PER_C)
    i = int(np.argmin(avar))
    bins = int(round(ZRO_RECORD_S / 0.1))
    edf = greenhall_edf(0, int(round(taus[i] / 0.1)), bins)
    room = np.sqrt(2.0 / edf) * avar[i]
    unit = gauss_markov_allan_variance(taus[i], per_s * 1e-9, DELAY_DRIFT_TIME_S)  # 1 ns
    return float(1e-9 * np.sqrt(room / unit))
