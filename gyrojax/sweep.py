r"""Open-loop frequency sweep of the drive mode: the chain the fit differentiates.

`SweepConfig` (stimulus, controller, LPF, decimation), `simulate_sweep_reference` (the
literal per-sample recurrence, the oracle) and `SweepModel` (the same arithmetic solved
block-parallel with the LPF's block kernels, agreeing with the reference to round-off),
`adc_noise`, `check_memory`, `delayed_codes`. The chain, its timing and the block
reorganisation: docs/design.md §3 and §5.
"""

from __future__ import annotations

import functools
import math
import os
from dataclasses import dataclass

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from . import _x64  # noqa: F401
from .dsp import BlockFilter, LowPass, block_filter, nco_step, references, sos_init, sos_step
from .errors import ConfigError
from .params import DriveMode
from .plant import DiscretePlant, discretize_drive_mode
from .stimulus import AbstractStimulus, Chirp
from .validation import (
    check_adc_bits,
    check_decimation,
    check_finite,
    check_has_rows,
    check_lpf_cutoff_hz,
    check_lpf_order,
    check_sample_rate_hz,
)

MAX_LOOP_DELAY_S = 100e-6
"""Longest transport delay a sweep model can represent (delay-line length)."""


@dataclass(frozen=True)
class SweepConfig:
    """Everything static about a sweep recording (the sidecar minus `truth`).

    Validated once, on construction, by the rules of `gyrojax.validation` (the same
    rules the sidecar reader applies); a value out of its domain raises `ConfigError`
    naming the field and its range.

    **Arguments:**

    - `stimulus`: an `AbstractStimulus` (`Chirp`, `Stepped`, `Multisine`) that can be
      played at `sample_rate_hz` (a stepped sweep's dwell lasts a controller sample or more).
    - `sample_rate_hz`: controller rate $f_s$, > 0.
    - `demod_phase_deg`: demodulation initial phase $\\varphi_0$, finite.
    - `lpf_order`, `lpf_cutoff_hz`: Butterworth LPF of both demodulator channels; order
      in 1..12, cutoff in (0, $f_s/2$).
    - `decimation`: controller samples per output row, >= 1 and at most the stimulus's
      length (the recording has at least one row).
    - `adc_bits`: ADC width in 2..32; `None` for an unquantised ADC.
    """

    stimulus: AbstractStimulus
    sample_rate_hz: float = 200_000.0
    demod_phase_deg: float = 0.0
    lpf_order: int = 2
    lpf_cutoff_hz: float = 20.0
    decimation: int = 200
    adc_bits: int | None = None

    # jaxtyping's check of `__init__` (on in the test suite) would refuse a wrongly typed
    # argument before `__post_init__` raises the `ConfigError` that names the field and its
    # domain; `__post_init__` checks every field's type and range itself.
    __no_type_check__ = True

    def __post_init__(self):
        if not isinstance(self.stimulus, AbstractStimulus):
            raise ConfigError(
                f"stimulus must be a gyrojax.stimulus.AbstractStimulus (a Chirp, a Stepped or "
                f"a Multisine), got {self.stimulus!r}"
            )
        fs = check_sample_rate_hz(self.sample_rate_hz)
        check_finite(self.demod_phase_deg, "demod_phase_deg")
        check_lpf_order(self.lpf_order)
        check_lpf_cutoff_hz(self.lpf_cutoff_hz, fs)
        check_decimation(self.decimation)
        check_adc_bits(self.adc_bits)
        st = self.stimulus
        st.check_sample_rate(fs)
        check_has_rows(self.n_steps, self.decimation)
        nyquist = 0.5 * fs
        if max(st.start_hz, st.stop_hz) >= nyquist:
            raise ConfigError(
                f"stimulus.stop_hz = {max(st.start_hz, st.stop_hz):g} Hz is at or above the "
                f"Nyquist frequency {nyquist:g} Hz of sample_rate_hz {fs:g}: the DDS cannot "
                f"synthesise it"
            )

    @property
    def lowpass(self) -> LowPass:
        return LowPass(self.lpf_order, self.lpf_cutoff_hz, self.sample_rate_hz)

    @functools.cached_property
    def lpf_sos(self) -> np.ndarray:
        """The LPF's second-order sections (`LowPass.sos`), designed once per configuration:
        the simulator, the fit and its checks share them (not to be modified in place)."""
        return self.lowpass.sos()

    @functools.cached_property
    def lpf_blocks(self) -> BlockFilter:
        """`gyrojax.dsp.block_filter` of `lpf_sos` over one row (`decimation` samples),
        built once per configuration and read-only."""
        bf = block_filter(self.lpf_sos, self.decimation)
        for a in bf:
            a.flags.writeable = False
        return bf

    @property
    def sample_period_s(self) -> float:
        return 1.0 / self.sample_rate_hz

    @property
    def n_steps(self) -> int:
        return self.stimulus.n_steps(self.sample_rate_hz)

    @property
    def n_rows(self) -> int:
        return self.n_steps // self.decimation

    @property
    def row_steps(self) -> np.ndarray:
        """Controller sample index of each output row, $k = (n+1)D - 1$."""
        return (np.arange(self.n_rows, dtype=np.int64) + 1) * self.decimation - 1

    @property
    def time_s(self) -> np.ndarray:
        return self.row_steps * self.sample_period_s

    @property
    def freq_hz(self) -> np.ndarray:
        return self.stimulus.freq_hz(self.row_steps, self.sample_rate_hz)

    @property
    def delay_line_length(self) -> int:
        return int(math.ceil(MAX_LOOP_DELAY_S * self.sample_rate_hz)) + 2

    def drive_code(self, k) -> np.ndarray:
        """The stimulus's drive $u_k$ (a swept sine: $a\\sin\\theta_k$) for $k\\ge0$, 0 before
        the sweep starts."""
        k = np.asarray(k, dtype=np.int64)
        u = self.stimulus.drive(np.maximum(k, 0), self.sample_rate_hz)
        return np.where(k >= 0, u, 0.0)


