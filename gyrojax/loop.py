r"""The closed loop of the paper (Fig. 1, Fig. 6, DESIGN Sec. 4) as one jit-compiled scan.

At every controller step $k$ (rate $f_s$, DESIGN Sec. 3):

1. ADC: $x_m = g_x x(kT_s)$, $y_m = g_y y(kT_s)$ (+ pick-off noise), rounded to LSB.
2. DDS: drive phase $\theta_k$, reference phase $\theta_{r,k}$ (cycles, wrapped).
3. Demodulation with $\varphi_0$ on every reference: $D_I, D_Q$ of $x_m$ and $D_{yI},
   D_{yQ}$ of $y_m$ with $\sin/\cos(\theta_k+\varphi_0)$, $D_{ref}$ of $x_m$ with
   $\cos(\theta_{r,k}+\varphi_0)$ (Eqs. 18, 19, 26), each through its Butterworth LPF.
4. Controllers (one vector PI update): PLL on $e = \mathrm{atan2}(D_I, -D_Q)$ sets
   $f_k = f_c + \Delta f$; AGC on $A_{ref} - \mathrm{hypot}(D_I, D_Q)$ sets the drive
   amplitude $a_d\in[0, a_{max}]$; FTR integrators on $D_{yI}, D_{yQ}$ give
   $V_\Omega, V_Q$; the compensator integrates $-D_{ref}$ into $\varphi_0$ (Eq. 30).
5. DAC: $u_x = a_d\sin\theta_k + a_r\sin\theta_{r,k}$,
   $u_y = -(V_\Omega\sin\theta_k + V_Q\cos\theta_k)$; both pass through the same delay
   line and the exact delayed-ZOH plant of `gyrojax.plant` (Eq. 1 with $\Omega$ in the
   state matrix through `discretize_rate_expansion`).

Structure: a scan over output rows (decimation inside, memory O(rows)); inside a row
the rate $\Omega$, the temperature and the plant matrices are constant (the plant is
re-discretised per row only when `LoopConfig.time_varying_plant`), and an inner scan
runs the controller steps. The carry is a handful of small arrays (`LoopState`): XLA's
CPU backend pays per operation and per carry leaf, so the step packs all five PI
updates into one vector operation and all six carrier sines into one `sin`.

Everything physical is an array leaf of `LoopParams` (no recompilation when a value
changes, `vmap`-able over any of them); everything structural is in the frozen
`LoopConfig` (static).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import scipy.signal
from jaxtyping import Array, Float

from . import _x64  # noqa: F401
from .dsp import LowPass, sos_init, sos_step
from .noise import (
    gauss_markov_coefficients,
    pickoff_sigma,
    thermomechanical_force_psd,
    white_sigma,
)
from .params import Resonator, phase_delay_deg
from .plant import discretize_rate_expansion, resonator_matrices, split_delay

TWO_PI = 2.0 * np.pi
DEG = np.pi / 180.0
LOCK_FRACTION = 0.01
UNROLL = 1
"""The PLL's phase detector counts only above this fraction of the amplitude setpoint."""

# Telemetry channels (DESIGN Sec. 4), in CSV column order. Units in `TELEMETRY_UNITS`.
TELEMETRY_CHANNELS = (
    "time_s",
    "drive_freq_hz",
    "comp_phase_deg",
    "drive_amplitude",
    "amplitude",
    "d_i",
    "d_q",
    "d_ref",
    "rate_out",
    "quad_out",
    "rate_dps",
    "temperature_c",
    "input_rate_dps",
    "true_loop_delay_s",
    "true_phase_delay_deg",
)
TELEMETRY_UNITS = {
    "time_s": "s",
    "drive_freq_hz": "Hz",
    "comp_phase_deg": "deg",
    "drive_amplitude": "drive DAC code",
    "amplitude": "LSB",
    "d_i": "LSB",
    "d_q": "LSB",
    "d_ref": "LSB",
    "rate_out": "sense DAC code",
    "quad_out": "sense DAC code",
    "rate_dps": "deg/s",
    "temperature_c": "degC",
    "input_rate_dps": "deg/s",
    "true_loop_delay_s": "s",
    "true_phase_delay_deg": "deg",
}


# --- parameter trees (array leaves) -----------------------------------------------


def _f64(x) -> Float[Array, "..."]:
    return jnp.asarray(x, dtype=jnp.float64)


