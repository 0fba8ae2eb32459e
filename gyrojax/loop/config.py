r"""`LoopConfig`: everything structural about a closed-loop run (static under `jit`)."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

import numpy as np

from ..dsp import LowPass
from ..errors import ConfigError
from ..validation import (
    check_adc_bits,
    check_decimation,
    check_integer,
    check_lpf_cutoff_hz,
    check_lpf_order,
    check_nonnegative,
    check_positive,
    check_sample_rate_hz,
)

NOISE_GENERATORS = ("splitmix", "threefry")
"""Values of `LoopConfig.noise_generator` (the first is the default)."""


_FLAGS = ("noise", "compensation", "time_varying_plant", "rate_noise")
"""`LoopConfig`'s boolean fields."""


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
    - `noise`: simulate the noise terms of `LoopParams.noise` (force, pick-off and
      delay-drift noise; the warm-up; with `rate_noise` also the rate noise).
    - `compensation`: inject the reference tone and run the $\varphi_0$ integrator;
      `False` holds $\varphi_0$ at `demod_phase_deg` and injects nothing.
    - `time_varying_plant`: re-discretise the plant every row from $T(t)$ and the delay
      drift, every `plant_update_rows` rows (its cost: `benchmarks/results/closed_loop.md`).
    - `rate_interpolation`: "hold" or "linear" (see `Environment`).
    - `max_loop_delay_s`: longest $\tau$ the delay line holds (sets its length).
    - `noise_generator`: how the per-sample Gaussians are drawn (`NOISE_GENERATORS`):
      "splitmix" (default) SplitMix64 words of a per-run seed at the sample's global
      index, each 32-bit half through the float32 inverse error function; "threefry"
      the earlier generator, `jax.random.normal(fold_in(key_rows, n))` in
      float64 per row $n$, slower (`gyrojax.loop.run.row_normals`). Both make
      row $n$'s noise a function of the key and $n$ only, so chunking changes nothing.
    - `rate_noise`: with `noise`, simulate the bias instability and rate random walk of
      `NoiseParams` (a carried state of `flicker_sections` + 1 Gauss–Markov sections,
      updated once per output row from a stream of its own). False (default) leaves
      their levels unused and the run as it was before they existed, bit for bit.
    - `flicker_sections`: the sections of the bias-instability generator (≥ 2, a
      structural count: it sets the carry's shape); 2 per decade of corner range keep
      the PSD within 4 % of 1/f from a decade inside the corners (docs/design.md §4).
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
    noise_generator: str = "splitmix"
    rate_noise: bool = False
    flicker_sections: int = 9

    # jaxtyping's check of `__init__` (on in the test suite) would refuse a wrongly typed
    # argument before `__post_init__` raises the `ConfigError` that names the field and its
    # domain (as `gyrojax.sweep.SweepConfig`); `__post_init__` checks every field itself.
    __no_type_check__ = True

    def __post_init__(self):
        # One rule per fact, shared with the sidecar readers (`gyrojax.validation`).
        for name in _FLAGS:
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"{name} must be true or false, got {getattr(self, name)!r}")
        fs = check_sample_rate_hz(self.sample_rate_hz)
        check_decimation(self.decimation)
        check_decimation(self.control_decimation, "control_decimation")
        if self.decimation % self.control_decimation:
            raise ConfigError(
                f"control_decimation must divide decimation ({self.decimation}), "
                f"got {self.control_decimation}"
            )
        check_integer(self.plant_update_rows, "plant_update_rows", minimum=1)
        check_integer(self.flicker_sections, "flicker_sections", minimum=2)
        check_positive(self.duration_s, "duration_s")
        if self.rate_interpolation not in ("hold", "linear"):
            raise ConfigError(
                f"rate_interpolation must be 'hold' or 'linear', got {self.rate_interpolation!r}"
            )
        check_adc_bits(self.adc_bits)
        if self.noise_generator not in NOISE_GENERATORS:
            raise ConfigError(
                f"noise_generator must be one of {', '.join(map(repr, NOISE_GENERATORS))}, "
                f"got {self.noise_generator!r}"
            )
        check_nonnegative(self.max_loop_delay_s, "max_loop_delay_s")
        if self.max_loop_delay_s > 1e-3:
            raise ConfigError(f"max_loop_delay_s must be in 0..1e-3 s, got {self.max_loop_delay_s}")
        check_lpf_order(self.demod_lpf_order, "demod_lpf_order")
        check_lpf_order(self.reference_lpf_order, "reference_lpf_order")
        check_lpf_cutoff_hz(self.demod_lpf_cutoff_hz, fs, "demod_lpf_cutoff_hz")
        check_lpf_cutoff_hz(self.reference_lpf_cutoff_hz, fs, "reference_lpf_cutoff_hz")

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
        return {f.name: getattr(self, f.name) for f in fields(self)}