def paper_chirp_config(duration_s: float = 20.0, span_hz: float = 2.0, **kw) -> SweepConfig:
    """±`span_hz` linear chirp around the paper's $f_x$ (the bundled default)."""
    f0 = 3436.88
    return SweepConfig(Chirp(f0 - span_hz, f0 + span_hz, duration_s, 1.0), **kw)


# --- the literal recurrence -------------------------------------------------------


BYTES_PER_STEP = 80
"""Memory a `SweepModel` and its simulation hold per controller step, rounded up from the
figure `benchmarks/bench_sweep.py` measures (peak resident memory of two chirp lengths,
`benchmarks/results/sweep.md`)."""


def physical_memory_bytes() -> int | None:
    """This machine's physical memory, or None where the OS does not say."""
    try:
        return int(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):
        return None


def check_memory(config: SweepConfig) -> None:
    """Refuse, before allocating, a sweep whose simulation would not fit in memory.

    The block-parallel chain holds every controller step at once
    (`BYTES_PER_STEP` each); a sweep that needs more than 80 % of physical memory is a
    `ConfigError` that says how much it would need.
    """
    need = BYTES_PER_STEP * config.n_steps
    have = physical_memory_bytes()
    if have is not None and need > 0.8 * have:
        raise ConfigError(
            f"a {config.n_steps / config.sample_rate_hz:g} s sweep at "
            f"{config.sample_rate_hz:g} Hz has {config.n_steps:,} controller steps and needs "
            f"about {need / 2**30:.1f} GiB to simulate; this machine has "
            f"{have / 2**30:.1f} GiB: shorten the sweep or lower the sample rate"
        )


def _quantise(xm, adc_bits):
    if adc_bits is None:
        return xm
    full = 2.0 ** (adc_bits - 1)
    return jnp.clip(jnp.round(xm), -full, full - 1)