class Electronics(eqx.Module):
    r"""Converters and the loop's transport delay.

    **Arguments:**

    - `loop_delay_s`: lumped transport delay $\tau\ge0$ on the actuation side (both DACs),
      so $\varphi_e(f) = -360^\circ f(\tau + T_s/2)$ + `carrier_phase_deg` (DESIGN Sec. 3).
    - `carrier_phase_deg`: a constant phase added to every actuation carrier (drive, FTR
      feedback, reference tone), i.e. an FPGA phase-trim register. 0 for the paper; it
      lets a test reach $\varphi_e = 0$, which a causal delay plus the ZOH's $T_s/2$
      cannot.
    - `adc_gain_x`, `adc_gain_y`: pick-off + ADC gain, LSB per metre.
    - `dac_gain_x`, `dac_gain_y`: force per unit modal mass per DAC code, m/s² per code.
    """

    loop_delay_s: Float[Array, ""] = eqx.field(converter=_f64)
    carrier_phase_deg: Float[Array, ""] = eqx.field(converter=_f64)
    adc_gain_x: Float[Array, ""] = eqx.field(converter=_f64)
    adc_gain_y: Float[Array, ""] = eqx.field(converter=_f64)
    dac_gain_x: Float[Array, ""] = eqx.field(converter=_f64)
    dac_gain_y: Float[Array, ""] = eqx.field(converter=_f64)


class Controller(eqx.Module):
    r"""Setpoints and gains of the four loops (designed by `design_controller`).

    **Arguments:**

    - `f_center_hz`: PLL centre frequency $f_c$ (DDS frequency before lock).
    - `pll_kp` (Hz/rad), `pll_ki` (Hz/rad/s), `pll_range_hz`: PI on the phase error,
      output $\Delta f$ limited to $\pm$ `pll_range_hz`.
    - `amplitude_ref`: AGC setpoint $A_{ref}$ = hypot$(D_I, D_Q)$ in LSB
      ($=\tfrac12 g_x A_x$).
    - `agc_kp` (code/LSB), `agc_ki` (code/LSB/s), `drive_limit`: AGC PI, drive amplitude
      $a_d\in[0,$ `drive_limit`$]$ (clamping anti-windup).
    - `ftr_kp` (code/LSB), `ftr_ki` (code/LSB/s): the in-phase and quadrature FTR loops.
    - `reference_offset_hz`: $\Delta f_r = f_r - f_k$ of the reference DDS (80 Hz).
    - `reference_amplitude`: $a_r$, reference-tone code amplitude.
    - `comp_ki`: compensator integrator gain, rad/s per LSB of $D_{ref}$.
    - `reference_on_s`, `compensation_on_s`: switch-on times of the tone and of the
      $\varphi_0$ integrator (the paper starts the integrator 20 s after the drive is
      stable).
    - `demod_phase_deg`: initial $\varphi_0$.
    - `rate_scale_factor`: nominal scale factor, sense code per °/s, that turns
      $V_\Omega$ into `rate_dps` (negative: see `design_controller`).
    """

    f_center_hz: Float[Array, ""] = eqx.field(converter=_f64)
    pll_kp: Float[Array, ""] = eqx.field(converter=_f64)
    pll_ki: Float[Array, ""] = eqx.field(converter=_f64)
    pll_range_hz: Float[Array, ""] = eqx.field(converter=_f64)
    amplitude_ref: Float[Array, ""] = eqx.field(converter=_f64)
    agc_kp: Float[Array, ""] = eqx.field(converter=_f64)
    agc_ki: Float[Array, ""] = eqx.field(converter=_f64)
    drive_limit: Float[Array, ""] = eqx.field(converter=_f64)
    ftr_kp: Float[Array, ""] = eqx.field(converter=_f64)
    ftr_ki: Float[Array, ""] = eqx.field(converter=_f64)
    reference_offset_hz: Float[Array, ""] = eqx.field(converter=_f64)
    reference_amplitude: Float[Array, ""] = eqx.field(converter=_f64)
    comp_ki: Float[Array, ""] = eqx.field(converter=_f64)
    reference_on_s: Float[Array, ""] = eqx.field(converter=_f64)
    compensation_on_s: Float[Array, ""] = eqx.field(converter=_f64)
    demod_phase_deg: Float[Array, ""] = eqx.field(converter=_f64)
    rate_scale_factor: Float[Array, ""] = eqx.field(converter=_f64)


