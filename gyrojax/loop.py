r"""The closed loop of the paper (Fig. 1, Fig. 6, DESIGN Sec. 4) as one jit-compiled scan.

At every controller step $k$ (rate $f_s$, DESIGN Sec. 3):

1. ADC: $x_m = g_x x(kT_s)$, $y_m = g_y y(kT_s)$ (+ pick-off noise), rounded to LSB.
2. DDS: drive phase $\theta_k$, reference phase $\theta_{r,k}$ (cycles, wrapped).
3. Demodulation with $\varphi_0$ on every reference: $D_I, D_Q$ of $x_m$ and $D_{yI},
   D_{yQ}$ of $y_m$ with $\sin/\cos(\theta_k+\varphi_0)$, $D_{ref}$ of $x_m$ with
   $\cos(\theta_{r,k}+\varphi_0)$ (Eqs. 18, 19, 26), each through its Butterworth LPF.
4. Every $M$ steps, the controllers (one vector PI update): PLL on
   $e = \mathrm{atan2}(D_I, -D_Q)$ sets $f_k = f_c + \Delta f$; AGC on
   $A_{ref} - \mathrm{hypot}(D_I, D_Q)$ sets the drive amplitude $a_d\in[0, a_{max}]$;
   FTR integrators on $D_{yI}, D_{yQ}$ give $V_\Omega, V_Q$; the compensator
   integrates $-D_{ref}$ into $\varphi_0$ (Eq. 30).
5. DAC: $u_x = a_d\sin\theta_k + a_r\sin\theta_{r,k}$,
   $u_y = -(V_\Omega\sin\theta_k + V_Q\cos\theta_k)$; both pass through the same delay
   line and the exact delayed-ZOH plant of `gyrojax.plant` (Eq. 1 with $\Omega$ in the
   state matrix through `discretize_rate_expansion`).

Structure. A scan over output rows (decimation inside, memory O(rows)); inside a row
the rate $\Omega$, the temperature and the plant matrices are constant (the plant is
re-discretised every `plant_update_rows` rows when `LoopConfig.time_varying_plant`).
The loop registers are updated every $M$ = `control_decimation` steps (a registered
pipeline; $M = 1$ updates them every step), and each block of $M$ steps is solved at
once: the plant through block kernels ($p = P s_0 + KF$ on the block's DAC forces, the
same numbers as $M$ single steps, `_BlockKernels`), the LPFs through block filters
(`gyrojax.dsp.block_filter`), the carriers by rotating precomputed DDS tables. XLA's
CPU backend pays per operation and per carry leaf, so this turns ~20 small kernels per
step into ~25 per block; the carry is a handful of small arrays (`LoopState`), and all
five PI updates are one vector operation. An independent per-sample implementation
(`benchmarks/bench_closed_loop.py`, numba) agrees to 1e-9 (tests).

Everything physical is an array leaf of `LoopParams` (no recompilation when a value
changes, `vmap`-able over any of them); everything structural is in the frozen
`LoopConfig` (static).
"""

from __future__ import annotations

import functools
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
from .dsp import LowPass, block_filter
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
      output $\Delta f$ limited to $\pm$ `pll_range_hz`; keep
      $2\pi(M-1)\,$`pll_range_hz`$/f_s < 0.6$ (1 kHz at 200 kHz, $M$ = 20), the range of
      the carrier series (`_small_angle_cos_sin`).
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


def with_drive_mode(params: LoopParams, f_hz=None, Q=None, loop_delay_s=None) -> LoopParams:
    """`params` with the drive mode replaced (e.g. by posterior draws); `None` keeps a value.

    Array leaves stay arrays, so `jax.vmap(lambda f, q, t: run_closed_loop(with_drive_mode(
    params, f, q, t), config, key))` over draws compiles once.
    """
    r, el = params.resonator, params.electronics
    res = eqx.tree_at(
        lambda r: (r.fx_hz, r.Qx),
        r,
        (r.fx_hz if f_hz is None else _f64(f_hz), r.Qx if Q is None else _f64(Q)),
    )
    if loop_delay_s is not None:
        el = eqx.tree_at(lambda e: e.loop_delay_s, el, _f64(loop_delay_s))
    return eqx.tree_at(lambda p: (p.resonator, p.electronics), params, (res, el))


