r"""Named closed-loop scenarios: the paper's experiments as runs of the default instrument.

Each scenario is a static `LoopConfig`, the paper-calibrated `LoopParams`
(`gyrojax.calibration`) with its rate and temperature tables, and one line saying what it
is.

Public names: `Scenario`, `SCENARIOS`, `build_scenario`, `scale_factor_table`,
`pf_sweep_program`, `zro_design` (names and descriptions: `gyrojax.scenario_names`).

docs/design.md §9 (the scenarios).
"""

from __future__ import annotations

from dataclasses import dataclass

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from . import (
    _x64,  # noqa: F401
    paper,
)
from .calibration import (
    FX_TEMPCO_PPM_PER_C,
    WARMUP_TIME_S,
    ZRO_RECORD_S,
    ZRO_WARMUP_S,
    constant_environment,
    paper_params,
    paper_warmup_c,
)
from .errors import ConfigError
from .loop import (
    Environment,
    LoopConfig,
    LoopParams,
)
from .params import (
    PAPER_FX_HZ,
    PAPER_PHASE_DELAY_DEG,
    loop_delay_from_phase,
)
from .scenario_names import SCENARIO_DESCRIPTIONS

# --- named scenarios -------------------------------------------------------------------

SCALE_FACTOR_RATES_DPS = (0.1, 0.2, 0.5, 1, 2, 5, 10, 20, 50, 100, 200)


@dataclass(frozen=True)
class Scenario:
    """A named run: its static `config`, its `params`, and one line saying what it is."""

    name: str
    config: LoopConfig
    params: LoopParams
    description: str


def _table(times, values):
    return np.asarray(times, float), np.asarray(values, float)


def build_scenario(
    name: str = "paper",
    *,
    duration_s: float | None = None,
    noise: bool = True,
    compensation: bool = True,
    sample_rate_hz: float = 200_000.0,
) -> Scenario:
    """Build a scenario of `SCENARIOS` by name.

    **Arguments:**

    - `name`: one of `SCENARIOS`.
    - `duration_s`: simulated time (default per scenario).
    - `noise`: noise on (force, pick-off, ADC rounding is always on, delay drift).
    - `compensation`: reference tone and φ0 integrator on.
    - `sample_rate_hz`: controller rate.
    """
    if name not in SCENARIOS:
        raise ConfigError(f"unknown scenario {name!r}; choose one of {', '.join(SCENARIOS)}")
    # Every scenario is the paper's gyro: its reference tone (f_x + Δf_r) must lie below
    # Nyquist, and the paper's phase delay must be reachable with a causal delay (the
    # zero-order hold alone gives -360° f_x Ts/2).
    highest_hz = PAPER_FX_HZ + paper.REFERENCE_OFFSET_HZ
    if not sample_rate_hz > 2.0 * highest_hz:
        raise ConfigError(
            f"sample_rate_hz {sample_rate_hz:g} Hz is too low for the {name!r} scenario: "
            f"its drive and reference tones reach {highest_hz:g} Hz, so the controller "
            f"needs more than twice that, {2.0 * highest_hz:g} Hz (Nyquist)"
        )
    if loop_delay_from_phase(PAPER_PHASE_DELAY_DEG, PAPER_FX_HZ, sample_rate_hz) < 0:
        lowest = 1.0 / (-2.0 * PAPER_PHASE_DELAY_DEG / (360.0 * PAPER_FX_HZ))
        raise ConfigError(
            f"sample_rate_hz {sample_rate_hz:g} Hz is too low for the {name!r} scenario: "
            f"the zero-order hold alone then delays the drive by more than the paper's "
            f"{PAPER_PHASE_DELAY_DEG:g} deg at {PAPER_FX_HZ:g} Hz; use at least "
            f"{lowest:.6g} Hz"
        )
    return SCENARIOS[name](duration_s, noise, compensation, sample_rate_hz)


def _paper(duration_s, noise, compensation, fs):
    config = LoopConfig(
        sample_rate_hz=fs,
        duration_s=60.0 if duration_s is None else duration_s,
        noise=noise,
        compensation=compensation,
        time_varying_plant=noise,  # the delay drift needs the per-row plant
    )
    return Scenario("paper", config, paper_params(config), SCENARIO_DESCRIPTIONS["paper"])


def _rate_steps(duration_s, noise, compensation, fs):
    times, rates = _table([0, 5, 10, 15, 20, 25], [0, 10, -10, 100, -100, 0])
    config = LoopConfig(
        sample_rate_hz=fs,
        duration_s=30.0 if duration_s is None else duration_s,
        noise=noise,
        compensation=compensation,
    )
    env = constant_environment()
    env = Environment(times, rates, env.temperature_times_s, env.temperature_c)
    design = {"compensation_on_s": 2.0, "compensator_time_constant_s": 0.5}
    params = paper_params(config, environment=env, design=design)
    return Scenario("rate-steps", config, params, SCENARIO_DESCRIPTIONS["rate-steps"])