class Environment(eqx.Module):
    r"""Input rate $\Omega(t)$ and temperature $T(t)$ as breakpoint tables.

    $\Omega$ is held from each breakpoint to the next (`LoopConfig.rate_interpolation`
    "hold": constants and steps) or interpolated linearly ("linear": ramps); $T$ is
    always piecewise linear. Before the first breakpoint the first value applies. Both
    are evaluated at the start of every output row.

    **Arguments:**

    - `rate_times_s`, `rate_dps`: rate table (°/s).
    - `temperature_times_s`, `temperature_c`: temperature table (°C).
    """

    rate_times_s: Float[Array, " nr"] = eqx.field(converter=_f64)
    rate_dps: Float[Array, " nr"] = eqx.field(converter=_f64)
    temperature_times_s: Float[Array, " nt"] = eqx.field(converter=_f64)
    temperature_c: Float[Array, " nt"] = eqx.field(converter=_f64)


class Thermal(eqx.Module):
    r"""Linear temperature coefficients about `reference_c` (DESIGN Sec. 2).

    $f_x(T) = f_x + c_f\Delta T$, $Q_x(T) = Q_x(1 + c_Q\Delta T)$,
    $k_{xy}(T) = k_{xy} + c_k\Delta T$, $d_{xy}(T) = d_{xy} + c_d\Delta T$,
    $\tau(T) = \tau + c_\tau\Delta T$, $\Delta T = T - T_{ref}$. The coupling coefficients
    move `kxy` and `kyx` (and `dxy`, `dyx`) alike: a stiffness or damping matrix stays
    symmetric. Used only when `LoopConfig.time_varying_plant` (otherwise the plant is
    discretised once at the temperature of $t = 0$).
    """

    reference_c: Float[Array, ""] = eqx.field(converter=_f64)
    fx_hz_per_c: Float[Array, ""] = eqx.field(converter=_f64)
    qx_rel_per_c: Float[Array, ""] = eqx.field(converter=_f64)
    kxy_per_c: Float[Array, ""] = eqx.field(converter=_f64)
    dxy_per_c: Float[Array, ""] = eqx.field(converter=_f64)
    loop_delay_s_per_c: Float[Array, ""] = eqx.field(converter=_f64)


class NoiseParams(eqx.Module):
    r"""Noise levels (used only when `LoopConfig.noise`).

    **Arguments:**

    - `thermomechanical`: multiplier of the thermomechanical force noise
      $S_f = 4k_BT\,\omega/(Qm)$ on each mode (1 = physical, 0 = off).
    - `pickoff_x_m_rthz`, `pickoff_y_m_rthz`: white pick-off noise referred to
      displacement, m/√Hz (one-sided).
    - `delay_drift_s`: stationary rms of a Gauss–Markov drift of $\tau$ (s); needs
      `time_varying_plant`.
    - `delay_drift_time_s`: its correlation time.
    """

    thermomechanical: Float[Array, ""] = eqx.field(converter=_f64)
    pickoff_x_m_rthz: Float[Array, ""] = eqx.field(converter=_f64)
    pickoff_y_m_rthz: Float[Array, ""] = eqx.field(converter=_f64)
    delay_drift_s: Float[Array, ""] = eqx.field(converter=_f64)
    delay_drift_time_s: Float[Array, ""] = eqx.field(converter=_f64)


class LoopParams(eqx.Module):
    """Every array-valued input of `run_closed_loop`: device, electronics, loops, world."""

    resonator: Resonator
    electronics: Electronics
    controller: Controller
    environment: Environment
    thermal: Thermal
    noise: NoiseParams


# --- static configuration ---------------------------------------------------------