def simulate_sweep_reference(
    device: DriveMode,
    config: SweepConfig,
    adc_noise_lsb: Float[Array, "rows dec"] | None = None,
) -> tuple[Float[Array, " rows"], Float[Array, " rows"]]:
    """Sample-by-sample sweep as the FPGA runs it; returns `(d_i, d_q)` per output row.

    **Arguments:**

    - `device`: the drive mode (`f_hz`, `Q`, `loop_delay_s`, `gain`).
    - `config`: the static sweep description.
    - `adc_noise_lsb`: optional additive ADC noise per controller sample, in time order
      reshaped to (rows, decimation).
    """
    return _reference(device, config, adc_noise_lsb)


@eqx.filter_jit
def _reference(device, config, adc_noise_lsb):
    fs = config.sample_rate_hz
    ts = 1.0 / fs
    dec = config.decimation
    rows = config.n_rows
    sos = jnp.asarray(config.lpf_sos)
    freq = config.stimulus.freq_fn(fs)
    phi0 = np.deg2rad(config.demod_phase_deg)
    nbuf = config.delay_line_length
    plant, d = discretize_drive_mode(device, fs)
    d = jnp.clip(d, 0, nbuf - 2)
    g0 = plant.gamma0[:, 0]
    g1 = plant.gamma1[:, 0]
    if adc_noise_lsb is None:
        adc_noise_lsb = jnp.zeros((rows, dec))
    drive = config.stimulus.drive_fn(fs)

    def inner(carry, xs):
        s, buf, phase, zi, zq = carry
        k, noise = xs
        xm = _quantise(device.gain * s[0] + noise, config.adc_bits)
        sin_r, cos_r = references(phase, phi0)
        zi, yi = sos_step(zi, xm * sin_r, sos)
        zq, yq = sos_step(zq, xm * cos_r, sos)
        u = drive(k, phase)
        buf = jnp.concatenate([u[None], buf[:-1]])
        s = plant.Ad @ s + g0 * buf[d] + g1 * buf[d + 1]
        phase = nco_step(phase, freq(k), ts)
        return (s, buf, phase, zi, zq), (yi, yq)

    def outer(carry, xs):
        n, noise_row = xs
        ks = n * dec + jnp.arange(dec)
        carry, (yi, yq) = jax.lax.scan(inner, carry, (ks, noise_row))
        return carry, (yi[-1], yq[-1])

    init = (jnp.zeros(2), jnp.zeros(nbuf), jnp.zeros(()), sos_init(sos), sos_init(sos))
    _, (d_i, d_q) = jax.lax.scan(outer, init, (jnp.arange(rows), adc_noise_lsb))
    return d_i, d_q


# --- the block-parallel evaluation ------------------------------------------------


def delayed_codes(drive_code, d, config, advance: int = 0):
    """The delay line's taps $d$ and $d+1$ of `drive_code` (`SweepModel.drive_code`, offset
    by `delay_line_length`), `[j, n]` for sample $k = nD + j$, read `advance` samples ahead
    (0 or 1); $d$ clipped to the line."""
    dec, rows, nbuf = config.decimation, config.n_rows, config.delay_line_length
    d = jnp.clip(d, 0, nbuf - 2)
    u0 = jax.lax.dynamic_slice(drive_code, (nbuf - d + advance,), (rows * dec,))
    u1 = jax.lax.dynamic_slice(drive_code, (nbuf - d - 1 + advance,), (rows * dec,))
    return u0.reshape(rows, dec).T, u1.reshape(rows, dec).T


def _mul2(P, A):
    """2×2 matrix product written out (same order as a dot of length 2)."""
    return jnp.stack(
        [
            jnp.stack(
                [P[0, 0] * A[0, 0] + P[0, 1] * A[1, 0], P[0, 0] * A[0, 1] + P[0, 1] * A[1, 1]]
            ),
            jnp.stack(
                [P[1, 0] * A[0, 0] + P[1, 1] * A[1, 0], P[1, 0] * A[0, 1] + P[1, 1] * A[1, 1]]
            ),
        ]
    )


