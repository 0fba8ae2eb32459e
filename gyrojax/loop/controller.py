r"""Loop design from the nominal device: `design_controller` and its margins report.

Small-signal models about the locked, amplitude-held drive give the PLL and AGC PI gains
(crossover and margins from the open loop's frequency response, `scipy.signal`), the
FTR's integral gain (closed-loop poles of a complex-baseband model, `ftr_baseband`) and
the compensator's integrator gain (the time constant of the linearised Eq. 29).
python-control is not used: the open loops are a continuous envelope plant times a
discrete-time LPF (and the FTR a complex-coefficient loop), which it cannot combine into
one LTI system, so it could only read margins off the same sampled response (`control.margin`
on that FRD gives the PLL's 69.73° and 15.18 dB, as `_pi_loop` does) for one more dependency.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ..errors import ConfigError
from ..params import Resonator, phase_delay_deg
from .config import LoopConfig
from .params import DEG, TWO_PI, Controller, Electronics


def _sinc(x):
    return float(np.sinc(x))


class LoopDesign(NamedTuple):
    """`design_controller`'s result: the `Controller` and a report of the design numbers.

    `report` maps each loop to a dict: crossover (Hz), phase margin (deg), gain margin
    (dB) for the PLL, AGC and compensator; closed-loop decay rate and gain-margin factor
    for the FTR (a complex-coefficient loop, see `design_controller`).
    """

    controller: Controller
    report: dict


def _lpf_response(sos, f_hz, fs):
    import scipy.signal  # here, not at import: a closed-loop fit designs no loop

    _, h = scipy.signal.sosfreqz(sos, worN=np.atleast_1d(np.asarray(f_hz, float)), fs=fs)
    return h


def _pi_loop(plant, sos, fs, crossover_hz, zero_ratio):
    """PI $k_p(1+\\omega_i/s)$, $\\omega_i = \\omega_c/r$, with $|L(j\\omega_c)| = 1$; margins."""
    wc = TWO_PI * crossover_hz
    wi = wc / zero_ratio

    def open_loop(f, kp=1.0):
        s = 1j * TWO_PI * f
        return kp * (1.0 + wi / s) * plant(s) * _lpf_response(sos, f, fs)

    kp = 1.0 / abs(open_loop(np.array([crossover_hz]))[0])
    f = np.geomspace(crossover_hz / 100.0, 0.45 * fs, 20000)
    L = open_loop(f, kp)
    phase = np.unwrap(np.angle(L))
    pm = 180.0 + np.degrees(phase[np.argmin(np.abs(np.abs(L) - 1.0))])
    below = np.nonzero(phase <= -np.pi)[0]
    gm = -20.0 * np.log10(abs(L[below[0]])) if below.size else np.inf
    return kp, kp * wi, {"crossover_hz": crossover_hz, "phase_margin_deg": pm, "gain_margin_db": gm}


def ftr_baseband(res_fx, res_fy, Qy, sos_order, cutoff_hz, ki_norm, rotation_deg):
    r"""Closed-loop poles of the FTR in complex baseband (analog Butterworth LPF).

    Sense envelope $\dot z = (-\sigma_y + j\Delta)z - jF/(2\omega)$, $\Delta =
    (\omega_y^2-\omega^2)/2\omega$, normalised to unit DC gain; LPF on $z$; integral
    control $V = (k_i/s)D$ fed back through a rotation $e^{j\beta}$ (loop phase minus
    $\varphi_0$). Returns the eigenvalues (rad/s).
    """
    w = TWO_PI * res_fx
    wy = TWO_PI * res_fy
    sig = wy / (2.0 * Qy)
    dp = (wy**2 - w**2) / (2.0 * w)
    import scipy.signal  # as in `_lpf_response`

    b, a = scipy.signal.butter(sos_order, TWO_PI * cutoff_hz, analog=True)
    Af, Bf, Cf, Df = scipy.signal.tf2ss(b, a)
    n = Af.shape[0]
    c = sig - 1j * dp  # unit DC gain of z per unit force
    rot = np.exp(1j * np.radians(rotation_deg))
    M = np.zeros((n + 2, n + 2), complex)
    drow = np.zeros(n + 2, complex)
    drow[0] = Df[0, 0]
    drow[1 : 1 + n] = Cf[0]
    M[0, -1] = -rot * c * ki_norm
    M[0, 0] += -sig + 1j * dp
    M[1 : 1 + n, 1 : 1 + n] = Af
    M[1 : 1 + n, 0] = Bf[:, 0]
    M[-1] = drow
    return np.linalg.eigvals(M)


def design_controller(
    resonator: Resonator,
    electronics: Electronics,
    config: LoopConfig,
    *,
    amplitude_m: float = 5e-6,
    pll_crossover_hz: float = 2.0,
    agc_crossover_hz: float = 2.0,
    pi_zero_ratio: float = 5.0,
    ftr_crossover_hz: float = 0.8,
    compensator_time_constant_s: float = 2.5,
    reference_offset_hz: float = 80.0,
    reference_amplitude: float = 0.5,
    drive_limit: float = 0.5,
    pll_range_hz: float = 20.0,
    reference_on_s: float = 0.0,
    compensation_on_s: float = 20.0,
    demod_phase_deg: float = 0.0,
) -> LoopDesign:
    r"""Design the four loops from the nominal device (no trial and error).

    Small-signal models about the locked, amplitude-held drive (envelope of Eq. 2,
    $\sigma_x = \omega_x/2Q_x$ = 1.33 rad/s for Table 1):

    - **PLL**: the phase of $x$ against the DDS obeys $\dot\psi = -2\pi\Delta f -
      \sigma_x\psi$, so $e(s)/\Delta f(s) = 2\pi/(s+\sigma_x)$ (rad/Hz). PI
      $k_p(1+\omega_i/s)$, $\omega_i = \omega_c/5$, crossover 2 Hz: phase margin 70°,
      gain margin 15 dB (the 4th-order 20 Hz LPF's phase sets both); the slowest
      closed-loop pole is near $-\omega_c\omega_i/(\omega_c+\sigma_x)$ = −2.3 rad/s.
    - **AGC**: $\dot A = -\sigma_xA + \tfrac12g_xk_{dac,x}\,\mathrm{sinc}(f/f_s)\,a_d/(2\omega_x)$;
      the same PI shape at 2 Hz, same margins. The drive limit (0.5 code) leaves half the
      DAC range to the reference tone.
    - **FTR**: in complex baseband the sense mode is a lightly damped pole at the mode
      split $\Delta \approx 2\pi\cdot20.3$ Hz ($\sigma_y$ = 8.6 rad/s). In-phase position
      feedback only acts as an electrostatic spring (it moves that pole, it does not damp
      it), so a proportional term buys no margin: the loops are integral ($k_p = 0$),
      crossover 0.8 Hz. Closed-loop decay rate ≥ 4.5 rad/s for mode splits of 10–50 Hz
      and loop rotations of ±20°, gain margin 16 dB at the Table 1 split and ≥ 6 dB over
      that range (tested).
    - **Compensator**: near the fixed point $D_{ref} \approx
      \tfrac12g_xx_r(\varphi_0-\varphi_e(f_r)-\varepsilon)$ (Eq. 29) with $x_r$ the
      reference displacement; an integrator of gain $1/(T_c\tfrac12g_xx_r)$ makes a
      loop of time constant $T_c$ = 2.5 s (settles to 2 % in ≈9 s, the paper's ≈10 s of
      Fig. 13); the 7 Hz 6th-order LPF costs 2° of phase margin there (88°), 20° at the
      $T_c$ = 0.25 s the tests use (the step response then is faster than
      $e^{-t/T_c}$, tested against the linear model).

    Why 4th-order 20 Hz demodulator LPFs and a 6th-order 7 Hz reference LPF: the 80 Hz
    beat of the reference tone leaks through the drive LPFs into the PLL and AGC, which
    then phase/amplitude-modulate the drive at 80 Hz and put a sideband on top of the
    reference response. 4th order is the default: its bias of $\varphi_0$ stays under
    0.01° at half the LPF phase lag of 6th order in the drive loops, and the 6th-order
    7 Hz reference LPF keeps the drive's own 80 Hz beat out of $D_{ref}$ (the biases of
    each order: docs/design.md §4; `tests/test_loop.py` checks them).

    **Arguments:**

    - `resonator`, `electronics`: the nominal device the loops are designed for.
    - `config`: the static configuration (sample rate, LPFs).
    - `amplitude_m`: drive amplitude setpoint $A_x$ (5 µm, Table 1).
    - `pll_crossover_hz`, `agc_crossover_hz`, `pi_zero_ratio`: drive-loop crossovers and
      the PI zero at crossover/ratio.
    - `ftr_crossover_hz`: FTR integral crossover.
    - `compensator_time_constant_s`: $T_c$ of the $\varphi_0$ loop.
    - `reference_offset_hz`, `reference_amplitude`: the reference DDS.
    - `drive_limit`, `pll_range_hz`: actuator and frequency limits.
    - `reference_on_s`, `compensation_on_s`, `demod_phase_deg`: see `Controller`.

    **Returns:** a `LoopDesign`.
    """
    fs = config.sample_rate_hz
    if TWO_PI * (config.control_decimation - 1) * pll_range_hz / fs >= 0.6:
        raise ConfigError(
            f"pll_range_hz = {pll_range_hz:g} Hz is too wide for control blocks of "
            f"{config.control_decimation} steps at {fs:g} Hz (the carrier series needs "
            f"2π(M-1)·range/fs < 0.6)"
        )
    fx = float(resonator.fx_hz)
    fy = float(resonator.fy_hz)
    Qx = float(resonator.Qx)
    Qy = float(resonator.Qy)
    gx = float(electronics.adc_gain_x)
    gy = float(electronics.adc_gain_y)
    kx = float(electronics.dac_gain_x)
    ky = float(electronics.dac_gain_y)
    wx, wy = TWO_PI * fx, TWO_PI * fy
    sig = wx / (2.0 * Qx)
    sos = config.demod_lowpass.sos()

    pll_kp, pll_ki, pll_rep = _pi_loop(
        lambda s: TWO_PI / (s + sig), sos, fs, pll_crossover_hz, pi_zero_ratio
    )
    k_agc = 0.5 * gx * kx * _sinc(fx / fs) / (2.0 * wx)
    agc_kp, agc_ki, agc_rep = _pi_loop(
        lambda s: k_agc / (s + sig), sos, fs, agc_crossover_hz, pi_zero_ratio
    )

    k_ftr = 0.5 * gy * ky * _sinc(fx / fs) / (wy**2 - wx**2)
    wi = TWO_PI * ftr_crossover_hz
    ftr_ki = wi / k_ftr
    phi_e = float(phase_delay_deg(fx, float(electronics.loop_delay_s), fs)) + float(
        electronics.carrier_phase_deg
    )
    poles = ftr_baseband(fx, fy, Qy, config.demod_lpf_order, config.demod_lpf_cutoff_hz, wi, phi_e)
    gm = 1.0
    while (
        gm < 100.0
        and ftr_baseband(
            fx, fy, Qy, config.demod_lpf_order, config.demod_lpf_cutoff_hz, wi * gm, phi_e
        ).real.max()
        < 0
    ):
        gm *= 1.01
    ftr_rep = {
        "crossover_hz": ftr_crossover_hz,
        "decay_rate_per_s": float(-poles.real.max()),
        "gain_margin_factor": gm,
    }

    fr = fx + reference_offset_hz
    wr = TWO_PI * fr
    x_ref = kx * reference_amplitude * _sinc(fr / fs) / abs(wx**2 - wr**2 + 1j * wx * wr / Qx)
    d_ref_slope = 0.5 * gx * x_ref  # LSB per rad of phase error
    comp_ki = 1.0 / (compensator_time_constant_s * d_ref_slope) if reference_amplitude else 0.0
    wc = 1.0 / compensator_time_constant_s
    h = _lpf_response(config.reference_lowpass.sos(), wc / TWO_PI, fs)[0]
    comp_rep = {
        "time_constant_s": compensator_time_constant_s,
        "crossover_hz": wc / TWO_PI,
        "phase_margin_deg": 90.0 + float(np.degrees(np.angle(h))),
        "reference_displacement_m": x_ref,
        "d_ref_slope_lsb_per_rad": d_ref_slope,
    }

    scale = -2.0 * amplitude_m * wx * DEG / (ky * _sinc(fx / fs))
    controller = Controller(
        f_center_hz=fx,
        pll_kp=pll_kp,
        pll_ki=pll_ki,
        pll_range_hz=pll_range_hz,
        amplitude_ref=0.5 * gx * amplitude_m,
        agc_kp=agc_kp,
        agc_ki=agc_ki,
        drive_limit=drive_limit,
        ftr_kp=0.0,
        ftr_ki=ftr_ki,
        reference_offset_hz=reference_offset_hz,
        reference_amplitude=reference_amplitude,
        comp_ki=comp_ki,
        reference_on_s=reference_on_s,
        compensation_on_s=compensation_on_s,
        demod_phase_deg=demod_phase_deg,
        rate_scale_factor=scale,
    )
    report = {"pll": pll_rep, "agc": agc_rep, "ftr": ftr_rep, "compensator": comp_rep}
    return LoopDesign(controller, report)