@dataclass(frozen=True)
class LoopConfig:
    r"""Everything structural about a closed-loop run (static under `jit`).

    **Arguments:**

    - `sample_rate_hz`: controller rate $f_s$.
    - `duration_s`: simulated time; `n_rows` = ⌊round(duration·fs)/decimation⌋.
    - `decimation`: controller steps per telemetry row (200 → 1 kHz at 200 kHz).
    - `demod_lpf_order`, `demod_lpf_cutoff_hz`: the Butterworth LPF of the four drive
      and sense demodulator channels (default 4th order, 20 Hz; see `design_controller`
      for why not 2nd order).
    - `reference_lpf_order`, `reference_lpf_cutoff_hz`: the compensator's LPF (6th order,
      7 Hz).
    - `adc_bits`: ADC width (rounding to integer LSB and clipping); `None` = ideal.
    - `noise`: simulate force, pick-off and delay-drift noise (`LoopParams.noise`).
    - `compensation`: inject the reference tone and run the $\varphi_0$ integrator;
      `False` holds $\varphi_0$ at `demod_phase_deg` and injects nothing.
    - `time_varying_plant`: re-discretise the plant every row from $T(t)$ and the delay
      drift (about 20 µs per row on a CPU core).
    - `rate_interpolation`: "hold" or "linear" (see `Environment`).
    - `max_loop_delay_s`: longest $\tau$ the delay line holds (sets its length).
    """

    sample_rate_hz: float = 200_000.0
    duration_s: float = 60.0
    decimation: int = 200
    demod_lpf_order: int = 4
    demod_lpf_cutoff_hz: float = 20.0
    reference_lpf_order: int = 6
    reference_lpf_cutoff_hz: float = 7.0
    adc_bits: int | None = 16
    noise: bool = True
    compensation: bool = True
    time_varying_plant: bool = False
    rate_interpolation: str = "hold"
    max_loop_delay_s: float = 20e-6
    extra: dict = field(default_factory=dict, compare=False, hash=False, repr=False)

    def __post_init__(self):
        if not self.sample_rate_hz > 0:
            raise ValueError(f"sample_rate_hz must be > 0, got {self.sample_rate_hz}")
        if self.decimation < 1:
            raise ValueError(f"decimation must be >= 1, got {self.decimation}")
        if not self.duration_s > 0:
            raise ValueError(f"duration_s must be > 0, got {self.duration_s}")
        if self.rate_interpolation not in ("hold", "linear"):
            raise ValueError(
                f"rate_interpolation must be 'hold' or 'linear', got {self.rate_interpolation!r}"
            )
        if self.adc_bits is not None and not 2 <= self.adc_bits <= 32:
            raise ValueError(f"adc_bits must be None or 2..32, got {self.adc_bits}")
        if not 0 <= self.max_loop_delay_s <= 1e-3:
            raise ValueError(f"max_loop_delay_s must be in 0..1e-3 s, got {self.max_loop_delay_s}")
        _ = self.demod_lowpass, self.reference_lowpass  # validate the cutoffs

    @property
    def demod_lowpass(self) -> LowPass:
        return LowPass(self.demod_lpf_order, self.demod_lpf_cutoff_hz, self.sample_rate_hz)

    @property
    def reference_lowpass(self) -> LowPass:
        return LowPass(self.reference_lpf_order, self.reference_lpf_cutoff_hz, self.sample_rate_hz)

    @property
    def sample_period_s(self) -> float:
        return 1.0 / self.sample_rate_hz

    @property
    def n_steps(self) -> int:
        return int(round(self.duration_s * self.sample_rate_hz))

    @property
    def n_rows(self) -> int:
        return self.n_steps // self.decimation

    @property
    def output_rate_hz(self) -> float:
        return self.sample_rate_hz / self.decimation

    @property
    def delay_taps(self) -> int:
        """Length $L$ of the delay line: codes $u_k \\ldots u_{k-L+1}$ of both DACs."""
        return int(math.ceil(self.max_loop_delay_s * self.sample_rate_hz)) + 2

    @property
    def time_s(self) -> np.ndarray:
        """Telemetry times: row $n$ is controller step $k = (n+1)D - 1$."""
        k = (np.arange(self.n_rows, dtype=np.int64) + 1) * self.decimation - 1
        return k * self.sample_period_s

    def with_(self, **changes) -> LoopConfig:
        return replace(self, **changes)

    def to_json(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(self) if f.name != "extra"}


# --- outputs and carry --------------------------------------------------------------


class Telemetry(NamedTuple):
    """Decimated telemetry, one entry per output row (DESIGN Sec. 4); see `TELEMETRY_UNITS`.

    Each value is the controller's register at the last step of the row, $k=(n+1)D-1$.
    `temperature_c`, `input_rate_dps`, `true_loop_delay_s` and `true_phase_delay_deg`
    (at the drive frequency) are the simulated truth, not controller estimates.
    """

    time_s: Array
    drive_freq_hz: Array
    comp_phase_deg: Array
    drive_amplitude: Array
    amplitude: Array
    d_i: Array
    d_q: Array
    d_ref: Array
    rate_out: Array
    quad_out: Array
    rate_dps: Array
    temperature_c: Array
    input_rate_dps: Array
    true_loop_delay_s: Array
    true_phase_delay_deg: Array


class LoopState(NamedTuple):
    """The scan carry: a few small arrays (XLA pays per carry leaf).

    - `plant`: resonator state $[x,\\dot x,y,\\dot y]$.
    - `dac`: delay line of forces per unit mass, newest first, $(f_x,f_y)$ pairs.
    - `dds`: $[\\theta, \\theta_r]$ in cycles.
    - `lpf`: DF2T registers of the four demodulator channels $(x_I, x_Q, y_I, y_Q)$.
    - `lpf_ref`: DF2T registers of the compensator channel.
    - `integ`: integrators $[\\Delta f, a_d, V_\\Omega, V_Q, \\varphi_0]$.
    - `out`: the last step's $[f, a_d, V_\\Omega, V_Q, \\varphi_0, D_I, D_Q, D_{ref}]$.
    - `drift`: Gauss–Markov delay drift (s), per row.
    """

    plant: Array
    dac: Array
    dds: Array
    lpf: Array
    lpf_ref: Array
    integ: Array
    out: Array
    drift: Array