def _scale_factor(duration_s, noise, compensation, fs):
    dwell = 2.0
    rates = [0.0] + [s * r for r in SCALE_FACTOR_RATES_DPS for s in (1, -1)]
    start = 6.0  # drive lock + compensator settling before the first rate
    times = [0.0] + [start + i * dwell for i in range(len(rates) - 1)]
    total = times[-1] + dwell
    config = LoopConfig(
        sample_rate_hz=fs,
        duration_s=total if duration_s is None else duration_s,
        noise=noise,
        compensation=compensation,
    )
    env = constant_environment()
    env = Environment(
        np.asarray(times), np.asarray(rates), env.temperature_times_s, env.temperature_c
    )
    design = {"compensation_on_s": 1.0, "compensator_time_constant_s": 0.5}
    params = paper_params(config, environment=env, design=design)
    return Scenario("scale-factor", config, params, SCENARIO_DESCRIPTIONS["scale-factor"])


def _temperature(duration_s, noise, compensation, fs):
    duration = 120.0 if duration_s is None else duration_s
    config = LoopConfig(
        sample_rate_hz=fs,
        duration_s=duration,
        noise=noise,
        compensation=compensation,
        time_varying_plant=True,
    )
    start = min(10.0, 0.2 * duration)
    env = Environment(
        np.array([0.0]),
        np.array([0.0]),
        np.array([0.0, start, duration]),
        np.array([-20.0, -20.0, 40.0]),
    )
    design = {"compensation_on_s": 2.0, "compensator_time_constant_s": 2.5}
    fx_start = PAPER_FX_HZ + FX_TEMPCO_PPM_PER_C * 1e-6 * PAPER_FX_HZ * (-45.0)
    params = paper_params(config, environment=env, design=design)
    # The PLL starts where the cold resonator is (a gyro would look it up in its table).
    params = eqx.tree_at(lambda p: p.controller.f_center_hz, params, jnp.asarray(fx_start))
    return Scenario("temperature", config, params, SCENARIO_DESCRIPTIONS["temperature"])


ZRO_FTR_CROSSOVER_HZ = 2.0
"""`zro`: the FTR's integral crossover. The rate output is the FTR integrator, white
force noise seen through the loop; at the default 0.8 Hz its Allan deviation is below the
−½ line up to ≈2 s (σ(1 s)·√τ ≈ 0.85 N), while Fig. 17 shows white noise through
τ ≈ 1 s. 2 Hz (gain margin 2.6) brings the −½ region down to ≈0.3 s (0.95 N at 1 s);
3 Hz leaves a gain margin of 1.7, 4 Hz a resonance near 10 Hz."""


def zro_design() -> dict:
    """`design_controller` keywords of the `zro` scenario (compensator on at 2 s, T_c 2.5 s)."""
    return {
        "compensation_on_s": 2.0,
        "compensator_time_constant_s": 2.5,
        "ftr_crossover_hz": ZRO_FTR_CROSSOVER_HZ,
    }


def _zro(duration_s, noise, compensation, fs):
    config = LoopConfig(
        sample_rate_hz=fs,
        duration_s=ZRO_RECORD_S + ZRO_WARMUP_S if duration_s is None else duration_s,
        noise=noise,
        compensation=compensation,
        time_varying_plant=noise,  # the warm-up needs the per-row plant
    )
    params = paper_params(config, design=zro_design())
    # The switch-on record at room temperature warms up (the other scenarios start warm:
    # Fig. 18's incubator soaks, Figs. 13-15's runs are seconds to minutes).
    params = eqx.tree_at(
        lambda p: (p.noise.warmup_c, p.noise.warmup_time_s),
        params,
        (jnp.asarray(paper_warmup_c(fs)), jnp.asarray(WARMUP_TIME_S)),
    )
    return Scenario("zro", config, params, SCENARIO_DESCRIPTIONS["zro"])


SCALE_FACTOR_START_S = 6.0
"""Drive lock and compensator settling before the first rate of the scale-factor tables."""


