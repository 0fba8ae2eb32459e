r"""The closed loop's parameter trees: every physical input is an array leaf.

`LoopParams` groups the device (`gyrojax.params.Resonator`), the converters and delay
(`Electronics`), the four loops' setpoints and gains (`Controller`), the input rate and
temperature tables (`Environment`), the temperature coefficients (`Thermal`) and the
noise levels (`NoiseParams`). Changing a value does not recompile; `jax.vmap` maps over
any of them.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .. import _x64  # noqa: F401
from ..params import Resonator

TWO_PI = 2.0 * np.pi
DEG = np.pi / 180.0
"""Radians per degree."""


def _f64(x) -> Float[Array, "..."]:
    return jnp.asarray(x, dtype=jnp.float64)


class Electronics(eqx.Module):
    r"""Converters and the loop's transport delay.

    **Arguments:**

    - `loop_delay_s`: lumped transport delay $\tau\ge0$ on the actuation side (both DACs),
      so $\varphi_e(f) = -360^\circ f(\tau + T_s/2)$ + `carrier_phase_deg` (docs/design.md §3).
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
      the carrier series (`gyrojax.loop.step.small_angle_cos_sin`).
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
    r"""Input rate $\Omega(t)$, temperature $T(t)$ and the PLL's phase-setpoint program.

    $\Omega$ is held from each breakpoint to the next (`LoopConfig.rate_interpolation`
    "hold": constants and steps) or interpolated linearly ("linear": ramps); $T$ is
    always piecewise linear; the phase setpoint $\varphi_s$ is always held (steps, as a
    controller's register is written). Before the first breakpoint the first value
    applies. All are evaluated at the start of every output row.

    **Arguments:**

    - `rate_times_s`, `rate_dps`: rate table (°/s).
    - `temperature_times_s`, `temperature_c`: temperature table (°C).
    - `phase_setpoint_times_s`, `phase_setpoint_deg`: the drive PLL's phase setpoint
      $\varphi_s$ (°), default 0 throughout. The PLL locks where the demodulated phase
      $\mathrm{atan2}(D_I, -D_Q)$ equals $-\varphi_s$, so $\varphi_s$ adds to the loop's
      phase like $\varphi_e$: the drive locks at
      $f \approx f_x(1 + \tan(\varphi_e + \varphi_s - \varphi_0)/2Q)$ and needs the least drive
      where $\varphi_e + \varphi_s = \varphi_0$ (the P-F characteristic; the `pf-sweep`
      scenario steps it). A program of the controller rather than of the world, it lives
      here with the other time tables (the sidecar writes it under `controller`).
    """

    rate_times_s: Float[Array, " nr"] = eqx.field(converter=_f64)
    rate_dps: Float[Array, " nr"] = eqx.field(converter=_f64)
    temperature_times_s: Float[Array, " nt"] = eqx.field(converter=_f64)
    temperature_c: Float[Array, " nt"] = eqx.field(converter=_f64)
    phase_setpoint_times_s: Float[Array, " ns"] = eqx.field(converter=_f64, default=(0.0,))
    phase_setpoint_deg: Float[Array, " ns"] = eqx.field(converter=_f64, default=(0.0,))


class Thermal(eqx.Module):
    r"""Linear temperature coefficients about `reference_c` (docs/design.md §2).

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
    r"""Noise levels and trends (used only when `LoopConfig.noise`; docs/design.md §4).

    The IEEE Std 952 terms of the rate output, each from a physical source. Angle random
    walk is white force and pick-off noise, as built; bias instability and rate random
    walk enter as a sense-mode force on the FTR's in-phase carrier, the force of an
    equivalent input rate $\Omega_n$ (the rate output reads $\Omega + \Omega_n$); the
    warm-up is a temperature trend through `Thermal`. Levels default to 0 (off).

    **Arguments:**

    - `thermomechanical`: multiplier of the thermomechanical force noise
      $S_f = 4k_BT\,\omega/(Qm)$ on each mode (1 = physical, 0 = off).
    - `pickoff_x_m_rthz`, `pickoff_y_m_rthz`: white pick-off noise referred to
      displacement, m/√Hz (one-sided): the front end's and converters' white noise.
    - `delay_drift_s`: stationary rms of a Gauss–Markov drift of $\tau$ (s); needs
      `time_varying_plant`.
    - `delay_drift_time_s`: its correlation time.
    - `bias_instability_dph`: $B$ (°/h), flicker (1/f) noise of the rate: two-sided PSD
      $B^2/(2\pi f)$ between the corners, Allan floor $0.664B$. Its sources are the 1/f
      noise of the pick-off amplifiers, mixers and DAC references and the slow charge
      fluctuations on the electrodes. A sum of `LoopConfig.flicker_sections` first-order
      Gauss–Markov processes of equal variance $B^2\Delta/\pi$ (rate in °/s), corners
      log-spaced $\Delta$ apart in $\ln f$; needs `LoopConfig.rate_noise`.
    - `flicker_corner_low_hz`, `flicker_corner_high_hz`: the lowest and highest corner.
      Below the lowest the PSD is flat (finite variance), above the highest it falls as
      $f^{-2}$; at two sections per decade it follows $1/f$ within 4 % from a decade
      inside either end (`gyrojax.noise.flicker_psd`, docs/design.md §4).
    - `rate_random_walk_dph_rth`: $K$ (°/h/√h), a random walk of the rate: two-sided
      PSD $K^2/(2\pi f)^2$, Allan variance $K^2\tau/3$; the integrated drift of the
      bias (stress relaxation, the electronics' slow offsets). Starts at 0; needs
      `LoopConfig.rate_noise`.
    - `warmup_c`, `warmup_time_s`: a warm-up transient: the device's temperature is
      $T(t) + A(1 - e^{-t/\tau_w})$ (K; s, 0 = a step at switch-on), the die and the
      electronics heating themselves after switch-on; it acts through the `Thermal`
      coefficients, so it needs `time_varying_plant`.
    """

    thermomechanical: Float[Array, ""] = eqx.field(converter=_f64)
    pickoff_x_m_rthz: Float[Array, ""] = eqx.field(converter=_f64)
    pickoff_y_m_rthz: Float[Array, ""] = eqx.field(converter=_f64)
    delay_drift_s: Float[Array, ""] = eqx.field(converter=_f64)
    delay_drift_time_s: Float[Array, ""] = eqx.field(converter=_f64)
    bias_instability_dph: Float[Array, ""] = eqx.field(converter=_f64, default=0.0)
    flicker_corner_low_hz: Float[Array, ""] = eqx.field(converter=_f64, default=1e-4)
    flicker_corner_high_hz: Float[Array, ""] = eqx.field(converter=_f64, default=1.0)
    rate_random_walk_dph_rth: Float[Array, ""] = eqx.field(converter=_f64, default=0.0)
    warmup_c: Float[Array, ""] = eqx.field(converter=_f64, default=0.0)
    warmup_time_s: Float[Array, ""] = eqx.field(converter=_f64, default=0.0)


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