# --- the discrete plant at the current temperature ---------------------------------


def effective_resonator(params: LoopParams, temperature_c) -> Resonator:
    """The resonator at temperature `temperature_c` (`Thermal` coefficients)."""
    r, th = params.resonator, params.thermal
    dT = temperature_c - th.reference_c
    return Resonator(
        fx_hz=r.fx_hz + th.fx_hz_per_c * dT,
        fy_hz=r.fy_hz,
        Qx=r.Qx * (1.0 + th.qx_rel_per_c * dT),
        Qy=r.Qy,
        kxy=r.kxy + th.kxy_per_c * dT,
        kyx=r.kyx + th.kxy_per_c * dT,
        dxy=r.dxy + th.dxy_per_c * dT,
        dyx=r.dyx + th.dxy_per_c * dT,
        mass_kg=r.mass_kg,
    )


def effective_loop_delay_s(params: LoopParams, config: LoopConfig, temperature_c, drift_s):
    """$\\tau(T)$ + drift, limited to what the delay line represents."""
    dT = temperature_c - params.thermal.reference_c
    tau = params.electronics.loop_delay_s + params.thermal.loop_delay_s_per_c * dT + drift_s
    return jnp.clip(tau, 0.0, config.max_loop_delay_s)


class _Plant(NamedTuple):
    """$s_{k+1} = (A_d + \\Omega\\,dA_d)s_k + (G + \\Omega\\,dG)\\,\\mathrm{dac}_k$."""

    Ad: Array  # (4, 4)
    dAd: Array
    G: Array  # (4, 2L) acting on the delay line
    dG: Array


def _plant(res: Resonator, tau, config: LoopConfig) -> _Plant:
    r"""Delayed-ZOH plant with the delay-line taps: $\Gamma_0$ at tap $d$, $\Gamma_1$ at $d+1$."""
    A0, A_rate, B = resonator_matrices(res)
    d, alpha = split_delay(tau, config.sample_rate_hz)
    taps = config.delay_taps
    d = jnp.clip(d, 0, taps - 2)
    plant, deriv = discretize_rate_expansion(A0, A_rate, B, config.sample_period_s, alpha)
    j = jnp.arange(taps)
    on0 = (j == d).astype(jnp.float64)[None, :, None]
    on1 = (j == d + 1).astype(jnp.float64)[None, :, None]

    def taps_of(g0, g1):
        return (g0[:, None, :] * on0 + g1[:, None, :] * on1).reshape(4, 2 * taps)

    return _Plant(
        plant.Ad,
        deriv.dAd,
        taps_of(plant.gamma0, plant.gamma1),
        taps_of(deriv.dgamma0, deriv.dgamma1),
    )


def _table_hold(times, values, t):
    i = jnp.clip(jnp.searchsorted(times, t, side="right") - 1, 0, times.shape[0] - 1)
    return values[i]


def _rate_dps(env: Environment, config: LoopConfig, t):
    if config.rate_interpolation == "linear":
        return jnp.interp(t, env.rate_times_s, env.rate_dps)
    return _table_hold(env.rate_times_s, env.rate_dps, t)


def _temperature_c(env: Environment, t):
    return jnp.interp(t, env.temperature_times_s, env.temperature_c)


# --- the loop ------------------------------------------------------------------------

# Carrier angles, one `sin` call: [sin(θ+φ0), cos(θ+φ0), sin(θ+c), cos(θ+c),
# cos(θr+φ0), sin(θr+c)] with c the carrier phase trim.
_ANGLE_PHASE = np.array([0, 0, 0, 0, 1, 1])  # which DDS phase
_ANGLE_PHI0 = np.array([1.0, 1.0, 0.0, 0.0, 1.0, 0.0])  # which get φ0
_ANGLE_TRIM = np.array([0.0, 0.0, 1.0, 1.0, 0.0, 1.0])  # which get the carrier trim
_ANGLE_QUARTER = np.array([0.0, 0.5, 0.0, 0.5, 0.5, 0.0]) * np.pi  # cos = sin(· + π/2)