def scale_factor_table(dwell_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Times and rates of the Fig. 15 table: 0, then ±0.1 … ±200 °/s, `dwell_s` each."""
    rates = [0.0] + [s * r for r in SCALE_FACTOR_RATES_DPS for s in (1, -1)]
    times = [0.0] + [SCALE_FACTOR_START_S + i * dwell_s for i in range(len(rates) - 1)]
    return np.asarray(times, float), np.asarray(rates, float)


def _scale_factor_settled(duration_s, noise, compensation, fs):
    # The dwell follows from the duration (10 s each by default): the FTR's integral loops
    # decay at >= 4.5 rad/s, so a 400 deg/s step needs several seconds to settle to ppm.
    n_steps = 2 * len(SCALE_FACTOR_RATES_DPS)
    total = SCALE_FACTOR_START_S + n_steps * 10.0 if duration_s is None else duration_s
    dwell = (total - SCALE_FACTOR_START_S) / n_steps
    if not dwell > 0:
        raise ConfigError(
            f"duration_s {total:g} s leaves no dwell for the scale-factor table: it needs "
            f"more than the {SCALE_FACTOR_START_S:g} s start"
        )
    times, rates = scale_factor_table(dwell)
    config = LoopConfig(sample_rate_hz=fs, duration_s=total, noise=noise, compensation=compensation)
    env = constant_environment()
    env = Environment(times, rates, env.temperature_times_s, env.temperature_c)
    design = {"compensation_on_s": 1.0, "compensator_time_constant_s": 0.5}
    params = paper_params(config, environment=env, design=design)
    return Scenario(
        "scale-factor-settled", config, params, SCENARIO_DESCRIPTIONS["scale-factor-settled"]
    )


PF_SWEEP_SETPOINTS_DEG = (-30.0, -20.0, -10.0, 0.0, 10.0, 20.0, 30.0)
"""`pf-sweep`: the drive PLL's phase setpoints, in order."""
PF_SWEEP_LOCK_S = 3.0
"""`pf-sweep`: lock at setpoint 0 before the first step."""
PF_SWEEP_DWELL_S = 3.0
r"""`pf-sweep`: dwell per setpoint. After a 30° step the drive frequency is within 1e-3 of
the step in 1 s and the drive level in 2.2 s (the AGC against the resonator's
$2Q/\omega_x$ = 0.75 s); the transients carry information too."""


def pf_sweep_program(duration_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Times and values of the `pf-sweep` setpoint program over `duration_s`.

    0° for `PF_SWEEP_LOCK_S`, then `PF_SWEEP_SETPOINTS_DEG` with equal dwells that fill
    the duration (`PF_SWEEP_DWELL_S` each at the default 24 s).
    """
    n = len(PF_SWEEP_SETPOINTS_DEG)
    dwell = (duration_s - PF_SWEEP_LOCK_S) / n
    if not dwell >= 0.5:
        raise ConfigError(
            f"duration_s {duration_s:g} s is too short for the pf-sweep scenario: its "
            f"{n} setpoints need at least 0.5 s each after the {PF_SWEEP_LOCK_S:g} s lock, "
            f"{PF_SWEEP_LOCK_S + 0.5 * n:g} s in all"
        )
    times = [0.0] + [PF_SWEEP_LOCK_S + i * dwell for i in range(n)]
    return np.asarray(times), np.asarray((0.0, *PF_SWEEP_SETPOINTS_DEG))


def _pf_sweep(duration_s, noise, compensation, fs):
    # A P-F sweep runs with the compensator off (`compensation` is not used): the
    # setpoint program moves the lock phase, which the compensator would undo. No delay
    # drift (`time_varying_plant` off): the sweep identifies the delay of its 24 s.
    del compensation
    duration = PF_SWEEP_LOCK_S + len(PF_SWEEP_SETPOINTS_DEG) * PF_SWEEP_DWELL_S
    duration = duration if duration_s is None else duration_s
    config = LoopConfig(sample_rate_hz=fs, duration_s=duration, noise=noise, compensation=False)
    times, values = pf_sweep_program(duration)
    env = eqx.tree_at(
        lambda e: (e.phase_setpoint_times_s, e.phase_setpoint_deg),
        constant_environment(),
        (jnp.asarray(times), jnp.asarray(values)),
    )
    params = paper_params(config, environment=env)
    return Scenario("pf-sweep", config, params, SCENARIO_DESCRIPTIONS["pf-sweep"])


SCENARIOS = {  # the same names as SCENARIO_DESCRIPTIONS (tested)
    "paper": _paper,
    "rate-steps": _rate_steps,
    "scale-factor": _scale_factor,
    "temperature": _temperature,
    "zro": _zro,
    "scale-factor-settled": _scale_factor_settled,
    "pf-sweep": _pf_sweep,
}
"""Scenario builders by name: `(duration_s, noise, compensation, sample_rate_hz) -> Scenario`."""
