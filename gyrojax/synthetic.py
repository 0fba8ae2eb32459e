"""Synthetic sweep recordings: the chain of `gyrojax.sweep` plus ADC noise, with `truth`."""

from __future__ import annotations

import warnings

import jax
import numpy as np

from . import _x64  # noqa: F401
from .errors import AdcClipping
from .io import SweepRecording
from .params import DriveMode, phase_delay_deg
from .sweep import SweepConfig, SweepModel, adc_noise


@jax.jit
def _measure(model: SweepModel, device: DriveMode, noise):
    # One module-level jitted function: repeated simulations of the same shape reuse it.
    return model.measure_counting_clipped(device, noise)


def truth_block(device: DriveMode, config: SweepConfig, noise_lsb: float) -> dict:
    """The sidecar `truth` of docs/design.md §5 for a drive-mode-only device."""
    f = float(device.f_hz)
    tau = float(device.loop_delay_s)
    return {
        "f_hz": f,
        "Q": float(device.Q),
        "loop_delay_s": tau,
        "gain": float(device.gain),
        "phase_delay_deg": float(phase_delay_deg(f, tau, config.sample_rate_hz)),
        "noise_lsb": float(noise_lsb),
    }


def synthesize_sweep(
    device: DriveMode,
    config: SweepConfig,
    noise_lsb: float = 0.0,
    seed: int = 0,
    model: SweepModel | None = None,
) -> SweepRecording:
    """Simulate the recording `config` describes for `device`, with white ADC noise.

    **Arguments:**

    - `device`: the drive mode that produced the recording (becomes `truth`).
    - `config`: the sweep; `config.adc_bits` sets quantisation to integer LSB.
    - `noise_lsb`: RMS of white Gaussian ADC noise per controller sample, in LSB.
    - `seed`: PRNG seed of the noise (same seed, same recording, bit for bit).
    - `model`: a prebuilt `SweepModel(config)` to reuse across many recordings.

    **Returns:** a `SweepRecording` with `truth` filled in and the ADC's stated noise
    (`adc_noise_lsb`, the sidecar's `controller.adc_noise_lsb`).
    """
    model = SweepModel(config) if model is None else model
    noise = None
    if noise_lsb > 0:
        noise = adc_noise(jax.random.PRNGKey(seed), config, noise_lsb)
    d_i, d_q, n_clipped = _measure(model, device, noise)
    n_clipped = int(n_clipped)
    if n_clipped:
        full = 2 ** (config.adc_bits - 1)
        warnings.warn(
            f"{n_clipped:,} of {config.n_rows * config.decimation:,} ADC samples clipped at "
            f"the {config.adc_bits}-bit full scale (-{full}..{full - 1} LSB): the drive is "
            f"too strong for the converter",
            AdcClipping,
            stacklevel=2,
        )
    return SweepRecording(
        config=config,
        time_s=config.time_s,
        freq_hz=config.freq_hz,
        d_i=np.asarray(d_i),
        d_q=np.asarray(d_q),
        truth=truth_block(device, config, noise_lsb),
        adc_noise_lsb=float(noise_lsb),
    )