def initial_state(params: LoopParams, config: LoopConfig) -> LoopState:
    """Everything at rest: resonator still, filters empty, DDS at phase 0, $\\varphi_0$ set."""
    sos = config.demod_lowpass.sos()
    sos_r = config.reference_lowpass.sos()
    phi0 = params.controller.demod_phase_deg * DEG
    integ = jnp.zeros(5).at[4].set(phi0)
    out = jnp.zeros(8).at[0].set(params.controller.f_center_hz).at[4].set(phi0)
    return LoopState(
        plant=jnp.zeros(4),
        dac=jnp.zeros(2 * config.delay_taps),
        dds=jnp.zeros(2),
        lpf=sos_init(sos, (4,)),
        lpf_ref=sos_init(sos_r),
        integ=integ,
        out=out,
        drift=jnp.zeros(()),
    )


def _row_runner(params: LoopParams, config: LoopConfig, key):
    """Build `row(state, n) -> (state, telemetry_row)` for global row index `n`."""
    fs = config.sample_rate_hz
    ts = config.sample_period_s
    dec = config.decimation
    sos = jnp.asarray(config.demod_lowpass.sos())
    sos_r = jnp.asarray(config.reference_lowpass.sos())
    ctl, el = params.controller, params.electronics
    env, nz = params.environment, params.noise

    adc_gain = jnp.stack([el.adc_gain_x, el.adc_gain_y])
    dac_gain = jnp.stack([el.dac_gain_x, el.dac_gain_y])
    if config.adc_bits is not None:
        full = 2.0 ** (config.adc_bits - 1)
    trim = el.carrier_phase_deg * DEG
    angle_const = jnp.asarray(_ANGLE_QUARTER) + trim * jnp.asarray(_ANGLE_TRIM)
    phi0_mask = jnp.asarray(_ANGLE_PHI0)
    inf = jnp.inf
    # Integrator/output limits [Δf, a_d, V_Ω, V_Q, φ0].
    lo = jnp.stack([-ctl.pll_range_hz, 0.0, -inf, -inf, -jnp.pi])
    hi = jnp.stack([ctl.pll_range_hz, ctl.drive_limit, inf, inf, jnp.pi])
    kp = jnp.stack([ctl.pll_kp, ctl.agc_kp, ctl.ftr_kp, ctl.ftr_kp, 0.0])
    ki_ts = jnp.stack([ctl.pll_ki, ctl.agc_ki, ctl.ftr_ki, ctl.ftr_ki, ctl.comp_ki]) * ts
    dds_offset = jnp.stack([0.0, ctl.reference_offset_hz])
    lock_level = LOCK_FRACTION * ctl.amplitude_ref

    temperature0 = _temperature_c(env, 0.0)
    if not config.time_varying_plant:
        res0 = effective_resonator(params, temperature0)
        tau0 = effective_loop_delay_s(params, config, temperature0, 0.0)
        plant0 = _plant(res0, tau0, config)
    if config.noise:
        drift_rho, drift_kick = gauss_markov_coefficients(
            nz.delay_drift_s, nz.delay_drift_time_s, dec * ts
        )

    def row(state: LoopState, n):
        t0 = n * dec * ts
        temperature = _temperature_c(env, t0)
        rate_dps = _rate_dps(env, config, t0)
        omega = rate_dps * DEG
        if config.noise:
            key_row = jax.random.fold_in(key, n)
            key_steps, key_drift = jax.random.split(key_row)
        drift = state.drift
        if config.time_varying_plant:
            if config.noise:
                drift = drift_rho * drift + drift_kick * jax.random.normal(key_drift)
            res = effective_resonator(params, temperature)
            tau = effective_loop_delay_s(params, config, temperature, drift)
            plant = _plant(res, tau, config)
        else:
            res, tau, plant = res0, tau0, plant0
        Ad = plant.Ad + omega * plant.dAd
        G = plant.G + omega * plant.dG
        if config.compensation:
            ref_amp = jnp.where(t0 >= ctl.reference_on_s, ctl.reference_amplitude, 0.0)
            comp_gate = jnp.where(t0 >= ctl.compensation_on_s, 1.0, 0.0)
        else:
            ref_amp = jnp.zeros(())
            comp_gate = jnp.zeros(())
        if config.noise:
            force_psd = nz.thermomechanical * thermomechanical_force_psd(res, temperature)
            sigma = jnp.concatenate(
                [
                    white_sigma(force_psd, fs),
                    adc_gain
                    * jnp.stack(
                        [pickoff_sigma(nz.pickoff_x_m_rthz, fs), pickoff_sigma(nz.pickoff_y_m_rthz, fs)]
                    ),
                ]
            )
            noise = sigma * jax.random.normal(key_steps, (dec, 4))
        else:
            noise = None

        def step(st: LoopState, nk):
            phi0 = st.integ[4]
            meas = adc_gain * st.plant[::2]
            if nk is not None:
                meas = meas + nk[2:]
            if config.adc_bits is not None:
                meas = jnp.clip(jnp.round(meas), -full, full - 1.0)
            ang = TWO_PI * st.dds[_ANGLE_PHASE] + phi0 * phi0_mask + angle_const
            tr = jnp.sin(ang)
            mix = meas[np.array([0, 0, 1, 1])] * tr[np.array([0, 1, 0, 1])]
            lpf, dem = sos_step(st.lpf, mix, sos)
            lpf_ref, d_ref = sos_step(st.lpf_ref, meas[0] * tr[4], sos_r)
            amp = jnp.hypot(dem[0], dem[1])
            # No phase before there is amplitude (a lock detector): atan2(0, -0) = π.
            e_pll = jnp.where(amp > lock_level, jnp.arctan2(dem[0], -dem[1]), 0.0)
            err = jnp.stack([e_pll, ctl.amplitude_ref - amp, dem[2], dem[3], -comp_gate * d_ref])
            # Conditional integration (anti-windup): hold an integrator whose output is
            # saturated in the direction it would move.
            step_i = ki_ts * err
            pre = kp * err + st.integ
            held = ((pre >= hi) & (step_i > 0)) | ((pre <= lo) & (step_i < 0))
            integ = jnp.clip(jnp.where(held, st.integ, st.integ + step_i), lo, hi)
            u = jnp.clip(kp * err + integ, lo, hi)  # [Δf, a_d, V_Ω, V_Q, φ0]
            f = ctl.f_center_hz + u[0]
            code_x = u[1] * tr[2] + ref_amp * tr[5]
            code_y = -(u[2] * tr[2] + u[3] * tr[3])
            force = dac_gain * jnp.stack([code_x, code_y])
            if nk is not None:
                force = force + nk[:2]
            dac = jnp.concatenate([force, st.dac[:-2]])
            s = Ad @ st.plant + G @ dac
            dds = st.dds + (f + dds_offset) * ts
            dds = dds - jnp.floor(dds)
            out = jnp.concatenate([jnp.stack([f]), u[1:], jnp.stack([dem[0], dem[1], d_ref])])
            return LoopState(s, dac, dds, lpf, lpf_ref, integ, out, st.drift), None

        state = state._replace(drift=drift)
        state, _ = jax.lax.scan(step, state, noise, length=dec, unroll=UNROLL)
        o = state.out
        f = o[0]
        k_last = (n + 1) * dec - 1
        tel = Telemetry(
            time_s=k_last * ts,
            drive_freq_hz=f,
            comp_phase_deg=o[4] / DEG,
            drive_amplitude=o[1],
            amplitude=jnp.hypot(o[5], o[6]),
            d_i=o[5],
            d_q=o[6],
            d_ref=o[7],
            rate_out=o[2],
            quad_out=o[3],
            rate_dps=o[2] / ctl.rate_scale_factor,
            temperature_c=temperature,
            input_rate_dps=rate_dps,
            true_loop_delay_s=tau,
            true_phase_delay_deg=phase_delay_deg(f, tau, fs) + el.carrier_phase_deg,
        )
        return state, tel

    return row