class SweepModel(eqx.Module):
    """Fast, exact, forward-differentiable evaluation of one sweep configuration.

    Build once per recording (`SweepModel(config)` precomputes the drive code, the
    mixer references and the LPF's block kernels, which depend only on the
    configuration); call with a `DriveMode` to get the noise-free `(d_i, d_q)`. The
    fit's `fitting.sweep.model.TimeDomainModel` wraps one and evaluates the same chain
    (`block_displacement`, `demodulate_rows`) with its own discretisation.
    """

    config: SweepConfig = eqx.field(static=True)
    drive_code: Float[Array, " n"]  # u_k for k = -nbuf .. rows*dec (one past the last sample)
    ref_sin: Float[Array, "dec rows"]
    ref_cos: Float[Array, "dec rows"]
    filt_A_L: Float[Array, "q q"]
    filt_c_last: Float[Array, " q"]
    filt_k: Float[Array, " dec"]
    filt_M: Float[Array, "dec q"]

    def __init__(self, config: SweepConfig):
        check_memory(config)
        self.config = config
        dec, rows = config.decimation, config.n_rows
        nbuf = config.delay_line_length
        # One past the last sample: a chain read one sample ahead (`delayed_codes`) needs it.
        k = np.arange(-nbuf, rows * dec + 1, dtype=np.int64)
        self.drive_code = jnp.asarray(config.drive_code(k))
        phase = config.stimulus.phase_cycles(np.arange(rows * dec), config.sample_rate_hz)
        arg = 2.0 * np.pi * phase + np.deg2rad(config.demod_phase_deg)
        self.ref_sin = jnp.asarray(np.sin(arg).reshape(rows, dec).T)
        self.ref_cos = jnp.asarray(np.cos(arg).reshape(rows, dec).T)
        bf = config.lpf_blocks
        self.filt_A_L = jnp.asarray(bf.A_L)
        self.filt_c_last = jnp.asarray(bf.c_last)
        self.filt_k = jnp.asarray(bf.k)
        self.filt_M = jnp.asarray(bf.M)

    def displacement(self, device: DriveMode) -> Float[Array, "dec rows"]:
        """Drive displacement $x(kT_s)$, sample $k = nD + j$ at `[j, n]`."""
        plant, d = discretize_drive_mode(device, self.config.sample_rate_hz)
        return self.block_displacement(plant, d)

    def block_displacement(
        self, plant: DiscretePlant, d, advance: int = 0
    ) -> Float[Array, "dec rows"]:
        """$x(kT_s)$ of the discretised drive mode `plant` with whole-sample delay `d`, the
        drive code read `advance` samples ahead (`delayed_codes`); `[j, n]` for $k = nD + j$.

        The 2×2 products are written out elementwise (XLA:CPU runs the tiny batched dots of
        a forward-mode Jacobian ~8× slower than the fused elementwise arithmetic).
        """
        cfg = self.config
        dec, rows = cfg.decimation, cfg.n_rows
        u0, u1 = delayed_codes(self.drive_code, d, cfg, advance)
        Ad = plant.Ad
        g0 = plant.gamma0[:, 0]
        g1 = plant.gamma1[:, 0]

        # Response of every block from zero state, all blocks at once.
        def within(p, xs):
            a, b = xs
            x0 = Ad[0, 0] * p[0] + Ad[0, 1] * p[1] + g0[0] * a + g1[0] * b
            x1 = Ad[1, 0] * p[0] + Ad[1, 1] * p[1] + g0[1] * a + g1[1] * b
            return (x0, x1), p[0]

        zeros = jnp.zeros(rows, self.drive_code.dtype)
        (e0, e1), x_part = jax.lax.scan(within, (zeros, zeros), (u0, u1))

        # Block-start states s_n, then the free response A_d^j s_n inside each block.
        Ad_L = jnp.linalg.matrix_power(Ad, dec)

        def across(s, p):
            s0 = Ad_L[0, 0] * s[0] + Ad_L[0, 1] * s[1] + p[0]
            s1 = Ad_L[1, 0] * s[0] + Ad_L[1, 1] * s[1] + p[1]
            return (s0, s1), s

        zero = jnp.zeros((), self.drive_code.dtype)
        _, (s0, s1) = jax.lax.scan(across, (zero, zero), (e0, e1))

        def powers(P, _):
            return _mul2(P, Ad), P[0]

        _, first_rows = jax.lax.scan(powers, jnp.eye(2), None, length=dec)
        return x_part + (first_rows[:, 0:1] * s0[None, :] + first_rows[:, 1:2] * s1[None, :])

    def demodulate_rows(self, x_m: Float[Array, "dec rows *c"]) -> Float[Array, "rows 2 *c"]:
        """LPF'd mixer outputs $[D_I, D_Q]$ at the rows from ADC readings `x_m`.

        Linear in `x_m`: every trailing index of `x_m` is an independent reading (a
        Jacobian column), demodulated by the same matrix products (plain `(q, D) @ (D, n)`
        products: an `einsum` lowers on XLA:CPU to a dot with a much slower layout).
        """
        dec, rows = x_m.shape[:2]
        tail = x_m.shape[2:]
        x = x_m.reshape(dec, rows, -1)
        v = jnp.stack([x * self.ref_sin[..., None], x * self.ref_cos[..., None]], axis=2)
        v = v.reshape(dec, -1)  # (dec, rows · 2 · c)
        direct = (self.filt_k @ v).reshape(rows, -1)
        drive = (self.filt_M.T @ v).reshape(-1, rows, direct.shape[1])  # (q, rows, 2c)

        def across(q, xs):
            g, dk = xs
            y = self.filt_c_last @ q + dk
            return self.filt_A_L @ q + g, y

        q0 = jnp.zeros((self.filt_A_L.shape[0], direct.shape[1]), x.dtype)
        _, y = jax.lax.scan(across, q0, (jnp.moveaxis(drive, 1, 0), direct))
        return y.reshape(rows, 2, *tail)

    def demodulate(self, x_m: Float[Array, "dec rows"]):
        """`(d_i, d_q)`: `demodulate_rows` of one reading `x_m`."""
        y = self.demodulate_rows(x_m)
        return y[:, 0], y[:, 1]

    def __call__(self, device: DriveMode):
        """Noise-free `(d_i, d_q)` of the device on this sweep (gain applied at the end)."""
        x = self.displacement(device)
        d_i, d_q = self.demodulate(x)
        return device.gain * d_i, device.gain * d_q

    def measure(self, device: DriveMode, adc_noise_lsb=None):
        """`(d_i, d_q)` with ADC noise `(rows, dec)` in time order and quantisation."""
        return self.measure_counting_clipped(device, adc_noise_lsb)[:2]

    def measure_counting_clipped(self, device: DriveMode, adc_noise_lsb=None):
        """`(d_i, d_q, n_clipped)`: `measure` and how many ADC samples hit full scale.

        A reading beyond the converter's range is clipped to $[-2^{b-1}, 2^{b-1}-1]$ as the
        hardware does; `n_clipped` counts those samples (0 for an ideal ADC).
        """
        x_m = device.gain * self.displacement(device)
        if adc_noise_lsb is not None:
            x_m = x_m + jnp.asarray(adc_noise_lsb).T
        bits = self.config.adc_bits
        if bits is None:
            n_clipped = jnp.zeros((), jnp.int64)
        else:
            full = 2.0 ** (bits - 1)
            n_clipped = jnp.sum((jnp.round(x_m) < -full) | (jnp.round(x_m) > full - 1))
        d_i, d_q = self.demodulate(_quantise(x_m, bits))
        return d_i, d_q, n_clipped


def adc_noise(key, config: SweepConfig, noise_lsb) -> Float[Array, "rows dec"]:
    """White Gaussian ADC noise per controller sample, (rows, decimation) in time order."""
    return noise_lsb * jax.random.normal(key, (config.n_rows, config.decimation))