# --- static configuration ---------------------------------------------------------


@dataclass(frozen=True)
class LoopConfig:
    r"""Everything structural about a closed-loop run (static under `jit`).

    **Arguments:**

    - `sample_rate_hz`: controller rate $f_s$.
    - `duration_s`: simulated time; `n_rows` = ⌊round(duration·fs)/decimation⌋.
    - `decimation`: controller steps per telemetry row (200 → 1 kHz at 200 kHz).
    - `control_decimation`: $M$, controller steps per loop update. Demodulation, LPFs,
      DDS and DAC run every step; the loop registers ($f$, $a_d$, $V_\Omega$, $V_Q$,
      $\varphi_0$) are updated from the LPF outputs of every $M$-th step and take
      effect from the next step (a registered pipeline, as in an FPGA; 1 = every step).
      Default 20 (10 kHz loop rate, 500× the fastest loop's crossover).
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
      drift, every `plant_update_rows` rows (about 20 µs per update on a CPU core).
    - `rate_interpolation`: "hold" or "linear" (see `Environment`).
    - `max_loop_delay_s`: longest $\tau$ the delay line holds (sets its length).
    """

    sample_rate_hz: float = 200_000.0
    duration_s: float = 60.0
    decimation: int = 200
    control_decimation: int = 20
    demod_lpf_order: int = 4
    demod_lpf_cutoff_hz: float = 20.0
    reference_lpf_order: int = 6
    reference_lpf_cutoff_hz: float = 7.0
    adc_bits: int | None = 16
    noise: bool = True
    compensation: bool = True
    time_varying_plant: bool = False
    plant_update_rows: int = 10
    rate_interpolation: str = "hold"
    max_loop_delay_s: float = 20e-6
    extra: dict = field(default_factory=dict, compare=False, hash=False, repr=False)

    def __post_init__(self):
        if not self.sample_rate_hz > 0:
            raise ValueError(f"sample_rate_hz must be > 0, got {self.sample_rate_hz}")
        if self.decimation < 1:
            raise ValueError(f"decimation must be >= 1, got {self.decimation}")
        if self.control_decimation < 1 or self.decimation % self.control_decimation:
            raise ValueError(
                f"control_decimation must divide decimation ({self.decimation}), "
                f"got {self.control_decimation}"
            )
        if self.plant_update_rows < 1:
            raise ValueError(f"plant_update_rows must be >= 1, got {self.plant_update_rows}")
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
    def rows_per_group(self) -> int:
        """Rows per plant discretisation (1 unless `time_varying_plant`)."""
        return self.plant_update_rows if self.time_varying_plant else 1

    @property
    def n_groups(self) -> int:
        return -(-self.n_rows // self.rows_per_group)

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
    - `dac`: the delay line, forces per unit mass $(f_x, f_y)$ of the last $L-1$ steps,
      oldest first.
    - `dds`: $[\\theta, \\theta_r]$ in cycles.
    - `lpf`: registers of the five LPFs $(x_I, x_Q, y_I, y_Q, \\mathrm{ref})$, the DF2T
      registers of `gyrojax.dsp.sos_state_space`, zero-padded to a common order.
    - `integ`: integrators $[\\Delta f, a_d, V_\\Omega, V_Q, \\varphi_0]$.
    - `reg`: controller registers $[f, a_d, V_\\Omega, V_Q, \\varphi_0]$ (held for a
      control block) and the last LPF outputs $[D_I, D_Q, D_{ref}]$.
    - `carrier`: the current block's carriers, sin and cos of
      $[\\theta+\\varphi_0, \\theta+c, \\theta_r+\\varphi_0, \\theta_r+c]$, shape (2, 4, M).
    - `drift`: Gauss–Markov delay drift (s).
    """

    plant: Array
    dac: Array
    dds: Array
    lpf: Array
    integ: Array
    reg: Array
    carrier: Array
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
    """One step $s_{k+1} = (A_d + \\Omega\\,dA_d)s_k + \\sum_t (G_t + \\Omega\\,dG_t)f_{k-t}$."""

    Ad: Array  # (4, 4)
    dAd: Array
    G: Array  # (L, 4, 2): tap t acts on the force of step k - t
    dG: Array


def _plant(res: Resonator, tau, config: LoopConfig) -> _Plant:
    r"""Delayed-ZOH plant with delay-line taps: $\Gamma_0$ at tap $d$, $\Gamma_1$ at $d+1$."""
    A0, A_rate, B = resonator_matrices(res)
    d, alpha = split_delay(tau, config.sample_rate_hz)
    taps = config.delay_taps
    d = jnp.clip(d, 0, taps - 2)
    plant, deriv = discretize_rate_expansion(A0, A_rate, B, config.sample_period_s, alpha)
    j = jnp.arange(taps)
    on0 = (j == d).astype(jnp.float64)[:, None, None]
    on1 = (j == d + 1).astype(jnp.float64)[:, None, None]
    return _Plant(
        plant.Ad,
        deriv.dAd,
        plant.gamma0[None] * on0 + plant.gamma1[None] * on1,
        deriv.dgamma0[None] * on0 + deriv.dgamma1[None] * on1,
    )


class _BlockKernels(NamedTuple):
    r"""The plant over one control block of $M$ steps, as matrices on the block's forces.

    With $F$ the forces $f_{-L+1}\ldots f_{M-1}$ (delay line, then the block),
    flattened to $(f_{x}, f_{y})$ pairs: positions $p = P s_0 + K F$ (rows
    $(x_0, y_0, x_1, \ldots)$, the state at the start of each step) and
    $s_M = A_d^M s_0 + S F$: the same numbers as $M$ single steps.
    """

    free: Array  # (2M, 4)         rows C A^j
    forced: Array  # (2M, 2(M+L-1))
    A_M: Array  # (4, 4)
    state: Array  # (4, 2(M+L-1))


def _kernel_indices(M: int, L: int):
    """Static gathers building `_BlockKernels` from $A^nG_t$ (numpy index arrays + masks)."""
    j = np.arange(M)[:, None, None]
    m = np.arange(M + L - 1)[None, :, None]
    t = np.arange(L)[None, None, :]
    # p_j gets A^n G_t f_{i-t} from steps i < j with n = j-1-i, i.e. F index m = i-t+L-1.
    n = j + L - 2 - m - t
    valid = (n >= 0) & (n <= j - 1)
    forced = (np.clip(n, 0, M - 1), np.broadcast_to(t, n.shape), valid.astype(np.float64))
    mm = np.arange(M + L - 1)[:, None]
    tt = np.arange(L)[None, :]
    n2 = M + L - 2 - mm - tt  # s_M gets A^{M-1-i} G_t f_{i-t}
    valid2 = (n2 >= 0) & (n2 <= M - 1)
    state = (np.clip(n2, 0, M - 1), np.broadcast_to(tt, n2.shape), valid2.astype(np.float64))
    return forced, state


def _block_kernels(Ad, G, M: int, L: int) -> _BlockKernels:
    """`_BlockKernels` of the one-step plant `(Ad, G)`: about 50 µs on a CPU core."""

    def power(P, _):
        return Ad @ P, P

    A_M, powers = jax.lax.scan(power, jnp.eye(4), None, length=M)  # powers[n] = Ad^n
    PG = jnp.einsum("nab,tbc->ntac", powers, G)  # (M, L, 4, 2): A^n G_t
    (fn, ft, fv), (sn, st, sv) = _kernel_indices(M, L)
    forced = jnp.sum(PG[fn, ft][..., ::2, :] * fv[..., None, None], axis=2)  # (M, M+L-1, 2, 2)
    state = jnp.sum(PG[sn, st] * sv[..., None, None], axis=1)  # (M+L-1, 4, 2)
    nf = M + L - 1
    return _BlockKernels(
        powers[:, ::2, :].reshape(2 * M, 4),
        jnp.transpose(forced, (0, 2, 1, 3)).reshape(2 * M, 2 * nf),
        A_M,
        jnp.transpose(state, (1, 0, 2)).reshape(4, 2 * nf),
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


def _small_angle_cos_sin(x):
    r"""$\cos x$, $\sin x$ from their Taylor series to $x^{12}$, $x^{13}$.

    Truncation error below $|x|^{14}/14! < 3\times10^{-15}$ for $|x| < 0.6$.
    """
    x2 = x * x
    c = 1 - x2 / 2 * (1 - x2 / 12 * (1 - x2 / 30 * (1 - x2 / 56 * (1 - x2 / 90 * (1 - x2 / 132)))))
    s = x * (
        1 - x2 / 6 * (1 - x2 / 20 * (1 - x2 / 42 * (1 - x2 / 72 * (1 - x2 / 110 * (1 - x2 / 156)))))
    )
    return c, s


class _StackedFilters(NamedTuple):
    """Block-filter matrices of the five LPF channels, zero-padded to a common order."""

    A: Array  # (5, n, n)  A^M
    c: Array  # (5, n)     output row at the block's last step
    k: Array  # (5, M)     direct feed of the block's inputs to that output
    MT: Array  # (5, n, M)  inputs -> state at the block end


def _stacked_filters(config: LoopConfig, M: int) -> _StackedFilters:
    parts = [block_filter(lp.sos(), M) for lp in (config.demod_lowpass, config.reference_lowpass)]
    n = max(bf.A_L.shape[0] for bf in parts)

    def pad(bf):
        q = bf.A_L.shape[0]
        A = np.zeros((n, n))
        A[:q, :q] = bf.A_L
        c = np.zeros(n)
        c[:q] = bf.c_last
        MT = np.zeros((n, M))
        MT[:q] = bf.M.T
        return A, c, bf.k, MT

    demod, ref = pad(parts[0]), pad(parts[1])
    return _StackedFilters(
        *(jnp.asarray(np.stack([d] * 4 + [r])) for d, r in zip(demod, ref, strict=True))
    )


def initial_state(params: LoopParams, config: LoopConfig) -> LoopState:
    """Everything at rest: resonator still, filters empty, DDS at phase 0, $\\varphi_0$ set."""
    n = 2 * max(config.demod_lowpass.sos().shape[0], config.reference_lowpass.sos().shape[0])
    phi0 = params.controller.demod_phase_deg * DEG
    integ = jnp.zeros(5).at[4].set(phi0)
    reg = jnp.zeros(8).at[0].set(params.controller.f_center_hz).at[4].set(phi0)
    return LoopState(
        plant=jnp.zeros(4),
        dac=jnp.zeros((config.delay_taps - 1, 2)),
        dds=jnp.zeros(2),
        lpf=jnp.zeros((5, n)),
        integ=integ,
        reg=reg,
        carrier=jnp.zeros((2, 4, config.control_decimation)),
        drift=jnp.zeros(()),
    )


def _group_runner(params: LoopParams, config: LoopConfig, key, batched: bool = False):
    """Build `group(state, g) -> (state, telemetry)` for `rows_per_group` rows.

    `batched` picks how the LPF contractions are written, not what they compute: as
    multiply + reduce for one trajectory (fused loops, 1.3-1.5× faster there) and as
    `einsum` under `vmap` (batched GEMMs; the fused reduce is 4× slower at batch 64).
    """
    fs = config.sample_rate_hz
    ts = config.sample_period_s
    dec = config.decimation
    M = config.control_decimation
    L = config.delay_taps
    rows_per_group = config.rows_per_group
    filt = _stacked_filters(config, M)
    ctl, el = params.controller, params.electronics
    env, nz = params.environment, params.noise

    adc_gain = jnp.stack([el.adc_gain_x, el.adc_gain_y])
    dac_gain = jnp.stack([el.dac_gain_x, el.dac_gain_y])
    if config.adc_bits is not None:
        full = 2.0 ** (config.adc_bits - 1)
    trim = el.carrier_phase_deg * DEG
    inf = jnp.inf
    # Integrator/register limits [Δf, a_d, V_Ω, V_Q, φ0].
    lo = jnp.stack([-ctl.pll_range_hz, 0.0, -inf, -inf, -jnp.pi])
    hi = jnp.stack([ctl.pll_range_hz, ctl.drive_limit, inf, inf, jnp.pi])
    kp = jnp.stack([ctl.pll_kp, ctl.agc_kp, ctl.ftr_kp, ctl.ftr_kp, 0.0])
    ki_t = jnp.stack([ctl.pll_ki, ctl.agc_ki, ctl.ftr_ki, ctl.ftr_ki, ctl.comp_ki]) * (M * ts)
    lock_level = LOCK_FRACTION * ctl.amplitude_ref
    # Carrier tables: e^{i j 2π f_c Ts} for the drive and e^{i j 2π (f_c + Δf_r) Ts} for
    # the reference DDS, j < M; a block at f = f_c + Δf rotates them by e^{i j 2πΔf Ts}
    # (a short series, |j 2πΔf Ts| < 0.013 for the ±20 Hz PLL range at M = 20).
    j = jnp.arange(M, dtype=jnp.float64)
    w_c = TWO_PI * ts * jnp.stack([ctl.f_center_hz, ctl.f_center_hz + ctl.reference_offset_hz])
    tab_cos = jnp.cos(j[None, :] * w_c[:, None])  # (2, M)
    tab_sin = jnp.sin(j[None, :] * w_c[:, None])

    temperature0 = _temperature_c(env, 0.0)
    if not config.time_varying_plant:
        res0 = effective_resonator(params, temperature0)
        tau0 = effective_loop_delay_s(params, config, temperature0, 0.0)
        plant0 = _plant(res0, tau0, config)
    if config.noise:
        drift_rho, drift_kick = gauss_markov_coefficients(
            nz.delay_drift_s, nz.delay_drift_time_s, rows_per_group * dec * ts
        )
        key_rows, key_drift = jax.random.split(key)

    def carriers(dds, f, phi0):
        """[S; C] (2, 4, M): sin/cos of [θ+φ0, θ+c, θr+φ0, θr+c] + j·2πf Ts, j < M."""
        rc, rs = _small_angle_cos_sin(j * (TWO_PI * ts * (f - ctl.f_center_hz)))
        e_cos = tab_cos * rc - tab_sin * rs  # (2, M): cos(j 2π f Ts), drive and reference
        e_sin = tab_sin * rc + tab_cos * rs
        # (DDS, shift) = (drive|reference, φ0|trim): broadcasting, no gathers.
        start = TWO_PI * dds[:, None] + jnp.stack([phi0, trim])[None, :]  # (2, 2)
        sc = jnp.sin(jnp.stack([start, start + 0.5 * jnp.pi]))  # (2, 2, 2): sin, cos
        s0, c0 = sc[0][..., None], sc[1][..., None]
        S = s0 * e_cos[:, None, :] + c0 * e_sin[:, None, :]  # (2, 2, M)
        C = c0 * e_cos[:, None, :] - s0 * e_sin[:, None, :]
        return jnp.stack([S.reshape(4, M), C.reshape(4, M)])

    def kernels(plant: _Plant, omega):
        return _block_kernels(plant.Ad + omega * plant.dAd, plant.G + omega * plant.dG, M, L)

    def block(st: LoopState, xs):
        """M controller steps with the registers held, then one controller update."""
        kern, ref_amp, comp_gate, nk = xs
        f, a_d, v_rate, v_quad = (st.reg[i] for i in range(4))
        S, C = st.carrier[0], st.carrier[1]  # (4, M), computed by the previous block
        code_x = a_d * S[1] + ref_amp * S[3]
        code_y = -(v_rate * S[1] + v_quad * C[1])
        force = jnp.stack([code_x, code_y], axis=1) * dac_gain  # (M, 2)
        if nk is not None:
            force = force + nk[:, :2]
        F = jnp.concatenate([st.dac, force], axis=0)  # (M+L-1, 2)
        Ff = F.reshape(-1)
        pos = (kern.free @ st.plant + kern.forced @ Ff).reshape(M, 2)
        s_next = kern.A_M @ st.plant + kern.state @ Ff
        meas = pos * adc_gain
        if nk is not None:
            meas = meas + nk[:, 2:]
        if config.adc_bits is not None:
            meas = jnp.clip(jnp.round(meas), -full, full - 1.0)
        meas = jax.lax.optimization_barrier(meas.T)  # (2, M)
        mix = jnp.stack(
            [meas[0] * S[0], meas[0] * C[0], meas[1] * S[0], meas[1] * C[0], meas[0] * C[2]]
        )  # (5, M): x_I, x_Q, y_I, y_Q, ref
        if batched:
            dem = jnp.einsum("cn,cn->c", st.lpf, filt.c) + jnp.einsum("cm,cm->c", mix, filt.k)
            lpf = jnp.einsum("cnm,cm->cn", filt.A, st.lpf) + jnp.einsum("cnj,cj->cn", filt.MT, mix)
        else:
            dem = jnp.sum(st.lpf * filt.c, axis=1) + jnp.sum(mix * filt.k, axis=1)
            lpf = jnp.sum(st.lpf[:, None, :] * filt.A, axis=2) + jnp.sum(
                mix[:, None, :] * filt.MT, axis=2
            )
        # Controllers, one vector PI update for all five loops.
        amp = jnp.hypot(dem[0], dem[1])
        # No phase before there is amplitude (a lock detector): atan2(0, -0) = π.
        e_pll = jnp.where(amp > lock_level, jnp.arctan2(dem[0], -dem[1]), 0.0)
        err = jnp.stack([e_pll, ctl.amplitude_ref - amp, dem[2], dem[3], -comp_gate * dem[4]])
        # Conditional integration (anti-windup): hold an integrator whose register is
        # saturated in the direction it would move.
        step_i = ki_t * err
        pre = kp * err + st.integ
        held = ((pre >= hi) & (step_i > 0)) | ((pre <= lo) & (step_i < 0))
        integ = jnp.clip(jnp.where(held, st.integ, st.integ + step_i), lo, hi)
        u = jnp.clip(kp * err + integ, lo, hi)
        reg = jnp.concatenate([ctl.f_center_hz + u[:1], u[1:], dem[:2], dem[4:]])
        freqs = jnp.stack([f, f + ctl.reference_offset_hz])
        dds = st.dds + (M * ts) * freqs
        dds = dds - jnp.floor(dds)
        # The next block's carriers, from the new registers: carried, so computed once
        # (XLA would otherwise recompute them inside every consumer fusion).
        carrier = carriers(dds, reg[0], reg[4])
        return LoopState(s_next, F[M:], dds, lpf, integ, reg, carrier, st.drift), None

    def row(carry, xs):
        """One telemetry row: rate and switch-on gates at the row start, then dec/M blocks."""
        st, plant, kern, omega_prev, tau, res, temperature = carry
        n, key_steps = xs
        t0 = n * dec * ts
        rate_dps = _rate_dps(env, config, t0)
        omega = rate_dps * DEG
        # The block kernels are rebuilt only when the rate changes (a real `cond` under
        # `vmap` too, as long as the rate table is not batched).
        kern = jax.lax.cond(omega != omega_prev, lambda: kernels(plant, omega), lambda: kern)
        if config.compensation:
            ref_amp = jnp.where(t0 >= ctl.reference_on_s, ctl.reference_amplitude, 0.0)
            comp_gate = jnp.where(t0 >= ctl.compensation_on_s, 1.0, 0.0)
        else:
            ref_amp = jnp.zeros(())
            comp_gate = jnp.zeros(())
        if config.noise:
            force_psd = nz.thermomechanical * thermomechanical_force_psd(res, temperature)
            pick = jnp.stack(
                [pickoff_sigma(nz.pickoff_x_m_rthz, fs), pickoff_sigma(nz.pickoff_y_m_rthz, fs)]
            )
            sigma = jnp.concatenate([white_sigma(force_psd, fs), adc_gain * pick])
            noise = (sigma * jax.random.normal(key_steps, (dec, 4))).reshape(dec // M, M, 4)
        else:
            noise = None

        def blk(s, nk):
            return block(s, (kern, ref_amp, comp_gate, nk))

        st, _ = jax.lax.scan(blk, st, noise, length=dec // M)
        r = st.reg
        f = r[0]
        tel = Telemetry(
            time_s=((n + 1) * dec - 1) * ts,
            drive_freq_hz=f,
            comp_phase_deg=r[4] / DEG,
            drive_amplitude=r[1],
            amplitude=jnp.hypot(r[5], r[6]),
            d_i=r[5],
            d_q=r[6],
            d_ref=r[7],
            rate_out=r[2],
            quad_out=r[3],
            rate_dps=r[2] / ctl.rate_scale_factor,
            temperature_c=temperature,
            input_rate_dps=rate_dps,
            true_loop_delay_s=tau,
            true_phase_delay_deg=phase_delay_deg(f, tau, fs) + el.carrier_phase_deg,
        )
        return (st, plant, kern, omega, tau, res, temperature), tel

    def group(carry, g):
        """`rows_per_group` rows on one discretisation of the plant."""
        st, kern, omega_prev = carry
        rows = g * rows_per_group + jnp.arange(rows_per_group)
        t0 = rows[0] * dec * ts
        if config.noise:
            keys = jax.vmap(lambda n: jax.random.fold_in(key_rows, n))(rows)
        else:
            keys = jnp.zeros((rows_per_group,))
        if config.time_varying_plant:
            temperature = _temperature_c(env, t0)
            drift = st.drift
            if config.noise:
                kick = jax.random.normal(jax.random.fold_in(key_drift, g))
                drift = drift_rho * drift + drift_kick * kick
            res = effective_resonator(params, temperature)
            tau = effective_loop_delay_s(params, config, temperature, drift)
            plant = _plant(res, tau, config)
            st = st._replace(drift=drift)
            omega_prev = _rate_dps(env, config, t0) * DEG
            kern = kernels(plant, omega_prev)
        else:
            temperature, res, tau, plant = temperature0, res0, tau0, plant0
        carry = (st, plant, kern, omega_prev, tau, res, temperature)
        (st, _, kern, omega_prev, *_), tel = jax.lax.scan(row, carry, (rows, keys))
        return (st, kern, omega_prev), tel

    def start(st: LoopState):
        """The group carry at the start of a run (or chunk): kernels, carriers."""
        st = st._replace(carrier=carriers(st.dds, st.reg[0], st.reg[4]))
        omega0 = _rate_dps(env, config, 0.0) * DEG
        if config.time_varying_plant:
            res = effective_resonator(params, temperature0)
            tau = effective_loop_delay_s(params, config, temperature0, st.drift)
            kern = kernels(_plant(res, tau, config), omega0)
        else:
            kern = kernels(plant0, omega0)
        return (st, kern, omega0)

    return group, start, rows_per_group


def _scan_rows(params, config, key, state, group0, n_groups, batched=False):
    group, start, rows_per_group = _group_runner(params, config, key, batched)
    (state, *_), tel = jax.lax.scan(group, start(state), group0 + jnp.arange(n_groups))
    return state, jax.tree.map(lambda a: a.reshape(n_groups * rows_per_group), tel)


def _run(params, config, key, batched):
    state = initial_state(params, config)
    _, tel = _scan_rows(params, config, key, state, 0, config.n_groups, batched)
    return jax.tree.map(lambda a: a[: config.n_rows], tel)


@functools.lru_cache(maxsize=64)
def _vmappable(config: LoopConfig):
    """`_run` for one config, with a `vmap` rule that switches to the batched layout.

    Unbatched arguments stay unbatched inside (`in_axes=None`), so for example the
    block kernels of a shared plant are built once for the whole batch.
    """

    @jax.custom_batching.custom_vmap
    def run(params, key):
        return _run(params, config, key, batched=False)

    @run.def_vmap
    def _rule(axis_size, in_batched, params, key):
        p_axes, k_axis = in_batched
        in_axes = (jax.tree.map(lambda b: 0 if b else None, p_axes), 0 if k_axis else None)
        out = jax.vmap(
            lambda p, k: _run(p, config, k, batched=True), in_axes=in_axes, axis_size=axis_size
        )(params, key)
        return out, jax.tree.map(lambda _: True, out)

    return run


def run_closed_loop(params: LoopParams, config: LoopConfig, key) -> Telemetry:
    """Simulate the closed loop from rest for `config.duration_s`; pure, jittable, vmappable.

    **Arguments:**

    - `params`: a `LoopParams` (array leaves: `vmap` over any of them, e.g. posterior
      draws of `resonator.fx_hz`, `resonator.Qx`, `electronics.loop_delay_s`; see
      `with_drive_mode`).
    - `config`: the static `LoopConfig` (mark it static: `jax.jit(run_closed_loop,
      static_argnums=1)`, or use `run_closed_loop_jit`).
    - `key`: PRNG key of the noise (ignored when `config.noise` is False). Row $n$ uses
      `fold_in(key_rows, n)`, so the result does not depend on how the run is chunked.

    Under `jax.vmap` a custom batching rule runs the same arithmetic with batch-friendly
    contractions (`_group_runner`); results agree with single runs to round-off. Keep
    the rate table unbatched where you can: a batched rate makes the block kernels'
    rebuild condition batched, and they are then rebuilt every row (57 µs each).
    `jax.jvp` works on single runs.

    **Returns:** `Telemetry`, arrays of length `config.n_rows`.
    """
    return _vmappable(config)(params, key)


run_closed_loop_jit = jax.jit(run_closed_loop, static_argnums=1)
"""`run_closed_loop` under `jax.jit` with `config` static."""

_chunk = jax.jit(_scan_rows, static_argnums=(1, 5))


def simulate_closed_loop(
    params: LoopParams,
    config: LoopConfig,
    key,
    *,
    chunk_s: float = 1.0,
    progress: bool = False,
) -> Telemetry:
    """`run_closed_loop` in chunks on the host, with a tqdm progress bar; numpy output.

    The same numbers as `run_closed_loop` (noise keys depend on the global row index
    only; tested). Chunks have equal length (one compilation); the rows past the end
    of the run in the last chunk are simulated and dropped.

    **Arguments:**

    - `params`, `config`, `key`: as `run_closed_loop`.
    - `chunk_s`: simulated seconds per jitted call.
    - `progress`: show a tqdm bar in simulated seconds.

    **Returns:** `Telemetry` of numpy arrays.
    """
    from tqdm.auto import tqdm

    row_s = config.decimation * config.sample_period_s
    group_s = row_s * config.rows_per_group
    per_chunk = max(1, min(int(round(chunk_s / group_s)), config.n_groups))
    n_chunks = -(-config.n_groups // per_chunk)
    state = initial_state(params, config)
    parts = []
    total = config.n_rows * row_s
    with tqdm(total=round(total, 6), unit="s", disable=not progress, desc="closed loop") as bar:
        done = 0.0
        for c in range(n_chunks):
            state, tel = _chunk(params, config, key, state, c * per_chunk, per_chunk)
            parts.append(jax.tree.map(np.asarray, tel))
            now = min(total, (c + 1) * per_chunk * group_s)
            bar.update(round(now - done, 6))
            done = now
    return Telemetry(*(np.concatenate(col)[: config.n_rows] for col in zip(*parts, strict=True)))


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
    reference response. Measured here (noise-free, `tests/test_loop.py`): 2nd-order
    20 Hz drive LPFs bias $\varphi_0$ by −0.082°, 4th-order (−48 dB at 80 Hz) by
    +0.005°, 6th-order by +0.0003°; the 6th-order 7 Hz reference LPF (−128 dB at 80 Hz)
    keeps the drive's own 80 Hz beat out of $D_{ref}$. 4th order is the default: under
    0.01° at half the LPF phase lag of 6th order in the drive loops.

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
        raise ValueError(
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
    poles = _ftr_baseband(fx, fy, Qy, config.demod_lpf_order, config.demod_lpf_cutoff_hz, wi, phi_e)
    gm = 1.0
    while (
        gm < 100.0
        and _ftr_baseband(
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