def _scan_rows(params, config, key, state, row0, n_rows):
    row = _row_runner(params, config, key)
    return jax.lax.scan(row, state, row0 + jnp.arange(n_rows))


def run_closed_loop(params: LoopParams, config: LoopConfig, key) -> Telemetry:
    """Simulate the closed loop from rest for `config.duration_s`; pure, jittable, vmappable.

    **Arguments:**

    - `params`: a `LoopParams` (array leaves: `vmap` over any of them, e.g. posterior
      draws of `resonator.fx_hz`, `resonator.Qx`, `electronics.loop_delay_s`).
    - `config`: the static `LoopConfig` (mark it static: `jax.jit(run_closed_loop,
      static_argnums=1)`, or use `run_closed_loop_jit`).
    - `key`: PRNG key of the noise (ignored when `config.noise` is False). Row $n$ uses
      `fold_in(key, n)`, so the result does not depend on how the run is chunked.

    **Returns:** `Telemetry`, arrays of length `config.n_rows`.
    """
    state = initial_state(params, config)
    _, tel = _scan_rows(params, config, key, state, 0, config.n_rows)
    return tel


run_closed_loop_jit = jax.jit(run_closed_loop, static_argnums=1)
"""`run_closed_loop` under `jax.jit` with `config` static."""


_chunk = jax.jit(_scan_rows, static_argnums=(1, 5))


def simulate_closed_loop(
    params: LoopParams,
    config: LoopConfig,
    key,
    *,
    chunk_rows: int | None = None,
    progress: bool = False,
) -> Telemetry:
    """`run_closed_loop` in chunks on the host, with a tqdm progress bar; numpy output.

    Bit-for-bit the same numbers as `run_closed_loop` (noise keys depend on the global
    row index only). The last chunk is padded to the chunk length (one compilation) and
    the padding rows are dropped.

    **Arguments:**

    - `params`, `config`, `key`: as `run_closed_loop`.
    - `chunk_rows`: rows per jitted call (default: about 1 s of simulated time).
    - `progress`: show a tqdm bar (simulated seconds).

    **Returns:** `Telemetry` of numpy arrays.
    """
    from tqdm.auto import tqdm

    n = config.n_rows
    if chunk_rows is None:
        chunk_rows = max(1, int(round(config.output_rate_hz)))
    chunk_rows = max(1, min(int(chunk_rows), n))
    n_chunks = -(-n // chunk_rows)
    state = initial_state(params, config)
    parts = []
    row_s = config.decimation * config.sample_period_s
    with tqdm(
        total=round(n * row_s, 6), unit="s", disable=not progress, desc="closed loop"
    ) as bar:
        for c in range(n_chunks):
            state, tel = _chunk(params, config, key, state, c * chunk_rows, chunk_rows)
            parts.append(jax.tree.map(np.asarray, tel))
            bar.update(round(chunk_rows * row_s if c < n_chunks - 1 else (n - c * chunk_rows) * row_s, 6))
    return Telemetry(*(np.concatenate(col)[:n] for col in zip(*parts, strict=True)))


# --- loop design -----------------------------------------------------------------------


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


def _ftr_baseband(res_fx, res_fy, Qy, sos_order, cutoff_hz, ki_norm, rotation_deg):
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
      $k_p(1+\omega_i/s)$, $\omega_i = \omega_c/5$, crossover 2 Hz: phase margin 64°
      (the 4th-order 20 Hz LPF costs 15° there), gain margin 18 dB.
    - **AGC**: $\dot A = -\sigma_xA + \tfrac12g_xk_{dac,x}\,\mathrm{sinc}(f/f_s)\,a_d/(2\omega_x)$;
      the same PI shape at 2 Hz, same margins. Drive limit 0.5 code leaves half the DAC
      range to the reference tone; from rest the saturated drive reaches 5 µm in ≈45 ms.
    - **FTR**: in complex baseband the sense mode is a lightly damped pole at the mode
      split $\Delta \approx 2\pi\cdot20.3$ Hz ($\sigma_y$ = 8.6 rad/s). In-phase position
      feedback only acts as an electrostatic spring (it moves that pole, it does not damp
      it), so a proportional term buys no margin: the loops are integral ($k_p = 0$),
      crossover 0.8 Hz. Closed-loop decay rate ≥ 4.6 rad/s and gain margin ≥ ×6.4
      (16 dB) for mode splits of 10–50 Hz and loop rotations of ±20° (tested).
    - **Compensator**: near the fixed point $D_{ref} \approx
      \tfrac12g_xx_r(\varphi_0-\varphi_e(f_r)-\varepsilon)$ (Eq. 29) with $x_r$ the
      reference displacement; an integrator of gain $1/(T_c\tfrac12g_xx_r)$ makes a
      first-order loop of time constant $T_c$ = 2.5 s (98 % in 10 s, the paper's
      Fig. 13); the 7 Hz 6th-order LPF costs 1.3° there.

    Why 4th-order 20 Hz demodulator LPFs and a 6th-order 7 Hz reference LPF: the 80 Hz
    beat of the reference tone leaks through the drive LPFs into the PLL and AGC, which
    then phase/amplitude-modulate the drive at 80 Hz and put a sideband on top of the
    reference response. With 2nd-order drive LPFs that biased $\varphi_0$ by about
    0.2° in a sketch of this loop; 4th-order at 20 Hz (−48 dB at 80 Hz) with the 6th-order
    7 Hz reference LPF (−128 dB at 80 Hz) put it under 0.01° (tested here).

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
    poles = _ftr_baseband(
        fx, fy, Qy, config.demod_lpf_order, config.demod_lpf_cutoff_hz, wi, phi_e
    )
    gm = 1.0
    while gm < 100.0 and _ftr_baseband(
        fx, fy, Qy, config.demod_lpf_order, config.demod_lpf_cutoff_hz, wi * gm, phi_e
    ).real.max() < 0:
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
